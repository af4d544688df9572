"""The sensorized needle: geometry, material, FBG layout and calibration.

Two file formats are read:

- the lab's JSON (JHU LCSR, ``needle_params_*.json``): sensor locations measured from the needle
  **base**, calibration matrices keyed by location strings ("65.0", "99"), optional ``weights``,
  ``Reference Wavelengths`` and ``Central Core CH``;
- needleshape's own JSON (``"format": "needleshape-needle"``): explicit units, AA positions from the
  **tip**, versioned. Both convert into each other without loss, except the own format's optional
  ``calibration_error`` (:class:`CalibrationError`), which the lab's format has no key for.

See ``docs/conventions.md`` for units, AA and channel order.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_write_text, check_output_path, display_path, read_json, shorten
from .errors import EstimationError, NeedleFileError

FORMAT_NAME = "needleshape-needle"
FORMAT_VERSION = 1

#: Material assumed when a file has none; only the ratio GJ/EI = 1/(1+nu) shapes the needle.
DEFAULT_YOUNGS_MODULUS = 200_000.0  # N/mm^2, stainless steel
DEFAULT_POISSON_RATIO = 0.29

# Keys of the lab's format that needleshape interprets; any other key is kept verbatim.
_JHU_KNOWN = {
    "serial number", "length", "diameter", "Emod", "pratio", "# channels", "# active areas",
    "Sensor Locations", "Calibration Matrices", "weights", "Reference Wavelengths", "Central Core CH",
}


#: Bounds checked before anything is allocated (a file saying 39999999999 channels must not try):
#: interrogators have at most 16 channels, with a few dozen gratings each.
MAX_CHANNELS = 64
MAX_AAS = 256


#: Upper bounds of the calibration-error figures (a file saying 1e300 is refused, not believed):
#: a relative scale error of 100 %, an orientation error of 90 deg, a floor of 100 1/m (0.1 1/mm,
#: a 10 mm bend radius, past any needle's elastic range).
CALIBRATION_ERROR_LIMITS = {"scale": 1.0, "angle_deg": 90.0, "common_angle_deg": 90.0, "floor_per_mm": 0.1}
#: Longest ``source`` text of a calibration error (characters).
MAX_CALIBRATION_ERROR_SOURCE = 2000
# The own format's ``calibration_error`` keys: file key -> (field, file value per field value: 1/m per 1/mm).
_CALERR_KEYS = {"scale": ("scale", 1.0), "angle_deg": ("angle_deg", 1.0),
                "common_angle_deg": ("common_angle_deg", 1.0), "floor_per_m": ("floor_per_mm", 1e3)}


@dataclass(frozen=True)
class CalibrationError:
    """How wrong a needle's calibration may be (each figure 1 sd), for the measurement model.

    A reading y (omega_1, omega_2) of an AA is modelled as the true curvature turned and scaled
    by the calibration's errors, plus an absolute floor (``needleshape.bayesian`` uses it so).

    Attributes
    ----------
    scale : float
        Relative scale error of each AA's curvature, independent between AAs (dimensionless,
        e.g. 0.03 = 3 %): the jig's groove seating, the neutral axis.
    angle_deg : float
        Orientation error of each AA's calibration, independent between AAs (degrees).
    common_angle_deg : float
        Orientation error common to every AA (the holder's misalignment in the jig; degrees).
    floor_per_mm : float
        Absolute error of each curvature component (**1/mm**; the needle file stores it in 1/m
        as ``floor_per_m``, like its matrices), e.g. the random error of the fitted matrices.
    source : str
        What each figure came from (free text; ``""`` when not said).

    Every figure must be a finite number from 0 to :data:`CALIBRATION_ERROR_LIMITS` (scale <= 1,
    angles <= 90 deg, floor <= 0.1 1/mm). The error type says where a bad value came from: built
    in code, :class:`~needleshape.errors.EstimationError` (like every estimation option); read
    from a needle file, :class:`~needleshape.errors.NeedleFileError` naming the file and the key
    (:meth:`from_dict`). The defaults are those of ``needleshape.bayesian``'s measurement model
    (the stated figures of a groove-jig calibration like the paper's: 3 %, 0.25 deg per AA,
    1.5 deg common, 0.01 1/m); ``needleshape.calibration`` derives the figures of a fit
    (``docs/calibration.md``).
    """

    scale: float = 0.03
    angle_deg: float = 0.25
    common_angle_deg: float = 1.5
    floor_per_mm: float = 1e-5
    source: str = ""

    def __post_init__(self) -> None:
        for k, high in CALIBRATION_ERROR_LIMITS.items():
            v = getattr(self, k)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real) or not (0 <= v <= high):
                raise EstimationError(f"calibration error: {k} must be a finite number from 0 to {high:g}, got {shorten(v, 60)}")
            object.__setattr__(self, k, float(v))
        if not isinstance(self.source, str) or len(self.source) > MAX_CALIBRATION_ERROR_SOURCE:
            raise EstimationError(f"calibration error: source must be a text of at most "
                                  f"{MAX_CALIBRATION_ERROR_SOURCE} characters, got {shorten(self.source, 60)}")

    def to_dict(self) -> dict:
        """The needle file's ``calibration_error`` object (the floor in 1/m, as ``floor_per_m``)."""
        out: dict[str, Any] = {}
        for key, (name, per) in _CALERR_KEYS.items():
            # 12 significant digits both ways: file -> 1/mm -> file and 1/mm -> file -> 1/mm are exact
            out[key] = float(f"{getattr(self, name) * per:.12g}")
        out["source"] = self.source
        return out

    @classmethod
    def from_dict(cls, d: Any, source: str = "<dict>") -> CalibrationError:
        """Parse a needle file's ``calibration_error`` object; every key but ``source`` is required.

        Raises
        ------
        NeedleFileError
            Not an object, a missing or unknown key, a value that is not a number from 0 to its
            limit (NaN, negative, huge, a string, a boolean), a ``source`` that is not short text.
        """
        where = "'calibration_error'"
        if not isinstance(d, dict):
            raise NeedleFileError(f"{source}: {where} must be an object, got {shorten(d, 60)}")
        unknown = [k for k in d if k not in _CALERR_KEYS and k != "source"]
        if unknown:
            raise NeedleFileError(f"{source}: {where} has unknown key(s) {shorten(unknown, 80)} "
                                  f"(expected {', '.join(_CALERR_KEYS)}, source)")
        values = {}
        for key, (name, per) in _CALERR_KEYS.items():
            if key not in d:
                raise NeedleFileError(f"{source}: {where} has no {key!r}")
            high = CALIBRATION_ERROR_LIMITS[name] * per
            x = _number(d[key], f"{where} > {key!r}", source)
            if not 0 <= x <= high:
                raise NeedleFileError(f"{source}: {where} > {key!r} must be a number from 0 to {high:g}, got {shorten(d[key], 60)}")
            values[name] = float(f"{x / per:.12g}")  # 0.03 1/m is 3e-05 1/mm, not 2.9999999999999997e-05
        text = d.get("source", "")
        if text is None:
            text = ""
        if not isinstance(text, str) or len(text) > MAX_CALIBRATION_ERROR_SOURCE:
            raise NeedleFileError(f"{source}: {where} > 'source' must be a text of at most "
                                  f"{MAX_CALIBRATION_ERROR_SOURCE} characters, got {shorten(text, 60)}")
        return cls(**values, source=text)


def _holds_bool(value: Any) -> bool:
    """True if nested lists hold a boolean (numpy would take True for 1)."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, bool):
            return True
        if isinstance(v, (list, tuple)):
            stack.extend(v)
    return False


def _array(value: Any, shape: tuple[int, ...] | None, what: str, source: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
        if arr.dtype.kind not in "iuf" or _holds_bool(value):  # strings, booleans, null, ragged lists
            raise TypeError
        arr = arr.astype(float)
    except (TypeError, ValueError, OverflowError):
        raise NeedleFileError(f"{source}: {what} must be numbers (nested lists of numbers), got {shorten(value, 60)}") from None
    if shape is not None and arr.shape != shape:
        raise NeedleFileError(f"{source}: {what} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise NeedleFileError(f"{source}: {what} contains NaN or inf")
    return arr


def _number(value: Any, what: str, source: str, *, positive: bool = False) -> float:
    """A finite JSON number (not a string, not a boolean), as float; the message names ``what``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise NeedleFileError(f"{source}: {what} must be a number, got {shorten(value, 60)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x) or (positive and x <= 0):
        raise NeedleFileError(f"{source}: {what} must be a {'positive' if positive else 'finite'} number, got {shorten(value, 60)}")
    return x


def _count(value: Any, what: str, source: str, high: int, low: int = 1) -> int:
    """An integer in [low, high] (an integral float such as 3.0 is accepted)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise NeedleFileError(f"{source}: {what} must be an integer, got {shorten(value, 60)}")
    try:
        ok = float(value).is_integer() and low <= value <= high
    except OverflowError:
        ok = False
    if not ok:
        raise NeedleFileError(f"{source}: {what} must be an integer from {low} to {high}, got {shorten(value, 60)}")
    return int(value)


def _optional(d: dict, key: str, source: str, what: str | None = None) -> float | None:
    v = d.get(key)
    return None if v is None else _number(v, what or repr(key), source)


def _is_location(key: str) -> bool:
    try:
        return math.isfinite(float(key))
    except ValueError:
        return False


def _check_extra(extra: Any, source: str) -> dict:
    """The lab-format state an own-format file carries for writing the lab's file back (``jhu_extra``)."""
    if not isinstance(extra, dict):
        raise NeedleFileError(f"{source}: 'jhu_extra' must be an object, got {shorten(extra, 60)}")
    kinds = {"jhu": dict, "jhu_location_keys": list, "jhu_keys": list, "jhu_zero_weights": dict, "jhu_weights": dict}
    for key, value in extra.items():
        kind = kinds.get(key)
        if value is None or kind is None:
            continue
        ok = isinstance(value, kind) and (kind is not list or all(isinstance(v, str) for v in value))
        if ok and key == "jhu_location_keys":
            ok = all(_is_location(v) for v in value)
        if ok and key in ("jhu_zero_weights", "jhu_weights"):
            ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in value.values())
        if not ok:
            raise NeedleFileError(f"{source}: 'jhu_extra' > {key!r} is not what needleshape writes there, got {shorten(value, 60)}")
    return extra


@dataclass(frozen=True, eq=False)
class Needle:
    """A sensorized needle.

    Attributes
    ----------
    serial : str
        Serial number or name.
    length_mm : float
        Full needle length (mm).
    diameter_mm : float or None
        Outer diameter (mm); None if the file has none (stiffness then uses defaults).
    youngs_modulus : float or None
        E (N/mm^2).
    poisson_ratio : float or None
        nu.
    n_channels : int
        Number of fibres / cores (including a central core).
    aa_from_tip_mm : ndarray, shape (n_aa,)
        Distance of each active area from the tip (mm), in the file's AA order.
    calibration : ndarray, shape (n_aa, 2, n_cal)
        Per-AA matrix from temperature-compensated wavelength shifts (nm) to curvature
        (omega_1, omega_2) in **1/m** (the lab's unit). ``n_cal`` is ``n_channels`` or, with a
        central core, ``n_channels - 1``.
    weights : ndarray, shape (n_aa,), or None
        Per-AA weights of the fit (eq. 9), applied to the squared residuals. A lab-format file's
        ``weights`` w_j mean (w_j / sum w)^2 on the squared residual (the lab's code): they are
        converted on loading (:func:`lab_to_fit_weights`) and written back as they were.
    reference_wavelengths_nm : ndarray, shape (n_channels, n_aa), or None
        Unstrained wavelengths, if the file has them.
    central_core_channel : int or None
        1-based channel of a multicore fibre's central core (temperature reference).
    calibrated : bool
        False for a file without calibration matrices (``calibration`` is then all zeros).
    assumptions : tuple of str
        What the loader had to assume (e.g. default material), for the user to see.
    extra : dict
        Keys of the lab's format that needleshape does not interpret, kept for writing back.
    calibration_error : CalibrationError or None
        How wrong the calibration matrices may be, as stated by the file (needleshape's own
        format, key ``calibration_error``; written by ``needleshape calibrate``); None if the file
        states none (the lab's format never does), and the estimator then uses its default.
    """

    serial: str
    length_mm: float
    n_channels: int
    aa_from_tip_mm: np.ndarray
    calibration: np.ndarray
    diameter_mm: float | None = None
    youngs_modulus: float | None = None
    poisson_ratio: float | None = None
    weights: np.ndarray | None = None
    reference_wavelengths_nm: np.ndarray | None = None
    central_core_channel: int | None = None
    calibrated: bool = True
    assumptions: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)
    source: str = "<memory>"
    calibration_error: CalibrationError | None = None

    def __post_init__(self) -> None:
        src = self.source
        if not (isinstance(self.length_mm, (int, float)) and math.isfinite(self.length_mm) and self.length_mm > 0):
            raise NeedleFileError(f"{src}: needle length must be a positive number, got {self.length_mm!r}")
        if (not isinstance(self.n_channels, (int, np.integer)) or isinstance(self.n_channels, bool)
                or not 1 <= self.n_channels <= MAX_CHANNELS):
            raise NeedleFileError(f"{src}: number of channels must be an integer from 1 to {MAX_CHANNELS}, got {shorten(self.n_channels, 60)}")
        aa = _array(self.aa_from_tip_mm, None, "AA positions", src).reshape(-1)
        if aa.size == 0:
            raise NeedleFileError(f"{src}: the needle has no active areas")
        if aa.size > MAX_AAS:
            raise NeedleFileError(f"{src}: {aa.size} active areas, more than the {MAX_AAS} accepted")
        cc = self.central_core_channel
        if cc is not None and (not isinstance(cc, (int, np.integer)) or isinstance(cc, bool)):
            raise NeedleFileError(f"{src}: central core channel must be an integer channel number, got {shorten(cc, 60)}")
        if np.any(aa < 0) or np.any(aa > self.length_mm):
            raise NeedleFileError(f"{src}: AA positions {aa.tolist()} mm from the tip lie outside the needle (length {self.length_mm} mm)")
        n_cal = self.n_channels - (1 if self.central_core_channel is not None else 0)
        if self.central_core_channel is not None and not 1 <= self.central_core_channel <= self.n_channels:
            raise NeedleFileError(f"{src}: central core channel {self.central_core_channel} is not one of the {self.n_channels} channels")
        cal = _array(self.calibration, (aa.size, 2, n_cal), "calibration matrices (AA, 2, channels)", src)
        object.__setattr__(self, "aa_from_tip_mm", aa)
        object.__setattr__(self, "calibration", cal)
        if self.weights is not None:
            w = _array(self.weights, (aa.size,), "weights", src)
            if np.any(w < 0):
                raise NeedleFileError(f"{src}: weights must be >= 0, got {w.tolist()}")
            object.__setattr__(self, "weights", w)
        if self.reference_wavelengths_nm is not None:
            ref = _array(self.reference_wavelengths_nm, None, "reference wavelengths", src)
            if ref.size != self.n_channels * aa.size:
                raise NeedleFileError(f"{src}: {ref.size} reference wavelengths, expected {self.n_channels * aa.size} (channels x AAs)")
            ref = ref.reshape(self.n_channels, aa.size)
            if np.any(ref <= 0):
                raise NeedleFileError(f"{src}: reference wavelengths must be > 0 nm")
            object.__setattr__(self, "reference_wavelengths_nm", ref)
        for name in ("diameter_mm", "youngs_modulus"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise NeedleFileError(f"{src}: {name} must be positive, got {v!r}")
        if self.calibration_error is not None and not isinstance(self.calibration_error, CalibrationError):
            raise NeedleFileError(f"{src}: calibration_error must be a needle.CalibrationError or None, "
                                  f"got {type(self.calibration_error).__name__}")
        if self.poisson_ratio is not None and not (-1 < self.poisson_ratio < 0.5):
            raise NeedleFileError(f"{src}: Poisson ratio must lie in (-1, 0.5), got {self.poisson_ratio!r}")
        for arr in (self.aa_from_tip_mm, self.calibration, self.weights, self.reference_wavelengths_nm):
            if arr is not None:
                arr.setflags(write=False)

    # ------------------------------------------------------------------ derived quantities
    @property
    def n_aa(self) -> int:
        """Number of active areas."""
        return int(self.aa_from_tip_mm.size)

    @property
    def n_cal(self) -> int:
        """Number of calibrated channels (columns of each calibration matrix)."""
        return int(self.calibration.shape[2])

    @property
    def stiffness(self) -> np.ndarray:
        """B = [EI, EI, GJ] in N mm^2 (eq. 5), with defaults where the file has no material data."""
        d = self.diameter_mm if self.diameter_mm is not None else 1.0
        e = self.youngs_modulus if self.youngs_modulus is not None else DEFAULT_YOUNGS_MODULUS
        nu = self.poisson_ratio if self.poisson_ratio is not None else DEFAULT_POISSON_RATIO
        inertia = math.pi * d**4 / 64.0
        shear = e / (2.0 * (1.0 + nu))
        return np.array([e * inertia, e * inertia, shear * 2.0 * inertia])

    def aa_s_mm(self, depth_mm: float) -> np.ndarray:
        """Arclength (mm from the insertion point) of each AA at insertion depth ``depth_mm``."""
        return depth_mm - self.aa_from_tip_mm

    def inserted(self, depth_mm: float) -> np.ndarray:
        """Which AAs are inside the tissue at ``depth_mm`` (bool array, shape (n_aa,))."""
        return self.aa_from_tip_mm < depth_mm

    def __repr__(self) -> str:
        return (f"Needle({self.serial!r}, length={self.length_mm} mm, {self.n_channels} channels, "
                f"AAs at {self.aa_from_tip_mm.tolist()} mm from tip)")

    # ------------------------------------------------------------------ lab format
    @classmethod
    def from_jhu_dict(cls, d: dict, source: str = "<dict>") -> Needle:
        """Build a needle from the lab's JSON structure (locations from the base)."""
        if not isinstance(d, dict):
            raise NeedleFileError(f"{source}: expected a JSON object at the top level")
        for key in ("length", "# channels", "Sensor Locations"):
            if key not in d:
                raise NeedleFileError(f"{source}: missing key {key!r}")
        length = _number(d["length"], "'length' (mm)", source, positive=True)
        n_channels = _count(d["# channels"], "'# channels'", source, MAX_CHANNELS)
        locations = d["Sensor Locations"]
        if not isinstance(locations, dict) or not locations:
            raise NeedleFileError(f"{source}: 'Sensor Locations' must be a non-empty object {{AA number: mm from the base}}")
        if len(locations) > MAX_AAS:
            raise NeedleFileError(f"{source}: 'Sensor Locations' has {len(locations)} entries, more than the {MAX_AAS} accepted")
        numbered = {}
        for key, value in locations.items():
            try:
                aa = int(key)
            except ValueError:
                raise NeedleFileError(f"{source}: 'Sensor Locations' key {shorten(repr(key), 40)} is not an AA number") from None
            if aa in numbered:
                raise NeedleFileError(f"{source}: 'Sensor Locations' numbers AA {aa} twice")
            numbered[aa] = _number(value, f"'Sensor Locations' > {shorten(repr(key), 40)} (mm)", source)
        loc = np.array([numbered[k] for k in sorted(numbered)])
        if np.unique(loc).size != loc.size:
            raise NeedleFileError(f"{source}: 'Sensor Locations' puts two AAs at the same place ({loc.tolist()} mm)")
        n_aa_declared = d.get("# active areas")
        if n_aa_declared is not None and _count(n_aa_declared, "'# active areas'", source, MAX_AAS) != loc.size:
            raise NeedleFileError(f"{source}: '# active areas' is {n_aa_declared} but {loc.size} sensor locations are given")
        central = d.get("Central Core CH")
        central = None if central is None else _count(central, "'Central Core CH'", source, n_channels)
        n_cal = n_channels - (1 if central is not None else 0)
        assumptions: list[str] = []

        def by_location(table: Any, what: str) -> list:
            # the lab keys matrices by the location's string, written "65.0" or "99": match numerically
            if not isinstance(table, dict):
                raise NeedleFileError(f"{source}: {what} must be an object keyed by sensor location (mm), got {shorten(table, 60)}")
            numeric = {}
            for key, value in table.items():
                try:
                    x = float(key)
                except ValueError:
                    raise NeedleFileError(f"{source}: {what} key {shorten(repr(key), 40)} is not a sensor location") from None
                if x in numeric:
                    raise NeedleFileError(f"{source}: {what} has two entries for sensor location {x:g}")
                numeric[x] = value
            missing = [float(x) for x in loc if float(x) not in numeric]
            if missing:
                raise NeedleFileError(f"{source}: {what} has no entry for sensor location(s) {missing}")
            unknown = sorted(set(numeric) - set(float(x) for x in loc))
            if unknown:
                raise NeedleFileError(f"{source}: {what} has entries for unknown location(s) {unknown}")
            return [numeric[float(x)] for x in loc]

        calibrated = d.get("Calibration Matrices") not in (None, {})
        if calibrated:
            mats = by_location(d["Calibration Matrices"], "'Calibration Matrices'")
            cal = _array(mats, None, "'Calibration Matrices'", source)
            if cal.shape != (loc.size, 2, n_cal):
                raise NeedleFileError(f"{source}: each calibration matrix must be 2 x {n_cal} (got {cal.shape[1:]})")
        else:
            cal = np.zeros((loc.size, 2, n_cal))
            assumptions.append("no calibration matrices in the file: curvatures cannot be computed until it is calibrated")
        weights = None
        zero_weights = None
        lab_weights = None
        if d.get("weights") not in (None, {}):
            weights = _array(by_location(d["weights"], "'weights'"), (loc.size,), "'weights'", source)
            if np.all(weights == 0):
                # the lab writes all-zero weights to mean "not set"; zero weights would discard every AA
                assumptions.append("all weights are 0 in the file: treated as equal weights")
                zero_weights = d["weights"]
                weights = None
            elif np.all(np.isfinite(weights)) and np.all(weights >= 0):
                # the lab's convention (docs/conventions.md): AA j's squared residual is weighted by
                # (w_j / sum w)^2; needleshape weights it by its own w_j, so convert, keeping the
                # file's values to write back unchanged
                lab_weights = dict(d["weights"])
                weights = lab_to_fit_weights(weights)
        ref = d.get("Reference Wavelengths")
        material = {k: d.get(k) for k in ("diameter", "Emod", "pratio")}
        if any(v is None for v in material.values()):
            assumptions.append(
                f"no material data ({', '.join(k for k, v in material.items() if v is None)}): "
                f"stiffness from E = {DEFAULT_YOUNGS_MODULUS:g} N/mm^2, nu = {DEFAULT_POISSON_RATIO}, d = 1 mm "
                "(only GJ/EI shapes the needle)")
        extra = {k: v for k, v in d.items() if k not in _JHU_KNOWN}
        serial = d.get("serial number", Path(source).stem)
        if isinstance(serial, (dict, list, bool)) or serial is None:
            raise NeedleFileError(f"{source}: 'serial number' must be a string, got {shorten(serial, 60)}")
        try:
            return cls(
                serial=str(serial),
                length_mm=length,
                n_channels=n_channels,
                aa_from_tip_mm=length - loc,
                calibration=cal,
                diameter_mm=_optional(d, "diameter", source, "'diameter' (mm)"),
                youngs_modulus=_optional(d, "Emod", source, "'Emod' (N/mm^2)"),
                poisson_ratio=_optional(d, "pratio", source),
                weights=weights,
                reference_wavelengths_nm=None if ref is None else ref,
                central_core_channel=central,
                calibrated=calibrated,
                assumptions=tuple(assumptions),
                extra={"jhu": extra, "jhu_location_keys": list(d.get("Calibration Matrices", {}) or {}),
                       "jhu_keys": list(d), "jhu_zero_weights": zero_weights, "jhu_weights": lab_weights},
                source=source,
            )
        except (TypeError, ValueError) as exc:
            raise NeedleFileError(f"{source}: bad value ({exc})") from None

    def to_jhu_dict(self) -> dict:
        """The lab's JSON structure (locations from the base); keeps keys it does not interpret."""
        loc = self.length_mm - self.aa_from_tip_mm
        keys = list(self.extra.get("jhu_location_keys") or [])
        if len(keys) != self.n_aa or any(float(k) != float(x) for k, x in zip(keys, loc)):
            keys = [repr(float(x)) for x in loc]
        out: dict[str, Any] = {"serial number": self.serial, "length": self.length_mm}
        present = self.extra.get("jhu_keys")
        for key, value in (("diameter", self.diameter_mm), ("Emod", self.youngs_modulus), ("pratio", self.poisson_ratio)):
            if value is not None or present is None or key in present:
                out[key] = value
        out["# channels"] = self.n_channels
        out["# active areas"] = self.n_aa
        out["Sensor Locations"] = {str(i + 1): float(x) for i, x in enumerate(loc)}
        if self.calibrated:
            out["Calibration Matrices"] = {k: self.calibration[i].tolist() for i, k in enumerate(keys)}
        lab = self.extra.get("jhu_weights")
        if self.weights is not None:
            if lab is not None and len(lab) == self.n_aa and np.array_equal(
                    lab_to_fit_weights(np.array(list(lab.values()), dtype=float)), self.weights):
                out["weights"] = dict(lab)  # the file's own values, key for key
            else:
                out["weights"] = dict(zip(keys, fit_to_lab_weights(self.weights).tolist()))
        elif self.extra.get("jhu_zero_weights") is not None:
            out["weights"] = dict(self.extra["jhu_zero_weights"])
        if self.reference_wavelengths_nm is not None:
            out["Reference Wavelengths"] = self.reference_wavelengths_nm.reshape(-1).tolist()
        if self.central_core_channel is not None:
            out["Central Core CH"] = self.central_core_channel
        out.update(self.extra.get("jhu", {}))
        if present:  # the input's key order, so a diff against the input shows only real changes
            out = {k: out[k] for k in present if k in out} | {k: v for k, v in out.items() if k not in present}
        return out

    # ------------------------------------------------------------------ own format
    def to_dict(self) -> dict:
        """needleshape's own JSON structure (versioned, explicit units, AAs from the tip).

        ``calibration_error`` is written only when the needle has one (a file without it stays as it was).
        """
        out = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "serial": self.serial,
            "length_mm": self.length_mm,
            "diameter_mm": self.diameter_mm,
            "youngs_modulus_n_per_mm2": self.youngs_modulus,
            "poisson_ratio": self.poisson_ratio,
            "n_channels": self.n_channels,
            "central_core_channel": self.central_core_channel,
            "calibrated": self.calibrated,
            "active_areas": [
                {
                    "distance_from_tip_mm": float(self.aa_from_tip_mm[i]),
                    "calibration_1_per_m_per_nm": self.calibration[i].tolist(),
                    **({"weight": float(self.weights[i])} if self.weights is not None else {}),
                }
                for i in range(self.n_aa)
            ],
            "reference_wavelengths_nm": None if self.reference_wavelengths_nm is None else self.reference_wavelengths_nm.tolist(),
            "assumptions": list(self.assumptions),
            "jhu_extra": self.extra,
        }
        if self.calibration_error is not None:
            out["calibration_error"] = self.calibration_error.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> Needle:
        """Build a needle from needleshape's own JSON structure."""
        if not isinstance(d, dict):
            raise NeedleFileError(f"{source}: expected a JSON object at the top level")
        if d.get("format") != FORMAT_NAME:
            raise NeedleFileError(f"{source}: not a needleshape needle file (format {shorten(d.get('format'), 60)})")
        if d.get("version") != FORMAT_VERSION or isinstance(d.get("version"), bool):
            raise NeedleFileError(f"{source}: needle file version {shorten(d.get('version'), 60)} is not supported (expected {FORMAT_VERSION})")
        for key in ("serial", "length_mm", "n_channels", "active_areas"):
            if key not in d:
                raise NeedleFileError(f"{source}: missing key {key!r}")
        aas = d["active_areas"]
        if not isinstance(aas, list) or not aas:
            raise NeedleFileError(f"{source}: 'active_areas' must be a non-empty list")
        if len(aas) > MAX_AAS:
            raise NeedleFileError(f"{source}: 'active_areas' has {len(aas)} entries, more than the {MAX_AAS} accepted")
        for i, a in enumerate(aas):
            where = f"'active_areas' > [{i}]"
            if not isinstance(a, dict):
                raise NeedleFileError(f"{source}: {where} must be an object, got {shorten(a, 60)}")
            for key in ("distance_from_tip_mm", "calibration_1_per_m_per_nm"):
                if key not in a:
                    raise NeedleFileError(f"{source}: {where} has no {key!r}")
        has_w = ["weight" in a for a in aas]
        if any(has_w) and not all(has_w):
            raise NeedleFileError(f"{source}: either every active area has a 'weight' or none has")
        serial = d["serial"]
        if not isinstance(serial, (str, int, float)) or isinstance(serial, bool):
            raise NeedleFileError(f"{source}: 'serial' must be a string, got {shorten(serial, 60)}")
        calibrated = d.get("calibrated", True)
        if not isinstance(calibrated, bool):
            raise NeedleFileError(f"{source}: 'calibrated' must be true or false, got {shorten(calibrated, 60)}")
        assumptions = d.get("assumptions", [])
        if not isinstance(assumptions, list) or not all(isinstance(a, str) for a in assumptions):
            raise NeedleFileError(f"{source}: 'assumptions' must be a list of strings")
        extra = _check_extra(d.get("jhu_extra") or {}, source)
        central = d.get("central_core_channel")
        calerr = d.get("calibration_error")
        return cls(
            serial=str(serial),
            length_mm=_number(d["length_mm"], "'length_mm'", source, positive=True),
            n_channels=_count(d["n_channels"], "'n_channels'", source, MAX_CHANNELS),
            aa_from_tip_mm=[_number(a["distance_from_tip_mm"], f"'active_areas' > [{i}] > 'distance_from_tip_mm'", source)
                            for i, a in enumerate(aas)],
            calibration=_array([a["calibration_1_per_m_per_nm"] for a in aas], None,
                               "'active_areas' > 'calibration_1_per_m_per_nm'", source),
            diameter_mm=_optional(d, "diameter_mm", source),
            youngs_modulus=_optional(d, "youngs_modulus_n_per_mm2", source),
            poisson_ratio=_optional(d, "poisson_ratio", source),
            weights=[_number(a["weight"], f"'active_areas' > [{i}] > 'weight'", source) for i, a in enumerate(aas)]
            if all(has_w) else None,
            reference_wavelengths_nm=d.get("reference_wavelengths_nm"),
            central_core_channel=None if central is None else _count(central, "'central_core_channel'", source, MAX_CHANNELS),
            calibrated=calibrated,
            assumptions=tuple(assumptions),
            extra=dict(extra),
            source=source,
            calibration_error=None if calerr is None else CalibrationError.from_dict(calerr, source),
        )

    # ------------------------------------------------------------------ files
    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Needle:
        """Load a needle file of either format (detected from its content).

        Raises
        ------
        NeedleFileError
            Missing file, invalid JSON, missing keys, wrongly shaped matrices, ...
        """
        d = read_json(path, "needle file", error=NeedleFileError)
        source = display_path(path)
        if d.get("format") == FORMAT_NAME:
            return cls.from_dict(d, source=source)
        return cls.from_jhu_dict(d, source=source)

    def save(self, path: str | os.PathLike, format: str = "needleshape", *, inputs: tuple = ()) -> Path:
        """Write the needle as JSON, atomically; ``format`` is ``"needleshape"`` or ``"jhu"``.

        ``inputs`` are paths that must not be overwritten (the needle's own source is one). The lab's
        format has no key for ``calibration_error``: a ``"jhu"`` file leaves it out.
        """
        if format not in ("needleshape", "jhu"):
            raise NeedleFileError(f"{path}: unknown needle file format {format!r} (needleshape or jhu)")
        out = check_output_path(path, (self.source if self.source and not self.source.startswith("<") else None, *inputs))
        payload = self.to_dict() if format == "needleshape" else self.to_jhu_dict()
        return atomic_write_text(out, json.dumps(payload, indent=2) + "\n")

    def with_calibration(self, calibration: np.ndarray, weights: np.ndarray | None = None,
                         calibration_error: CalibrationError | None = None) -> Needle:
        """A copy with new calibration matrices (and optionally weights) and their calibration error.

        The old ``calibration_error`` is dropped: it described the old matrices, not these.
        """
        return replace(self, calibration=np.asarray(calibration, float), calibrated=True,
                       weights=self.weights if weights is None else np.asarray(weights, float),
                       calibration_error=calibration_error)


def lab_to_fit_weights(lab_weights: np.ndarray) -> np.ndarray:
    """The lab's per-AA weights w_j as needleshape's weights of the squared residuals: (w_j / sum w)^2.

    Parameters
    ----------
    lab_weights : ndarray, shape (n_aa,)
        The ``weights`` of a lab-format file (>= 0, not all 0).

    Returns
    -------
    ndarray, shape (n_aa,)
    """
    w = np.asarray(lab_weights, dtype=float)
    return (w / w.sum()) ** 2


def fit_to_lab_weights(weights: np.ndarray) -> np.ndarray:
    """Inverse of :func:`lab_to_fit_weights` up to the scale, which no fit sees: sqrt(w) / sum sqrt(w)."""
    r = np.sqrt(np.asarray(weights, dtype=float))
    return r / r.sum()


def example_needle_path() -> Path:
    """Path of the bundled example needle (the paper's 3-fibre, 3-AA needle)."""
    return Path(str(resources.files("needleshape") / "data" / "example_needle.json"))


def example_needle() -> Needle:
    """The paper's needle: AAs 70, 26 and 11 mm from the tip, calibration pinv(C_i) of Section III-A."""
    return Needle.from_file(example_needle_path())


def paper_calibration_matrices() -> np.ndarray:
    """The paper's C_1..C_3 (bottom, middle, tip; shape (3, 3, 2): shift nm per curvature 1/m)."""
    c = np.array([
        [[-0.2686, 0.039, 0.2295], [-0.1234, 0.239, -0.1156]],
        [[-0.24, 0.0498, 0.1901], [-0.0779, 0.2478, -0.1699]],
        [[-0.1355, 0.0227, 0.1128], [-0.0559, 0.143, -0.0871]],
    ])
    return np.transpose(c, (0, 2, 1))
