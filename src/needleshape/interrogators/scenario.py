"""A scripted insertion as the peak source of a simulated interrogator.

The needle follows the elastic-rod model (:mod:`needleshape.rod`, eq. 2 intrinsic curvature) with
a free tip (omega(L) = 0, no moment at the tip), at a depth that follows piecewise-linear key frames
(a ramp, pauses), or is set while running. Its curvature at each AA goes through the exact inverse
of the calibration (:func:`needleshape.fbg.wavelengths_for_curvatures`), a temperature drift common
to every grating, white interrogator noise and randomly lost peaks (a lost peak is *omitted*, as
the instruments do). Disconnects are scheduled as ``(time_s, down_s)``.

Scenario file (JSON), every key optional::

    {"keyframes": [[0, 40], [2, 90], [3, 90], [5, 120]],   # [time_s, depth_mm], held after the last
     "kappa_c_per_mm": 0.002, "theta0_deg": 0,
     "temperature_drift_nm_per_s": 0.002, "noise_nm": 0.0005,
     "lost_peak_probability": 0.001, "disconnects": [[4.0, 0.5]], "seed": 0}
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .. import fbg, rod
from .._io import display_path, read_json, shorten
from ..errors import InputFileError

_KEYS = {
    "keyframes", "kappa_c_per_mm", "theta0_deg", "temperature_drift_nm_per_s", "noise_nm",
    "lost_peak_probability", "disconnects", "seed",
}


#: Deepest key frame accepted (mm); :class:`ScenarioSource` also holds it within the needle.
MAX_DEPTH_MM = 1000.0
#: Most key frames or disconnects a scenario may list.
MAX_EVENTS = 10_000


def _bad(message: str) -> InputFileError:
    return InputFileError(f"scenario: {message}")


def _number(value, what: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise _bad(f"{what} must be a number, got {shorten(value, 40)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise _bad(f"{what} must be a finite number, got {shorten(value, 40)}")
    return x


def _pairs(value, what: str, form: str) -> tuple[tuple[float, float], ...]:
    """A list of two-number lists, e.g. key frames [[time_s, depth_mm], ...], as float pairs."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__"):
        raise _bad(f"{what} must be a list of {form} pairs, got {shorten(value, 40)}")
    if len(value) > MAX_EVENTS:
        raise _bad(f"{what}: {len(value)} entries, more than the {MAX_EVENTS} accepted")
    out = []
    for i, item in enumerate(value):
        if isinstance(item, (str, bytes, dict)) or not hasattr(item, "__len__") or len(item) != 2:
            raise _bad(f"{what} > [{i}] must be a {form} pair, got {shorten(item, 40)}")
        out.append((_number(item[0], f"{what} > [{i}] > [0]"), _number(item[1], f"{what} > [{i}] > [1]")))
    return tuple(out)


@dataclass(frozen=True)
class Scenario:
    """What happens during a simulated insertion.

    Attributes
    ----------
    keyframes : tuple of (time_s, depth_mm)
        Depth against time, linear in between, held before the first and after the last.
    kappa_c_per_mm : float
        Intrinsic curvature of eq. (2), 1/mm.
    theta0_deg : float
        Initial rotation at the insertion point, degrees.
    temperature_drift_nm_per_s : float
        Common wavelength drift of every grating, nm/s.
    noise_nm : float
        Standard deviation of white noise on each peak, nm.
    lost_peak_probability : float
        Chance that a given peak is missing from a sample.
    disconnects : tuple of (time_s, down_s)
        When the instrument drops its connections, and for how long it refuses new ones.
    seed : int
        Seed of the noise and lost-peak generator.
    """

    keyframes: tuple[tuple[float, float], ...] = ((0.0, 90.0),)
    kappa_c_per_mm: float = 0.002
    theta0_deg: float = 0.0
    temperature_drift_nm_per_s: float = 0.0
    noise_nm: float = 0.0
    lost_peak_probability: float = 0.0
    disconnects: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    seed: int = 0

    def __post_init__(self) -> None:
        kf = _pairs(self.keyframes, "keyframes", "[time_s, depth_mm]")
        if not kf:
            raise _bad("a scenario needs at least one key frame")
        times = [t for t, _ in kf]
        if any(b < a for a, b in zip(times, times[1:])):
            raise _bad("keyframes: key frame times must not decrease")
        for i, (_, d) in enumerate(kf):
            if not 0 < d <= MAX_DEPTH_MM:
                raise _bad(f"keyframes > [{i}]: depth must be in (0, {MAX_DEPTH_MM:g}] mm, got {d:g}")
        for name, low, high in (("kappa_c_per_mm", -1.0, 1.0), ("theta0_deg", -360.0, 360.0),
                                ("temperature_drift_nm_per_s", -100.0, 100.0), ("noise_nm", 0.0, 100.0),
                                ("lost_peak_probability", 0.0, 1.0)):
            v = _number(getattr(self, name), name)
            if not low <= v <= high or (name == "lost_peak_probability" and v == 1.0):
                interval = "[0, 1)" if name == "lost_peak_probability" else f"[{low:g}, {high:g}]"
                raise _bad(f"{name} must be in {interval}, got {v:g}")
            object.__setattr__(self, name, v)
        dis = _pairs(self.disconnects, "disconnects", "[time_s, down_s]")
        for i, (_, down) in enumerate(dis):
            if down < 0:
                raise _bad(f"disconnects > [{i}]: down_s must be >= 0, got {down:g}")
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64:
            raise _bad(f"seed must be an integer from 0 to 2^64 - 1, got {shorten(seed, 40)}")
        object.__setattr__(self, "keyframes", kf)
        object.__setattr__(self, "disconnects", dis)

    @classmethod
    def steady(cls, depth_mm: float, **kwargs) -> Scenario:
        """A needle held at one depth."""
        return cls(keyframes=((0.0, float(depth_mm)),), **kwargs)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Scenario:
        """Read a scenario JSON file (see the module docstring).

        Raises
        ------
        InputFileError
            If the file cannot be read, is not JSON, has unknown keys or invalid values.
        """
        d = read_json(path, "scenario file")
        path = display_path(path)
        unknown = set(d) - _KEYS
        if unknown:
            raise InputFileError(f"{path}: unknown scenario keys {shorten(sorted(unknown), 80)} (known: {', '.join(sorted(_KEYS))})")
        try:
            return cls(**d)
        except InputFileError as exc:
            raise InputFileError(f"{path}: {str(exc).removeprefix('scenario: ')}") from None

    def depth_mm(self, t_s: float) -> float:
        """Scripted depth at ``t_s`` seconds from the start, mm."""
        t = np.array([k[0] for k in self.keyframes])
        d = np.array([k[1] for k in self.keyframes])
        return float(np.interp(t_s, t, d))


def default_reference_wavelengths(needle) -> np.ndarray:
    """Unstrained wavelengths (n_channels, n_aa) in nm: the needle's own, else gratings 8 nm
    apart on each fibre in the C band (wide enough that strain and drift never cross gratings)."""
    if needle.reference_wavelengths_nm is not None:
        return np.asarray(needle.reference_wavelengths_nm, dtype=float)
    return 1530.0 + 8.0 * np.arange(needle.n_aa)[None, :] + 0.25 * np.arange(needle.n_channels)[:, None]


class ScenarioSource:
    """Peaks of a needle in a :class:`Scenario`; a :class:`~.simulator.PeakSource`.

    The strained wavelengths depend on depth only, so they are solved once per 0.5 mm of depth
    (cached) and interpolated per sample: producing a sample costs microseconds.

    Parameters
    ----------
    needle : Needle
    scenario : Scenario
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths; default :func:`default_reference_wavelengths`.
    """

    DEPTH_STEP_MM = 0.5

    def __init__(self, needle, scenario: Scenario | None = None, reference_nm: np.ndarray | None = None):
        self.needle = needle
        self.scenario = scenario or Scenario()
        self.n_channels = needle.n_channels
        self.reference_nm = default_reference_wavelengths(needle) if reference_nm is None else np.asarray(reference_nm, float)
        self.disconnects = self.scenario.disconnects
        self._rng = np.random.default_rng(self.scenario.seed)
        self._table: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._override: float | None = None
        depths = [d for _, d in self.scenario.keyframes]
        if max(depths) > needle.length_mm:  # deeper than the needle; also bounds the table below
            raise InputFileError(f"scenario: key frame depth {max(depths):g} mm is deeper than the needle "
                                 f"{shorten(needle.serial, 40)} is long ({needle.length_mm:g} mm)")
        for k in range(self._key(min(depths)), self._key(max(depths)) + 2):
            self._entry(k)

    # -- the rod at a depth ---------------------------------------------------------------------------
    def _key(self, depth_mm: float) -> int:
        return int(math.floor(depth_mm / self.DEPTH_STEP_MM))

    def solve(self, depth_mm: float) -> tuple[np.ndarray, rod.RodSolution]:
        """omega_init (1/mm) giving a free tip, and the rod, at ``depth_mm``."""
        kc = self.scenario.kappa_c_per_mm
        stiffness = self.needle.stiffness
        theta0 = math.radians(self.scenario.theta0_deg)

        def tip_moment(w):
            return rod.integrate(w, kc, depth_mm, stiffness, theta0_rad=theta0).curvature[-1] * 1e3

        w = least_squares(tip_moment, np.array([kc, 0.0, 0.0]), xtol=1e-12, ftol=1e-12).x
        return w, rod.integrate(w, kc, depth_mm, stiffness, theta0_rad=theta0)

    def aa_curvatures(self, depth_mm: float) -> np.ndarray:
        """True (omega_1, omega_2) at each AA, shape (n_aa, 2), 1/mm; 0 for an AA outside the tissue."""
        _, sol = self.solve(depth_mm)
        s = self.needle.aa_s_mm(depth_mm)
        inside = self.needle.inserted(depth_mm)
        out = np.zeros((self.needle.n_aa, 2))
        for j in range(2):
            out[:, j] = np.where(inside, np.interp(s, sol.s_mm, sol.curvature[:, j]), 0.0)
        return out

    def _entry(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._table:
            depth = max(k * self.DEPTH_STEP_MM, self.DEPTH_STEP_MM)
            curv = self.aa_curvatures(depth)
            wl = fbg.wavelengths_for_curvatures(self.needle, curv, self.reference_nm)
            self._table[k] = (curv, wl)
        return self._table[k]

    def _interp(self, depth_mm: float, which: int) -> np.ndarray:
        x = depth_mm / self.DEPTH_STEP_MM
        k = int(math.floor(x))
        f = x - k
        return (1.0 - f) * self._entry(k)[which] + f * self._entry(k + 1)[which]

    # -- PeakSource -------------------------------------------------------------------------------------
    def depth_mm(self, t_s: float) -> float:
        return self._override if self._override is not None else self.scenario.depth_mm(t_s)

    def set_depth(self, depth_mm: float, t_s: float = 0.0) -> None:
        """Hold the needle at ``depth_mm`` from now on (ends the scripted key frames)."""
        if not depth_mm > 0:
            raise ValueError(f"depth must be positive, got {depth_mm}")
        self._override = float(depth_mm)

    def clean_wavelengths(self, t_s: float) -> np.ndarray:
        """Noise-free wavelengths at ``t_s`` (drift included), shape (n_channels, n_aa), nm."""
        return self._interp(self.depth_mm(t_s), 1) + self.scenario.temperature_drift_nm_per_s * t_s

    def peaks(self, t_s: float) -> list[np.ndarray]:
        wl = self.clean_wavelengths(t_s)
        if self.scenario.noise_nm > 0:
            wl = wl + self._rng.normal(0.0, self.scenario.noise_nm, wl.shape)
        if self.scenario.lost_peak_probability > 0:
            keep = self._rng.random(wl.shape) >= self.scenario.lost_peak_probability
            return [row[k] for row, k in zip(wl, keep)]
        return list(wl)
