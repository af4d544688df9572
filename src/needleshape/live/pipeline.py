"""Per-sample processing of a live FBG stream: reference capture, peaks -> curvatures -> shape.

:class:`ShapePipeline` is synchronous and deterministic: given the same frames, depths and
reference-capture requests it produces the same shapes, which is what lets
:func:`needleshape.live.recording.replay` reproduce a live session offline. The asyncio
orchestration (connections, reconnects, staleness, publishing) lives in :mod:`.session`.

Each sample:

1. its peaks are placed on the (channel, AA) gratings by nearest reference wavelength
   (:func:`needleshape.interrogators.assign_peaks`); a missing peak is NaN at its grating;
   a channel with more peaks than the needle can have is not looked at (bounded work per frame);
2. plausibility (the instruments' protocols carry no checksum, so a corrupted byte can move a
   peak): a peak that jumped more than ``max_jump_nm`` since its last accepted value is left out
   of the fit and the shape flagged ``implausible``, until ``confirm_samples`` consecutive
   samples agree on its new value (a real step); a channel with too many peaks is left out the
   same way. The first sample after a start, a reconnection or a new reference has no
   predecessor: its peaks are checked against their windows only;
3. while a reference capture is running, the sample is averaged into the reference instead
   (:func:`needleshape.fbg.average`, which ignores lost peaks) and no shape is made;
4. curvatures per AA (:class:`needleshape.fbg.CurvatureDecoder`: shift against the reference,
   temperature compensation, calibration, as one precomputed matrix); an AA with a lost peak is NaN and left out of the fit;
5. the shape, by the stream of the chosen method (:func:`needleshape.methods.estimator`; the
   lie-group fit is warm-started from the previous sample). A shape that is not finite everywhere
   is never published as one: it is an estimation failure (``estimation_failed``, no result), as
   is a depth or theta0 that is not a finite number.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .. import fbg
from ..errors import NeedleShapeError
from .. import methods
from ..interrogators.frame import PeakFrame, assign_peaks, frame_to_grid

#: Flag bits of a shape (stored as an integer mask in recordings).
FLAGS = {
    "lost_peaks": 1,          # at least one grating had no peak: its AA was left out
    "depth_stale": 2,         # the depth source is silent: the last depth is held
    "reconnected": 4,         # first shape after the interrogator link came back
    "not_converged": 8,       # the fit stopped before its tolerances
    "estimation_failed": 16,  # no shape (e.g. no AA inside the tissue); the message says why
    "implausible": 32,        # a peak jumped or a channel had too many peaks: left out of the fit
}

#: The most samples a reference capture may average (one minute at 1 kHz).
MAX_REFERENCE_SAMPLES = 60_000
#: Default plausibility limit: the largest move of a peak between consecutive samples, nm. Bending
#: the paper's needle from straight to its largest curvatures moves a peak by ~0.3 nm; 0.02 nm in
#: one sample (20 nm/s at 1 kHz) is far faster than an insertion bends it and ~10x the noise of
#: a Hyperion (~1-2 pm); a peak wrong by less than that moves the tip by at most ~0.2 mm (the most
#: sensitive grating of that needle: ~10 mm of tip per nm).
MAX_JUMP_NM = 0.02
#: How long (samples) the last accepted value of a peak counts for the jump check after it was lost.
JUMP_MEMORY = 20


def flags_to_mask(flags) -> int:
    return sum(FLAGS[f] for f in flags)


def mask_to_flags(mask: int) -> tuple[str, ...]:
    return tuple(name for name, bit in FLAGS.items() if int(mask) & bit)


@dataclass(frozen=True)
class DepthReading:
    """Insertion depth for a sample: ``depth_mm``, optional ``theta0_deg`` and whether it is held."""

    depth_mm: float
    theta0_deg: float | None = None
    stale: bool = False


@dataclass(frozen=True, eq=False)
class LiveShape:
    """The result of one sample.

    Attributes
    ----------
    index : int
        Sample number since the session started (0-based, every received frame counts).
    timestamp_s : float
        Instrument time stamp, s.
    receipt_s, computed_s : float
        ``time.perf_counter()`` when the frame was read and when the shape was ready, s.
    depth_mm, theta0_deg : float
        Depth and initial rotation used.
    wavelengths_nm : ndarray, shape (n_channels, n_aa)
        The sample's peaks on their gratings (NaN: lost).
    curvatures : ndarray, shape (n_aa, 2)
        Measured (omega_1, omega_2) per AA, 1/mm (NaN: lost or no reference).
    aa_s_mm : ndarray, shape (n_aa,)
        Arclength of each AA at this depth, mm (<= 0: outside the tissue).
    flags : tuple of str
        Names from :data:`FLAGS`.
    result : ShapeResult or None
        The fit (positions, frames, eta, ...); None when it failed (see ``message``).
    message : str
    """

    index: int
    timestamp_s: float
    receipt_s: float
    computed_s: float
    depth_mm: float
    theta0_deg: float
    wavelengths_nm: np.ndarray
    curvatures: np.ndarray
    aa_s_mm: np.ndarray
    flags: tuple[str, ...]
    result: object | None
    message: str = ""

    @property
    def tip_mm(self) -> np.ndarray:
        return self.result.tip_mm if self.result is not None else np.full(3, np.nan)

    @property
    def eta(self) -> np.ndarray:
        return self.result.eta if self.result is not None else np.full(0, np.nan)

    @property
    def latency_s(self) -> float:
        """Receipt of the frame to shape ready, s."""
        return self.computed_s - self.receipt_s


@dataclass
class _Capture:
    n: int
    samples: list = field(default_factory=list)


class ShapePipeline:
    """Frames in, shapes out.

    Parameters
    ----------
    needle : Needle
        Calibrated needle.
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths. If None, the needle's are used; if it has none, the first
        ``reference_samples`` samples are averaged (the needle must then be straight and unloaded).
    reference_samples : int
        Samples averaged by a reference capture.
    window_nm : float, optional
        How far a peak may be from its grating's reference; default 0.45 x the smallest spacing
        of the gratings on one channel (capped at 4 nm).
    ds_mm, theta0_deg, kappa_c : as :class:`~needleshape.estimate.ShapeEstimator`.
    method : str
        Shape method, a key of :data:`needleshape.methods.METHODS` (default
        :data:`~needleshape.methods.DEFAULT_METHOD`).
    tissue : needleshape.tissue.Tissue, optional
        Layered tissue: kappa_c fixed at its layers' values (or fitted per reached layer with
        ``fit_kappa_c``), omega_init fitted, as :func:`needleshape.tissue.estimate_in_tissue`.
    rotations : needleshape.tissue.Rotations, optional
        Rotations of the needle about its axis at given depths; shapes are returned in the
        insertion frame (:func:`needleshape.tissue.to_insertion_frame`).
    fit_kappa_c : bool
        With a tissue: fit the reached layers' kappa_c too.
    depth_resolution_mm : float
        Round the depth to this step before fitting (0: exact). The estimator prepares each new
        depth once (~0.2 ms, more with a tissue, whose layer boundaries are solved for); a stage
        streaming a continuously changing depth makes every sample a new depth.
    max_jump_nm : float or None
        Plausibility: the largest move of a peak between consecutive samples, nm (default
        :data:`MAX_JUMP_NM`; None: no check).
    confirm_samples : int
        Consecutive samples that must agree (within ``max_jump_nm``) on a peak's new value before
        a jump is taken as real.
    max_peaks_per_channel : int, optional
        A channel reporting more peaks is left out of the sample (default 2 x n_aa + 4).
    entry_stiffness_nmm_per_rad, entry_stiffness_sd_nmm_per_rad : float, optional
        The guide's rotational stiffness at the insertion point and its sd (bayesian method only; None:
        a rigid hold, and an sd of the stiffness itself): the shape takes the base's tilt, the error bar
        its uncertainty (:func:`needleshape.bayesian.bayesian_shape`).
    theta0_sd_deg : float, optional
        How well theta0 is known, its sd in degrees (bayesian method only; None: known exactly): the error bar
        counts the turn it allows (:func:`needleshape.bayesian.bayesian_shape`).
    error_bar_scale : float, optional
        Multiplies the model-form part of the error bar, in (0, 100] (bayesian method only; None: 1, as tuned on the
        accuracy harness; ``needleshape calibrate error-bar`` fits it): the shape is unchanged
        (:func:`needleshape.bayesian.bayesian_shape`).
    """

    def __init__(self, needle, *, reference_nm=None, reference_samples: int = 200, window_nm: float | None = None,
                 ds_mm: float = 0.5, theta0_deg: float = 0.0, kappa_c=None, tissue=None, rotations=None,
                 fit_kappa_c: bool = False, depth_resolution_mm: float = 0.0,
                 method: str = methods.DEFAULT_METHOD, max_jump_nm: float | None = MAX_JUMP_NM,
                 confirm_samples: int = 3, max_peaks_per_channel: int | None = None,
                 entry_stiffness_nmm_per_rad: float | None = None,
                 entry_stiffness_sd_nmm_per_rad: float | None = None, theta0_sd_deg: float | None = None,
                 error_bar_scale: float | None = None) -> None:
        if isinstance(reference_samples, bool) or not 1 <= reference_samples <= MAX_REFERENCE_SAMPLES \
                or int(reference_samples) != reference_samples:
            raise NeedleShapeError(f"reference_samples must be an integer in 1..{MAX_REFERENCE_SAMPLES}, "
                                   f"got {reference_samples}")
        if not (math.isfinite(depth_resolution_mm) and 0 <= depth_resolution_mm <= 10):
            raise NeedleShapeError(f"depth_resolution_mm must be in [0, 10] mm, got {depth_resolution_mm}")
        if not (math.isfinite(theta0_deg) and abs(theta0_deg) <= 3600):
            raise NeedleShapeError(f"theta0_deg must be a finite angle in [-3600, 3600] degrees, got {theta0_deg}")
        if max_jump_nm is not None and not (math.isfinite(max_jump_nm) and 0 < max_jump_nm <= 100):
            raise NeedleShapeError(f"max_jump_nm must be in (0, 100] nm or None, got {max_jump_nm}")
        if not 1 <= int(confirm_samples) <= 1000:
            raise NeedleShapeError(f"confirm_samples must be in 1..1000, got {confirm_samples}")
        if window_nm is not None and not (math.isfinite(window_nm) and 0 < window_nm <= 50):
            raise NeedleShapeError(f"window_nm must be in (0, 50] nm, got {window_nm}")
        self.max_jump_nm = None if max_jump_nm is None else float(max_jump_nm)
        self.confirm_samples = int(confirm_samples)
        self.max_peaks_per_channel = int(max_peaks_per_channel if max_peaks_per_channel is not None
                                         else 2 * needle.n_aa + 4)
        if self.max_peaks_per_channel < needle.n_aa:
            raise NeedleShapeError(f"max_peaks_per_channel must be >= the needle's {needle.n_aa} AAs")
        self.implausible_samples = 0
        if method not in methods.METHODS:
            raise NeedleShapeError(f"unknown method {method!r} (one of {', '.join(methods.METHODS)})")
        self.method = method
        k = entry_stiffness_nmm_per_rad
        if k is not None:
            if isinstance(k, bool) or not isinstance(k, (int, float)) or not (math.isfinite(k) and k > 0):
                raise NeedleShapeError(f"entry_stiffness_nmm_per_rad must be a finite number > 0 (N mm/rad) or None, got {k!r}")
            if method != "bayesian":
                raise NeedleShapeError(f"the guide's stiffness is the bayesian method's (its shape and error bar); "
                                       f"{method} takes none")
        sd = entry_stiffness_sd_nmm_per_rad
        if sd is not None:
            if isinstance(sd, bool) or not isinstance(sd, (int, float)) or not (math.isfinite(sd) and sd >= 0):
                raise NeedleShapeError(f"entry_stiffness_sd_nmm_per_rad must be a finite number >= 0 (N mm/rad) or None, "
                                       f"got {sd!r}")
            if k is None:
                raise NeedleShapeError("entry_stiffness_sd_nmm_per_rad is the sd of entry_stiffness_nmm_per_rad: give both")
        if theta0_sd_deg is not None:
            from ..bayesian import check_theta0_sd

            theta0_sd_deg = check_theta0_sd(theta0_sd_deg)
            if method != "bayesian":
                raise NeedleShapeError(f"theta0's sd widens the bayesian method's error bar; {method} has none")
        self.theta0_sd_deg = theta0_sd_deg
        if error_bar_scale is not None:
            from ..bayesian import check_error_bar_scale

            error_bar_scale = check_error_bar_scale(error_bar_scale)
            if method != "bayesian":
                raise NeedleShapeError(f"error_bar_scale scales the bayesian method's error bar; {method} has none")
        self.error_bar_scale = error_bar_scale
        self.entry_stiffness_nmm_per_rad = None if k is None else float(k)
        self.entry_stiffness_sd_nmm_per_rad = None if sd is None else float(sd)
        if method not in methods.TAKES_TISSUE and (tissue is not None or (rotations is not None and len(rotations))):
            raise NeedleShapeError(f"a tissue and rotations apply to the {' and '.join(methods.TAKES_TISSUE)} "
                                   f"methods only, not {method}")
        self.needle = needle
        self.tissue = tissue
        self.rotations = rotations if rotations is not None and len(rotations) else None
        self.fit_kappa_c = bool(fit_kappa_c)
        self.depth_resolution_mm = float(depth_resolution_mm)
        self.reference_samples = int(reference_samples)
        self.window_nm_setting = window_nm
        self.ds_mm = ds_mm
        self.theta0_deg = float(theta0_deg)
        self.kappa_c = kappa_c
        self._new_estimator(self.theta0_deg)
        self.reference_nm: np.ndarray | None = None
        self.window_nm = 4.0
        self._capture: _Capture | None = None
        self.samples = 0
        self._reset_plausibility()
        ref = reference_nm if reference_nm is not None else needle.reference_wavelengths_nm
        if ref is not None:
            self.set_reference(np.asarray(ref, dtype=float))
        else:
            self.capture_reference()

    def _new_estimator(self, theta0_deg: float) -> None:
        # theta0 is part of what the estimator precomputes per depth: a new one for a new theta0
        # (a rotation event), keeping the warm start
        previous = getattr(getattr(self, "estimator", None), "previous", None)
        kappa_c, intrinsic_for_depth = self.kappa_c, None
        if self.tissue is not None or self.rotations is not None:
            from .. import tissue as tm

            def intrinsic_for_depth(depth_mm):
                return tm.model_kwargs(depth_mm, self.tissue, rotations=self.rotations, theta0_deg=theta0_deg,
                                       fit_kappa_c=self.fit_kappa_c)["intrinsic"]

            if self.tissue is not None and not self.fit_kappa_c:
                kappa_c = self.tissue.kappa_c
        options = dict(ds_mm=self.ds_mm, theta0_deg=theta0_deg)
        if self.method == "lie-group":
            options.update(kappa_c=kappa_c, intrinsic_for_depth=intrinsic_for_depth)
        elif self.method == "bayesian":
            options.update(tissue=self.tissue, rotations=self.rotations)
            if self.entry_stiffness_nmm_per_rad is not None:
                options.update(entry_stiffness_nmm_per_rad=self.entry_stiffness_nmm_per_rad,
                               entry_stiffness_sd_nmm_per_rad=self.entry_stiffness_sd_nmm_per_rad)
            if self.theta0_sd_deg is not None:
                options.update(theta0_sd_deg=self.theta0_sd_deg)
            if self.error_bar_scale is not None:
                options.update(error_bar_scale=self.error_bar_scale)
        self.estimator = methods.estimator(self.method, self.needle, **options)
        if previous is not None and hasattr(self.estimator, "previous"):
            self.estimator.previous = previous
        self._estimator_theta0 = theta0_deg

    # -- reference -------------------------------------------------------------------------------------
    @property
    def capturing(self) -> bool:
        return self._capture is not None

    def capture_reference(self, n_samples: int | None = None) -> None:
        """Start averaging the next ``n_samples`` samples (1..MAX_REFERENCE_SAMPLES) into a new reference."""
        n = self.reference_samples if n_samples is None else n_samples
        if isinstance(n, bool) or int(n) != n or not 1 <= n <= MAX_REFERENCE_SAMPLES:
            raise NeedleShapeError(f"a reference capture averages 1..{MAX_REFERENCE_SAMPLES} samples, got {n_samples}")
        self._capture = _Capture(int(n))

    def set_reference(self, reference_nm: np.ndarray) -> None:
        ref = np.asarray(reference_nm, dtype=float).reshape(self.needle.n_channels, self.needle.n_aa)
        if np.any(fbg.lost_peaks(ref)):
            raise NeedleShapeError("reference wavelengths have lost peaks (NaN or 0 nm)")
        self.reference_nm = ref
        # temperature compensation and calibration folded into one matrix (fbg's hot path)
        self._decoder = fbg.CurvatureDecoder(self.needle, ref)
        if self.window_nm_setting is not None:
            self.window_nm = float(self.window_nm_setting)
        elif ref.shape[1] > 1:
            spacing = np.min(np.abs(np.diff(np.sort(ref, axis=1), axis=1)))
            self.window_nm = float(min(4.0, 0.45 * spacing))
        self.estimator.reset()
        self._capture = None
        self._reset_plausibility()

    def _grid(self, frame: PeakFrame) -> np.ndarray:
        if self.reference_nm is not None:
            return assign_peaks(frame, self.reference_nm, self.window_nm, max_peaks=self.max_peaks_per_channel)
        return frame_to_grid(frame, self.needle.n_channels, self.needle.n_aa)

    # -- plausibility ------------------------------------------------------------------------------------
    def _reset_plausibility(self) -> None:
        shape = (self.needle.n_channels, self.needle.n_aa)
        self._last_ok = np.full(shape, np.nan)  # last accepted wavelength of each grating
        self._last_ok_index = np.full(shape, -(10**9), dtype=np.int64)
        self._pending = np.full(shape, np.nan)  # a new value waiting for confirmation
        self._pending_n = np.zeros(shape, dtype=np.int64)

    def _implausible(self, frame: PeakFrame, grid: np.ndarray, index: int) -> tuple[np.ndarray, str]:
        """Gratings whose peak fails the checks (a bool mask) and why (the first reason)."""
        n_ch = self.needle.n_channels
        bad = np.zeros(grid.shape, dtype=bool)
        why = ""
        if frame.counts.size >= n_ch:
            over = frame.counts[:n_ch] > self.max_peaks_per_channel
            if over.any():
                c = int(np.argmax(over))
                bad[over] = True
                why = (f"channel {c + 1} reported {int(frame.counts[c])} peaks, more than the needle can have "
                       f"({self.max_peaks_per_channel})")
        if self.max_jump_nm is None:
            return bad, why
        seen = np.isfinite(grid) & ~bad
        recent = np.isfinite(self._last_ok) & (index - self._last_ok_index <= JUMP_MEMORY)
        jump = np.abs(grid - self._last_ok)
        jumped = seen & recent & ~(jump <= self.max_jump_nm)
        if jumped.any():
            # a real step is confirmed by the next samples agreeing on the new value
            agrees = np.abs(grid - self._pending) <= self.max_jump_nm
            self._pending_n = np.where(jumped, np.where(agrees, self._pending_n + 1, 1), 0)
            self._pending = np.where(jumped, grid, np.nan)
            confirmed = jumped & (self._pending_n >= self.confirm_samples)
            held = jumped & ~confirmed
            if held.any() and not why:
                c, a = (int(v) for v in np.argwhere(held)[0])
                why = (f"peak of channel {c + 1}, AA {a + 1} moved {jump[c, a]:.3g} nm since its last accepted value "
                       f"(limit {self.max_jump_nm:g} nm per sample)")
            bad |= held
        else:
            self._pending_n[:] = 0
        ok = seen & ~bad
        self._last_ok[ok] = grid[ok]
        self._last_ok_index[ok] = index
        return bad, why

    # -- warm-up -----------------------------------------------------------------------------------------
    @property
    def n_eta(self) -> int:
        """Length of eta = [omega_init, kappa_c]: 3 + the number of intrinsic-curvature parameters."""
        return 3 + (self.tissue.n_layers if self.tissue is not None else 1)

    def config(self) -> dict:
        """Settings (JSON-ready) from which :meth:`from_config` rebuilds an identical pipeline."""
        return {"reference_samples": self.reference_samples, "window_nm": self.window_nm_setting, "ds_mm": self.ds_mm,
                "theta0_deg": self.theta0_deg, "kappa_c": None if self.kappa_c is None else np.atleast_1d(self.kappa_c).tolist(),
                "tissue": None if self.tissue is None else self.tissue.to_dict(),
                "rotations": None if self.rotations is None else self.rotations.to_text(),
                "fit_kappa_c": self.fit_kappa_c, "depth_resolution_mm": self.depth_resolution_mm,
                "method": self.method,
                "max_jump_nm": self.max_jump_nm, "confirm_samples": self.confirm_samples,
                "max_peaks_per_channel": self.max_peaks_per_channel,
                "entry_stiffness_nmm_per_rad": self.entry_stiffness_nmm_per_rad,
                "entry_stiffness_sd_nmm_per_rad": self.entry_stiffness_sd_nmm_per_rad,
                "theta0_sd_deg": self.theta0_sd_deg,
                "error_bar_scale": self.error_bar_scale,
                "initial_reference_nm": None if self.reference_nm is None else self.reference_nm.tolist()}

    @classmethod
    def from_config(cls, needle, config: dict) -> ShapePipeline:
        """The pipeline of :meth:`config` (reference capture pending if it had no reference)."""
        from .. import tissue as tm

        t = config.get("tissue")
        r = config.get("rotations")
        ref = config.get("initial_reference_nm")
        return cls(needle, reference_nm=None if ref is None else np.array(ref),
                   reference_samples=config.get("reference_samples", 200), window_nm=config.get("window_nm"),
                   ds_mm=config.get("ds_mm", 0.5), theta0_deg=config.get("theta0_deg", 0.0),
                   kappa_c=config.get("kappa_c"), tissue=None if t is None else tm.Tissue.from_dict(t),
                   rotations=None if not r else tm.parse_rotations(r), fit_kappa_c=config.get("fit_kappa_c", False),
                   depth_resolution_mm=config.get("depth_resolution_mm", 0.0),
                   # a recording made before methods were named was made by the lie-group fit
                   method=config.get("method", "lie-group"),
                   # recordings made before the plausibility checks replay without them
                   max_jump_nm=config.get("max_jump_nm"), confirm_samples=config.get("confirm_samples", 3),
                   max_peaks_per_channel=config.get("max_peaks_per_channel"),
                   entry_stiffness_nmm_per_rad=config.get("entry_stiffness_nmm_per_rad"),
                   entry_stiffness_sd_nmm_per_rad=config.get("entry_stiffness_sd_nmm_per_rad"),
                   # recordings made before it replay with theta0 known exactly, as they were made
                   theta0_sd_deg=config.get("theta0_sd_deg"),
                   # and with the error bar as tuned
                   error_bar_scale=config.get("error_bar_scale"))

    def warm_up(self, depth_mm: float) -> None:
        """Run one throw-away fit so that compiled code is ready before the stream starts."""
        saved = self.estimator
        try:
            for d in (depth_mm, float(self.needle.length_mm)):
                self._new_estimator(self._estimator_theta0)
                try:
                    self.estimator.update(np.zeros((self.needle.n_aa, 2)), d)
                    break
                except NeedleShapeError:
                    continue
        finally:
            self.estimator = saved

    # -- one sample --------------------------------------------------------------------------------------
    def process(self, frame: PeakFrame, depth: DepthReading, *, reconnected: bool = False) -> LiveShape | None:
        """Process one frame; returns its shape, or None while the sample went into a reference capture."""
        index = self.samples
        self.samples += 1
        grid = self._grid(frame)
        if self._capture is not None:
            self._capture.samples.append(grid)
            if len(self._capture.samples) >= self._capture.n:
                ref = fbg.average(np.array(self._capture.samples))
                if np.all(np.isfinite(ref)):
                    self.set_reference(ref)
                else:  # a grating never seen: keep averaging until it is
                    self._capture.n += 1
            return None
        flags = []
        if reconnected:
            self._reset_plausibility()  # the instrument may have been restarted: nothing to compare with
        lost = ~np.isfinite(grid)
        if lost.any():
            flags.append("lost_peaks")
        implausible, why = self._implausible(frame, grid, index)
        used = grid
        if implausible.any():
            flags.append("implausible")
            self.implausible_samples += 1
            used = np.where(implausible, np.nan, grid)
        if depth.stale:
            flags.append("depth_stale")
        if reconnected:
            flags.append("reconnected")
        theta0 = self.theta0_deg if depth.theta0_deg is None else float(depth.theta0_deg)
        depth_mm = float(depth.depth_mm)
        if self.depth_resolution_mm > 0 and math.isfinite(depth_mm):
            depth_mm = round(depth_mm / self.depth_resolution_mm) * self.depth_resolution_mm
        curv = self._decoder(used)  # NaN rows for AAs with a lost or implausible peak
        result, message = None, why
        if not (math.isfinite(theta0) and math.isfinite(depth_mm) and depth_mm > 0):
            flags.append("estimation_failed")
            message = f"no shape: depth {depth_mm} mm, theta0 {theta0} deg are not usable numbers"
            return LiveShape(index, frame.timestamp_s, frame.receipt_s, time.perf_counter(), depth_mm, theta0,
                             grid, curv, np.full(self.needle.n_aa, np.nan), tuple(flags), None, message)
        if theta0 != self._estimator_theta0:
            self._new_estimator(theta0)
        try:
            result = self.estimator.update(curv, depth_mm)
            if self.rotations is not None and self.method == "lie-group":  # bayesian: already in the insertion frame
                from ..tissue import to_insertion_frame

                result = to_insertion_frame(result, self.rotations)
            if not _finite(result):
                # never a NaN shape without a flag: it is an estimation failure, and the warm start
                # must not carry it into the next sample
                self.estimator.reset()
                raise NeedleShapeError("the fit gave a non-finite shape")
            message = "; ".join(m for m in (why, result.message) if m)
            if not result.converged:
                flags.append("not_converged")
        except NeedleShapeError as exc:
            result = None
            flags.append("estimation_failed")
            message = "; ".join(m for m in (why, str(exc)) if m)
        return LiveShape(index, frame.timestamp_s, frame.receipt_s, time.perf_counter(), depth_mm, theta0,
                         grid, curv, self.needle.aa_s_mm(depth_mm), tuple(flags), result, message)


def _finite(result) -> bool:
    """Whether a shape is finite everywhere a caller reads it (positions, frames, eta)."""
    return bool(np.isfinite(result.positions_mm).all() and np.isfinite(result.eta).all()
                and np.isfinite(result.frames[-1]).all())
