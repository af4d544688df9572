"""Tissue models: N-layer intrinsic curvature (eq. 3 generalised), kappa_c depth scaling, theta0, rotations.

Layers (Section II-A of the paper)
    The beam analogy behind eq. (2) is a cantilever (clamped at the insertion point s = 0, free at the
    tip s = L) under a uniform load. A load q on the segment [a, b] gives the moment
    M(s) = q/2 [(b - s)_+^2 - (a - s)_+^2], (x)_+ = max(x, 0). Superposing one such load per layer,
    with layer i occupying the arclength [s*_{i-1}, s*_i] (s*_0 = 0, s*_N = L), gives

        omega_0(s) = sum_i kappa_c[i] * c_i * phi_i(s) * d(s),
        phi_i(s) = [(s*_i - s)_+^2 - (s*_{i-1} - s)_+^2] / L^2,

    where d(s) is the bevel direction (below) and c_i the depth-scaling factor. N = 1 is eq. (2)
    exactly; N = 2 is eq. (3) exactly. Each phi_i is C^1 in s (x_+^2 is), so omega_0 and its slope
    are continuous at every boundary.

Boundaries
    A layer is a slab of thickness ``thickness_mm`` along the insertion axis z; the boundary arclength
    s*_i is found as the paper says: the shape with one layer (kappa_c of the first layer, the
    needle's ideal insertion u = omega - omega_0 = 0) is computed and s*_i is where its z reaches
    z*_i. A boundary the needle does not reach is clipped to the tip (a layer of length 0).

Depth scaling (Section IV, Fig. 10)
    kappa_c values are given at a reference depth L_ref (90 mm in Table II); in a layer the needle
    crosses over the length L_i = s*_i - s*_{i-1} the effective value is
    kappa_c[i] (L_i / L_ref)^p with p = 0 (``"constant"``), 1 (``"linear"``, the paper's finding,
    the default) or any p >= 0 (``"power"``). The factor is built into the basis, so the fitted
    and the fixed parameters are always reference-depth values, comparable with Table II at any depth.

Needle rotation during insertion (beyond the paper)
    Events (d_k, a_k): at insertion depth d_k the needle is turned about its own axis by a_k. The
    angle is right-handed about the body z axis (the tangent, pointing to the tip): positive turns
    body x towards body y, i.e. counter-clockwise seen from the tip looking back at the base
    (clockwise for the surgeon at the base). With alpha(s) = sum of a_k for d_k <= s, the path cut
    while the tip was at s carries the bevel's curvature about the axis [cos alpha(s), sin alpha(s), 0]
    of the frame that never turned. The FBGs turn with the needle, so in the needle's body frame at
    depth L (where curvatures are measured and fitted) the direction is
    d(s) = [cos beta, sin beta, 0], beta(s) = alpha(s) - alpha(L); omega_0 jumps at each d_k (the rod
    integrates u = omega - omega_0, so a jump needs no special case). The insertion point's frame has
    turned too: R(0) = Rot_x(theta0) Rot_z(alpha(L)). The core rod starts from Rot_x(theta0), so the
    functions here left-multiply its shape by G = Rot_x(theta0) Rot_z(alpha(L)) Rot_x(theta0)^T
    (:func:`to_insertion_frame`), which puts it in the insertion frame of ``docs/conventions.md``.

theta0 (Fig. 8, Table V)
    :func:`fit_theta0` minimises the RMSE of eq. (10) against ground-truth points over theta0.

See ``docs/tissue.md``.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from . import rod
from ._io import atomic_write_text, display_path, read_json, read_text, shorten
from .errors import DepthError, InputFileError, NeedleShapeError

__all__ = [
    "SCALING_LAWS", "DEFAULT_REFERENCE_DEPTH_MM", "Layer", "Tissue", "PRESETS", "preset", "load_tissue",
    "Rotations", "parse_rotations", "load_rotations", "LayeredIntrinsic", "layered_intrinsic",
    "insertion_frame_rotation", "to_insertion_frame", "model_kwargs", "estimate_in_tissue", "estimate_layered",
    "layer_from_trials", "Theta0Fit", "fit_theta0", "theta0_statistics", "theta0_prediction_sd", "read_theta0_fit",
]

#: kappa_c depth-scaling laws: exponent p of (L_i / L_ref)^p ("power" takes p from the tissue).
SCALING_LAWS = {"constant": 0.0, "linear": 1.0, "power": None}
#: The paper's reference insertion depth of Table II (mm).
DEFAULT_REFERENCE_DEPTH_MM = 90.0
#: Step (mm) of the ideal single-layer shape that locates the boundaries s*.
BOUNDARY_DS_MM = 0.25

#: Most layers a tissue file may have (the paper's phantoms have 1 or 2).
MAX_LAYERS = 100
_TISSUE_KEYS = {"name", "description", "layers", "kappa_c_reference_depth_mm", "kappa_c_scaling",
                "kappa_c_scaling_power"}
_LAYER_KEYS = {"name", "thickness_mm", "kappa_c", "kappa_c_std"}


# ------------------------------------------------------------------------------------------ tissue
@dataclass(frozen=True)
class Layer:
    """One tissue layer: a slab perpendicular to the insertion axis.

    Attributes
    ----------
    name : str
    kappa_c : float
        Curvature parameter at the tissue's reference depth (1/mm), e.g. a Table II mean.
    thickness_mm : float
        Extent along z (mm); ``inf`` for the last layer, which extends to the tip.
    kappa_c_std : float or None
        Spread of ``kappa_c`` over the trials it came from (1/mm), for information.
    """

    name: str
    kappa_c: float
    thickness_mm: float = math.inf
    kappa_c_std: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.kappa_c, (int, float)) and math.isfinite(self.kappa_c) and self.kappa_c >= 0):
            raise InputFileError(f"layer {shorten(repr(self.name), 40)}: kappa_c must be a finite number >= 0 (1/mm), got {shorten(self.kappa_c, 40)}")
        if not (isinstance(self.thickness_mm, (int, float)) and self.thickness_mm > 0):
            raise InputFileError(f"layer {shorten(repr(self.name), 40)}: thickness_mm must be > 0, got {shorten(self.thickness_mm, 40)}")
        if self.kappa_c_std is not None and not (math.isfinite(self.kappa_c_std) and self.kappa_c_std >= 0):
            raise InputFileError(f"layer {shorten(repr(self.name), 40)}: kappa_c_std must be a finite number >= 0, got {shorten(self.kappa_c_std, 40)}")


@dataclass(frozen=True)
class Tissue:
    """Layered tissue for the model: layers in the order the needle meets them, and the kappa_c law.

    Attributes
    ----------
    layers : tuple of Layer
        All but the last have a finite thickness; the last extends to the tip.
    reference_depth_mm : float
        Insertion depth L_ref at which the layers' kappa_c hold (mm).
    scaling : {"constant", "linear", "power"}
        kappa_c -> kappa_c (L_i / L_ref)^p with p = 0, 1 or ``scaling_power``.
    scaling_power : float or None
        p of the ``"power"`` law (>= 0); None otherwise.
    name : str
    description : str
        Where the values come from.
    """

    layers: tuple[Layer, ...]
    reference_depth_mm: float = DEFAULT_REFERENCE_DEPTH_MM
    scaling: str = "linear"
    scaling_power: float | None = None
    name: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        label = f"tissue {shorten(repr(self.name), 40)}" if self.name else "tissue"
        layers = tuple(self.layers)
        object.__setattr__(self, "layers", layers)
        if not layers or not all(isinstance(x, Layer) for x in layers):
            raise InputFileError(f"{label}: needs at least one Layer")
        for layer in layers[:-1]:
            if not math.isfinite(layer.thickness_mm):
                raise InputFileError(f"{label}: layer {shorten(repr(layer.name), 40)} needs a finite thickness_mm (only the last layer extends to the tip)")
        if math.isfinite(layers[-1].thickness_mm):
            raise InputFileError(f"{label}: the last layer {shorten(repr(layers[-1].name), 40)} extends to the tip; give it no thickness_mm")
        if not (isinstance(self.reference_depth_mm, (int, float)) and math.isfinite(self.reference_depth_mm)
                and self.reference_depth_mm > 0):
            raise InputFileError(f"{label}: kappa_c_reference_depth_mm must be > 0, got {shorten(self.reference_depth_mm, 40)}")
        if self.scaling not in SCALING_LAWS:
            raise InputFileError(f"{label}: unknown kappa_c_scaling {shorten(repr(self.scaling), 40)} (one of {', '.join(SCALING_LAWS)})")
        if self.scaling == "power":
            p = self.scaling_power
            if not (isinstance(p, (int, float)) and math.isfinite(p) and p >= 0):
                raise InputFileError(f"{label}: the 'power' law needs kappa_c_scaling_power >= 0, got {shorten(p, 40)}")
        elif self.scaling_power is not None:
            raise InputFileError(f"{label}: kappa_c_scaling_power is only used with kappa_c_scaling 'power'")

    # ------------------------------------------------------------------ properties
    @property
    def n_layers(self) -> int:
        return len(self.layers)

    @property
    def kappa_c(self) -> np.ndarray:
        """Reference-depth kappa_c of each layer (1/mm), shape (n_layers,)."""
        return np.array([layer.kappa_c for layer in self.layers], dtype=float)

    @property
    def boundaries_z_mm(self) -> np.ndarray:
        """z* of each boundary between layers (mm), shape (n_layers - 1,)."""
        return np.cumsum([layer.thickness_mm for layer in self.layers[:-1]], dtype=float)

    @property
    def exponent(self) -> float:
        """p of the scaling law (L_i / L_ref)^p."""
        p = SCALING_LAWS[self.scaling]
        return float(self.scaling_power if p is None else p)

    def scale_factors(self, layer_lengths_mm: np.ndarray) -> np.ndarray:
        """(L_i / L_ref)^p for the lengths L_i (mm) the needle runs in each layer; 0 for an unreached layer."""
        lengths = np.asarray(layer_lengths_mm, dtype=float)
        out = np.zeros_like(lengths)
        reached = lengths > 0
        out[reached] = (lengths[reached] / self.reference_depth_mm) ** self.exponent
        return out

    # ------------------------------------------------------------------ geometry
    def boundary_arclengths(self, depth_mm: float, *, theta0_deg: float = 0.0,
                            rotations: Rotations | None = None, ds_mm: float = BOUNDARY_DS_MM) -> np.ndarray:
        """s*_i: arclength at which the needle crosses each boundary z*_i (the paper's procedure).

        The shape is that of one layer with the first layer's kappa_c (scaled to the whole depth),
        inserted ideally (omega = omega_0), with ``theta0_deg`` and ``rotations``; s*_i is where its
        z equals z*_i, or L if the needle does not reach it.

        Returns
        -------
        ndarray, shape (n_layers - 1,)
            Non-decreasing, in [0, L] (mm).
        """
        _check_depth(depth_mm)
        z_star = self.boundaries_z_mm
        if z_star.size == 0:
            return z_star
        kc1 = self.layers[0].kappa_c * self.scale_factors(np.array([depth_mm]))[0]
        single = layered_intrinsic(depth_mm, (), rotations=rotations)
        s, pos = _ideal_shape(single, np.array([kc1]), depth_mm, theta0_deg, rotations, ds_mm)
        z = pos[:, 2]
        if not np.all(np.diff(z) > 0):
            raise NeedleShapeError(f"{self._label()}: the single-layer shape turns back in z at depth {depth_mm} mm; "
                                   "the layer boundaries are not defined")
        return np.where(z_star >= z[-1], depth_mm, np.interp(z_star, z, s))

    def layer_lengths(self, depth_mm: float, boundaries_s_mm: np.ndarray | None = None, **kwargs) -> np.ndarray:
        """L_i, the arclength of needle in each layer at ``depth_mm`` (mm), shape (n_layers,)."""
        b = self.boundary_arclengths(depth_mm, **kwargs) if boundaries_s_mm is None else np.asarray(boundaries_s_mm, float)
        return np.diff(np.r_[0.0, b, depth_mm])

    def effective_kappa_c(self, depth_mm: float, **kwargs) -> np.ndarray:
        """kappa_c[i] (L_i / L_ref)^p at ``depth_mm`` (1/mm), shape (n_layers,); kwargs as :meth:`boundary_arclengths`."""
        return self.kappa_c * self.scale_factors(self.layer_lengths(depth_mm, **kwargs))

    def intrinsic(self, depth_mm: float, *, theta0_deg: float = 0.0, rotations: Rotations | None = None,
                  reached_only: bool = False) -> LayeredIntrinsic:
        """The intrinsic-curvature basis of this tissue at ``depth_mm`` (parameters: reference kappa_c).

        Parameters
        ----------
        depth_mm : float
        theta0_deg : float
            Initial rotation; it moves the boundaries s* a little (they are found in z).
        rotations : Rotations, optional
        reached_only : bool
            Leave out the layers the needle has not reached (length 0, a zero basis function):
            needed when kappa_c is fitted, harmless otherwise. With False (the default) there is
            always one parameter per layer, so ``kappa_c = self.kappa_c`` fits every depth (streams).

        Returns
        -------
        LayeredIntrinsic
        """
        b = self.boundary_arclengths(depth_mm, theta0_deg=theta0_deg, rotations=rotations)
        scales = self.scale_factors(self.layer_lengths(depth_mm, b))
        out = layered_intrinsic(depth_mm, b, scales, rotations)
        if reached_only:
            keep = np.flatnonzero(scales > 0)
            out = replace(out, starts_mm=out.starts_mm[keep], ends_mm=out.ends_mm[keep], scales=out.scales[keep],
                          layers=keep)
        return out

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        """JSON-ready dict in the tissue file format (``docs/tissue.md``)."""
        layers = []
        for layer in self.layers:
            d: dict = {"name": layer.name}
            if math.isfinite(layer.thickness_mm):
                d["thickness_mm"] = layer.thickness_mm
            d["kappa_c"] = layer.kappa_c
            if layer.kappa_c_std is not None:
                d["kappa_c_std"] = layer.kappa_c_std
            layers.append(d)
        out: dict = {"name": self.name} if self.name else {}
        if self.description:
            out["description"] = self.description
        out.update({"layers": layers, "kappa_c_reference_depth_mm": self.reference_depth_mm,
                    "kappa_c_scaling": self.scaling})
        if self.scaling_power is not None:
            out["kappa_c_scaling_power"] = self.scaling_power
        return out

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "<dict>") -> Tissue:
        """Build from the tissue file format; errors name ``source`` and the problem."""
        try:
            if not isinstance(d, Mapping):
                raise InputFileError("a tissue file is a JSON object with a 'layers' list")
            unknown = set(d) - _TISSUE_KEYS
            if unknown:
                raise InputFileError(f"unknown keys {shorten(sorted(unknown), 80)} (known: {sorted(_TISSUE_KEYS)})")
            items = d.get("layers")
            if not isinstance(items, list) or not items:
                raise InputFileError("a tissue file needs a non-empty 'layers' list")
            if len(items) > MAX_LAYERS:
                raise InputFileError(f"{len(items)} layers, more than the {MAX_LAYERS} accepted")
            for key in ("name", "description", "kappa_c_scaling"):
                if not isinstance(d.get(key, ""), str):
                    raise InputFileError(f"{key!r} must be a string, got {shorten(d[key], 60)}")
            layers = []
            for i, item in enumerate(items, start=1):
                if not isinstance(item, Mapping):
                    raise InputFileError(f"layer {i} is not an object")
                unknown = set(item) - _LAYER_KEYS
                if unknown:
                    raise InputFileError(f"layer {i} has unknown keys {shorten(sorted(unknown), 80)} (known: {sorted(_LAYER_KEYS)})")
                if "kappa_c" not in item:
                    raise InputFileError(f"layer {i} has no 'kappa_c' (1/mm)")
                thick = item.get("thickness_mm")
                layers.append(Layer(name=str(item.get("name", f"layer{i}")), kappa_c=_number(item["kappa_c"], f"layer {i} kappa_c"),
                                    thickness_mm=math.inf if thick is None else _number(thick, f"layer {i} thickness_mm"),
                                    kappa_c_std=None if item.get("kappa_c_std") is None
                                    else _number(item["kappa_c_std"], f"layer {i} kappa_c_std")))
            power = d.get("kappa_c_scaling_power")
            return cls(layers=tuple(layers),
                       reference_depth_mm=_number(d.get("kappa_c_reference_depth_mm", DEFAULT_REFERENCE_DEPTH_MM),
                                                  "kappa_c_reference_depth_mm"),
                       scaling=str(d.get("kappa_c_scaling", "linear")),
                       scaling_power=None if power is None else _number(power, "kappa_c_scaling_power"),
                       name=str(d.get("name", "")), description=str(d.get("description", "")))
        except InputFileError as exc:
            msg = str(exc)
            raise InputFileError(msg if msg.startswith(source) else f"{source}: {msg}") from None

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Tissue:
        """Read a tissue JSON file (format in ``docs/tissue.md``)."""
        d = read_json(path, "tissue file", hint=f"built-in presets: {', '.join(PRESETS)}")
        t = cls.from_dict(d, source=display_path(path))
        return t if t.name else replace(t, name=Path(path).stem)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the tissue file (atomically)."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    def _label(self) -> str:
        return f"tissue {shorten(repr(self.name), 40)}" if self.name else "tissue"


def _number(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputFileError(f"{what} must be a number, got {shorten(v, 60)}")
    try:
        return float(v)
    except OverflowError:  # an int beyond float range (a dict built in Python; files never get here)
        raise InputFileError(f"{what} must be a finite number, got {shorten(v, 60)}") from None


def _check_depth(depth_mm: float) -> None:
    if not (isinstance(depth_mm, (int, float, np.floating)) and math.isfinite(depth_mm) and depth_mm > 0):
        raise DepthError(f"insertion depth must be > 0 mm, got {depth_mm}")


def _preset_dir() -> Path:
    return Path(str(resources.files("needleshape") / "data" / "tissues"))


def _preset_names() -> tuple[str, ...]:
    d = _preset_dir()
    return tuple(sorted(p.stem for p in d.glob("*.json"))) if d.is_dir() else ()


#: Names of the built-in tissues: the paper's Table II means for each calibration ('jig', 'beam')
#: in soft, hard and soft-hard (z* = 45 mm) phantoms, L_ref = 90 mm, linear scaling.
PRESETS: tuple[str, ...] = _preset_names()


def preset(name: str) -> Tissue:
    """A built-in tissue by name (:data:`PRESETS`)."""
    if name not in PRESETS:
        raise InputFileError(f"unknown tissue preset {shorten(repr(name), 60)} (built in: {', '.join(PRESETS)}; or a JSON file)")
    return Tissue.from_file(_preset_dir() / f"{name}.json")


def load_tissue(spec: str | os.PathLike) -> Tissue:
    """A preset name or a tissue JSON file."""
    if isinstance(spec, str) and spec in PRESETS:
        return preset(spec)
    return Tissue.from_file(spec)


# ------------------------------------------------------------------------------------------ rotations
@dataclass(frozen=True, eq=False)
class Rotations:
    """Needle rotations during insertion: at depth ``depths_mm[k]`` the needle turns by ``angles_rad[k]``.

    Angles are right-handed about the body z axis (the tangent, towards the tip); see the module
    docstring. Events are kept sorted by depth (stable for equal depths, whose angles add).

    Attributes
    ----------
    depths_mm : ndarray, shape (k,)
        Insertion depth of each rotation (mm, >= 0).
    angles_rad : ndarray, shape (k,)
    """

    depths_mm: np.ndarray
    angles_rad: np.ndarray

    def __post_init__(self) -> None:
        d = np.atleast_1d(np.asarray(self.depths_mm, dtype=float)).reshape(-1)
        a = np.atleast_1d(np.asarray(self.angles_rad, dtype=float)).reshape(-1)
        if d.shape != a.shape:
            raise InputFileError(f"rotations: {d.size} depths but {a.size} angles")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(a))) or np.any(d < 0):
            raise InputFileError("rotations: depths must be finite and >= 0 mm, angles finite")
        order = np.argsort(d, kind="stable")
        d, a = d[order], a[order]
        d.setflags(write=False)
        a.setflags(write=False)
        object.__setattr__(self, "depths_mm", d)
        object.__setattr__(self, "angles_rad", a)

    @classmethod
    def from_degrees(cls, events: Iterable[tuple[float, float]]) -> Rotations:
        """From (depth_mm, angle_deg) pairs."""
        ev = [(float(d), math.radians(float(a))) for d, a in events]
        return cls(np.array([e[0] for e in ev]), np.array([e[1] for e in ev]))

    def __len__(self) -> int:
        return int(self.depths_mm.size)

    def angle_at(self, s_mm: np.ndarray) -> np.ndarray:
        """alpha(s): total rotation in force when the tip was at depth s (rad); events at d <= s count."""
        s = np.asarray(s_mm, dtype=float)
        cum = np.r_[0.0, np.cumsum(self.angles_rad)]
        return cum[np.searchsorted(self.depths_mm, s, side="right")]

    def to_text(self) -> str:
        """``depth:angle`` pairs in mm and degrees, comma-separated (the CLI's form)."""
        return ",".join(f"{d:g}:{math.degrees(a):g}" for d, a in zip(self.depths_mm, self.angles_rad))


def parse_rotations(text: str, source: str = "--rotations") -> Rotations:
    """Parse ``"DEPTH:ANGLE[,DEPTH:ANGLE...]"`` (mm, degrees), e.g. ``"60:180"``.

    Also accepts one event per line, ``DEPTH:ANGLE`` or ``DEPTH,ANGLE``, with ``#`` comments and an
    optional header ``depth_mm,angle_deg`` (the file form).
    """
    events = []
    lines = [(n, ln.split("#", 1)[0].strip()) for n, ln in enumerate(text.splitlines(), 1)]
    lines = [(n, ln) for n, ln in lines if ln]
    if lines and lines[0][1].replace(" ", "").lower() == "depth_mm,angle_deg":
        lines = lines[1:]
    many = len(lines) > 1  # the file form: messages name the line
    for n, ln in lines:
        where = f"{source}:{n}" if many else source
        items = [ln] if (":" not in ln and "," in ln) else [x for x in ln.split(",") if x.strip()]
        for item in items:
            parts = item.replace(",", ":").split(":")
            try:
                if len(parts) != 2:
                    raise ValueError
                depth, angle = float(parts[0]), float(parts[1])
            except ValueError:
                raise InputFileError(f"{where}: {shorten(item.strip(), 40)} is not DEPTH:ANGLE (mm:deg), e.g. 60:180") from None
            if not (math.isfinite(depth) and math.isfinite(angle) and depth >= 0):
                raise InputFileError(f"{where}: {shorten(item.strip(), 40)}: the depth must be finite and >= 0 mm, the angle finite")
            events.append((depth, angle))
            if len(events) > MAX_ROTATION_EVENTS:
                raise InputFileError(f"{source}: more than {MAX_ROTATION_EVENTS} rotation events")
    if not events:
        raise InputFileError(f"{source}: no rotation events (expected DEPTH:ANGLE, e.g. 60:180)")
    return Rotations.from_degrees(events)


#: A ``--rotations`` value made only of these characters is an event list, never a file name: so a
#: long list is not tried as a path (ENAMETOOLONG); a file with such a name is given as ``./60:180``.
_EVENT_TEXT = re.compile(r"[\d\s.,:+\-eE]*")
#: Largest rotations file read (bytes), and most events accepted.
MAX_ROTATIONS_BYTES = 1 << 20
MAX_ROTATION_EVENTS = 10_000


def load_rotations(spec: str | os.PathLike) -> Rotations:
    """Rotation events from a ``"60:180,75:-90"`` string or a file (lines ``DEPTH:ANGLE`` or CSV ``depth_mm,angle_deg``).

    A string of digits, signs, points, ``e``, colons, commas and spaces (or one with a line break)
    is the event list itself; anything else, and every ``os.PathLike``, is a file.

    Raises
    ------
    InputFileError
        Bad events, or a missing, unreadable (EIO, special file) or too large file.
    """
    if isinstance(spec, str) and ("\n" in spec or _EVENT_TEXT.fullmatch(spec)):
        return parse_rotations(spec)
    text = read_text(spec, "rotations file", max_bytes=MAX_ROTATIONS_BYTES,
                     hint="or give the events themselves, DEPTH:ANGLE in mm:deg like 60:180")
    return parse_rotations(text, source=display_path(spec))


# ------------------------------------------------------------------------------------------ basis
@dataclass(frozen=True, eq=False)
class LayeredIntrinsic:
    """The general intrinsic curvature: layers (beam-analogy loads) times the bevel direction.

    omega_0(s) = sum_i kappa_c[i] * scales[i] * phi_i(s) * [cos beta(s), sin beta(s), 0], with
    phi_i(s) = [(ends[i] - s)_+^2 - (starts[i] - s)_+^2] / L^2 and beta(s) = alpha(s) - alpha(L)
    (module docstring). Satisfies :class:`needleshape.rod.Intrinsic`.

    Attributes
    ----------
    depth_mm : float
        Insertion depth L (mm).
    starts_mm, ends_mm : ndarray, shape (n_params,)
        Arclength interval of each layer's load (mm).
    scales : ndarray, shape (n_params,)
        Depth-scaling factor of each layer.
    rotations : Rotations or None
    layers : ndarray of int, shape (n_params,)
        Index of the tissue layer of each parameter.
    """

    depth_mm: float
    starts_mm: np.ndarray
    ends_mm: np.ndarray
    scales: np.ndarray
    rotations: Rotations | None = None
    layers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    @property
    def n_params(self) -> int:
        return int(self.starts_mm.size)

    def direction_angle(self, s_mm: np.ndarray) -> np.ndarray:
        """beta(s) = alpha(s) - alpha(L): the bevel direction in the body frame at depth L (rad)."""
        s = np.asarray(s_mm, dtype=float)
        if self.rotations is None or len(self.rotations) == 0:
            return np.zeros_like(s)
        return self.rotations.angle_at(s) - self.rotations.angle_at(self.depth_mm)

    def basis(self, s_mm: np.ndarray) -> np.ndarray:
        """phi_i(s) d(s), shape (n_params, len(s), 3)."""
        s = np.asarray(s_mm, dtype=float).reshape(-1)
        big = np.maximum(self.ends_mm[:, None] - s[None, :], 0.0)
        small = np.maximum(self.starts_mm[:, None] - s[None, :], 0.0)
        phi = self.scales[:, None] * (big**2 - small**2) / self.depth_mm**2
        out = np.zeros((self.n_params, s.size, 3))
        if self.rotations is None or len(self.rotations) == 0:
            out[..., 0] = phi
        else:
            beta = self.direction_angle(s)
            out[..., 0] = phi * np.cos(beta)[None, :]
            out[..., 1] = phi * np.sin(beta)[None, :]
        return out


def layered_intrinsic(depth_mm: float, boundaries_s_mm: Sequence[float] = (), scales: Sequence[float] | None = None,
                      rotations: Rotations | None = None) -> LayeredIntrinsic:
    """The N-layer basis for layers split at arclengths ``boundaries_s_mm`` (N - 1 of them).

    Parameters
    ----------
    depth_mm : float
        Insertion depth L (mm).
    boundaries_s_mm : sequence of float
        s*_1 <= ... <= s*_{N-1} in [0, L]; empty for one layer (eq. 2).
    scales : sequence of float, optional
        Factor of each layer's basis function (default 1: kappa_c are the effective values).
    rotations : Rotations, optional
    """
    _check_depth(depth_mm)
    b = np.asarray(boundaries_s_mm, dtype=float).reshape(-1)
    if b.size and (np.any(np.diff(b) < 0) or b[0] < 0 or b[-1] > depth_mm or not np.all(np.isfinite(b))):
        raise NeedleShapeError(f"layer boundaries must be non-decreasing in [0, {depth_mm}] mm, got {b.tolist()}")
    edges = np.r_[0.0, b, float(depth_mm)]
    n = edges.size - 1
    sc = np.ones(n) if scales is None else np.asarray(scales, dtype=float).reshape(-1)
    if sc.shape != (n,) or not np.all(np.isfinite(sc)):
        raise NeedleShapeError(f"need {n} finite layer scales, got {np.asarray(scales).tolist()}")
    return LayeredIntrinsic(float(depth_mm), edges[:-1].copy(), edges[1:].copy(), sc, rotations, np.arange(n))


# ------------------------------------------------------------------------------------------ frames
def insertion_frame_rotation(theta0_rad: float, rotations: Rotations | None, depth_mm: float) -> np.ndarray:
    """G = Rot_x(theta0) Rot_z(alpha(L)) Rot_x(theta0)^T: the rod's shape (started at Rot_x(theta0)) -> insertion frame."""
    a = 0.0 if rotations is None or len(rotations) == 0 else float(rotations.angle_at(depth_mm))
    rx = rod.rot_x(theta0_rad)
    c, s = math.cos(a), math.sin(a)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rx @ rz @ rx.T


def to_insertion_frame(result, rotations: Rotations | None, base_frame: np.ndarray | None = None):
    """A ShapeResult (or RodSolution) whose rod started at Rot_x(theta0), turned into the insertion frame.

    With rotations the needle's base frame is R(0) = Rot_x(theta0) Rot_z(alpha(L)); positions and
    frames are left-multiplied by G = R0 Rot_z(alpha(L)) R0^T with R0 = ``base_frame``, default
    ``result.frames[0]`` (which is :func:`insertion_frame_rotation` for R0 = Rot_x(theta0); a shape whose
    base a guide's give has tilted passes its nominal base frame). Curvatures (body frame) are unchanged.
    Without rotations (or a net rotation of 0) the input is returned as is.
    """
    if rotations is None or len(rotations) == 0:
        return result
    a = float(rotations.angle_at(float(result.s_mm[-1])))
    if math.remainder(a, 2 * math.pi) == 0.0:
        return result
    r0 = np.asarray(result.frames[0] if base_frame is None else base_frame, dtype=float)
    c, s = math.cos(a), math.sin(a)
    g = r0 @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ r0.T
    return replace(result, positions_mm=result.positions_mm @ g.T, frames=np.einsum("ij,njk->nik", g, result.frames))


def _ideal_shape(intrinsic: LayeredIntrinsic, kappa_c: np.ndarray, depth_mm: float, theta0_deg: float,
                 rotations: Rotations | None, ds_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Arclength and insertion-frame positions of the ideal insertion omega = omega_0 (u = 0)."""
    w_init = np.einsum("i,ij->j", kappa_c, intrinsic.basis(np.zeros(1))[:, 0, :])
    # u = 0 stays 0 under eq. (6) whatever B is, so the stiffness does not matter here
    sol = rod.integrate(w_init, kappa_c, depth_mm, np.ones(3), theta0_rad=math.radians(theta0_deg), ds_mm=ds_mm,
                        intrinsic=intrinsic)
    g = insertion_frame_rotation(math.radians(theta0_deg), rotations, depth_mm)
    return sol.s_mm, sol.positions_mm @ g.T


# ------------------------------------------------------------------------------------------ estimation
def model_kwargs(depth_mm: float, tissue: Tissue | None = None, *, rotations: Rotations | None = None,
                 theta0_deg: float = 0.0, fit_kappa_c: bool = False) -> dict:
    """Keyword arguments of :func:`needleshape.estimate.estimate_shape` for a tissue and rotations.

    Parameters
    ----------
    depth_mm : float
    tissue : Tissue, optional
        None: one layer with kappa_c fitted (eq. 2), as the core does without tissue.
    rotations : Rotations, optional
    theta0_deg : float
    fit_kappa_c : bool
        Fit every reached layer's kappa_c with omega_init (when the data can carry it) instead of
        the paper's procedure (kappa_c fixed at the tissue's values, omega_init fitted).

    Returns
    -------
    dict
        ``{"intrinsic": ...}`` plus ``"kappa_c"`` (reference-depth values) when they are fixed.
    """
    if tissue is None:
        return {"intrinsic": layered_intrinsic(depth_mm, (), None, rotations)}
    if fit_kappa_c:
        return {"intrinsic": tissue.intrinsic(depth_mm, theta0_deg=theta0_deg, rotations=rotations, reached_only=True)}
    return {"intrinsic": tissue.intrinsic(depth_mm, theta0_deg=theta0_deg, rotations=rotations),
            "kappa_c": tissue.kappa_c}


def estimate_in_tissue(needle, curvatures, depth_mm: float, tissue: Tissue | None = None, *,
                       rotations: Rotations | None = None, theta0_deg: float = 0.0, fit_kappa_c: bool = False,
                       **kwargs):
    """Shape from FBG curvatures with layered tissue and rotations, in the insertion frame.

    :func:`needleshape.estimate.estimate_shape` with :func:`model_kwargs`, then
    :func:`to_insertion_frame`. ``result.kappa_c`` holds reference-depth values (one per layer, or
    per reached layer with ``fit_kappa_c``); ``kwargs`` go to ``estimate_shape`` (``ds_mm``,
    ``weights``, ``x0``, ``solver``, ...).

    Returns
    -------
    ShapeResult
    """
    from .estimate import estimate_shape

    kw = model_kwargs(depth_mm, tissue, rotations=rotations, theta0_deg=theta0_deg, fit_kappa_c=fit_kappa_c)
    res = estimate_shape(needle, curvatures, depth_mm, theta0_deg=theta0_deg, **kw, **kwargs)
    return to_insertion_frame(res, rotations)


def estimate_layered(needle, curvatures, depth_mm: float, *, boundaries_mm: Sequence[float], kappa_c_ref: Sequence[float],
                     reference_depth_mm: float = DEFAULT_REFERENCE_DEPTH_MM, scaling: str = "linear",
                     theta0_deg: float = 0.0, rotations: Rotations | None = None, **kwargs):
    """The paper's layered-tissue procedure from plain numbers: boundaries z* (mm) and per-layer kappa_c.

    Equivalent to :func:`estimate_in_tissue` with ``Tissue`` of thicknesses ``diff([0, *boundaries_mm])``.
    """
    z = np.asarray(boundaries_mm, dtype=float).reshape(-1)
    kc = np.asarray(kappa_c_ref, dtype=float).reshape(-1)
    if kc.size != z.size + 1:
        raise NeedleShapeError(f"{z.size} boundaries need {z.size + 1} kappa_c values, got {kc.size}")
    thick = np.diff(np.r_[0.0, z])
    if np.any(thick <= 0):
        raise NeedleShapeError(f"layer boundaries must increase and be > 0 mm, got {z.tolist()}")
    layers = [Layer(f"layer{i + 1}", float(k), float(t)) for i, (k, t) in enumerate(zip(kc[:-1], thick))]
    layers.append(Layer(f"layer{kc.size}", float(kc[-1])))
    tissue = Tissue(tuple(layers), reference_depth_mm=reference_depth_mm, scaling=scaling)
    return estimate_in_tissue(needle, curvatures, depth_mm, tissue, rotations=rotations, theta0_deg=theta0_deg, **kwargs)


def layer_from_trials(name: str, kappa_c: Sequence[float], depths_mm: float | Sequence[float], *,
                      reference_depth_mm: float = DEFAULT_REFERENCE_DEPTH_MM, scaling: str = "linear",
                      scaling_power: float | None = None, thickness_mm: float = math.inf) -> Layer:
    """Step one of the paper's procedure: a layer's kappa_c from single-layer insertions.

    Each trial's fitted (effective) kappa_c at its depth L is brought to the reference depth,
    kappa_c / (L / L_ref)^p, and the layer gets their mean and sample standard deviation.
    """
    kc = np.asarray(kappa_c, dtype=float).reshape(-1)
    depths = np.broadcast_to(np.asarray(depths_mm, dtype=float), kc.shape)
    if kc.size == 0 or not np.all(np.isfinite(kc)) or np.any(depths <= 0):
        raise NeedleShapeError(f"layer {name!r}: need finite kappa_c values and positive depths")
    probe = Tissue((Layer(name, 0.0),), reference_depth_mm, scaling, scaling_power)
    ref = kc / probe.scale_factors(depths)
    std = float(ref.std(ddof=1)) if ref.size > 1 else None
    return Layer(name, float(ref.mean()), thickness_mm, std)


# ------------------------------------------------------------------------------------------ theta0
@dataclass(frozen=True, eq=False)
class Theta0Fit:
    """theta0 fitted to ground truth for one trial.

    Attributes
    ----------
    theta0_deg : float
        The initial rotation angle minimising the RMSE (deg).
    rmse_mm : float
        Eq. (10) at that angle.
    tip_error_mm : float
        The paper's tip deflection error at that angle.
    result : ShapeResult
        The shape at that angle.
    evaluations : int
    """

    theta0_deg: float
    rmse_mm: float
    tip_error_mm: float
    result: object
    evaluations: int


def fit_theta0(shape_for: Callable[[float], object], truth, *, bound_deg: float = 10.0,
               xtol_deg: float = 1e-4) -> Theta0Fit:
    """theta0 minimising the RMSE (eq. 10) between the shape and ground-truth points (the paper's Table V).

    Parameters
    ----------
    shape_for : callable
        ``theta0_deg -> ShapeResult`` (e.g. a lambda around :func:`estimate_in_tissue`, or a baseline).
    truth : needleshape.evaluate.Truth or ndarray
        (z, y) image points or (x, y, z) points, insertion frame (mm).
    bound_deg : float
        Search interval [-bound, bound] (deg); the paper's angles are 1-2 deg.
    xtol_deg : float
        Tolerance on theta0 (deg).

    Returns
    -------
    Theta0Fit

    Raises
    ------
    NeedleShapeError
        Bad bound, or the shape turns back in z (eq. 10 undefined).
    """
    from scipy.optimize import minimize_scalar

    from . import evaluate

    if not (math.isfinite(bound_deg) and 0 < bound_deg < 90):
        raise NeedleShapeError(f"theta0 search bound must be in (0, 90) deg, got {bound_deg}")
    t = truth if isinstance(truth, evaluate.Truth) else evaluate.Truth(np.asarray(truth, dtype=float))
    cache: dict[float, tuple[float, object]] = {}

    def rmse(th: float) -> float:
        res = shape_for(float(th))
        e = evaluate.compare(res.positions_mm, t, s_mm=res.s_mm)
        if not math.isfinite(e.rmse_mm):
            raise NeedleShapeError(f"{t.source}: the shape turns back in z at theta0 = {th:.3f} deg; eq. (10) is undefined")
        cache[float(th)] = (e.rmse_mm, res)
        return e.rmse_mm

    opt = minimize_scalar(rmse, bounds=(-bound_deg, bound_deg), method="bounded", options={"xatol": xtol_deg})
    th = float(opt.x)
    if th not in cache:
        rmse(th)
    best, res = cache[th]
    e = evaluate.compare(res.positions_mm, t, s_mm=res.s_mm)
    return Theta0Fit(th, float(best), float(e.tip_error_mm), res, int(opt.nfev))


def theta0_prediction_sd(fits: Iterable[Theta0Fit | float]) -> float:
    """How far a new insertion's theta0 may be from the mean of these trials' (deg): its ``theta0_sd_deg``.

    The sd of a new draw about the mean of n, s sqrt(1 + 1/n) (s: the trials' sample sd), widened by
    t_{0.975, n-1} / z_{0.975} so that its Gaussian 95 % interval is Student's (s is itself estimated from n
    values: 1.18x for n = 9). NaN for fewer than two trials.
    """
    from scipy.stats import norm, t

    th = np.array([f.theta0_deg if isinstance(f, Theta0Fit) else float(f) for f in fits], dtype=float)
    if not np.isfinite(th).all():
        raise NeedleShapeError(f"theta0 values must be finite, got {th.tolist()}")
    n = th.size
    if n < 2:
        return math.nan
    return float(th.std(ddof=1) * math.sqrt(1.0 + 1.0 / n) * t.ppf(0.975, n - 1) / norm.ppf(0.975))


def read_theta0_fit(path) -> tuple[float, float | None]:
    """theta0 for a new insertion from ``needleshape fit-theta0 -o DIR``'s ``DIR/theta0.json``.

    Returns
    -------
    mean_deg : float
        The calibration trials' mean theta0 (deg, in [-180, 180]).
    prediction_sd_deg : float or None
        How far a new insertion's may be from it (:func:`theta0_prediction_sd`; deg, at most
        :data:`needleshape.bayesian.THETA0_SD_MAX_DEG`); None when the
        fit had one trial.

    Raises
    ------
    InputFileError
        Unreadable, not fit-theta0's JSON, or values out of range (naming the file and the field).
    """
    from ._io import display_path, read_json

    doc = read_json(path, "theta0 fit (fit-theta0's theta0.json)", max_bytes=2**20)
    th = doc.get("theta0_deg")
    where = display_path(path)
    if not isinstance(th, dict):
        raise InputFileError(f"{where}: no 'theta0_deg' object: not the theta0.json of `needleshape fit-theta0 -o`")

    def number(key: str, lo: float, hi: float, required: bool) -> float | None:
        v = th.get(key)
        if v is None and not required:
            return None
        x = _number(v, f"{where}: theta0_deg.{key}")  # the module's check of a file's number (message shortened)
        if not (math.isfinite(x) and lo <= x <= hi):
            raise InputFileError(f"{where}: theta0_deg.{key} must be a number in [{lo:g}, {hi:g}], got {x:g}")
        return x

    from .bayesian import THETA0_SD_MAX_DEG  # the sd the default method takes

    return number("mean", -180.0, 180.0, True), number("prediction_sd", 0.0, THETA0_SD_MAX_DEG, False)


def theta0_statistics(fits: Iterable[Theta0Fit | float]):
    """Mean and sample standard deviation of theta0 over trials (deg), as Table V: an ``evaluate.Stat``."""
    from .evaluate import Stat

    return Stat.of(f.theta0_deg if isinstance(f, Theta0Fit) else float(f) for f in fits)
