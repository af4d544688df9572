"""Truth model B: path following, kinematic.

The bevel tip cuts a path of layer-dependent curvature and the shaft lies on the path cut so far (history
dependent, a small elastic relaxation, curvature at the tip).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from ..errors import NeedleShapeError
from ..rod import rot_x
from ._geometry import _curvature_at, _rot_z, _step
from .kirchhoff_rod import solve_rod
from .physical_tissue import Insertion, Tissue, TissueLayer


@dataclass(frozen=True, eq=False)
class PathSimulation:
    """A needle lying on the path its tip cut (truth model B), on a uniform arclength grid.

    The same attributes as :class:`RodSimulation` where they mean the same (no forces: the model is
    kinematic), so :func:`grating_curvatures`, :func:`truth_3d` and :func:`image_truth` take either.

    Attributes
    ----------
    depth_mm : float
    s_mm : ndarray, shape (N,)
    positions_mm : ndarray, shape (N, 3)
    frames : ndarray, shape (N, 3, 3)
    curvature : ndarray, shape (N, 3)
        Body curvature of the shaft at depth L (1/mm), relaxation included; torsion 0.
    cut_curvature : ndarray, shape (N, 3)
        Curvature of the path as cut (no relaxation), in the same body frame (1/mm).
    theta0_rad : float
    tissue : str
    relaxation : float
    """

    depth_mm: float
    s_mm: np.ndarray
    positions_mm: np.ndarray
    frames: np.ndarray
    curvature: np.ndarray
    cut_curvature: np.ndarray
    theta0_rad: float
    tissue: str
    relaxation: float = 0.0

    @property
    def tip_mm(self) -> np.ndarray:
        """Tip position r(L), shape (3,)."""
        return self.positions_mm[-1]

    def curvature_at(self, s_mm: np.ndarray) -> np.ndarray:
        """w at arclengths ``s_mm`` (linear interpolation; 0 outside the tissue, s < 0)."""
        return _curvature_at(self.s_mm, self.curvature, s_mm)


@lru_cache(maxsize=64)
def _path_curvature(layer: TissueLayer, stiffness: tuple, depth_mm: float) -> float:
    rod = solve_rod(np.array(stiffness), depth_mm, Tissue("equivalent", (replace(layer, thickness_mm=math.inf),)))
    defl = float(np.hypot(rod.tip_mm[0], rod.tip_mm[1]))
    if defl <= 0:
        return 0.0
    # the arc of curvature k through the insertion point deflects its end by (1 - cos kL) / k
    return float(brentq(lambda k: (1.0 - math.cos(k * depth_mm)) / k - defl, 1e-12, math.pi / depth_mm))


def path_curvature(layer: TissueLayer, stiffness: Sequence[float], *, depth_mm: float = 90.0) -> float:
    """Curvature (1/mm) of the path a bevel cuts in ``layer`` (truth model B).

    Chosen so that the two truth models agree on the size of the deflection: the arc of this
    curvature deflects its tip at ``depth_mm`` as much as model A's rod (``stiffness``) in the layer
    with its mean loads, theta0 = 0 and the bevel at 0. A stiffer needle therefore cuts a straighter
    path, as a stiffer rod deflects less.
    """
    return _path_curvature(layer, tuple(float(x) for x in np.asarray(stiffness, float).reshape(3)), float(depth_mm))


def solve_path(depth_mm: float, curvature_per_mm: Sequence[float], tissue: Tissue | None = None,
               insertion: Insertion | None = None, *, rotations=None, relaxation: float = 0.0,
               relaxation_length_mm: float = 20.0, ds_mm: float = 0.1) -> PathSimulation:
    """Truth model B: the shaft lies on the path its bevel tip cut (kinematic, history dependent).

    While the tip advances through layer i (the slab of ``tissue`` containing the tip's z) it cuts a
    path of curvature ``k_i = curvature_per_mm[i] * insertion.load_scale[i]`` towards the bevel side;
    the bevel is turned by the bevel angle phi and by the rotations alpha(s) applied so far. In the
    frame that never turned, the path's body curvature and the path are

        w_c(s) = k(z(s)) [cos(alpha(s) - phi), sin(alpha(s) - phi), 0],
        Q' = Q [w_c]x,  p' = Q e3,  Q(0) = Rot_x(theta0),  p(0) = 0,

    and the layer is the one containing the path's own z(s) (so layers are slabs in z, as in model A).
    At depth L the inserted shaft is the path cut up to L, seen by the FBGs in their turned frame, and
    relaxed elastically a little where it was cut long ago:

        w(s) = Rot_z(-alpha(L)) w_c(s) g(s),   g(s) = 1 - rho (1 - exp(-(L - s) / ell)),
        R' = R [w]x,  r' = R e3,  R(0) = Rot_x(theta0) Rot_z(alpha(L)),  r(0) = 0.

    With rho = 0 the shaft at depth L is exactly the path (r(s) = p(s)): the shape at a shallower depth
    is the first part of the shape at a deeper one. g(L) = 1: the curvature at the tip is the cut
    curvature, not 0 as in a free-ended rod. Torsion is 0 (the path is torsion-free in the body frame
    it was cut in).

    Parameters
    ----------
    depth_mm : float
        Insertion depth L (mm).
    curvature_per_mm : sequence of float
        Nominal path curvature per tissue layer (1/mm), e.g. :func:`path_curvature` of each layer.
    tissue : Tissue, optional
        Gives the layer boundaries (z) and the name; None: one layer.
    insertion : Insertion, optional
        theta0, bevel angle phi, per-layer scale of the curvature (trial-to-trial variation).
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion; a 180 deg turn flips the sign of the curvature cut after it.
    relaxation, relaxation_length_mm : float
        rho (0 <= rho < 1) and ell (mm) of the elastic relaxation.
    ds_mm : float
        Integration step (mm); each step is exact for its (piecewise constant) curvature.

    Returns
    -------
    PathSimulation
    """
    if not (math.isfinite(depth_mm) and depth_mm > 0):
        raise NeedleShapeError(f"simulation: insertion depth must be > 0 mm, got {depth_mm!r}")
    if not (0.0 <= relaxation < 1.0 and relaxation_length_mm > 0):
        raise NeedleShapeError(f"simulation: relaxation must lie in [0, 1) and its length be > 0, got "
                               f"{relaxation!r}, {relaxation_length_mm!r}")
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_layer = np.asarray(curvature_per_mm, float).reshape(-1)
    if k_layer.size != n_layers or not np.all(np.isfinite(k_layer)):
        raise NeedleShapeError(f"simulation: need {n_layers} finite path curvature(s), got {k_layer.tolist()}")
    k_layer = k_layer * np.broadcast_to(np.asarray(ins.load_scale, float), (n_layers,))
    bounds = np.zeros(0) if tissue is None else tissue.boundaries_mm
    has_rot = rotations is not None and len(rotations) > 0
    alpha = (lambda s: float(rotations.angle_at(s))) if has_rot else (lambda s: 0.0)  # noqa: E731
    length = float(depth_mm)
    alpha_l = alpha(length)
    n = max(2, int(math.ceil(length / ds_mm)))
    h = length / n
    s = np.linspace(0.0, length, n + 1)
    phi = ins.bevel_angle_rad
    to_body = _rot_z(-alpha_l)  # never-turned body frame -> the FBGs' frame at depth L

    def cut(s_j: float, z_j: float) -> np.ndarray:
        k = k_layer[int(np.searchsorted(bounds, z_j, side="right"))]
        a = alpha(s_j) - phi
        return k * np.array([math.cos(a), math.sin(a), 0.0])

    def relax(s_j: float) -> float:
        return 1.0 - relaxation * (1.0 - math.exp(-(length - s_j) / relaxation_length_mm))

    q = rot_x(ins.theta0_rad)  # the path's frame (never turned)
    p = np.zeros(3)
    rr = q @ _rot_z(alpha_l)  # the shaft's frame
    r = np.zeros(3)
    pos = np.empty((n + 1, 3))
    frames = np.empty((n + 1, 3, 3))
    pos[0], frames[0] = r, rr
    for j in range(n):
        sm_ = (j + 0.5) * h
        z_mid = p[2] + 0.5 * h * q[2, 2]  # where the tip was half a step on: its layer
        wc = cut(sm_, z_mid)
        rot, disp = _step(wc, h)
        p = p + q @ disp
        q = q @ rot
        rot, disp = _step(relax(sm_) * (to_body @ wc), h)
        r = r + rr @ disp
        rr = rr @ rot
        pos[j + 1], frames[j + 1] = r, rr
    # curvature on the nodes, for grating averages: the path's at the node's z (the shaft's z differs by
    # the relaxation only)
    cut_w = np.array([to_body @ cut(float(sj), float(zj)) for sj, zj in zip(s, pos[:, 2])])
    w = cut_w * np.array([relax(float(sj)) for sj in s])[:, None]
    u, _, vt = np.linalg.svd(frames)
    return PathSimulation(depth_mm=length, s_mm=s, positions_mm=pos, frames=u @ vt, curvature=w, cut_curvature=cut_w,
                          theta0_rad=float(ins.theta0_rad), tissue="none" if tissue is None else tissue.name,
                          relaxation=float(relaxation))
