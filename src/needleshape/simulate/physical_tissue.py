"""The simulator's physical tissue: layers of loads, the tissue's variation along the depth, one trial's draws.

Not :mod:`needleshape.tissue`, the shape model's tissue (kappa_c per layer): these are the forces the simulated
needle meets. Each property is set per tissue layer; layers are slabs along the insertion axis z and blend over
``transition_mm`` so that the truth models' boundary-value problems stay smooth. :class:`TissueField` makes the
tissue heterogeneous within a layer (truth model D). :class:`Insertion` holds the random parts of one trial.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .._io import display_path, read_json, shorten
from ..errors import InputFileError, NeedleShapeError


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


def _smooth_layers(tissue: Tissue, values: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Per-layer values blended across boundaries with a tanh step of width transition_mm."""
    out = np.full_like(z, values[0], dtype=float)
    for b, lo, hi in zip(tissue.boundaries_mm, values[:-1], values[1:]):
        out += (hi - lo) * 0.5 * (1.0 + np.tanh((z - b) / tissue.transition_mm))
    return out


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
