"""Comparing needle shapes with ground truth: tip error, RMSE (eq. 10), max error, tables.

Ground truth arrives as points in the insertion frame (``docs/conventions.md``): in-plane ``(z, y)``
pairs from camera images, or ``(x, y, z)`` from stereo or CT, at any spacing. A shape (model,
interpolation, ...) is a polyline ``r(s)``, s = 0 at the insertion point. Each truth point is matched
to the shape

``"z"``
    at the same z (the paper's eq. 10 compares y at the image's z samples; the shape is extended
    along its end tangents where the truth reaches slightly further);
``"arclength"``
    at the same arclength, the truth's measured along a cubic spline through its points from the
    first one (which must be the insertion point); noise in the truth lengthens it a little;
``"closest"``
    at the closest point of the shape polyline.

Errors are distances in the truth's space: the yz plane for in-plane truth, 3D otherwise. Rigid
registration (Kabsch, iterated with the matching) is **off by default**: it hides errors such as a
wrong initial angle; when used, the result says so and gives the transform.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from ._io import atomic_write_text
from .errors import InputFileError

__all__ = [
    "MATCHES", "Truth", "read_truth", "write_truth", "read_shape", "write_shape", "Registration",
    "ShapeErrors", "compare", "Stat", "Summary", "summarize", "summary_markdown", "summary_csv",
    "errors_csv",
]

MATCHES = ("z", "arclength", "closest")


# ------------------------------------------------------------------------------------------- data
@dataclass(frozen=True, eq=False)
class Truth:
    """Ground-truth points.

    Attributes
    ----------
    points_mm : ndarray, shape (M, 2) or (M, 3)
        ``(z, y)`` for in-plane truth, ``(x, y, z)`` for 3D truth (mm, insertion frame), ordered from
        the insertion point to the tip.
    source : str
    """

    points_mm: np.ndarray
    source: str = "<memory>"

    def __post_init__(self) -> None:
        p = np.asarray(self.points_mm, dtype=float)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or p.shape[0] < 2:
            raise InputFileError(f"{self.source}: ground truth must be at least 2 points of (z, y) or (x, y, z), "
                                 f"got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise InputFileError(f"{self.source}: ground truth has non-finite coordinates")
        p = p.copy()
        p.setflags(write=False)
        object.__setattr__(self, "points_mm", p)

    @property
    def in_plane(self) -> bool:
        """True for (z, y) truth."""
        return self.points_mm.shape[1] == 2

    @property
    def z(self) -> np.ndarray:
        return self.points_mm[:, 0] if self.in_plane else self.points_mm[:, 2]

    @property
    def y(self) -> np.ndarray:
        return self.points_mm[:, 1]

    @property
    def xyz(self) -> np.ndarray:
        """Points as (x, y, z), x = NaN for in-plane truth; shape (M, 3)."""
        if self.in_plane:
            return np.column_stack([np.full(len(self.points_mm), np.nan), self.y, self.z])
        return self.points_mm


def _read_csv_columns(path: str | os.PathLike, what: str) -> tuple[dict[str, np.ndarray], Path]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputFileError(f"{path}: not a text CSV {what} file") from None
    rows = [r for r in csv.reader(io.StringIO(text)) if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 2:
        raise InputFileError(f"{path}: a {what} CSV needs a header and at least one row")
    header = [h.strip() for h in rows[0]]
    data = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputFileError(f"{path}: row {i} has {len(row)} fields, the header has {len(header)}")
        try:
            data.append([float(v) for v in row])
        except ValueError:
            raise InputFileError(f"{path}: row {i} has a value that is not a number") from None
    arr = np.array(data, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InputFileError(f"{path}: non-finite values in the {what}")
    return {h: arr[:, j] for j, h in enumerate(header)}, path


def read_truth(path: str | os.PathLike) -> Truth:
    """Read ground truth: CSV with columns ``z_mm,y_mm`` or ``x_mm,y_mm,z_mm`` (any order)."""
    cols, path = _read_csv_columns(path, "ground truth")
    if {"x_mm", "y_mm", "z_mm"} <= set(cols):
        pts = np.column_stack([cols["x_mm"], cols["y_mm"], cols["z_mm"]])
    elif {"z_mm", "y_mm"} <= set(cols):
        pts = np.column_stack([cols["z_mm"], cols["y_mm"]])
    else:
        raise InputFileError(f"{path}: ground truth needs columns z_mm,y_mm or x_mm,y_mm,z_mm; got {sorted(cols)}")
    return Truth(pts, source=str(path))


def write_truth(path: str | os.PathLike, truth: Truth | np.ndarray) -> Path:
    """Write ground truth as CSV (``z_mm,y_mm`` or ``x_mm,y_mm,z_mm``), atomically."""
    t = truth if isinstance(truth, Truth) else Truth(truth)
    header = "z_mm,y_mm" if t.in_plane else "x_mm,y_mm,z_mm"
    lines = [header] + [",".join(f"{v:.6f}" for v in p) for p in t.points_mm]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_shape(path: str | os.PathLike, sample: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a shape CSV ``s_mm,x_mm,y_mm,z_mm`` (optionally with a leading ``sample`` column).

    Parameters
    ----------
    path : path
    sample : int, optional
        Which sample of a multi-sample file; default the last one.

    Returns
    -------
    s_mm : ndarray, shape (N,)
    positions_mm : ndarray, shape (N, 3)
    """
    cols, path = _read_csv_columns(path, "shape")
    need = ("s_mm", "x_mm", "y_mm", "z_mm")
    if not set(need) <= set(cols):
        raise InputFileError(f"{path}: a shape needs columns {','.join(need)}; got {sorted(cols)}")
    keep = np.ones(cols["s_mm"].size, dtype=bool)
    if "sample" in cols:
        samples = cols["sample"]
        pick = samples[-1] if sample is None else float(sample)
        keep = samples == pick
        if not keep.any():
            raise InputFileError(f"{path}: no sample {sample} (samples {int(samples.min())}..{int(samples.max())})")
    elif sample is not None:
        raise InputFileError(f"{path}: the file has no 'sample' column")
    s = cols["s_mm"][keep]
    if s.size < 2 or np.any(np.diff(s) <= 0):
        raise InputFileError(f"{path}: a shape needs >= 2 points with increasing s_mm")
    return s, np.column_stack([cols["x_mm"][keep], cols["y_mm"][keep], cols["z_mm"][keep]])


def write_shape(path: str | os.PathLike, s_mm: np.ndarray, positions_mm: np.ndarray) -> Path:
    """Write a shape as CSV ``s_mm,x_mm,y_mm,z_mm``, atomically."""
    s = np.asarray(s_mm, float).reshape(-1)
    p = np.asarray(positions_mm, float).reshape(-1, 3)
    lines = ["s_mm,x_mm,y_mm,z_mm"] + [f"{a:.6f},{b:.6f},{c:.6f},{d:.6f}" for a, (b, c, d) in zip(s, p)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


# ------------------------------------------------------------------------------------------- matching
def _arclength(points: np.ndarray) -> np.ndarray:
    """Cumulative length along a polyline, shape (M,)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _spline_arclength(points: np.ndarray, refine: int = 16) -> np.ndarray:
    """Arclength at each point along a chord-length cubic spline through them.

    Sparse truth points on a curve make the polyline shorter than the curve (a chord of length h
    on curvature k is short by k^2 h^3 / 24); the spline removes most of that.
    """
    chord = _arclength(points)
    if len(points) < 4 or np.any(np.diff(chord) <= 0):
        return chord
    spline = CubicSpline(chord, points, axis=0)
    u = np.linspace(0.0, chord[-1], (len(points) - 1) * refine + 1)
    return _arclength(spline(u))[::refine]


def _interp_extended(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Linear interpolation of the columns of fp, extrapolated along the end segments."""
    out = np.column_stack([np.interp(x, xp, fp[:, j]) for j in range(fp.shape[1])])
    hi, lo = x > xp[-1], x < xp[0]
    if hi.any():
        slope = (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
        out[hi] = fp[-1] + (x[hi, None] - xp[-1]) * slope
    if lo.any():
        slope = (fp[1] - fp[0]) / (xp[1] - xp[0])
        out[lo] = fp[0] + (x[lo, None] - xp[0]) * slope
    return out


def _closest_on_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """For each point, the closest point of the polyline (segments), same dimension."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    t = np.einsum("mij,ij->mi", points[:, None, :] - a[None], ab) / denom
    t = np.clip(t, 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    d2 = np.einsum("mij,mij->mi", proj - points[:, None, :], proj - points[:, None, :])
    return proj[np.arange(len(points)), np.argmin(d2, axis=1)]


def _monotonic_z(z: np.ndarray) -> bool:
    return bool(np.all(np.diff(z) > 0))


def _matched(model: np.ndarray, s_model: np.ndarray, truth: Truth, match: str) -> np.ndarray:
    """Model points matched to each truth point, in the truth's coordinates (M, 2) or (M, 3)."""
    if truth.in_plane:
        model_t = model[:, [2, 1]]  # (z, y)
    else:
        model_t = model
    pts = truth.points_mm
    if match == "z":
        z = model[:, 2]
        if not _monotonic_z(z):
            raise InputFileError(f"{truth.source}: the shape turns back in z; match by arclength or closest point")
        return _interp_extended(truth.z, z, model_t)
    if match == "arclength":
        return _interp_extended(_spline_arclength(pts), s_model, model_t)
    if match == "closest":
        return _closest_on_polyline(pts, model_t)
    raise InputFileError(f"unknown matching {match!r} (one of {', '.join(MATCHES)})")


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation minimising |R src + t - dst| (rows are points)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    corr = np.eye(src.shape[1])
    corr[-1, -1] = d
    rot = vt.T @ corr @ u.T
    return rot, cd - rot @ cs


# ------------------------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class Registration:
    """A rigid transform applied to the shape before comparison: r -> rotation r + translation.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
    translation_mm : ndarray, shape (3,)
    angle_deg : float
        Total rotation angle.
    iterations : int
    """

    rotation: np.ndarray
    translation_mm: np.ndarray
    angle_deg: float
    iterations: int


@dataclass(frozen=True, eq=False)
class ShapeErrors:
    """Errors of one shape against one ground truth.

    Attributes
    ----------
    method : str
        Label of the shape's method (e.g. ``model (jig)``, ``interpolation``).
    match : str
        How truth points were matched (``z``, ``arclength``, ``closest``).
    in_plane : bool
        True when the truth was (z, y) only.
    n_points : int
        Truth points compared.
    tip_error_mm : float
        The paper's tip deflection error: lateral error at the z of the truth's last point (|dy| for
        in-plane truth, |(dx, dy)| for 3D truth). NaN if the shape turns back in z.
    tip_distance_mm : float
        Distance between the shape's tip r(L) and the truth's last point (yz plane or 3D).
    rmse_mm : float
        Eq. (10): RMS of y(model) - y(truth) at the truth's z samples. NaN if the shape turns back in z.
    rmse_3d_mm : float
        RMS of the matched distances (yz plane for in-plane truth, 3D otherwise).
    max_error_mm : float
        Largest matched distance.
    errors_mm : ndarray, shape (n_points,)
        Matched distance at each truth point.
    registration : Registration or None
        The rigid transform applied first, if registration was asked for.
    source : str
        Where the truth came from.
    """

    method: str
    match: str
    in_plane: bool
    n_points: int
    tip_error_mm: float
    tip_distance_mm: float
    rmse_mm: float
    rmse_3d_mm: float
    max_error_mm: float
    errors_mm: np.ndarray
    registration: Registration | None = None
    source: str = ""

    @property
    def registered(self) -> bool:
        return self.registration is not None


def compare(positions_mm: np.ndarray, truth: Truth | np.ndarray, *, s_mm: np.ndarray | None = None,
            match: str = "z", register: bool = False, method: str = "shape",
            max_iterations: int = 30) -> ShapeErrors:
    """Errors of a shape against ground truth.

    Parameters
    ----------
    positions_mm : ndarray, shape (N, 3)
        The shape r(s), insertion frame, from the insertion point to the tip.
    truth : Truth or ndarray
        Ground truth; an array of shape (M, 2) is (z, y), (M, 3) is (x, y, z).
    s_mm : ndarray, shape (N,), optional
        Arclength of the shape's points (default: along the polyline).
    match : {"z", "arclength", "closest"}
        How truth points find their shape point (module docstring).
    register : bool
        Rigidly align the shape to the truth first (iterated with the matching). Off by default:
        registration hides errors; the result reports the transform when used.
    method : str
        Label stored in the result.
    max_iterations : int
        Iterations of registration.

    Returns
    -------
    ShapeErrors
    """
    if match not in MATCHES:
        raise InputFileError(f"unknown matching {match!r} (one of {', '.join(MATCHES)})")
    t = truth if isinstance(truth, Truth) else Truth(truth)
    p = np.asarray(positions_mm, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
        raise InputFileError(f"{method}: a shape must be >= 2 finite points (N, 3), got shape {p.shape}")
    s = _arclength(p) if s_mm is None else np.asarray(s_mm, dtype=float)
    registration = None
    if register:
        p, registration = _register(p, s, t, match, max_iterations)
    matched = _matched(p, s, t, match)
    dist = np.linalg.norm(matched - t.points_mm, axis=1)
    # eq. (10) and the paper's tip error use z matching whatever the chosen match is
    if _monotonic_z(p[:, 2]):
        at_z = _interp_extended(t.z, p[:, 2], p[:, :2])  # (x, y) of the shape at the truth's z
        dy = at_z[:, 1] - t.y
        rmse = float(np.sqrt(np.mean(dy**2)))
        if t.in_plane:
            tip_err = float(abs(dy[-1]))
        else:
            tip_err = float(np.hypot(at_z[-1, 0] - t.points_mm[-1, 0], dy[-1]))
    else:
        rmse = tip_err = math.nan
    tip = p[-1, [2, 1]] if t.in_plane else p[-1]
    return ShapeErrors(method=method, match=match, in_plane=t.in_plane, n_points=len(dist),
                       tip_error_mm=tip_err, tip_distance_mm=float(np.linalg.norm(tip - t.points_mm[-1])),
                       rmse_mm=rmse, rmse_3d_mm=float(np.sqrt(np.mean(dist**2))),
                       max_error_mm=float(dist.max()), errors_mm=dist, registration=registration,
                       source=t.source)


def _register(p: np.ndarray, s: np.ndarray, t: Truth, match: str, max_iterations: int):
    """Iterated closest-point style registration with the chosen matching."""
    rot3, trans3 = np.eye(3), np.zeros(3)
    cur = p
    it = 0
    for it in range(1, max_iterations + 1):
        matched = _matched(cur, s, t, match)
        if t.in_plane:
            r2, t2 = _kabsch(matched, t.points_mm)  # in (z, y)
            # lift the (z, y) transform to 3D: a rotation about x and a translation in y, z
            step_r = np.eye(3)
            step_r[np.ix_([2, 1], [2, 1])] = r2
            step_t = np.zeros(3)
            step_t[[2, 1]] = t2
        else:
            step_r, step_t = _kabsch(matched, t.points_mm)
        cur = cur @ step_r.T + step_t
        rot3, trans3 = step_r @ rot3, step_r @ trans3 + step_t
        if np.linalg.norm(step_t) < 1e-9 and abs(np.trace(step_r) - 3) < 1e-12:
            break
    angle = math.degrees(math.acos(np.clip((np.trace(rot3) - 1) / 2, -1.0, 1.0)))
    return cur, Registration(rotation=rot3, translation_mm=trans3, angle_deg=angle, iterations=it)


# ------------------------------------------------------------------------------------------- statistics
METRICS = {
    "tip_error_mm": "Tip error [mm]",
    "rmse_mm": "RMSE [mm]",
    "tip_distance_mm": "Tip distance [mm]",
    "rmse_3d_mm": "RMSE (matched) [mm]",
    "max_error_mm": "Max error [mm]",
}


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation (ddof = 1; 0 for one value) of the finite values."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> Stat:
        v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
        if v.size == 0:
            return cls(math.nan, math.nan, 0)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size))

    def format(self, digits: int = 4) -> str:
        if self.n == 0:
            return "-"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


@dataclass(frozen=True)
class Summary:
    """Statistics over the trials of one method.

    Attributes
    ----------
    method : str
    n_trials : int
    stats : dict
        Metric name (keys of :data:`METRICS`) -> :class:`Stat`.
    registered : bool
        Whether any of the trials was registered.
    """

    method: str
    n_trials: int
    stats: dict
    registered: bool = False


def summarize(errors: Iterable[ShapeErrors]) -> list[Summary]:
    """Mean ± std of every metric per method, methods in the order first seen."""
    groups: dict[str, list[ShapeErrors]] = {}
    for e in errors:
        groups.setdefault(e.method, []).append(e)
    return [Summary(method=m, n_trials=len(es), stats={k: Stat.of(getattr(e, k) for e in es) for k in METRICS},
                    registered=any(e.registered for e in es)) for m, es in groups.items()]


def summary_markdown(summaries: Sequence[Summary], metrics: Sequence[str] = ("tip_error_mm", "rmse_mm"), *,
                     title: str | None = None, digits: int = 4) -> str:
    """A markdown table like the paper's Tables III and IV (``mean ± std``)."""
    lines = [f"**{title}**", ""] if title else []
    lines.append("| method | n | " + " | ".join(METRICS[m] for m in metrics) + " |")
    lines.append("| --- | ---: | " + " | ".join("---:" for _ in metrics) + " |")
    for s in summaries:
        name = s.method + (" (registered)" if s.registered else "")
        lines.append(f"| {name} | {s.n_trials} | " + " | ".join(s.stats[m].format(digits) for m in metrics) + " |")
    return "\n".join(lines) + "\n"


def summary_csv(summaries: Sequence[Summary], *, extra: dict | None = None) -> str:
    """CSV: one row per method, ``<metric>_mean`` and ``<metric>_std`` columns.

    ``extra`` adds constant leading columns (e.g. ``{"tissue": "soft"}``).
    """
    extra = extra or {}
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow([*extra, "method", "n", "registered"] + [f"{m}_{k}" for m in METRICS for k in ("mean", "std")])
    for s in summaries:
        w.writerow([*extra.values(), s.method, s.n_trials, int(s.registered)]
                   + [f"{getattr(s.stats[m], k):.6g}" for m in METRICS for k in ("mean", "std")])
    return out.getvalue()


def errors_csv(errors: Sequence[ShapeErrors], labels: Sequence[str] | None = None) -> str:
    """CSV of per-shape errors: one row per comparison (``label`` names the shape)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["label", "method", "truth", "match", "registered", "n_points", *METRICS, "registration_angle_deg"])
    for i, e in enumerate(errors):
        label = labels[i] if labels is not None else str(i + 1)
        reg = f"{e.registration.angle_deg:.6g}" if e.registration else ""
        w.writerow([label, e.method, e.source, e.match, int(e.registered), e.n_points]
                   + [f"{getattr(e, m):.6g}" for m in METRICS] + [reg])
    return out.getvalue()
