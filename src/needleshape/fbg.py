"""FBG signal processing: recordings, averaging, shifts, temperature compensation, curvatures.

A sample is an array of peak wavelengths of shape (n_channels, n_aa) in nm, channel-major on the
wire and in files (CH1 AA1..AAn, CH2 ...). Interrogators report a lost peak as 0 nm; needleshape
turns lost peaks into NaN so that they can never be mistaken for a huge shift.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from ._io import atomic_write_text, display_path, read_bytes, shorten
from .errors import RecordingError

#: Wavelengths outside this window (nm) are not FBG peaks of any interrogator band we know.
PLAUSIBLE_NM = (500.0, 2000.0)

#: Largest recording read as text (bytes): an hour at 1 kHz of a 4 x 4 needle is about 1 GB (longer
#: sessions are recorded as HDF5).
MAX_RECORDING_BYTES = 2 * 2**30

_LOG_LINE = re.compile(r"^\s*(\d{1,2})[-:](\d{2})[-:](\d{2}(?:\.\d+)?)\s*:\s*(.*)$")


@dataclass(frozen=True, eq=False)
class Recording:
    """FBG peak wavelengths over time.

    Attributes
    ----------
    wavelengths_nm : ndarray, shape (n_samples, n_channels, n_aa)
        Peak wavelengths (nm); NaN where a peak was lost.
    time_s : ndarray, shape (n_samples,), or None
        Time stamps (s); for the lab's log, seconds since midnight of the interrogator clock.
    depth_mm : ndarray, shape (n_samples,), or None
        Insertion depth per sample, if recorded.
    source : str
        Where it came from (a path).
    """

    wavelengths_nm: np.ndarray
    time_s: np.ndarray | None = None
    depth_mm: np.ndarray | None = None
    source: str = "<memory>"

    @property
    def n_samples(self) -> int:
        return int(self.wavelengths_nm.shape[0])

    def mean(self) -> np.ndarray:
        """Average of all samples, shape (n_channels, n_aa); see :func:`average`."""
        return average(self.wavelengths_nm, source=self.source)


def lost_peaks(wavelengths_nm: np.ndarray) -> np.ndarray:
    """Mask of lost peaks: 0 nm (as interrogators report them), NaN, inf or implausible values."""
    w = np.asarray(wavelengths_nm, dtype=float)
    with np.errstate(invalid="ignore"):
        return ~np.isfinite(w) | (w < PLAUSIBLE_NM[0]) | (w > PLAUSIBLE_NM[1])


def _clean(wavelengths: np.ndarray) -> np.ndarray:
    w = np.array(wavelengths, dtype=float)
    w[lost_peaks(w)] = np.nan
    return w


def average(wavelengths_nm: np.ndarray, source: str = "<data>") -> np.ndarray:
    """Average a block of samples, ignoring lost peaks.

    Parameters
    ----------
    wavelengths_nm : ndarray, shape (n_samples, n_channels, n_aa)

    Returns
    -------
    ndarray, shape (n_channels, n_aa)
        Mean wavelength (nm); NaN for a grating lost in every sample.
    """
    w = _clean(wavelengths_nm)
    if w.ndim != 3 or w.shape[0] == 0:
        raise RecordingError(f"{source}: expected samples of shape (n_samples, n_channels, n_aa), got {w.shape}")
    valid = np.isfinite(w)
    count = valid.sum(axis=0)
    total = np.where(valid, w, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def temperature_mode(n_channels: int, central_core_channel: int | None) -> str:
    """How temperature is removed: ``"central-core"``, ``"common-mode"`` or ``"none"``.

    With two channels the common mode would take one of the two bending directions with it, so no
    compensation is applied (the lab's 2-channel needles are calibrated that way too).
    """
    if central_core_channel is not None:
        return "central-core"
    return "common-mode" if n_channels >= 3 else "none"


def compensate_temperature(shifts_nm: np.ndarray, central_core_channel: int | None = None) -> np.ndarray:
    """Remove the temperature (common) part of wavelength shifts.

    Parameters
    ----------
    shifts_nm : ndarray, shape (..., n_channels, n_aa)
        Wavelength shifts against the reference (nm).
    central_core_channel : int, optional
        1-based central core of a multicore fibre; its shift is subtracted from the others and it is
        dropped from the output.

    Returns
    -------
    ndarray, shape (..., n_cal, n_aa)
        ``n_cal = n_channels - 1`` with a central core, else ``n_channels``.
    """
    d = np.asarray(shifts_nm, dtype=float)
    n_channels = d.shape[-2]
    mode = temperature_mode(n_channels, central_core_channel)
    if mode == "central-core":
        k = central_core_channel - 1
        others = [c for c in range(n_channels) if c != k]
        return d[..., others, :] - d[..., k : k + 1, :]
    if mode == "common-mode":
        return d - d.mean(axis=-2, keepdims=True)
    return d.copy()


def compensation_matrix(n_channels: int, central_core_channel: int | None = None) -> np.ndarray:
    """:func:`compensate_temperature` of one AA as a matrix P, shape (n_cal, n_channels).

    The compensated shifts of an AA are ``P @ shifts``; calibration matrices act on them.
    """
    return compensate_temperature(np.eye(n_channels)[:, :, None], central_core_channel)[:, :, 0].T


def _check_sample(needle, arr: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(arr, dtype=float)
    if a.size != needle.n_channels * needle.n_aa:
        raise RecordingError(
            f"{what}: {a.size} wavelengths, expected {needle.n_channels * needle.n_aa} "
            f"({needle.n_channels} channels x {needle.n_aa} AAs)")
    return a.reshape(needle.n_channels, needle.n_aa)


class CurvatureDecoder:
    """Wavelengths -> curvatures for one needle and reference, as one precomputed linear map.

    Temperature compensation and the per-AA calibration matrices are folded into one block matrix
    K of shape (2 n_aa, n_channels n_aa), so that a sample costs one small matrix product (the
    live pipeline's hot path); :func:`curvatures` uses the same map.

    Parameters
    ----------
    needle : Needle
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths; defaults to the needle's reference wavelengths.
    reference_source : str
        Where the reference came from (a path), for error messages.
    """

    def __init__(self, needle, reference_nm: np.ndarray | None = None, reference_source: str = "reference") -> None:
        if not needle.calibrated:
            raise RecordingError(f"{needle.source}: the needle has no calibration matrices; calibrate it first")
        if reference_nm is None:
            if needle.reference_wavelengths_nm is None:
                raise RecordingError(f"{needle.source}: no reference wavelengths (give a reference recording)")
            reference_nm = needle.reference_wavelengths_nm
            reference_source = needle.source
        ref = _check_sample(needle, reference_nm, reference_source)
        if np.any(lost_peaks(ref)):
            bad = [f"CH{c + 1}_AA{a + 1}" for c, a in zip(*np.nonzero(lost_peaks(ref)))]
            raise RecordingError(f"{reference_source}: lost peaks (0 nm / NaN) in the reference at {', '.join(bad)}")
        self.needle = needle
        self.reference_nm = ref
        n_c, n_a = needle.n_channels, needle.n_aa
        p = compensation_matrix(n_c, needle.central_core_channel)
        k = np.zeros((n_a, 2, n_c, n_a))
        for a in range(n_a):
            k[a, :, :, a] = needle.calibration[a] @ p * 1e-3  # 1/m -> 1/mm
        self.matrix = k.reshape(2 * n_a, n_c * n_a)
        self._ref_flat = ref.reshape(-1)
        self._lo, self._hi = PLAUSIBLE_NM

    def __call__(self, wavelengths_nm: np.ndarray) -> np.ndarray:
        """Curvatures (n_aa, 2) in 1/mm of one sample (n_channels, n_aa); NaN rows for lost peaks."""
        w = np.asarray(wavelengths_nm, dtype=float).reshape(-1)
        if w.size != self._ref_flat.size:
            needle = self.needle
            raise RecordingError(
                f"sample: {w.size} wavelengths, expected {self._ref_flat.size} "
                f"({needle.n_channels} channels x {needle.n_aa} AAs)")
        return _decode(w, self._ref_flat, self.matrix, self.needle.n_aa, self._lo, self._hi)


@njit(cache=True)
def _decode(w, ref, matrix, n_aa, lo, hi):
    # one compiled pass: this runs on every sample of a live stream (a few numpy calls cost 5 us)
    n = w.size
    n_channels = n // n_aa
    d = np.empty(n)
    lost = np.zeros(n_aa, dtype=np.bool_)
    for i in range(n):
        v = w[i]
        if v >= lo and v <= hi:  # False for NaN too
            d[i] = v - ref[i]
        else:
            d[i] = 0.0
            lost[i % n_aa] = True  # channel-major: index c * n_aa + a
    out = np.empty((n_aa, 2))
    for a in range(n_aa):
        for comp in range(2):
            row = 2 * a + comp
            if lost[a]:
                out[a, comp] = np.nan
                continue
            acc = 0.0
            for c in range(n_channels):
                j = c * n_aa + a  # the block matrix is zero outside AA a's own gratings
                acc += matrix[row, j] * d[j]
            out[a, comp] = acc
    return out


def curvatures(needle, wavelengths_nm: np.ndarray, reference_nm: np.ndarray | None = None) -> np.ndarray:
    """Curvature (omega_1, omega_2) at each AA from one (averaged) sample.

    Parameters
    ----------
    needle : Needle
    wavelengths_nm : ndarray, shape (n_channels, n_aa)
        Peak wavelengths (nm); 0 or NaN marks a lost peak.
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths; defaults to the needle's reference wavelengths.

    Returns
    -------
    ndarray, shape (n_aa, 2)
        Curvature in **1/mm**; a row is NaN where any peak of that AA is lost.
    """
    return CurvatureDecoder(needle, reference_nm)(wavelengths_nm)


def wavelengths_for_curvatures(needle, curvature_per_mm: np.ndarray, reference_nm: np.ndarray,
                               temperature_shift_nm: float | np.ndarray = 0.0) -> np.ndarray:
    """Wavelengths that the calibration decodes to the given curvatures (the exact inverse).

    The shift per AA is the minimum-norm solution of C P d = kappa (P the temperature compensation),
    plus a common shift for temperature, which compensation removes.

    Parameters
    ----------
    curvature_per_mm : ndarray, shape (n_aa, 2)
    reference_nm : ndarray, shape (n_channels, n_aa)
    temperature_shift_nm : float or ndarray (n_aa,)

    Returns
    -------
    ndarray, shape (n_channels, n_aa)
    """
    kappa = np.asarray(curvature_per_mm, dtype=float).reshape(needle.n_aa, 2) * 1e3
    ref = _check_sample(needle, reference_nm, "reference")
    n = needle.n_channels
    p = compensation_matrix(n, needle.central_core_channel)
    temp = np.broadcast_to(np.asarray(temperature_shift_nm, dtype=float), (needle.n_aa,))
    out = np.empty((n, needle.n_aa))
    for a in range(needle.n_aa):
        m = needle.calibration[a] @ p
        out[:, a] = ref[:, a] + np.linalg.pinv(m) @ kappa[a] + temp[a]
    return out


# ---------------------------------------------------------------------- readers
def read_recording(path: str | os.PathLike, n_channels: int, n_aa: int) -> Recording:
    """Read an interrogator text log or a CSV recording (detected from the content).

    Parameters
    ----------
    path : path
    n_channels, n_aa : int
        Expected layout; a sample with another number of values is an error.

    Raises
    ------
    RecordingError
        Missing or unreadable file, wrong number of values, no samples, garbage.
    """
    source = display_path(path)
    raw = read_bytes(path, "recording", max_bytes=MAX_RECORDING_BYTES, error=RecordingError)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{source}: not a text recording (binary data at byte {exc.start})") from None
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    if not first:
        raise RecordingError(f"{source}: recording is empty")
    if _LOG_LINE.match(first):
        return _parse_log(text, n_channels, n_aa, source)
    if "CH1_AA1" in first.replace(" ", "").upper():
        return _parse_csv(text, n_channels, n_aa, source)
    raise RecordingError(f"{source}: neither an interrogator log (HH-MM-SS.ffffff: w1, ...) nor a CSV with CH{{c}}_AA{{a}} columns")


def _parse_log(text: str, n_channels: int, n_aa: int, source: str) -> Recording:
    n = n_channels * n_aa
    rows, times = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        m = _LOG_LINE.match(line)
        if not m:
            raise RecordingError(f"{source}:{lineno}: not a log line 'HH-MM-SS.ffffff: w1, ..., wN'")
        hh, mm, ss, rest = m.groups()
        if not (int(hh) < 24 and int(mm) < 60 and float(ss) < 61):  # 60.x: a leap second
            raise RecordingError(f"{source}:{lineno}: {hh}-{mm}-{ss} is not a time of day")
        fields = [f for f in re.split(r"[,\s]+", rest.strip()) if f]
        if len(fields) != n:
            raise RecordingError(f"{source}:{lineno}: {len(fields)} wavelengths, expected {n} ({n_channels} channels x {n_aa} AAs)")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise RecordingError(f"{source}:{lineno}: a wavelength is not a number") from None
        times.append(int(hh) * 3600 + int(mm) * 60 + float(ss))
    w = np.array(rows).reshape(len(rows), n_channels, n_aa)
    return Recording(_clean(w), np.array(times), None, source)


def _parse_csv(text: str, n_channels: int, n_aa: int, source: str) -> Recording:
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        return _read_csv(reader, n_channels, n_aa, source)
    except csv.Error as exc:  # a bare CR inside a field, a field over the csv module's 131,072 characters
        raise RecordingError(f"{source}:{reader.line_num}: not a CSV row ({exc})") from None


def _read_csv(reader, n_channels: int, n_aa: int, source: str) -> Recording:
    header = [h.strip() for h in next(reader, [])]
    index = {h.upper(): i for i, h in enumerate(header)}
    if len(index) != len(header):
        twice = sorted({h for h in header if sum(g.upper() == h.upper() for g in header) > 1})
        raise RecordingError(f"{source}:1: column(s) {', '.join(shorten(h, 40) for h in twice)} appear more than once")
    cols = []
    for c in range(1, n_channels + 1):
        for a in range(1, n_aa + 1):
            key = f"CH{c}_AA{a}"
            if key not in index:
                raise RecordingError(f"{source}: no column {key} (expected CH1_AA1 .. CH{n_channels}_AA{n_aa})")
            cols.append(index[key])
    extra_gratings = [h for h in header if re.fullmatch(r"CH\d+_AA\d+", h.upper()) and index[h.upper()] not in cols]
    if extra_gratings:
        raise RecordingError(f"{source}: columns {extra_gratings} do not belong to a {n_channels} x {n_aa} needle")
    t_col, d_col = index.get("TIME_S"), index.get("DEPTH_MM")
    rows, times, depths = [], [], []
    while True:
        lineno = reader.line_num + 1  # where the row starts (a quoted field may span lines)
        rec = next(reader, None)
        if rec is None:
            break
        if not rec or all(not f.strip() for f in rec):
            continue
        if len(rec) != len(header):
            raise RecordingError(f"{source}:{lineno}: {len(rec)} values, the header has {len(header)}")
        try:
            rows.append([float(rec[i]) for i in cols])
            if t_col is not None:
                times.append(float(rec[t_col]))
            if d_col is not None:
                depths.append(float(rec[d_col]))
        except ValueError:
            raise RecordingError(f"{source}:{lineno}: a value is not a number") from None
    if not rows:
        raise RecordingError(f"{source}: no samples after the header")
    if depths and not np.all(np.isfinite(depths)):
        raise RecordingError(f"{source}: depth_mm has NaN/inf values")
    w = np.array(rows).reshape(len(rows), n_channels, n_aa)
    return Recording(_clean(w), np.array(times) if t_col is not None else None,
                     np.array(depths) if d_col is not None else None, source)


# ---------------------------------------------------------------------- writers
def write_interrogator_log(path: str | os.PathLike, wavelengths_nm: np.ndarray,
                           time_s: np.ndarray | None = None, rate_hz: float = 1000.0) -> Path:
    """Write samples as the lab's interrogator text log (lost peaks as 0 nm).

    Parameters
    ----------
    wavelengths_nm : ndarray, shape (n_samples, n_channels, n_aa)
    time_s : ndarray, shape (n_samples,), optional
        Seconds since midnight; defaults to ``rate_hz`` samples per second from 12:00:00.
    """
    w = np.asarray(wavelengths_nm, dtype=float)
    if w.ndim != 3:
        raise RecordingError(f"{path}: expected samples of shape (n_samples, n_channels, n_aa), got {w.shape}")
    t = 12 * 3600 + np.arange(w.shape[0]) / rate_hz if time_s is None else np.asarray(time_s, float)
    lines = []
    for ti, sample in zip(t, w.reshape(w.shape[0], -1)):
        hh, rem = divmod(ti, 3600.0)
        mm, ss = divmod(rem, 60.0)
        vals = ", ".join("0" if not math.isfinite(v) else f"{v:.10f}" for v in sample)
        lines.append(f"{int(hh) % 24:02d}-{int(mm):02d}-{ss:09.6f}: {vals}")
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_csv(path: str | os.PathLike, recording: Recording) -> Path:
    """Write a recording as CSV with ``time_s``/``depth_mm`` (when present) and ``CH{c}_AA{a}`` columns."""
    w = np.asarray(recording.wavelengths_nm, dtype=float)
    n_s, n_c, n_a = w.shape
    header = []
    cols = []
    if recording.time_s is not None:
        header.append("time_s")
        cols.append(np.asarray(recording.time_s, float)[:, None])
    if recording.depth_mm is not None:
        header.append("depth_mm")
        cols.append(np.asarray(recording.depth_mm, float)[:, None])
    header += [f"CH{c}_AA{a}" for c in range(1, n_c + 1) for a in range(1, n_a + 1)]
    cols.append(np.nan_to_num(w.reshape(n_s, -1), nan=0.0))
    table = np.hstack(cols)
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for row in table:
        buf.write(",".join(f"{v:.10g}" for v in row) + "\n")
    return atomic_write_text(path, buf.getvalue())
