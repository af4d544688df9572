"""Truth model C: virtual springs.

A small-deflection beam inserted step by step into springs anchored on the path its tip cut, loaded by a bevel
force at the tip (elastic and history dependent, free tip).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from ..errors import NeedleShapeError
from ..rod import rot_x
from ._geometry import _curvature_at, _rot_z, _step
from .physical_tissue import Insertion, Tissue


@dataclass(frozen=True, eq=False)
class SpringSimulation:
    """A needle inserted step by step into a bed of virtual springs (truth model C).

    The same attributes as :class:`RodSimulation` where they mean the same, so
    :func:`grating_curvatures`, :func:`truth_3d` and :func:`image_truth` take it.

    Attributes
    ----------
    depth_mm : float
    s_mm : ndarray, shape (N,)
        The beam's nodes, 0..L (mm).
    positions_mm : ndarray, shape (N, 3)
        The centreline: the exact integration of ``curvature`` (insertion frame, mm).
    frames : ndarray, shape (N, 3, 3)
    curvature : ndarray, shape (N, 3)
        Body curvature in the FBGs' frame at depth L (1/mm): the beam's w'' turned into that frame;
        torsion 0.
    deflection_mm : ndarray, shape (N, 2)
        The beam's lateral deflection w(s) along the guide frame's x and y (the frame Rot_x(theta0),
        never turned by rotations), mm.
    rest_mm : ndarray, shape (N, 2)
        Where the springs pull each point: the tip's path when it cut the tissue there (same frame).
    foundation_n_per_mm2 : ndarray, shape (N,)
        Spring stiffness at each node (the layer of its rest point).
    theta0_rad : float
    tissue : str
    steps : int
        Insertion steps.
    """

    depth_mm: float
    s_mm: np.ndarray
    positions_mm: np.ndarray
    frames: np.ndarray
    curvature: np.ndarray
    deflection_mm: np.ndarray
    rest_mm: np.ndarray
    foundation_n_per_mm2: np.ndarray
    theta0_rad: float
    tissue: str
    steps: int

    @property
    def tip_mm(self) -> np.ndarray:
        """Tip position r(L), shape (3,)."""
        return self.positions_mm[-1]

    def curvature_at(self, s_mm: np.ndarray) -> np.ndarray:
        """w at arclengths ``s_mm`` (linear interpolation; 0 outside the tissue, s < 0)."""
        return _curvature_at(self.s_mm, self.curvature, s_mm)


def spring_beam(ei: float, h_mm: float, foundation_n_per_mm2: np.ndarray, rest_mm: np.ndarray,
                tip_force_n: Sequence[float], tip_weight: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One static solve of the virtual-springs beam, in two bending planes, by finite differences.

    Solves ``EI w'''' + k(s) (w - w_rest(s)) = 0`` on the nodes ``s_i = i h`` (i = 0..n, L = n h),
    clamped at the insertion point (``w(0) = 0``, ``w'(0) = 0``: the guide frame carries theta0) and
    free at the tip but for the force F (``w''(L) = 0``, ``EI w'''(L) = -F``: F pulls the tip
    towards +F). Central differences with two ghost nodes at each end (second order in h); the
    system is banded and solved by :func:`scipy.linalg.solve_banded`, both planes at once.

    Rest points may move with the tip, ``w_rest,i = rest_i + tip_weight_i w(L)`` (the tissue the tip
    cuts while it moves to its new equilibrium: :func:`solve_springs`); the problem stays linear.

    Parameters
    ----------
    ei : float
        Bending stiffness EI (N mm^2).
    h_mm : float
        Node spacing (mm).
    foundation_n_per_mm2 : ndarray, shape (n + 1,)
        Spring stiffness k at each node (N/mm^2).
    rest_mm : ndarray, shape (n + 1, 2)
        Rest point of each node's springs (mm).
    tip_force_n : sequence of 2 floats
        Lateral force at the tip (N).
    tip_weight : ndarray, shape (n + 1,), optional
        How much each rest point moves with the tip (default 0: fixed rest points); non-zero only on
        nodes near the tip (it widens the band).

    Returns
    -------
    w : ndarray, shape (n + 1, 2)
        Deflection at the nodes (mm).
    curvature : ndarray, shape (n + 1, 2)
        w'' at the nodes (1/mm); ``curvature[-1] = 0`` (the free tip).
    tip_slope : ndarray, shape (2,)
        w'(L).
    """
    from scipy.linalg import solve_banded

    k = np.asarray(foundation_n_per_mm2, float)
    rest = np.asarray(rest_mm, float).reshape(-1, 2)
    n = k.size - 1
    if n < 1 or rest.shape[0] != n + 1 or not (ei > 0 and h_mm > 0):
        raise NeedleShapeError(f"spring beam: need >= 2 nodes, one rest point per node and EI, h > 0 "
                               f"(got {k.size} nodes, {rest.shape[0]} rest points, EI = {ei}, h = {h_mm})")
    f = np.asarray(tip_force_n, float).reshape(2)
    weight = np.zeros(n + 1) if tip_weight is None else np.asarray(tip_weight, float).reshape(-1)
    if weight.size != n + 1:
        raise NeedleShapeError(f"spring beam: need one tip weight per node, got {weight.size} for {n + 1} nodes")
    coupled = np.flatnonzero(weight[1:n] * k[1:n]) + 1  # nodes whose springs pull towards the moving tip
    m = n + 4  # unknowns w_{-1}, w_0, ..., w_{n+2}: column j is w_{j-1}
    lower, upper = 4, max(2, n - int(coupled.min()) if coupled.size else 0)
    ab = np.zeros((lower + upper + 1, m))
    rhs = np.zeros((m, 2))

    def put(rows, cols, vals):
        ab[upper + np.asarray(rows) - np.asarray(cols), cols] = vals

    c = h_mm**4 / ei  # rows scaled by h^4 / EI
    put(0, 0, -1.0)  # clamp: (w_1 - w_{-1}) / 2h = 0
    put(0, 2, 1.0)
    put(1, 1, 1.0)  # w_0 = 0
    rows = np.arange(2, n + 2)  # the beam equation at node i = row - 1
    diag = c * k[1:]
    diag[-1] *= 1.0 - weight[n]  # the tip's own spring, towards a rest point that moves with it
    for off, coef in zip(range(-2, 3), (1.0, -4.0, 6.0, -4.0, 1.0)):
        put(rows, rows + off, coef + (diag if off == 0 else 0.0))
    if coupled.size:  # added to the stencil's entries in the tip's column
        ab[upper + coupled + 1 - (n + 1), n + 1] -= c * k[coupled] * weight[coupled]
    rhs[2:n + 2] = c * k[1:, None] * rest[1:]
    put([n + 2] * 3, [n, n + 1, n + 2], [1.0, -2.0, 1.0])  # w''(L) = 0
    put([n + 3] * 4, [n - 1, n, n + 2, n + 3], [-1.0, 2.0, -2.0, 1.0])  # w'''(L) = -F / EI
    rhs[n + 3] = -2.0 * h_mm**3 * f / ei
    x = solve_banded((lower, upper), ab, rhs)
    w = x[1:n + 2]
    curv = (x[2:n + 3] - 2.0 * x[1:n + 2] + x[0:n + 1]) / h_mm**2
    slope = (x[n + 2] - x[n]) / (2.0 * h_mm)
    return w, curv, slope


def solve_springs(stiffness: Sequence[float], depth_mm: float, foundation_n_per_mm2: Sequence[float],
                  bevel_force_n: Sequence[float], tissue: Tissue | None = None, insertion: Insertion | None = None,
                  *, rotations=None, step_mm: float = 0.5, nodes_per_step: int = 2) -> SpringSimulation:
    """Truth model C: a beam in a bed of virtual springs, inserted step by step (history dependent).

    After the virtual-springs needle-tissue models (Glozman & Shoham 2007; Roesthuis et al. 2014):
    the inserted needle is a small-deflection Euler-Bernoulli beam, lateral deflection w(s) in the
    guide frame G = Rot_x(theta0) (two planes, x and y), clamped at the insertion point. The tissue at
    depth s is a bed of springs of stiffness k (N/mm^2, the layer of the slab containing the tissue's
    z) that pull the shaft towards ``w_rest(s)``, where the tip was when it cut s; a lateral bevel force
    of size F (the layer containing the tip) acts at the tip along the bevel's direction
    ``d = -(sin(phi - alpha), cos(phi - alpha))`` (phi the bevel angle, alpha the rotations so far;
    ``docs/conventions.md``: towards -y for phi = alpha = 0), and there is no tip moment:

        EI w'''' + k(s) (w - w_rest(s)) = 0,   w(0) = w'(0) = 0,   w''(L) = 0,   EI w'''(L) = -F d.

    The needle advances by ``step_mm``; at each depth the static problem is solved
    (:func:`spring_beam`). The tissue a step cuts, ``L_prev < s <= L``, gets as rest points the path
    of the tip during the step, the segment from its equilibrium position at the previous depth to
    its new one, ``w_rest(s) = w_tip(L_prev) + (s - L_prev) / (L - L_prev) (w(L) - w_tip(L_prev))``:
    implicit in w(L), which keeps the problem linear. The cut path is then continuous and the tip's
    own spring is unstretched. (Extrapolating along the tip's slope, ``w(L_prev) + w'(L_prev) (s -
    L_prev)``, would leave a jump in the rest path at every step, where the tip's equilibrium differs
    from the extrapolation, and make the insertion first order in the grid.) The truth curvature at the final depth is
    the beam's ``w''`` as body curvature in the FBGs' frame, ``w = Rot_z(-alpha(L)) (-w_y'', w_x'', 0)``,
    and the centreline is its exact integration (``R' = R [w]x``, ``r' = R e3``,
    ``R(0) = Rot_x(theta0) Rot_z(alpha(L))``), so curvature and positions agree at any deflection.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2); only EI enters.
    depth_mm : float
        Final insertion depth L (mm).
    foundation_n_per_mm2 : sequence of float
        Spring stiffness k per tissue layer (N/mm^2).
    bevel_force_n : sequence of float
        Bevel force F per tissue layer (N); multiplied by ``insertion.load_scale``.
    tissue : Tissue, optional
        Layer boundaries (slabs in z) and the name; None: one layer.
    insertion : Insertion, optional
        theta0, bevel angle, per-layer load scale.
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion: they turn the bevel force (a 180 deg turn flips it).
    step_mm : float
        Nominal insertion step (mm); the depth is divided into equal steps no longer than it.
    nodes_per_step : int
        Beam nodes per step (the grid step is ``step / nodes_per_step``).

    Returns
    -------
    SpringSimulation
    """
    if not (math.isfinite(depth_mm) and depth_mm > 0):
        raise NeedleShapeError(f"simulation: insertion depth must be > 0 mm, got {depth_mm!r}")
    if not (math.isfinite(step_mm) and step_mm > 0 and int(nodes_per_step) >= 1):
        raise NeedleShapeError(f"simulation: step must be > 0 mm and nodes_per_step >= 1, got {step_mm!r}, "
                               f"{nodes_per_step!r}")
    ei = float(np.asarray(stiffness, float).reshape(3)[0])
    if not ei > 0:
        raise NeedleShapeError(f"simulation: EI must be positive, got {ei!r}")
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_layer = np.asarray(foundation_n_per_mm2, float).reshape(-1)
    f_layer = np.asarray(bevel_force_n, float).reshape(-1)
    for what, v in (("spring stiffness", k_layer), ("bevel force", f_layer)):
        if v.size != n_layers or not np.all(np.isfinite(v)) or np.any(v < 0):
            raise NeedleShapeError(f"simulation: need {n_layers} finite, non-negative {what}(s), got {v.tolist()}")
    f_layer = f_layer * np.broadcast_to(np.asarray(ins.load_scale, float), (n_layers,))
    bounds = np.zeros(0) if tissue is None else tissue.boundaries_mm
    has_rot = rotations is not None and len(rotations) > 0
    alpha = (lambda s: float(rotations.angle_at(s))) if has_rot else (lambda s: 0.0)  # noqa: E731
    length = float(depth_mm)
    per = int(nodes_per_step)
    n_steps = max(1, int(math.ceil(length / step_mm - 1e-9)))
    h = length / (n_steps * per)
    n = n_steps * per
    s = np.arange(n + 1) * h
    s[-1] = length
    g = rot_x(ins.theta0_rad)  # the guide frame (never turned)
    phi = ins.bevel_angle_rad
    rest = np.zeros((n + 1, 2))
    k_node = np.zeros(n + 1)
    tip_w = np.zeros(2)
    w = curv = None
    for j in range(1, n_steps + 1):
        lo, hi = (j - 1) * per, j * per
        new = slice(lo + 1, hi + 1)
        t = (s[new] - s[lo]) / (s[hi] - s[lo])  # where along the step each new node was cut
        weight = np.zeros(hi + 1)
        weight[new] = t
        rest[new] = (1.0 - t)[:, None] * tip_w
        # the layer: the slab holding the cut tissue's z, taken with the tip's lateral position at the step's
        # start (the rest point's own z differs by theta0 times the step's lateral motion, ~1e-4 mm)
        z = g[2, 0] * tip_w[0] + g[2, 1] * tip_w[1] + g[2, 2] * s[new]
        k_node[new] = k_layer[np.searchsorted(bounds, z, side="right")]
        a = alpha(s[hi])
        force = f_layer[int(np.searchsorted(bounds, z[-1], side="right"))] * -np.array([math.sin(phi - a), math.cos(phi - a)])
        w, curv, _ = spring_beam(ei, h, k_node[:hi + 1], rest[:hi + 1], force, weight)
        tip_w = w[-1]
        rest[new] += t[:, None] * tip_w
    alpha_l = alpha(length)
    w_body = np.column_stack([-curv[:, 1], curv[:, 0], np.zeros(n + 1)]) @ _rot_z(-alpha_l).T
    rr = g @ _rot_z(alpha_l)
    r = np.zeros(3)
    pos = np.empty((n + 1, 3))
    frames = np.empty((n + 1, 3, 3))
    pos[0], frames[0] = r, rr
    for i in range(n):
        # the curvature is linear between nodes: its mean over the step integrates it to O(h^3) per step
        rot, disp = _step(0.5 * (w_body[i] + w_body[i + 1]), s[i + 1] - s[i])
        r = r + rr @ disp
        rr = rr @ rot
        pos[i + 1], frames[i + 1] = r, rr
    u, _, vt = np.linalg.svd(frames)
    return SpringSimulation(depth_mm=length, s_mm=s, positions_mm=pos, frames=u @ vt, curvature=w_body,
                            deflection_mm=w, rest_mm=rest, foundation_n_per_mm2=k_node,
                            theta0_rad=float(ins.theta0_rad), tissue="none" if tissue is None else tissue.name,
                            steps=n_steps)


def arc_deflection(curvature_per_mm: float, length_mm: float) -> float:
    """Lateral end deflection (mm) of a circular arc of curvature k and length L: (1 - cos kL) / k."""
    k = float(curvature_per_mm)
    return 0.5 * k * length_mm**2 if abs(k * length_mm) < 1e-8 else (1.0 - math.cos(k * length_mm)) / k


@lru_cache(maxsize=64)
def _spring_force(ei: float, foundation: float, deflection_mm: float, depth_mm: float, step_mm: float) -> float:
    def tip(force):
        sim = solve_springs((ei, ei, ei), depth_mm, [foundation], [force], step_mm=step_mm)
        return float(np.hypot(sim.tip_mm[0], sim.tip_mm[1]))

    # the beam is linear in F; the exact centreline deflects a little less than w(L) at large angles
    guess = deflection_mm / tip(1.0) if deflection_mm > 0 else 0.0
    if guess == 0.0:
        return 0.0
    return float(brentq(lambda f: tip(f) - deflection_mm, 0.5 * guess, 2.0 * guess, xtol=1e-12 * guess))


def spring_force(stiffness: Sequence[float], foundation_n_per_mm2: float, tip_deflection_mm: float, *,
                 depth_mm: float = 90.0, step_mm: float = 0.5) -> float:
    """Bevel force (N) that deflects model C's tip by ``tip_deflection_mm`` at ``depth_mm`` (one layer).

    theta0 = 0, the bevel at 0, no rotations. With ``tip_deflection_mm`` the deflection of model A's rod
    in a layer (``arc_deflection(path_curvature(layer, stiffness), 90)``, which is that deflection by
    construction) the three truth models agree on the size of the deflection at 90 mm.
    """
    ei = float(np.asarray(stiffness, float).reshape(3)[0])
    if not (tip_deflection_mm >= 0 and math.isfinite(tip_deflection_mm) and foundation_n_per_mm2 >= 0):
        raise NeedleShapeError(f"simulation: need a finite deflection >= 0 and a stiffness >= 0, got "
                               f"{tip_deflection_mm!r}, {foundation_n_per_mm2!r}")
    return _spring_force(ei, float(foundation_n_per_mm2), float(tip_deflection_mm), float(depth_mm), float(step_mm))
