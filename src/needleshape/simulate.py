"""Simulated needle insertions: a Kirchhoff rod in tissue and the forward FBG model.

The simulator gives ground truth that none of needleshape's shape models assume. The needle is an
inextensible, unshearable Kirchhoff rod with no intrinsic curvature, clamped at the insertion point
(s = 0, ``R(0) = Rot_x(theta0)``: the guide hole's misalignment) and free at the tip (s = L). The
tissue loads it with

* a distributed load ``q`` (N/mm) normal to the needle, towards the bevel side (the reaction of the
  tissue the bevel pushes aside, the paper's uniform-load analogy, ref. [24]);
* an elastic (Winkler) foundation ``k`` (N/mm^2) pulling each point back towards the guide's
  axis (the straight path through the insertion point along R(0) e3), the tissue's resistance to
  lateral displacement;
* the bevel force ``F`` (N) at the tip, normal to the needle.

Each property is set per tissue layer; layers are slabs along the insertion axis z and blend over
``transition_mm`` so that the boundary-value problem stays smooth. The bevel direction is turned
about the needle by a small angle per trial, which bends the needle out of the yz plane a little.

In the insertion frame (``docs/conventions.md``) the static balance of a rod with internal force
``n`` and moment ``m`` (both in the insertion frame) is

    r' = R e3,   R' = R [w]x,   n' = -f,   m' = -r' x n,   w = B^-1 R^T m,

with ``r(0) = 0``, ``R(0) = Rot_x(theta0)``, ``n(L) = F R(L) d``, ``m(L) = 0`` and
``f = q R d - k (r - (r . t0) t0)``, ``t0 = R(0) e3``. It is solved as a
boundary-value problem with :func:`scipy.integrate.solve_bvp` (collocation), continuing in the load
if Newton does not converge from the straight needle.

The forward FBG model averages the true curvature over each grating's length, maps it to
wavelength shifts with the needle's physical strain map (the paper's C_i for the paper's needle),
adds a temperature drift common to the gratings of an AA and interrogator noise, and writes the
lab's interrogator log. :func:`miscalibrate` simulates the jig or beam-theory calibration of the
needle to give the needle file a realistic calibration error.

A second truth model of a different kind, :func:`solve_path` (truth model B, ``docs/accuracy.md``), is
kinematic: the bevel tip cuts a path of layer-dependent curvature and the shaft lies on the path cut
so far (history dependent, a small elastic relaxation, curvature at the tip). The rod above gains
needle rotations during the insertion and a foundation towards a path already cut
(:class:`RestPath`) for the accuracy families of :mod:`needleshape.accuracy`.

A third, :func:`solve_springs` (truth model C), is the virtual-springs model: a small-deflection beam
inserted step by step into springs anchored on the path its tip cut, loaded by a bevel force at the
tip (elastic and history dependent, free tip).

A fourth, :func:`solve_incremental_rod` (truth model D), inserts the geometrically exact rod above
step by step into tissue that holds the path its tip cut (springs of :func:`winkler_modulus` anchored
on it, the bevel's force or moment at the tip) and whose properties vary randomly along the depth
(:class:`TissueField`): large deflection, memory and heterogeneous tissue together.

A fifth, :func:`solve_event_rod` (truth model E), adds localized tissue events: membranes, fascia and
stiff inclusions that turn the cutting tip (:class:`TissueEvent`), so that the path it cut has local
turns; the rod of :func:`solve_rod` is held on that path by the tissue's foundation, with the bevel's
moment at the tip, and its curvature has localized features around each event.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.integrate import solve_bvp
from scipy.optimize import brentq

from . import fbg
from ._io import display_path, read_json, shorten
from .rod import rot_x
from .errors import InputFileError, NeedleShapeError

__all__ = [
    "TissueLayer", "Tissue", "TISSUES", "tissue_preset", "load_physical_tissue", "Insertion", "sample_insertion",
    "RodSimulation", "RestPath", "solve_rod", "simulate_insertion", "PathSimulation", "path_curvature", "solve_path",
    "SpringSimulation", "spring_beam", "solve_springs", "arc_deflection", "spring_force",
    "TissueField", "winkler_modulus", "IncrementalRodSimulation", "solve_incremental_rod",
    "TissueEvent", "random_events", "event_cut_path", "EventRodSimulation", "solve_event_rod",
    "grating_curvatures", "fbg_samples",
    "miscalibrate", "image_truth", "truth_3d", "default_reference_wavelengths", "Trial", "simulate_trials",
    "trial_row", "write_trial",
]


# ---------------------------------------------------------------------------------------- tissue
@dataclass(frozen=True)
class TissueLayer:
    """One slab of tissue, perpendicular to the insertion axis.

    Attributes
    ----------
    name : str
    thickness_mm : float
        Extent along z (mm); ``inf`` for the last layer.
    distributed_load_n_per_mm : float
        Load ``q`` normal to the needle, towards the bevel side (N/mm).
    foundation_n_per_mm2 : float
        Winkler foundation stiffness ``k`` (N/mm per mm of needle, i.e. N/mm^2).
    bevel_force_n : float
        Bevel force ``F`` at the tip while the tip is in this layer (N).
    theta0_deg : float
        Mean misalignment of the guide hole (deg) when this is the first layer.
    theta0_std_deg : float
        Trial-to-trial spread of theta0 (deg).
    """

    name: str
    thickness_mm: float
    distributed_load_n_per_mm: float
    foundation_n_per_mm2: float
    bevel_force_n: float
    theta0_deg: float = 1.0
    theta0_std_deg: float = 0.4

    def __post_init__(self) -> None:
        for key in ("distributed_load_n_per_mm", "foundation_n_per_mm2", "bevel_force_n", "theta0_std_deg"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise InputFileError(f"tissue layer {shorten(repr(self.name), 40)}: {key} must be finite and >= 0, got {v!r}")
        if not (self.thickness_mm > 0):
            raise InputFileError(f"tissue layer {shorten(repr(self.name), 40)}: thickness_mm must be > 0, got {self.thickness_mm!r}")
        if not math.isfinite(self.theta0_deg):
            raise InputFileError(f"tissue layer {shorten(repr(self.name), 40)}: theta0_deg must be finite")


@dataclass(frozen=True)
class Tissue:
    """Layered tissue: layers in the order the needle meets them.

    Attributes
    ----------
    name : str
    layers : tuple of TissueLayer
    load_variability : float
        Relative (log-normal) trial-to-trial spread of each layer's loads.
    bevel_angle_std_deg : float
        Spread of the bevel's orientation about the needle axis (deg); it bends out of plane.
    transition_mm : float
        Width over which the properties blend at a layer boundary (mm).
    """

    name: str
    layers: tuple[TissueLayer, ...]
    load_variability: float = 0.15
    bevel_angle_std_deg: float = 3.0
    transition_mm: float = 0.5

    def __post_init__(self) -> None:
        if not self.layers:
            raise InputFileError(f"tissue {shorten(repr(self.name), 40)}: no layers")
        object.__setattr__(self, "layers", tuple(self.layers))
        for layer in self.layers[:-1]:
            if not math.isfinite(layer.thickness_mm):
                raise InputFileError(f"tissue {shorten(repr(self.name), 40)}: only the last layer may be infinitely thick")
        if not (self.load_variability >= 0 and self.bevel_angle_std_deg >= 0 and self.transition_mm > 0):
            raise InputFileError(f"tissue {shorten(repr(self.name), 40)}: variabilities must be >= 0 and transition_mm > 0")

    @property
    def boundaries_mm(self) -> np.ndarray:
        """z of each boundary between layers (mm), shape (n_layers - 1,)."""
        return np.cumsum([layer.thickness_mm for layer in self.layers[:-1]])

    def layer_index(self, z_mm: float) -> int:
        """Index of the layer containing depth ``z_mm``."""
        return int(np.searchsorted(self.boundaries_mm, z_mm, side="right"))

    def to_dict(self) -> dict:
        """JSON-ready dict (the format :func:`load_physical_tissue` reads)."""
        layers = []
        for layer in self.layers:
            d = {k: getattr(layer, k) for k in TissueLayer.__dataclass_fields__}
            if not math.isfinite(d["thickness_mm"]):
                d["thickness_mm"] = None
            layers.append(d)
        return {"name": self.name, "layers": layers, "load_variability": self.load_variability,
                "bevel_angle_std_deg": self.bevel_angle_std_deg, "transition_mm": self.transition_mm}

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "<dict>") -> Tissue:
        """Build from the dict of :meth:`to_dict` (a missing/null thickness means infinite)."""
        if not isinstance(d, Mapping) or not isinstance(d.get("layers"), list) or not d["layers"]:
            raise InputFileError(f"{source}: a tissue file needs a non-empty 'layers' list")
        if len(d["layers"]) > MAX_LAYERS:
            raise InputFileError(f"{source}: {len(d['layers'])} layers, more than the {MAX_LAYERS} accepted")
        known = set(TissueLayer.__dataclass_fields__)
        required = ("distributed_load_n_per_mm", "foundation_n_per_mm2", "bevel_force_n")
        layers = []
        try:
            for i, item in enumerate(d["layers"], 1):
                if not isinstance(item, Mapping):
                    raise InputFileError(f"layer {i} is not an object")
                unknown = set(item) - known
                if unknown:
                    raise InputFileError(f"layer {i} has unknown keys {shorten(sorted(unknown), 80)}")
                missing = [k for k in required if k not in item]
                if missing:
                    raise InputFileError(f"layer {i} has no {missing[0]!r}")
                name = item.get("name", f"layer{i}")
                if not isinstance(name, str):
                    raise InputFileError(f"layer {i}: 'name' must be a string, got {shorten(name, 40)}")
                kw = {k: _finite(v, f"layer {i} {k}") for k, v in item.items() if k not in ("name", "thickness_mm")}
                thick = item.get("thickness_mm")
                kw["thickness_mm"] = math.inf if thick is None else _finite(thick, f"layer {i} thickness_mm")
                layers.append(TissueLayer(name=name, **kw))
            opts = {k: _finite(d[k], k) for k in ("load_variability", "bevel_angle_std_deg", "transition_mm") if k in d}
            name = d.get("name", Path(source).stem)
            if not isinstance(name, str):
                raise InputFileError(f"'name' must be a string, got {shorten(name, 40)}")
            return cls(name=name, layers=tuple(layers), **opts)
        except InputFileError as exc:
            msg = str(exc)
            raise InputFileError(msg if msg.startswith(source) else f"{source}: {msg}") from None


#: Most layers a physical tissue file may have.
MAX_LAYERS = 100


def _finite(value: object, what: str) -> float:
    """A finite JSON number as float (not a string or a boolean); the message names ``what``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputFileError(f"{what} must be a number, got {shorten(value, 40)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise InputFileError(f"{what} must be a finite number, got {shorten(value, 40)}")
    return x


# Loads chosen so that at L = 90 mm the paper's needle (EI = 6441 N mm^2) reaches base curvatures of
# about 0.0017 (soft) and 0.0027 1/mm (hard) and tip deflections of about 4 and 6 mm (Table II,
# Fig. 9); the distributed load carries about 70 % of the base moment, the bevel force the rest. The
# foundation makes the base curvature grow more slowly than L^2 with depth.
_SOFT = TissueLayer("soft", math.inf, distributed_load_n_per_mm=2.3e-3, foundation_n_per_mm2=3.0e-4,
                    bevel_force_n=0.047, theta0_deg=1.3, theta0_std_deg=0.35)
_HARD = TissueLayer("hard", math.inf, distributed_load_n_per_mm=4.3e-3, foundation_n_per_mm2=6.0e-4,
                    bevel_force_n=0.093, theta0_deg=1.7, theta0_std_deg=0.7)

#: Built-in tissues: the paper's soft and hard phantoms and the soft-hard double layer (z* = 45 mm).
TISSUES: dict[str, Tissue] = {
    "soft": Tissue("soft", (_SOFT,), bevel_angle_std_deg=2.0),
    "hard": Tissue("hard", (_HARD,), bevel_angle_std_deg=4.0),
    "soft-hard": Tissue("soft-hard", (replace(_SOFT, thickness_mm=45.0), _HARD), bevel_angle_std_deg=4.0),
}


def tissue_preset(name: str) -> Tissue:
    """A built-in tissue (``soft``, ``hard`` or ``soft-hard``)."""
    try:
        return TISSUES[name]
    except KeyError:
        raise InputFileError(f"unknown tissue {name!r} (built in: {', '.join(TISSUES)}; or a JSON file)") from None


def load_physical_tissue(spec: str | os.PathLike) -> Tissue:
    """A built-in physical tissue (the simulator's loads) by name, or its JSON file (see :meth:`Tissue.to_dict`).

    Not :func:`needleshape.tissue.load_tissue`, which reads the shape model's tissue (kappa_c per
    layer); this one holds the forces the simulated needle meets.
    """
    if isinstance(spec, str) and spec in TISSUES:
        return TISSUES[spec]
    d = read_json(spec, "physical tissue file", hint=f"built in: {', '.join(TISSUES)}")
    return Tissue.from_dict(d, source=display_path(spec))


@dataclass(frozen=True)
class Insertion:
    """The random parts of one trial.

    Attributes
    ----------
    theta0_rad : float
        Initial rotation about x at the insertion point.
    bevel_angle_rad : float
        Rotation of the bevel (load direction) about the needle axis; 0 bends in the yz plane.
    load_scale : ndarray, shape (n_layers,)
        Multiplier of each layer's loads for this trial.
    """

    theta0_rad: float = 0.0
    bevel_angle_rad: float = 0.0
    load_scale: np.ndarray = field(default_factory=lambda: np.ones(1))


def sample_insertion(tissue: Tissue, rng: np.random.Generator) -> Insertion:
    """Draw theta0 (from the first layer), the bevel angle and per-layer load scales."""
    first = tissue.layers[0]
    theta0 = math.radians(rng.normal(first.theta0_deg, first.theta0_std_deg))
    bevel = math.radians(rng.normal(0.0, tissue.bevel_angle_std_deg))
    sigma = tissue.load_variability
    scale = np.exp(rng.normal(-0.5 * sigma**2, sigma, size=len(tissue.layers)))  # mean 1
    return Insertion(theta0_rad=theta0, bevel_angle_rad=bevel, load_scale=scale)


# ---------------------------------------------------------------------------------------- rod
@dataclass(frozen=True, eq=False)
class RodSimulation:
    """A solved rod, sampled on a uniform arclength grid.

    Attributes
    ----------
    depth_mm : float
        Inserted length L (mm).
    s_mm : ndarray, shape (N,)
        Arclength from the insertion point, 0..L.
    positions_mm : ndarray, shape (N, 3)
        r(s) in the insertion frame (mm).
    frames : ndarray, shape (N, 3, 3)
        R(s) (columns: body axes in the insertion frame).
    curvature : ndarray, shape (N, 3)
        Body curvature and torsion w(s) = B^-1 R^T m (1/mm).
    force_n : ndarray, shape (N, 3)
        Internal force n(s), insertion frame (N).
    moment_nmm : ndarray, shape (N, 3)
        Internal moment m(s), insertion frame (N mm).
    theta0_rad : float
    tissue : str
    nodes : int
        Collocation nodes of the final mesh.
    """

    depth_mm: float
    s_mm: np.ndarray
    positions_mm: np.ndarray
    frames: np.ndarray
    curvature: np.ndarray
    force_n: np.ndarray
    moment_nmm: np.ndarray
    theta0_rad: float
    tissue: str
    nodes: int

    @property
    def tip_mm(self) -> np.ndarray:
        """Tip position r(L), shape (3,)."""
        return self.positions_mm[-1]

    def curvature_at(self, s_mm: np.ndarray) -> np.ndarray:
        """w at arclengths ``s_mm`` (linear interpolation; 0 outside the tissue, s < 0).

        The needle is clamped in the guide before the insertion point, so it is straight there.
        """
        return _curvature_at(self.s_mm, self.curvature, s_mm)


def _smooth_layers(tissue: Tissue, values: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Per-layer values blended across boundaries with a tanh step of width transition_mm."""
    out = np.full_like(z, values[0], dtype=float)
    for b, lo, hi in zip(tissue.boundaries_mm, values[:-1], values[1:]):
        out += (hi - lo) * 0.5 * (1.0 + np.tanh((z - b) / tissue.transition_mm))
    return out


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _step(w: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact step of r' = R e3, R' = R [w]x over h for a constant body curvature w.

    Returns (exp(h [w]x), integral_0^h exp(t [w]x) e3 dt), both in the body frame at the step's start.
    """
    k = float(np.linalg.norm(w))
    wx = _hat(w)
    wx2 = wx @ wx
    if k * h < 1e-6:  # series: avoids 0/0 for a straight step
        rot = np.eye(3) + h * wx + 0.5 * h**2 * wx2
        disp = (h * np.eye(3) + 0.5 * h**2 * wx + h**3 / 6.0 * wx2)[:, 2]
    else:
        th = k * h
        rot = np.eye(3) + math.sin(th) / k * wx + (1.0 - math.cos(th)) / k**2 * wx2
        disp = (h * np.eye(3) + (1.0 - math.cos(th)) / k**2 * wx + (th - math.sin(th)) / k**3 * wx2)[:, 2]
    return rot, disp


def _arc(r0: np.ndarray, w: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) and frames (N, 3, 3) of the constant-curvature rod from R(0) = r0, r(0) = 0."""
    steps = [_step(w, float(sj)) for sj in s]
    return (np.array([r0 @ d for _, d in steps]), np.array([r0 @ rot for rot, _ in steps]))


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:
        raise NeedleShapeError("simulation: a rest path turns back by 180 deg")
    vx = _hat(v)
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


@dataclass(frozen=True, eq=False)
class RestPath:
    """A path in the insertion frame that the tissue's foundation pulls the shaft towards.

    Attributes
    ----------
    s_mm : ndarray, shape (N,)
        Arclength along the path, from 0 (the insertion point).
    positions_mm : ndarray, shape (N, 3)
    tangents : ndarray, shape (N, 3)
        Unit tangents. Beyond the last point the path goes on straight along the last tangent.
    """

    s_mm: np.ndarray
    positions_mm: np.ndarray
    tangents: np.ndarray

    def at(self, s_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and unit tangents at arclengths ``s_mm``, each shape (3, len(s))."""
        s = np.atleast_1d(np.asarray(s_mm, float))
        end = self.s_mm[-1]
        inside = np.minimum(s, end)
        pts = np.stack([np.interp(inside, self.s_mm, self.positions_mm[:, i]) for i in range(3)])
        tan = np.stack([np.interp(inside, self.s_mm, self.tangents[:, i]) for i in range(3)])
        tan /= np.linalg.norm(tan, axis=0)
        pts = pts + tan * np.maximum(s - end, 0.0)
        return pts, tan

    @classmethod
    def arc(cls, r0: np.ndarray, w_body: np.ndarray, length_mm: float, ds_mm: float = 0.1) -> RestPath:
        """The circular arc of constant body curvature ``w_body`` (1/mm) from r = 0, R = r0."""
        s = np.linspace(0.0, length_mm, max(2, int(math.ceil(length_mm / ds_mm)) + 1))
        pos, frames = _arc(np.asarray(r0, float), np.asarray(w_body, float), s)
        return cls(s, pos, frames[:, :, 2])

    @classmethod
    def of(cls, sim) -> RestPath:
        """The centreline of a solved needle (:class:`RodSimulation` or :class:`PathSimulation`)."""
        return cls(np.asarray(sim.s_mm, float), np.asarray(sim.positions_mm, float), np.asarray(sim.frames)[:, :, 2])


def solve_rod(stiffness: Sequence[float], depth_mm: float, tissue: Tissue | None = None,
              insertion: Insertion | None = None, *, tip_moment_body_nmm: Sequence[float] = (0.0, 0.0, 0.0),
              rotations=None, rest_path: RestPath | None = None, field: TissueField | None = None,
              ds_mm: float = 0.25, tol: float = 1e-6) -> RodSimulation:
    """Solve the clamped Kirchhoff rod in tissue (a boundary-value problem).

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2), e.g. ``Needle.stiffness``.
    depth_mm : float
        Inserted length L (mm).
    tissue : Tissue, optional
        Loads; ``None`` for no tissue (only ``tip_moment_body_nmm`` loads the rod).
    insertion : Insertion, optional
        theta0, bevel angle and load scales of this trial (default: none of them).
    tip_moment_body_nmm : sequence of 3 floats
        An extra moment applied at the tip, in the tip's body frame (N mm); for validation (a pure end
        moment bends the rod into an exact circular arc); the bevel's moment in the path-following
        family.
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion (S-shapes). The tissue around arclength s was cut while
        the tip was at depth s, with the bevel turned by alpha(s); its load keeps that direction, so in
        the body frame at depth L the load direction is d(s) = -(sin(phi - beta), cos(phi - beta), 0),
        beta(s) = alpha(s) - alpha(L) (blended over ``transition_mm`` at each event), and the base
        frame is R(0) = Rot_x(theta0) Rot_z(alpha(L)) (``docs/conventions.md``).
    rest_path : RestPath, optional
        Where the foundation pulls the shaft: the point at arclength s towards the rest path's point at
        s, laterally to its tangent. Default: the guide's axis (s t0, the path a straight needle would
        cut), so theta0 alone loads nothing. The path-following family uses the arc the bevel cut
        (:meth:`RestPath.arc`), the S-shape family the shape at the depth of the rotation
        (:meth:`RestPath.of`): the tissue holds the shaft on the channel already cut.
    field : TissueField, optional
        Heterogeneous tissue: every load of the tissue at depth z (q, k and the bevel force at the tip's
        z) is multiplied by ``field.at(z)``. Default: homogeneous layers (truth model D,
        :func:`solve_incremental_rod`, passes one).
    ds_mm : float
        Spacing of the output grid (mm).
    tol : float
        Relative collocation tolerance of :func:`scipy.integrate.solve_bvp`.

    Returns
    -------
    RodSimulation

    Raises
    ------
    NeedleShapeError
        If the depth is not positive or the solver does not converge even with load continuation.
    """
    b = np.asarray(stiffness, dtype=float).reshape(3)
    if not (depth_mm > 0 and math.isfinite(depth_mm)):
        raise NeedleShapeError(f"simulation: insertion depth must be > 0 mm, got {depth_mm!r}")
    if np.any(b <= 0):
        raise NeedleShapeError(f"simulation: stiffness must be positive, got {b.tolist()}")
    ins = insertion or Insertion()
    length = float(depth_mm)
    has_rot = rotations is not None and len(rotations) > 0
    alpha_l = float(rotations.angle_at(length)) if has_rot else 0.0
    r0 = rot_x(ins.theta0_rad) @ _rot_z(alpha_l)
    t0 = r0[:, 2]
    if tissue is None:
        q_layer = k_layer = f_layer = np.zeros(1)
        tissue_name = "none"
        blend = lambda v, z: np.full_like(z, v[0], dtype=float)  # noqa: E731
    else:
        scale = np.broadcast_to(np.asarray(ins.load_scale, float), (len(tissue.layers),))
        q_layer = scale * [layer.distributed_load_n_per_mm for layer in tissue.layers]
        k_layer = scale * [layer.foundation_n_per_mm2 for layer in tissue.layers]
        f_layer = scale * [layer.bevel_force_n for layer in tissue.layers]
        tissue_name = tissue.name
        blend = lambda v, z: _smooth_layers(tissue, np.asarray(v, float), z)  # noqa: E731
    if field is not None:
        layered = blend
        blend = lambda v, z: layered(v, z) * field.at(z)  # noqa: E731
    # load direction in the body frame: towards -y (the bevel side, conventions) turned by the bevel angle
    phi = ins.bevel_angle_rad
    d_body = -np.array([math.sin(phi), math.cos(phi), 0.0])
    tip_m = np.asarray(tip_moment_body_nmm, dtype=float).reshape(3)
    width = tissue.transition_mm if tissue is not None else 0.5
    if has_rot:
        ev_d, ev_a = np.asarray(rotations.depths_mm, float), np.asarray(rotations.angles_rad, float)

        def d_of_s(s):
            # beta(s) = alpha(s) - alpha(L), each event blended with a tanh step so the BVP stays smooth
            beta = (ev_a[:, None] * 0.5 * (1.0 + np.tanh((s[None, :] - ev_d[:, None]) / width))).sum(axis=0) - alpha_l
            return -np.array([np.sin(phi - beta), np.cos(phi - beta), np.zeros_like(s)])
    else:
        def d_of_s(s):
            return np.broadcast_to(d_body[:, None], (3, np.size(s)))
    if rest_path is None:
        def lateral_of(p, s):
            return p - np.outer(t0, t0 @ p)
    else:
        def lateral_of(p, s):
            pts, tan = rest_path.at(s)
            v = p - pts
            return v - tan * np.einsum("ik,ik->k", tan, v)

    def make(load: float):
        def fun(s, y):
            m = y.shape[1]
            rot = y[3:12].reshape(3, 3, m)
            nf, mm = y[12:15], y[15:18]
            w = np.einsum("ijk,ik->jk", rot, mm) / b[:, None]
            dr = rot[:, 2, :]
            # R' = R [w]x, column by column: (R [w]x) e_j = R (w x e_j)
            drot = np.empty_like(rot)
            drot[:, 0] = rot[:, 1] * w[2] - rot[:, 2] * w[1]
            drot[:, 1] = rot[:, 2] * w[0] - rot[:, 0] * w[2]
            drot[:, 2] = rot[:, 0] * w[1] - rot[:, 1] * w[0]
            z = y[2]
            direction = np.einsum("ijk,jk->ik", rot, d_of_s(s))
            f = load * blend(q_layer, z) * direction
            # the foundation resists displacement away from the guide's axis t0 (the path a straight
            # needle would cut), so theta0 alone tilts the needle without loading it; or away from the
            # path already cut (rest_path)
            f -= load * blend(k_layer, z) * lateral_of(y[:3], s)
            dm = -np.cross(dr, nf, axis=0)
            return np.concatenate([dr, drot.reshape(9, m), -f, dm])

        def bc(ya, yb):
            rot_l = yb[3:12].reshape(3, 3)
            f_tip = load * blend(f_layer, np.array([yb[2]]))[0] * (rot_l @ d_of_s(np.array([length]))[:, 0])
            return np.concatenate([ya[:3], ya[3:12] - r0.ravel(), yb[12:15] - f_tip,
                                   yb[15:18] - load * (rot_l @ tip_m)])

        return fun, bc

    n0 = max(21, int(length / 2.0) + 1)
    s_init = np.linspace(0.0, length, n0)
    y = np.zeros((18, n0))
    y[:3] = np.outer(r0[:, 2], s_init)
    y[3:12] = r0.ravel()[:, None]
    if rest_path is not None:
        # start on the rest path: Newton from the straight needle may be far from it
        pts, tan = rest_path.at(s_init)
        y[:3] = pts
        for j in range(n0):
            y[3:12, j] = (_align(t0, tan[:, j]) @ r0).ravel()
    guess = (s_init, y)
    sol = None
    # continuation in the load: try the full load first, then ramp up if Newton fails
    for ramp in ((1.0,), (0.25, 0.5, 0.75, 1.0), tuple(np.linspace(0.1, 1.0, 10))):
        guess_i = guess
        ok = True
        for load in ramp:
            fun, bc = make(load)
            sol = solve_bvp(fun, bc, guess_i[0], guess_i[1], tol=tol, bc_tol=1e-9, max_nodes=20000)
            if sol.status != 0:
                ok = False
                break
            guess_i = (sol.x, sol.y)
        if ok:
            break
    else:
        raise NeedleShapeError(f"simulation: the rod did not converge in tissue {tissue_name!r} at "
                               f"{length} mm ({sol.message}); loads too large?")

    n_out = max(2, int(round(length / ds_mm)) + 1)
    s = np.linspace(0.0, length, n_out)
    yy = sol.sol(s)
    rot = yy[3:12].reshape(3, 3, n_out).transpose(2, 0, 1)
    # the collocation solution is orthonormal only to the tolerance: project onto SO(3) (polar part)
    u, _, vt = np.linalg.svd(rot)
    rot = u @ vt
    mm = yy[15:18].T
    w = np.einsum("kij,ki->kj", rot, mm) / b
    return RodSimulation(depth_mm=length, s_mm=s, positions_mm=yy[:3].T.copy(), frames=rot, curvature=w,
                         force_n=yy[12:15].T.copy(), moment_nmm=mm.copy(), theta0_rad=float(ins.theta0_rad),
                         tissue=tissue_name, nodes=int(sol.x.size))


def simulate_insertion(needle, tissue: Tissue, depth_mm: float, insertion: Insertion | None = None,
                       **kwargs) -> RodSimulation:
    """The needle's rod (its stiffness) inserted ``depth_mm`` into ``tissue``; see :func:`solve_rod`."""
    if depth_mm > needle.length_mm:
        raise NeedleShapeError(f"simulation: depth {depth_mm} mm exceeds the needle length {needle.length_mm} mm")
    return solve_rod(needle.stiffness, depth_mm, tissue, insertion, **kwargs)


# ---------------------------------------------------------------------------------------- truth model B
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


def _curvature_at(grid_s: np.ndarray, curvature: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
    s = np.asarray(s_mm, dtype=float)
    out = np.stack([np.interp(s, grid_s, curvature[:, i]) for i in range(3)], axis=-1)
    out[s < 0] = 0.0  # clamped in the guide before the insertion point: straight
    return out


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


# ---------------------------------------------------------------------------------------- FBG forward model
def grating_curvatures(sim: RodSimulation | PathSimulation, needle, *, grating_length_mm: float = 5.0,
                       n_points: int = 9) -> np.ndarray:
    """Curvature each AA's gratings see: the true (w1, w2) averaged over the grating length.

    Parameters
    ----------
    sim : RodSimulation
    needle : Needle
        Gives the AA positions.
    grating_length_mm : float
        Length of a grating (mm); 0 samples the curvature at the AA centre.
    n_points : int
        Gauss-Legendre points of the average.

    Returns
    -------
    ndarray, shape (n_aa, 2)
        1/mm. AAs outside the tissue (s < 0) see the straight, clamped part: 0.
    """
    s_aa = needle.aa_s_mm(sim.depth_mm)
    if grating_length_mm <= 0:
        return sim.curvature_at(s_aa)[:, :2]
    x, wts = np.polynomial.legendre.leggauss(n_points)
    half = 0.5 * grating_length_mm
    pts = s_aa[:, None] + half * x[None, :]
    # a grating reaching past the tip only has fibre up to the tip
    pts = np.minimum(pts, sim.depth_mm)
    w = sim.curvature_at(pts)[..., :2]  # (n_aa, n_points, 2)
    return np.einsum("apk,p->ak", w, wts) / wts.sum()


def default_reference_wavelengths(needle) -> np.ndarray:
    """Plausible unstrained wavelengths when the needle file has none: (n_channels, n_aa) in nm.

    Gratings of one fibre are written a few nm apart in the C band, as in the lab's needles.
    """
    if needle.reference_wavelengths_nm is not None:
        return np.asarray(needle.reference_wavelengths_nm, float)
    c = np.arange(needle.n_channels)[:, None]
    a = np.arange(needle.n_aa)[None, :]
    return 1530.0 + 5.0 * a + 0.3 * c  # broadcasts to (n_channels, n_aa)


def _check_calibrated(needle) -> None:
    if not needle.calibrated:
        raise NeedleShapeError(f"{needle.source}: the needle has no calibration matrices, so its strain map "
                               "is unknown; calibrate it before simulating its gratings")


def fbg_samples(needle, curvature_per_mm: np.ndarray, rng: np.random.Generator, *,
                reference_nm: np.ndarray | None = None, n_samples: int = 200, rate_hz: float = 100.0,
                noise_pm: float = 1.0, temperature_offset_nm: float = 0.02,
                temperature_drift_nm_per_s: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Interrogator samples for a static curvature, through the needle's **true** strain map.

    ``needle`` here is the physical needle (its calibration is the exact inverse of its strain map);
    give the estimator a :func:`miscalibrate`-d copy.

    Parameters
    ----------
    needle : Needle
    curvature_per_mm : ndarray, shape (n_aa, 2)
        Curvature seen by each AA (:func:`grating_curvatures`), 1/mm.
    rng : numpy.random.Generator
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths (default :func:`default_reference_wavelengths`).
    n_samples, rate_hz : int, float
        Length and rate of the recording.
    noise_pm : float
        Standard deviation of the interrogator's white noise per peak (pm); the sm130 resolves 1 pm.
    temperature_offset_nm : float
        Standard deviation of the temperature shift against the reference (nm; ~10 pm/K).
    temperature_drift_nm_per_s : float
        Standard deviation of a linear temperature drift during the recording (nm/s).

    Returns
    -------
    wavelengths_nm : ndarray, shape (n_samples, n_channels, n_aa)
    time_s : ndarray, shape (n_samples,)
        Seconds since midnight, starting at 12:00:00.
    """
    _check_calibrated(needle)
    ref = default_reference_wavelengths(needle) if reference_nm is None else np.asarray(reference_nm, float)
    t = np.arange(n_samples) / rate_hz
    # temperature acts on every grating of a cross-section alike (one AA); compensation removes it
    offset = rng.normal(0.0, temperature_offset_nm, size=needle.n_aa)
    drift = rng.normal(0.0, temperature_drift_nm_per_s, size=needle.n_aa)
    base = fbg.wavelengths_for_curvatures(needle, curvature_per_mm, ref)
    temp = offset[None, :] + t[:, None] * drift[None, :]  # (n_samples, n_aa)
    w = base[None] + temp[:, None, :]
    w = w + rng.normal(0.0, noise_pm * 1e-3, size=w.shape)
    return w, 12 * 3600.0 + t


def miscalibrate(needle, rng: np.random.Generator, method: str = "jig", *, repeats: int = 5,
                 noise_pm: float = 1.0, holder_deg: float = 1.5):
    """The needle with the calibration a simulated calibration experiment would give it.

    The physical strain map is the one ``needle``'s calibration inverts exactly. The experiment
    bends the needle by known curvatures in the yz and xz planes, reads the gratings through that
    map (averaged shifts with ``noise_pm`` noise), compensates temperature and fits each AA's
    matrix by least squares with :func:`needleshape.calibration.fit_calibration_matrices`, as the
    lab does. Its errors are those of the experiment:

    ``"jig"`` (grooves of constant curvature 0-2.94 1/m, Section III-A)
        a holder misalignment common to the session (1.5 deg std), a groove seating / neutral-axis
        scale error per AA (3 % std), and per placement 1 deg of orientation and 2 % of curvature
        scatter.
    ``"beam"`` (a cantilever of free length 120 mm with known tip deflections, ref. [10])
        nominal curvatures from Euler-Bernoulli theory (:func:`needleshape.calibration.beam_curvature`)
        while the effective clamp point (1 mm std) and each AA's position (0.5 mm std) are off, the
        deflection is read to 0.02 mm, and a 1 deg orientation bias. Gratings near the tip see
        little curvature in this set-up, so their matrices are the least accurate.

    Parameters
    ----------
    needle : Needle
    rng : numpy.random.Generator
    method : {"jig", "beam"}
    repeats : int
        Placements per curvature and plane.
    noise_pm : float
        Noise of the averaged shift per grating (pm).
    holder_deg : float
        Std of the jig's holder misalignment (deg; 0: a perfectly aligned holder). The random stream
        is the same whatever its value.

    Returns
    -------
    Needle
        A copy with the fitted calibration; the method is recorded in ``assumptions``.
    """
    from .calibration import beam_curvature, fit_calibration_matrices

    if method not in ("jig", "beam"):
        raise NeedleShapeError(f"calibration method must be 'jig' or 'beam', got {method!r}")
    _check_calibrated(needle)
    ref = default_reference_wavelengths(needle)
    n_aa = needle.n_aa
    d_tip = needle.aa_from_tip_mm
    if method == "jig":
        levels = np.linspace(0.0, 2.9412, 12)  # groove curvatures, 1/m
        if not (math.isfinite(holder_deg) and holder_deg >= 0):
            raise NeedleShapeError(f"holder misalignment must be a finite number >= 0 deg, got {holder_deg!r}")
        bias = math.radians(rng.normal(0.0, holder_deg))
        scale = 1.0 + rng.normal(0.0, 0.03, size=n_aa)
    else:
        free_l = max(120.0, float(d_tip.max()) + 20.0)
        levels = np.linspace(0.0, 20.0, 7)  # tip deflections, mm
        bias = math.radians(rng.normal(0.0, 1.0))
        l_true = free_l + rng.normal(0.0, 1.0)
        d_true = d_tip + rng.normal(0.0, 0.5, size=n_aa)
    shifts, targets = [], []
    for plane in (0, 1):  # 0: bending about body x (yz plane, omega_1), 1: about body y (omega_2)
        axis = np.eye(2)[plane]
        for level in levels:
            for _ in range(repeats):
                if method == "jig":
                    ang = bias + math.radians(rng.normal(0.0, 1.0))
                    k_true = level * scale * (1.0 + rng.normal(0.0, 0.02, size=n_aa))
                    k_nom = np.full(n_aa, level)
                else:
                    ang = bias
                    k_nom = 1e3 * beam_curvature(level, free_l, free_l - d_tip)
                    k_true = 1e3 * beam_curvature(level + rng.normal(0.0, 0.02), l_true, l_true - d_true)
                c, s_ = math.cos(ang), math.sin(ang)
                direction = np.array([c, s_]) if plane == 0 else np.array([-s_, c])
                w = fbg.wavelengths_for_curvatures(needle, 1e-3 * k_true[:, None] * direction, ref)
                w = w + rng.normal(0.0, noise_pm * 1e-3, size=w.shape)
                shifts.append(fbg.compensate_temperature(w - ref, needle.central_core_channel))
                targets.append(k_nom[:, None] * axis)
    fit = fit_calibration_matrices(np.array(shifts), np.array(targets), n_channels=needle.n_channels,
                                   central_core_channel=needle.central_core_channel)
    note = f"calibration simulated by the {method} method (needleshape.simulate.miscalibrate)"
    out = needle.with_calibration(fit.calibration)
    return replace(out, assumptions=tuple(needle.assumptions) + (note,), serial=f"{needle.serial}-{method}")


# ---------------------------------------------------------------------------------------- ground truth
def image_truth(sim: RodSimulation | PathSimulation, rng: np.random.Generator | None = None, *, spacing_mm: float = 1.0,
                noise_mm: float = 0.05) -> np.ndarray:
    """In-plane ground truth as image analysis gives it: (z, y) at uniform z, with pixel noise.

    A needle that turns back in z is sampled at uniform arclength instead.

    The paper's camera resolves 10 mm in 55 px (0.18 mm/px); a skeleton's centre line is good to a
    fraction of a pixel, hence 0.05 mm.

    Returns
    -------
    ndarray, shape (M, 2)
        Columns z_mm, y_mm, from z = 0 to the tip's z.
    """
    z, y = sim.positions_mm[:, 2], sim.positions_mm[:, 1]
    if np.all(np.diff(z) > 0):
        zs = np.arange(0.0, z[-1], spacing_mm)
        zs = np.append(zs, z[-1]) if z[-1] - zs[-1] > 1e-9 else zs
        pts = np.column_stack([zs, np.interp(zs, z, y)])
    else:
        # a needle that turns back in z: the image still shows a curve; sample it along its length
        s = np.arange(0.0, sim.depth_mm, spacing_mm)
        s = np.append(s, sim.depth_mm) if sim.depth_mm - s[-1] > 1e-9 else s
        pts = np.column_stack([np.interp(s, sim.s_mm, z), np.interp(s, sim.s_mm, y)])
    if rng is not None and noise_mm > 0:
        pts[:, 1] += rng.normal(0.0, noise_mm, size=len(pts))
    return pts


def truth_3d(sim: RodSimulation | PathSimulation, *, spacing_mm: float = 1.0) -> np.ndarray:
    """Exact 3D ground truth (as from CT): (x, y, z) at uniform arclength; shape (M, 3)."""
    s = np.arange(0.0, sim.depth_mm, spacing_mm)
    s = np.append(s, sim.depth_mm) if sim.depth_mm - s[-1] > 1e-9 else s
    return np.column_stack([np.interp(s, sim.s_mm, sim.positions_mm[:, i]) for i in range(3)])


# ---------------------------------------------------------------------------------------- trials
@dataclass(frozen=True, eq=False)
class Trial:
    """One simulated insertion with everything a reader and an evaluator need.

    Attributes
    ----------
    index : int
        1-based trial number.
    tissue : Tissue
    insertion : Insertion
    rod : RodSimulation
        The true needle.
    curvature_true : ndarray, shape (n_aa, 2)
        Curvature each AA's gratings see (grating-averaged), 1/mm.
    wavelengths_nm : ndarray, shape (n_samples, n_channels, n_aa)
        The interrogator's samples.
    time_s : ndarray, shape (n_samples,)
    truth_yz : ndarray, shape (M, 2)
        Image-like in-plane truth (z, y) with pixel noise.
    truth_xyz : ndarray, shape (M3, 3)
        Exact 3D truth at uniform arclength.
    """

    index: int
    tissue: Tissue
    insertion: Insertion
    rod: RodSimulation
    curvature_true: np.ndarray
    wavelengths_nm: np.ndarray
    time_s: np.ndarray
    truth_yz: np.ndarray
    truth_xyz: np.ndarray


def simulate_trials(needle, tissue: Tissue, depth_mm: float, n_trials: int, rng: np.random.Generator, *,
                    reference_nm: np.ndarray | None = None, n_samples: int = 200, noise_pm: float = 1.0,
                    grating_length_mm: float = 5.0, image_noise_mm: float = 0.05,
                    on_trial=None, first_index: int = 1) -> list[Trial]:
    """``n_trials`` insertions of the (physical) ``needle`` into ``tissue`` at ``depth_mm``.

    Parameters
    ----------
    needle : Needle
        The physical needle: its calibration is the exact inverse of its strain map.
    tissue : Tissue
    depth_mm : float
    n_trials : int
    rng : numpy.random.Generator
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths (default :func:`default_reference_wavelengths`).
    n_samples, noise_pm, grating_length_mm, image_noise_mm
        See :func:`fbg_samples`, :func:`grating_curvatures`, :func:`image_truth`.
    on_trial : callable, optional
        Called with each finished :class:`Trial` (progress reporting).
    first_index : int
        Number of the first trial.

    Returns
    -------
    list of Trial
    """
    if n_trials < 1:
        raise NeedleShapeError(f"simulation: need at least one trial, got {n_trials}")
    _check_calibrated(needle)
    ref = default_reference_wavelengths(needle) if reference_nm is None else np.asarray(reference_nm, float)
    out = []
    for i in range(n_trials):
        ins = sample_insertion(tissue, rng)
        rod = simulate_insertion(needle, tissue, depth_mm, ins)
        kappa = grating_curvatures(rod, needle, grating_length_mm=grating_length_mm)
        w, t = fbg_samples(needle, kappa, rng, reference_nm=ref, n_samples=n_samples, noise_pm=noise_pm)
        trial = Trial(first_index + i, tissue, ins, rod, kappa, w, t,
                      image_truth(rod, rng, noise_mm=image_noise_mm), truth_3d(rod))
        out.append(trial)
        if on_trial is not None:
            on_trial(trial)
    return out


def trial_row(trial: Trial) -> dict:
    """A flat, CSV-ready description of a trial (parameters and true tip)."""
    row = {"trial": trial.index, "tissue": trial.tissue.name, "depth_mm": trial.rod.depth_mm,
           "theta0_deg": math.degrees(trial.insertion.theta0_rad),
           "bevel_angle_deg": math.degrees(trial.insertion.bevel_angle_rad)}
    for layer, sc in zip(trial.tissue.layers, np.broadcast_to(trial.insertion.load_scale, len(trial.tissue.layers))):
        row[f"load_scale_{layer.name}"] = float(sc)
    row.update({f"tip_{c}_mm": float(v) for c, v in zip("xyz", trial.rod.tip_mm)})
    for a, (w1, w2) in enumerate(trial.curvature_true, start=1):
        row[f"AA{a}_w1_per_mm"] = float(w1)
        row[f"AA{a}_w2_per_mm"] = float(w2)
    return row


def write_trial(folder: str | os.PathLike, trial: Trial) -> Path:
    """Write one trial into ``folder`` (which must exist).

    Files: ``fbg.txt`` (interrogator log), ``truth_yz.csv`` (image-like truth), ``truth_xyz.csv``
    (exact 3D truth), ``shape_true.csv`` (``s_mm,x_mm,y_mm,z_mm``), ``curvature_true.csv``
    (``s_mm,w1_per_mm,w2_per_mm,w3_per_mm``).
    """
    from ._io import atomic_write_text
    from .evaluate import write_shape, write_truth

    folder = Path(folder)
    fbg.write_interrogator_log(folder / "fbg.txt", trial.wavelengths_nm, time_s=trial.time_s)
    write_truth(folder / "truth_yz.csv", trial.truth_yz)
    write_truth(folder / "truth_xyz.csv", trial.truth_xyz)
    write_shape(folder / "shape_true.csv", trial.rod.s_mm, trial.rod.positions_mm)
    lines = ["s_mm,w1_per_mm,w2_per_mm,w3_per_mm"] + [
        f"{s:.6f},{a:.9e},{b:.9e},{c:.9e}" for s, (a, b, c) in zip(trial.rod.s_mm, trial.rod.curvature)]
    atomic_write_text(folder / "curvature_true.csv", "\n".join(lines) + "\n")
    return folder


# ---------------------------------------------------------------------------------------- truth model C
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


# ---------------------------------------------------------------------------------------- truth model D
@dataclass(frozen=True, eq=False)
class TissueField:
    """A smooth relative variation of the tissue along the insertion axis (heterogeneous tissue).

    The tissue's properties at depth z are those of its layer times ``factor(z)``; real tissue (and a
    poured phantom) is not homogeneous within a layer.

    Attributes
    ----------
    z_mm : ndarray, shape (M,)
        Increasing depths along the insertion axis (mm).
    factor : ndarray, shape (M,)
        The multiplier at ``z_mm`` (> 0, dimensionless); linear in between, the end values beyond.
    """

    z_mm: np.ndarray
    factor: np.ndarray

    def __post_init__(self) -> None:
        z = np.asarray(self.z_mm, float).reshape(-1)
        f = np.asarray(self.factor, float).reshape(-1)
        if z.size < 2 or z.shape != f.shape:
            raise NeedleShapeError(f"tissue field: need >= 2 depths and one factor per depth, got {z.size} and {f.size}")
        if not (np.all(np.isfinite(z)) and np.all(np.diff(z) > 0)):
            raise NeedleShapeError("tissue field: depths must be finite and increasing")
        if not (np.all(np.isfinite(f)) and np.all(f > 0)):
            raise NeedleShapeError("tissue field: factors must be finite and > 0")
        object.__setattr__(self, "z_mm", z)
        object.__setattr__(self, "factor", f)

    def at(self, z_mm: np.ndarray) -> np.ndarray:
        """The factor at depths ``z_mm`` (any shape; the same shape back)."""
        return np.interp(z_mm, self.z_mm, self.factor)

    @classmethod
    def uniform(cls) -> TissueField:
        """Homogeneous tissue: factor 1 everywhere."""
        return cls(np.array([0.0, 1.0]), np.ones(2))

    @classmethod
    def random(cls, rng: np.random.Generator, *, relative_std: float = 0.4, correlation_mm: float = 20.0,
               extent_mm: tuple[float, float] = (-20.0, 250.0), dz_mm: float = 0.25) -> TissueField:
        """A log-normal random field of mean 1, smooth, with a squared-exponential correlation.

        ``factor(z) = exp(sigma g(z) - sigma^2 / 2)``, where g is a stationary Gaussian process of unit
        variance with correlation ``exp(-dz^2 / (2 ell^2))`` (white noise convolved with a Gaussian of
        standard deviation ell / sqrt 2) and ``sigma^2 = log(1 + relative_std^2)``, so that the factor's
        mean is 1 and its standard deviation ``relative_std``.

        Parameters
        ----------
        rng : numpy.random.Generator
        relative_std : float
            Standard deviation of the factor (0.4: the tissue is +-40 % about its layer's value).
        correlation_mm : float
            The correlation length ell (mm).
        extent_mm : (float, float)
            Depths covered (mm); the end values hold beyond.
        dz_mm : float
            Grid step (mm).
        """
        lo, hi = (float(x) for x in extent_mm)
        if not (math.isfinite(relative_std) and relative_std >= 0 and math.isfinite(correlation_mm)
                and correlation_mm > 0 and math.isfinite(dz_mm) and dz_mm > 0 and math.isfinite(lo)
                and math.isfinite(hi) and hi > lo):
            raise NeedleShapeError(f"tissue field: need relative_std >= 0, correlation length > 0, step > 0 and "
                                   f"a finite extent, got {relative_std!r}, {correlation_mm!r}, {dz_mm!r}, {extent_mm!r}")
        if (hi - lo) / dz_mm > 1e6:
            raise NeedleShapeError(f"tissue field: {(hi - lo) / dz_mm:.3g} grid points; use a larger step")
        z = np.arange(lo, hi + 0.5 * dz_mm, dz_mm)
        width = correlation_mm / math.sqrt(2.0)
        half = int(math.ceil(4.0 * width / dz_mm))
        kernel = np.exp(-0.5 * (np.arange(-half, half + 1) * dz_mm / width) ** 2)
        kernel /= math.sqrt(float(np.sum(kernel**2)))
        g = np.convolve(rng.standard_normal(z.size + 2 * half), kernel, mode="valid")
        sigma2 = math.log1p(relative_std**2)
        return cls(z, np.exp(math.sqrt(sigma2) * g - 0.5 * sigma2))


def winkler_modulus(tissue_modulus_n_per_mm2: float, diameter_mm: float, ei_nmm2: float, *,
                    poisson_ratio: float = 0.49) -> float:
    """Winkler foundation modulus k (N/mm^2) of a slender beam in an elastic medium (Vesic 1961).

    ``k = 0.65 (E d^4 / EI)^(1/12) E / (1 - nu^2)``: the foundation that gives a beam of bending
    stiffness EI and width d on an elastic half-space of modulus E and Poisson ratio nu its exact
    deflection far from the load. For the paper's needle (d = 0.9 mm, EI = 6441 N mm^2) in a 10 kPa
    phantom it is 0.0027 N/mm^2, about a third of E.

    Parameters
    ----------
    tissue_modulus_n_per_mm2 : float
        Young's modulus of the tissue (N/mm^2; 1 kPa = 1e-3 N/mm^2).
    diameter_mm : float
        Needle diameter (mm).
    ei_nmm2 : float
        Needle bending stiffness (N mm^2).
    poisson_ratio : float
        Of the tissue (soft tissue is nearly incompressible: 0.45-0.49).
    """
    e, d, ei, nu = (float(x) for x in (tissue_modulus_n_per_mm2, diameter_mm, ei_nmm2, poisson_ratio))
    if not (math.isfinite(e) and e >= 0 and math.isfinite(d) and d > 0 and math.isfinite(ei) and ei > 0
            and -1.0 < nu < 0.5):
        raise NeedleShapeError(f"winkler modulus: need E >= 0, d > 0, EI > 0 and -1 < nu < 0.5, got "
                               f"{tissue_modulus_n_per_mm2!r}, {diameter_mm!r}, {ei_nmm2!r}, {poisson_ratio!r}")
    return 0.65 * (e * d**4 / ei) ** (1.0 / 12.0) * e / (1.0 - nu**2)


@dataclass(frozen=True, eq=False)
class IncrementalRodSimulation(RodSimulation):
    """A Kirchhoff rod inserted step by step into heterogeneous tissue that remembers its cut (truth model D).

    The same attributes as :class:`RodSimulation` (the rod at the final depth), so
    :func:`grating_curvatures`, :func:`truth_3d` and :func:`image_truth` take it, plus the insertion's
    history.

    Attributes
    ----------
    depth_mm, s_mm, positions_mm, frames, curvature, force_n, moment_nmm, theta0_rad, tissue, nodes
        As in :class:`RodSimulation`, at the final depth.
    cut_depth_mm : ndarray, shape (M,)
        Depths at which the insertion stopped, 0..L (mm); a rotation's depth appears twice (before and
        after the swing), so M = steps + 1 + the rotations made.
    cut_path_mm : ndarray, shape (M, 3)
        Where the tip was at each of them: the path it cut, where the tissue's springs are anchored
        (insertion frame, mm).
    field : TissueField
        The tissue's variation along z.
    steps : int
        Insertion steps (rod solves but for the swings).
    """

    cut_depth_mm: np.ndarray
    cut_path_mm: np.ndarray
    field: TissueField
    steps: int


def _extrapolated_cut(depths: list, points: list, t0: np.ndarray, new_s: np.ndarray) -> np.ndarray:
    """Where the tip will cut the tissue at depths ``new_s``: the cut path continued by the parabola through
    its last three points (the guide's axis t0 before the first cut), shape (len(new_s), 3)."""
    if len(depths) == 1:
        return points[0] + np.outer(new_s - depths[0], t0)
    if len(depths) == 2:  # the tangent at the insertion point is the guide's: a parabola through 2 points and t0
        (d0, d1), (p0, p1) = depths, points
        h = d1 - d0
        a = (p1 - p0 - h * t0) / h**2
        x = new_s - d0
        return p0 + np.outer(x, t0) + np.outer(x**2, a)
    d = np.asarray(depths[-3:], float)
    p = np.asarray(points[-3:], float)
    # Lagrange basis of the three last depths, evaluated at the new depths
    basis = np.empty((new_s.size, 3))
    for i in range(3):
        others = [d[j] for j in range(3) if j != i]
        basis[:, i] = (new_s - others[0]) * (new_s - others[1]) / ((d[i] - others[0]) * (d[i] - others[1]))
    return basis @ p


def _cut_rest_path(segments: list, swing_mm: float, spacing_mm: float = 0.25) -> RestPath:
    """The cut path as a :class:`RestPath`: each segment (depths, points, start tangent) a cubic spline
    leaving its first point along its tangent, sampled every ``spacing_mm`` (so that the polyline's chords
    are 4e-6 mm off the spline at the paths' curvatures, whatever the insertion step); where a rotation
    swung the tip, the next segment starts ``swing_mm`` further on (the anchors ramp across)."""
    from scipy.interpolate import CubicSpline

    s_parts, p_parts, t_parts = [], [], []
    for i, (depths, points, t_start) in enumerate(segments):
        d = np.asarray(depths, float)
        p = np.asarray(points, float)
        if d.size == 1:
            continue
        if d.size == 2:  # one step: straight along its tangent (no curvature known yet)
            spline = CubicSpline(d, p, axis=0, bc_type=((1, t_start), (2, np.zeros(3))))
        else:
            spline = CubicSpline(d, p, axis=0, bc_type=((1, t_start), "not-a-knot"))
        start = d[0] + (swing_mm if i > 0 else 0.0)
        if start >= d[-1]:
            start = 0.5 * (d[0] + d[-1])
        s = np.linspace(start, d[-1], max(2, int(math.ceil((d[-1] - start) / spacing_mm)) + 1))
        if s_parts and s[0] <= s_parts[-1][-1]:  # the previous segment ends at this one's start depth
            s_parts[-1], p_parts[-1], t_parts[-1] = s_parts[-1][:-1], p_parts[-1][:-1], t_parts[-1][:-1]
        tan = spline(s, 1)
        s_parts.append(s)
        p_parts.append(spline(s))
        t_parts.append(tan / np.linalg.norm(tan, axis=1)[:, None])
    return RestPath(np.concatenate(s_parts), np.concatenate(p_parts), np.concatenate(t_parts))


class _TurnedBy:
    """The needle turned by ``angle_rad`` before the tissue, as :func:`solve_rod` reads rotations.

    Model D has no distributed load, so each step's rod needs only the bevel's current orientation: the
    base frame ``Rot_x(theta0) Rot_z(alpha)`` and, at the tip, the bevel's own body direction (an event at
    depth -inf: the blending of :func:`solve_rod` is then exactly 1).
    """

    def __init__(self, angle_rad: float) -> None:
        self.depths_mm = np.array([-np.inf])
        self.angles_rad = np.array([float(angle_rad)])

    def __len__(self) -> int:
        return 1

    def angle_at(self, s_mm) -> float:
        return float(self.angles_rad[0])


def solve_incremental_rod(stiffness: Sequence[float], depth_mm: float, foundation_n_per_mm2: Sequence[float],
                          bevel_force_n: Sequence[float], tissue: Tissue | None = None,
                          insertion: Insertion | None = None, *, field: TissueField | None = None,
                          bevel_moment_nmm: Sequence[float] | None = None, rotations=None, step_mm: float = 2.0,
                          swing_mm: float = 2.0, ds_mm: float = 0.25, tol: float = 1e-6) -> IncrementalRodSimulation:
    """Truth model D: a Kirchhoff rod inserted step by step into heterogeneous tissue that holds the path it cut.

    The needle advances by ``step_mm`` at a time. At each depth L_j the inserted part is the
    geometrically exact rod of :func:`solve_rod` (inextensible, unshearable, clamped at the insertion
    point with ``R(0) = Rot_x(theta0) Rot_z(alpha(L_j))``, free at the tip, any deflection), loaded by

    * springs (a Winkler foundation, N/mm^2) that pull the shaft at arclength s towards the point the
      tip cut at depth s, laterally to the cut path: the tissue remembers where the needle went (as in
      the virtual-springs model C, :func:`solve_springs`, but geometrically exact);
    * the bevel force F (N) at the tip, normal to the needle, towards the bevel side turned by the bevel
      angle and the rotations so far;
    * optionally the bevel's moment M (N mm) at the tip (the pressure on the bevel face does not act
      through the needle's axis), bending towards the bevel side: the tip keeps a curvature M / EI;

    each the value of the layer (slab in z) times the tissue's variation ``field(z)`` (springs at the
    shaft's z, F and M at the tip's): real tissue is not homogeneous. ``insertion.load_scale``
    multiplies F and M of each layer (trial-to-trial variation); the springs stay. There is no
    distributed load.

    The cut path is the tip's position at each depth, ``c(L_j) = r_j(L_j)``, and becomes the rest path
    (:class:`RestPath`, parametrized by depth) of every later step. The tissue a step cuts, L_{j-1} < s
    <= L_j, is anchored on the cut path continued by the parabola through its last three points (a
    predictor; the tip then settles where its forces balance, which is the next point of the path).
    The cut path between its points is a cubic spline leaving the insertion point along the guide.
    The insertion converges fast in the step (observed order 4, tested). Each step is a
    boundary-value problem solved by collocation from the rest path.

    A rotation is made at a stop (the steps are set so that each rotation depth is one): the needle
    turns in place, the bevel's force and moment turn with it, and the tip swings to its new
    equilibrium against the tissue already cut, whose anchors stay. The cut path then starts again from
    the swung tip (the anchors ramp across the swing over ``swing_mm``): the tissue cut before the turn
    keeps the shape it was cut in.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2).
    depth_mm : float
        Final insertion depth L (mm).
    foundation_n_per_mm2 : sequence of float
        Spring stiffness k per tissue layer (N/mm^2), e.g. :func:`winkler_modulus` of the layer.
    bevel_force_n : sequence of float
        Bevel force F per tissue layer (N).
    tissue : Tissue, optional
        Layer boundaries (slabs in z), their blending width and the name; None: one layer. Its loads are
        not used (they are model A's).
    insertion : Insertion, optional
        theta0, bevel angle phi, per-layer scale of F and M.
    field : TissueField, optional
        The tissue's variation along z (default: homogeneous).
    bevel_moment_nmm : sequence of float, optional
        The bevel's moment M per tissue layer (N mm); default none.
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion: they turn the bevel force and moment (a 180 deg turn
        flips them); the cut path stays where it was cut.
    step_mm : float
        Nominal insertion step (mm); the depth between rotations is divided into equal steps no
        longer than it.
    swing_mm : float
        Length over which the anchors ramp from the cut path before a rotation to the one after (mm).
    ds_mm, tol : float
        Output grid spacing (mm) and collocation tolerance of each solve (:func:`solve_rod`).

    Returns
    -------
    IncrementalRodSimulation

    Raises
    ------
    NeedleShapeError
        On bad input, or if a step's rod does not converge.
    """
    if not (math.isfinite(depth_mm) and depth_mm > 0):
        raise NeedleShapeError(f"simulation: insertion depth must be > 0 mm, got {depth_mm!r}")
    if not (math.isfinite(step_mm) and step_mm > 0 and math.isfinite(swing_mm) and swing_mm > 0):
        raise NeedleShapeError(f"simulation: insertion step and swing length must be > 0 mm, got {step_mm!r}, {swing_mm!r}")
    b = np.asarray(stiffness, float).reshape(3)
    if not (np.all(np.isfinite(b)) and np.all(b > 0)):
        raise NeedleShapeError(f"simulation: stiffness must be positive, got {b.tolist()}")
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_layer = np.asarray(foundation_n_per_mm2, float).reshape(-1)
    f_layer = np.asarray(bevel_force_n, float).reshape(-1)
    m_layer = np.zeros(n_layers) if bevel_moment_nmm is None else np.asarray(bevel_moment_nmm, float).reshape(-1)
    for what, v in (("spring stiffness", k_layer), ("bevel force", f_layer), ("bevel moment", m_layer)):
        if v.size != n_layers or not np.all(np.isfinite(v)) or np.any(v < 0):
            raise NeedleShapeError(f"simulation: need {n_layers} finite, non-negative {what}(s), got {v.tolist()}")
    scale = np.broadcast_to(np.asarray(ins.load_scale, float), (n_layers,))
    if not (np.all(np.isfinite(scale)) and np.all(scale >= 0)):
        raise NeedleShapeError(f"simulation: load scales must be finite and >= 0, got {scale.tolist()}")
    field = TissueField.uniform() if field is None else field
    if not isinstance(field, TissueField):
        raise NeedleShapeError(f"simulation: field must be a TissueField, got {type(field).__name__}")
    # the rod's tissue: D's springs and scaled bevel force per layer, no distributed load
    names = [f"layer{i + 1}" for i in range(n_layers)] if tissue is None else [x.name for x in tissue.layers]
    thick = [math.inf] if tissue is None else [x.thickness_mm for x in tissue.layers]
    rod_tissue = Tissue("none" if tissue is None else tissue.name,
                        tuple(TissueLayer(nm, th, 0.0, float(k), float(f * sc), 0.0, 0.0)
                              for nm, th, k, f, sc in zip(names, thick, k_layer, f_layer, scale)),
                        load_variability=0.0, bevel_angle_std_deg=0.0,
                        transition_mm=0.5 if tissue is None else tissue.transition_mm)
    rod_ins = Insertion(theta0_rad=ins.theta0_rad, bevel_angle_rad=ins.bevel_angle_rad, load_scale=np.ones(n_layers))
    m_scaled = m_layer * scale
    phi = ins.bevel_angle_rad
    bevel_dir = np.array([math.cos(phi), -math.sin(phi), 0.0])  # body curvature towards the bevel side (conventions)
    length = float(depth_mm)
    has_rot = rotations is not None and len(rotations) > 0
    ev_d = np.asarray(rotations.depths_mm, float) if has_rot else np.zeros(0)
    ev_a = np.asarray(rotations.angles_rad, float) if has_rot else np.zeros(0)
    # the stops: equal steps no longer than step_mm between the rotations (each rotation is made at a stop)
    breaks = sorted({float(d) for d in ev_d if 0.0 < d < length}) + [length]
    stops, prev = [], 0.0
    for end in breaks:
        n = max(1, int(math.ceil((end - prev) / step_mm - 1e-9)))
        stops += [prev + (end - prev) * i / n for i in range(1, n)] + [end]
        prev = end
    t0 = rot_x(ins.theta0_rad)[:, 2]
    segments = [([0.0], [np.zeros(3)], t0)]  # the cut path: (depths, tip positions, start tangent) per segment
    cut_d, cut_p = [0.0], [np.zeros(3)]

    def solve_at(lj: float, turn: float, pred_z: float):
        tip_m = np.zeros(3)
        if np.any(m_scaled > 0):
            # the moment's layer and tissue: where the tip is (predicted to be)
            m = _smooth_layers(rod_tissue, m_scaled, np.array([pred_z]))[0] if tissue is not None else m_scaled[0]
            tip_m = float(m * field.at(pred_z)) * bevel_dir
        rest = _cut_rest_path(segments, swing_mm)
        return solve_rod(b, lj, rod_tissue, rod_ins, tip_moment_body_nmm=tip_m,
                         rotations=_TurnedBy(turn) if turn != 0.0 else None, rest_path=rest, field=field,
                         ds_mm=ds_mm if lj == length else max(ds_mm, 1.0), tol=tol)

    sim = None
    for lj in stops:
        depths, points, t_start = segments[-1]
        pred = _extrapolated_cut(depths, points, t_start, np.array([lj]))[0]
        segments[-1] = (depths + [lj], points + [pred], t_start)
        before = float(ev_a[ev_d < lj].sum())  # the turns made before the tip reached lj
        sim = solve_at(lj, before, float(pred[2]))
        segments[-1][1][-1] = np.array(sim.tip_mm, float)
        cut_d.append(lj)
        cut_p.append(np.array(sim.tip_mm, float))
        after = float(ev_a[ev_d <= lj].sum())
        if np.any(ev_d == lj) and after != before:
            # a rotation at this depth: the needle turns in place, the bevel's load turns with it and the tip
            # swings to its new equilibrium against the tissue already cut; what it cuts next starts there
            sim = solve_at(lj, after, float(sim.tip_mm[2]))
            segments.append(([lj], [np.array(sim.tip_mm, float)], np.array(sim.frames[-1][:, 2], float)))
            cut_d.append(lj)
            cut_p.append(np.array(sim.tip_mm, float))
    return IncrementalRodSimulation(
        depth_mm=length, s_mm=sim.s_mm, positions_mm=sim.positions_mm, frames=sim.frames, curvature=sim.curvature,
        force_n=sim.force_n, moment_nmm=sim.moment_nmm, theta0_rad=float(ins.theta0_rad),
        tissue=rod_tissue.name, nodes=sim.nodes, cut_depth_mm=np.asarray(cut_d), cut_path_mm=np.asarray(cut_p),
        field=field, steps=len(stops))


# ---------------------------------------------------------------------------------------- truth model E
@dataclass(frozen=True)
class TissueEvent:
    """A localized tissue event that turns the cutting tip: a membrane, a fascia or a stiff inclusion.

    A bevel tip that meets a membrane or fascia obliquely slides along it before it punctures it, and one
    that meets a stiff inclusion (a vessel wall, a calcification, a gland) glances off it: either way the
    tip's heading turns by a small angle over a short length, and the path it cuts has a localized turn.
    The turn's curvature is a raised-cosine bump of integral ``angle_rad`` on
    ``depth_mm <= s <= depth_mm + length_mm``; its axis is ``(cos psi, sin psi, 0)`` in the cut path's
    untwisted (parallel-transported) frame, which starts as the guide frame ``Rot_x(theta0)``.

    Attributes
    ----------
    depth_mm : float
        Arclength along the cut path where the turn starts (mm, >= 0).
    angle_rad : float
        Heading change (rad, 0 <= angle < pi / 2).
    direction_rad : float
        psi, the turn's axis about the needle (rad; psi = 0 turns about x, bending towards -y).
    length_mm : float
        Length over which the heading turns (mm, > 0): the membrane's contact length.
    """

    depth_mm: float
    angle_rad: float
    direction_rad: float
    length_mm: float

    def __post_init__(self) -> None:
        vals = (self.depth_mm, self.angle_rad, self.direction_rad, self.length_mm)
        if not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) for v in vals):
            raise NeedleShapeError(f"tissue event: depth, angle, direction and length must be finite numbers, got {vals!r}")
        if not (self.depth_mm >= 0 and 0 <= self.angle_rad < 0.5 * math.pi and self.length_mm > 0):
            raise NeedleShapeError(f"tissue event: need depth >= 0 mm, 0 <= angle < pi/2 and length > 0 mm, got "
                                   f"depth {self.depth_mm!r}, angle {self.angle_rad!r}, length {self.length_mm!r}")

    def curvature(self, s_mm: np.ndarray) -> np.ndarray:
        """The turn's curvature vector at arclengths ``s_mm`` (1/mm), shape (len(s), 3), untwisted frame."""
        s = np.atleast_1d(np.asarray(s_mm, float))
        x = (s - self.depth_mm) / self.length_mm
        mag = np.where((x >= 0) & (x <= 1), self.angle_rad / self.length_mm * (1.0 - np.cos(2.0 * math.pi * x)), 0.0)
        return mag[:, None] * np.array([math.cos(self.direction_rad), math.sin(self.direction_rad), 0.0])


def random_events(rng: np.random.Generator, depth_mm: float, *, rate_per_mm: float = 1.0 / 30.0,
                  angle_deg: tuple[float, float] = (1.0, 4.0), length_mm: tuple[float, float] = (1.0, 3.0)
                  ) -> tuple[TissueEvent, ...]:
    """Tissue events met on an insertion of ``depth_mm``: a Poisson process along the depth.

    Parameters
    ----------
    rng : numpy.random.Generator
    depth_mm : float
        Insertion depth (mm); the events start uniformly in [0, depth).
    rate_per_mm : float
        Mean number of events per mm of depth (default: one per 30 mm).
    angle_deg : (float, float)
        Uniform range of each event's heading change (deg).
    length_mm : (float, float)
        Uniform range of each event's length (mm).

    Returns
    -------
    tuple of TissueEvent
        Sorted by depth; each turns about a uniformly random axis ``psi``.
    """
    lo_a, hi_a = (float(x) for x in angle_deg)
    lo_l, hi_l = (float(x) for x in length_mm)
    if not (math.isfinite(depth_mm) and depth_mm > 0 and math.isfinite(rate_per_mm) and rate_per_mm >= 0
            and 0 <= lo_a <= hi_a < 90 and 0 < lo_l <= hi_l and math.isfinite(hi_l)):
        raise NeedleShapeError(f"tissue events: need depth > 0, rate >= 0, 0 <= angles < 90 deg and lengths > 0 "
                               f"(ranges low <= high), got {depth_mm!r}, {rate_per_mm!r}, {angle_deg!r}, {length_mm!r}")
    if rate_per_mm * depth_mm > 1e4:
        raise NeedleShapeError(f"tissue events: {rate_per_mm * depth_mm:.3g} events expected; at most 1e4")
    n = int(rng.poisson(rate_per_mm * depth_mm))
    depths = np.sort(rng.uniform(0.0, depth_mm, n))
    angles = np.radians(rng.uniform(lo_a, hi_a, n))
    psi = rng.uniform(0.0, 2.0 * math.pi, n)
    lengths = rng.uniform(lo_l, hi_l, n)
    return tuple(TissueEvent(float(d), float(a), float(p), float(ell)) for d, a, p, ell in zip(depths, angles, psi, lengths))


def _layer_scale(insertion: Insertion, n_layers: int) -> np.ndarray:
    scale = np.asarray(insertion.load_scale, float).reshape(-1)
    if scale.size not in (1, n_layers) or not np.all(np.isfinite(scale)) or np.any(scale < 0):
        raise NeedleShapeError(f"simulation: the insertion's load scale must be 1 or {n_layers} finite, non-negative "
                               f"value(s), got {scale.tolist()}")
    return np.broadcast_to(scale, (n_layers,))


def _check_layers(values, n_layers: int, what: str) -> np.ndarray:
    v = np.asarray(values, float).reshape(-1)
    if v.size != n_layers or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise NeedleShapeError(f"simulation: need {n_layers} finite, non-negative {what}(s), got {v.tolist()}")
    return v


def event_cut_path(depth_mm: float, curvature_per_mm: Sequence[float], tissue: Tissue | None = None,
                   insertion: Insertion | None = None, *, events: Sequence[TissueEvent] = (), rotations=None,
                   ds_mm: float = 0.1) -> RestPath:
    """The path a bevel tip cuts through layered tissue with localized events (truth model E's channel).

    The path starts at the insertion point along the guide, ``C(0) = Rot_x(theta0)``, and its body
    curvature in its untwisted frame C(s) is

        u(s) = k(z) Rot_z(alpha(s)) (cos phi, -sin phi, 0) + sum_i u_i(s),

    the bevel's curvature ``k = curvature_per_mm * insertion.load_scale`` of the layer at the path's depth
    z (blended over ``transition_mm``), turned by the bevel angle phi and the rotations alpha made before
    the tip cut s, plus each event's turn (:meth:`TissueEvent.curvature`). Integrated exactly step by step
    for the curvature at each step's midpoint (second order in ``ds_mm``).

    Parameters
    ----------
    depth_mm : float
        Length of the path (mm).
    curvature_per_mm : sequence of float
        Bevel curvature per tissue layer (1/mm, >= 0).
    tissue : Tissue, optional
        Layer boundaries (slabs in z); None: one layer.
    insertion : Insertion, optional
        theta0, bevel angle and per-layer scale of the curvature.
    events : sequence of TissueEvent
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion: they turn the bevel's curvature.
    ds_mm : float
        Integration step and spacing of the returned path (mm).

    Returns
    -------
    RestPath
        Points and unit tangents, insertion frame, every ``ds_mm`` (the last step shorter) to ``depth_mm``.
    """
    if not (isinstance(depth_mm, (int, float, np.floating, np.integer)) and math.isfinite(depth_mm) and depth_mm > 0):
        raise NeedleShapeError(f"simulation: insertion depth must be > 0 mm, got {depth_mm!r}")
    if not (math.isfinite(ds_mm) and 0 < ds_mm):
        raise NeedleShapeError(f"simulation: path step must be > 0 mm, got {ds_mm!r}")
    if depth_mm / ds_mm > 1e6:
        raise NeedleShapeError(f"simulation: {depth_mm / ds_mm:.3g} path steps; use a larger step")
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_layer = _check_layers(curvature_per_mm, n_layers, "path curvature")
    k_layer = k_layer * _layer_scale(ins, n_layers)
    events = tuple(events)
    if not all(isinstance(e, TissueEvent) for e in events):
        raise NeedleShapeError("simulation: events must be TissueEvent objects")
    has_rot = rotations is not None and len(rotations) > 0
    phi = ins.bevel_angle_rad
    bevel = np.array([math.cos(phi), -math.sin(phi), 0.0])
    n = max(1, int(math.ceil(depth_mm / ds_mm - 1e-9)))
    s = np.minimum(np.arange(n + 1) * ds_mm, float(depth_mm))
    mid = 0.5 * (s[:-1] + s[1:])
    turn = np.zeros((n, 3))
    for e in events:
        turn += e.curvature(mid)
    alpha = np.asarray(rotations.angle_at(mid), float) if has_rot else np.zeros(n)
    bevel_mid = np.column_stack([np.cos(alpha) * bevel[0] - np.sin(alpha) * bevel[1],
                                 np.sin(alpha) * bevel[0] + np.cos(alpha) * bevel[1], np.zeros(n)])
    c = rot_x(ins.theta0_rad)
    r = np.zeros(3)
    pos = np.empty((n + 1, 3))
    tan = np.empty((n + 1, 3))
    pos[0], tan[0] = r, c[:, 2]
    for i in range(n):
        h = float(s[i + 1] - s[i])
        z_mid = np.array([r[2] + 0.5 * h * c[2, 2]])
        k = _smooth_layers(tissue, k_layer, z_mid)[0] if tissue is not None else k_layer[0]
        rot, disp = _step(k * bevel_mid[i] + turn[i], h)
        r = r + c @ disp
        c = c @ rot
        pos[i + 1], tan[i + 1] = r, c[:, 2]
    return RestPath(s, pos, tan)


@dataclass(frozen=True, eq=False)
class EventRodSimulation(RodSimulation):
    """A Kirchhoff rod held on a cut path with localized tissue events (truth model E).

    The same attributes as :class:`RodSimulation`, so :func:`grating_curvatures`, :func:`truth_3d` and
    :func:`image_truth` take it, plus the cut path and the events.

    Attributes
    ----------
    depth_mm, s_mm, positions_mm, frames, curvature, force_n, moment_nmm, theta0_rad, tissue, nodes
        As :class:`RodSimulation`.
    cut_path : RestPath
        The path the tip cut (:func:`event_cut_path`), where the tissue holds the shaft.
    events : tuple of TissueEvent
    """

    cut_path: RestPath
    events: tuple


def solve_event_rod(stiffness: Sequence[float], depth_mm: float, foundation_n_per_mm2: Sequence[float],
                    curvature_per_mm: Sequence[float], tissue: Tissue | None = None,
                    insertion: Insertion | None = None, *, events: Sequence[TissueEvent] = (), rotations=None,
                    path_ds_mm: float = 0.1, ds_mm: float = 0.25, tol: float = 1e-6) -> EventRodSimulation:
    """Truth model E: an elastic rod held on a cut path that localized tissue events turned.

    The bevel tip cuts a path of the layer's bevel curvature, and membranes, fascia and stiff inclusions
    it meets turn it locally (:class:`TissueEvent`, :func:`event_cut_path`). The needle is the
    geometrically exact Kirchhoff rod of :func:`solve_rod`, clamped in the guide (``R(0) =
    Rot_x(theta0) Rot_z(alpha(L))``), held on the cut path by the tissue's Winkler foundation k of each
    layer (the point at arclength s towards the path's point at s, laterally), with the bevel's moment
    ``EI k(z_tip) (cos phi, -sin phi, 0)`` (body frame) at the tip, which keeps the tip on the
    curvature it cuts; no other load. Memoryless given the path: the rod is solved once, at the final
    depth (:func:`solve_rod` with the path as its ``rest_path``).

    Without events in one layer the cut path is a circular arc of curvature k and the rod lies on it
    exactly (the arc is in equilibrium: its moment is the tip's everywhere and the foundation does not
    load it). An event makes the rest path turn within ``length_mm``; the rod cannot, and smooths the
    turn over its elastic length ``(4 EI / k)^(1/4)`` (40 mm for the paper's needle at k = 0.01
    N/mm^2), with the decaying oscillation of a beam on an elastic foundation: the curvature has
    localized features of either sign around each event.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2).
    depth_mm : float
        Insertion depth L (mm).
    foundation_n_per_mm2 : sequence of float
        Winkler foundation k per tissue layer (N/mm^2), not scaled by the insertion's load scale.
    curvature_per_mm : sequence of float
        Bevel curvature per tissue layer (1/mm), multiplied by ``insertion.load_scale``.
    tissue : Tissue, optional
        Layer boundaries, transition width and name (its loads are not used); None: one layer.
    insertion : Insertion, optional
        theta0, bevel angle and per-layer scale of the curvature.
    events : sequence of TissueEvent
        The events on the cut path (:func:`random_events` draws them).
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion: they turn the bevel's curvature in the cut path; the
        bevel's moment turns with the needle.
    path_ds_mm : float
        Step of the cut path (mm; its error is second order in it).
    ds_mm : float
        Spacing of the output grid (mm).
    tol : float
        Relative collocation tolerance of the rod (:func:`solve_rod`).

    Returns
    -------
    EventRodSimulation

    Raises
    ------
    NeedleShapeError
        On a non-positive depth or stiffness, wrong per-layer counts, negative or non-finite values,
        events that are not :class:`TissueEvent`, or a rod that does not converge.
    """
    b = np.asarray(stiffness, dtype=float).reshape(-1)
    if b.size != 3 or not np.all(np.isfinite(b)) or np.any(b <= 0):
        raise NeedleShapeError(f"simulation: stiffness must be 3 positive finite numbers, got {b.tolist()}")
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_found = _check_layers(foundation_n_per_mm2, n_layers, "foundation stiffness")
    cut = event_cut_path(depth_mm, curvature_per_mm, tissue, ins, events=events, rotations=rotations, ds_mm=path_ds_mm)
    k_path = _check_layers(curvature_per_mm, n_layers, "path curvature") * _layer_scale(ins, n_layers)
    if tissue is None:
        base = Tissue("none", (TissueLayer("none", math.inf, 0.0, float(k_found[0]), 0.0),))
    else:
        base = tissue
    rod_tissue = replace(base, layers=tuple(replace(layer, distributed_load_n_per_mm=0.0, bevel_force_n=0.0,
                                                    foundation_n_per_mm2=float(k)) for layer, k in zip(base.layers, k_found)))
    z_tip = np.array([float(cut.positions_mm[-1, 2])])
    k_tip = _smooth_layers(rod_tissue, k_path, z_tip)[0] if tissue is not None else float(k_path[0])
    phi = ins.bevel_angle_rad
    tip_m = b[0] * k_tip * np.array([math.cos(phi), -math.sin(phi), 0.0])
    rod_ins = Insertion(theta0_rad=ins.theta0_rad, bevel_angle_rad=phi, load_scale=np.ones(n_layers))
    sim = solve_rod(b, depth_mm, rod_tissue, rod_ins, tip_moment_body_nmm=tip_m, rotations=rotations,
                    rest_path=cut, ds_mm=ds_mm, tol=tol)
    return EventRodSimulation(depth_mm=sim.depth_mm, s_mm=sim.s_mm, positions_mm=sim.positions_mm, frames=sim.frames,
                              curvature=sim.curvature, force_n=sim.force_n, moment_nmm=sim.moment_nmm,
                              theta0_rad=sim.theta0_rad, tissue=base.name, nodes=sim.nodes, cut_path=cut,
                              events=tuple(events))
