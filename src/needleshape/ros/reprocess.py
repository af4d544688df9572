"""``needleshape bag sense``: a shape for the samples of a recorded bag, written to a new bag.

Two passes over the input bag:

1. a scan: the wavelength messages' log times (one message decoded, to check its layout against
   the needle), every stage pose (the insertion depth, ``pose.position.<axis>``, mm) and every
   ground-truth PoseArray;
2. a copy: every message of the input is copied unchanged, and after each selected wavelength
   sample its shape and the lab's state topics are written at the sample's log time.

A sample's depth is that of the last stage message at or before it (the stage's latest pose, as
the lab's node holds it); samples before the first stage message get no shape. The reference is
``reference_nm`` (``--reference`` or the needle file's); without one it is the mean of the first
``reference_samples`` samples logged before the stage first moves, as ``live`` captures it with
the needle straight; those samples get no shape. Ground truth is paired with the sample nearest
to its own header stamp; that sample always gets a shape.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import fbg
from ..errors import DepthError, InputFileError, NeedleShapeError
from ..interrogators.frame import PeakFrame, assign_peaks, frame_to_grid
from . import messages as rm
from .bag import BagWriter, deserialize, messages, open_bag, storage_of
from .topics import FLOAT64_MULTI_ARRAY, POSE_ARRAY, POSE_STAMPED, Topics

#: Stage motion (mm) below which the needle counts as not yet moved (reference capture).
STAGE_STILL_MM = 1e-3
#: Ground truth farther than this from every sample (s) is not paired.
MAX_TRUTH_GAP_S = 0.1
#: The constant that turns processed shifts (nm) into wavelengths for the decoder: the shift
#: against it is the shift itself; any plausible wavelength works.
PROCESSED_BASE_NM = 1550.0


@dataclass(frozen=True)
class SenseOptions:
    """Settings of :func:`sense_bag` (the CLI's options).

    Attributes
    ----------
    method : str
        A key of :data:`needleshape.methods.METHODS`.
    theta0_deg, ds_mm : as ``needleshape sense``.
    tissue, rotations, fit_kappa_c : layered tissue (lie-group method), as ``sense``.
    every : int
        Shape for every N-th sample after the reference (1: all).
    rate_hz : float, optional
        Instead of ``every``: at most this many shapes per second of bag time.
    processed : bool
        Read the processed topic (shifts, nm) instead of the raw wavelengths.
    depth_mm : float, optional
        Fixed insertion depth instead of the stage topic.
    depth_axis : {"x", "y", "z"}
        Stage pose coordinate that is the insertion depth (the lab's node: y).
    depth_resolution_mm : float
        Round depths to this step (0: exact), as ``live --depth-resolution``.
    reference_nm : ndarray (n_channels, n_aa), optional
        Unstrained wavelengths; None: the needle's, else captured from the first samples.
    reference_source : str
    reference_samples : int
    frame_id : str
        ``header.frame_id`` of the shapes (the lab's node: ``needle``).
    topics : Topics
    storage : {"sqlite3", "mcap"}, optional
        Output storage; default the input's.
    entry_stiffness_nmm_per_rad, entry_stiffness_sd_nmm_per_rad : float, optional
        The guide's rotational stiffness and its sd (bayesian method; None: a rigid hold, and an sd of
        the stiffness itself), as ``sense --entry-stiffness --entry-stiffness-sd``.
    theta0_sd_deg : float, optional
        How well theta0 is known, its sd in degrees (bayesian method; None: known exactly), as
        ``sense --theta0-sd``.
    error_bar_scale : float, optional
        Multiplies the model-form part of the error bar (bayesian method; None: 1, as tuned), as
        ``sense --error-bar-scale``.
    """

    method: str
    theta0_deg: float = 0.0
    ds_mm: float = 0.5
    tissue: object | None = None
    rotations: object | None = None
    fit_kappa_c: bool = False
    every: int = 1
    rate_hz: float | None = None
    processed: bool = False
    depth_mm: float | None = None
    depth_axis: str = "y"
    depth_resolution_mm: float = 0.0
    reference_nm: np.ndarray | None = None
    reference_source: str = "reference"
    reference_samples: int = 200
    frame_id: str = "needle"
    topics: Topics = field(default_factory=Topics)
    storage: str | None = None
    entry_stiffness_nmm_per_rad: float | None = None
    entry_stiffness_sd_nmm_per_rad: float | None = None
    theta0_sd_deg: float | None = None
    error_bar_scale: float | None = None


@dataclass(frozen=True)
class TruthComparison:
    """One ground-truth message against the shape of its sample."""

    stamp_ns: int
    sample: int
    depth_mm: float
    errors: object  # needleshape.evaluate.ShapeErrors


@dataclass(frozen=True)
class SenseReport:
    """What :func:`sense_bag` did.

    Attributes
    ----------
    output : Path
    samples : int
        Wavelength messages in the bag.
    shapes : int
        Shapes written.
    reference : str
        Where the reference came from.
    no_shape : dict
        Reason -> number of selected samples without a shape (nothing is written for them).
    first_no_shape : dict
        Reason -> the first such sample (0-based).
    tip_radius95 : int
        ``tip_radius95`` messages written (the method's error bar, when it has one).
    dropped : dict
        Input topic -> messages not copied because the output rewrites that topic.
    truth : list of TruthComparison
    unpaired_truth : int
        Ground-truth messages with no sample within :data:`MAX_TRUTH_GAP_S` (or no shape).
    """

    output: Path
    samples: int
    shapes: int
    reference: str
    no_shape: dict
    first_no_shape: dict
    tip_radius95: int
    dropped: dict
    truth: list
    unpaired_truth: int


# ------------------------------------------------------------------------------------------- shaper
class _Shaper:
    """Wavelengths -> grid -> curvatures -> shape, one sample at a time (the method's stream)."""

    def __init__(self, needle, options: SenseOptions) -> None:
        from .. import methods

        self.needle, self.o = needle, options
        self.decoder = None
        self.reference = None
        self.window_nm = 4.0
        opts = {"ds_mm": options.ds_mm, "theta0_deg": options.theta0_deg}
        tissue, rotations = options.tissue, options.rotations
        if tissue is not None or rotations is not None:
            from .. import tissue as tm

            def intrinsic_for_depth(depth_mm):
                return tm.model_kwargs(depth_mm, tissue, rotations=rotations, theta0_deg=options.theta0_deg,
                                       fit_kappa_c=options.fit_kappa_c)["intrinsic"]

            opts["intrinsic_for_depth"] = intrinsic_for_depth
            if tissue is not None and not options.fit_kappa_c:
                opts["kappa_c"] = tissue.kappa_c
        from ..entry import check_stated

        check_stated(options.method, options.entry_stiffness_nmm_per_rad, options.entry_stiffness_sd_nmm_per_rad)
        if options.entry_stiffness_nmm_per_rad is not None:
            opts["entry_stiffness_nmm_per_rad"] = options.entry_stiffness_nmm_per_rad
            opts["entry_stiffness_sd_nmm_per_rad"] = options.entry_stiffness_sd_nmm_per_rad
        if options.theta0_sd_deg is not None:  # a method without an error bar refuses it (methods.estimator)
            opts["theta0_sd_deg"] = options.theta0_sd_deg
        if options.error_bar_scale is not None:  # likewise refused by a method without an error bar
            opts["error_bar_scale"] = options.error_bar_scale
        try:
            self.stream = methods.estimator(options.method, needle, **opts)
        except NeedleShapeError as exc:
            what = " with --tissue/--rotations" if "intrinsic_for_depth" in opts else ""
            raise NeedleShapeError(f"--method {options.method}{what}: {exc}") from None

    def set_reference(self, reference_nm: np.ndarray, source: str) -> None:
        self.decoder = fbg.CurvatureDecoder(self.needle, reference_nm, reference_source=source)
        self.reference = self.decoder.reference_nm
        if self.reference.shape[1] > 1:
            spacing = np.min(np.abs(np.diff(np.sort(self.reference, axis=1), axis=1)))
            self.window_nm = float(min(4.0, 0.45 * spacing)) if spacing > 0 else 4.0
        self.stream.reset()

    def grid(self, channels: list[np.ndarray] | None, flat: np.ndarray) -> np.ndarray:
        """(n_channels, n_aa) wavelengths, NaN where a peak is lost."""
        n_ch, n_aa = self.needle.n_channels, self.needle.n_aa
        if self.o.processed:
            if channels is None:
                w = flat.reshape(n_ch, n_aa) if flat.size == n_ch * n_aa else np.full((n_ch, n_aa), np.nan)
            else:
                w = frame_to_grid(PeakFrame.from_channels(channels, 0.0), n_ch, n_aa)
            # a lost peak is 0 nm on the raw side, i.e. a shift of minus the reference: implausible here too
            return w + PROCESSED_BASE_NM
        if channels is None:
            return flat.reshape(n_ch, n_aa) if flat.size == n_ch * n_aa else np.full((n_ch, n_aa), np.nan)
        frame = PeakFrame.from_channels(channels, 0.0)
        if self.reference is not None and any(c.size != n_aa for c in channels):
            return assign_peaks(frame, self.reference, self.window_nm)
        return frame_to_grid(frame, n_ch, n_aa)

    def shape(self, grid: np.ndarray, depth_mm: float):
        """(result or None, curvatures (n_aa, 2) 1/mm, reason when there is no shape)."""
        curv = self.decoder(grid)
        try:
            res = self.stream.update(curv, depth_mm)
            if self.o.rotations is not None:  # the fit ran in the needle's turned frame
                from ..tissue import to_insertion_frame

                res = to_insertion_frame(res, self.o.rotations)
        except NeedleShapeError as exc:
            return None, curv, _reason(str(exc))
        except (ValueError, FloatingPointError, ZeroDivisionError) as exc:
            return None, curv, _reason(str(exc))
        if not res.converged:
            return None, curv, _reason(res.message or "did not converge")
        if not (np.all(np.isfinite(res.positions_mm)) and np.all(np.isfinite(res.frames))):
            return None, curv, "non-finite shape"
        return res, curv, ""


def _reason(text: str) -> str:
    # one reason per kind of failure (numbers vary from sample to sample)
    return re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", " ".join(text.split()))[:120]


# ------------------------------------------------------------------------------------------- scan
@dataclass
class _Scan:
    wl_topic: str
    wl_times: np.ndarray
    stage_times: np.ndarray
    stage_depths: np.ndarray
    truth: list  # (stamp_ns, positions (N, 3))
    first: object  # first wavelength message


def _check_type(path, reader, topic: str, expected: str, required: bool, what: str) -> list:
    cons = [c for c in reader.connections if c.topic == topic]
    if not cons:
        if required:
            present = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            raise InputFileError(f"{path}: no topic {topic} ({what}, {expected}); topics in the bag: {present}")
        return []
    wrong = sorted({c.msgtype for c in cons if c.msgtype != expected})
    if wrong:
        raise InputFileError(f"{path}: {topic} is {', '.join(wrong)}, expected {expected} ({what})")
    return cons


def _scan(path: Path, needle, o: SenseOptions) -> _Scan:
    t = o.topics
    wl_topic = t.processed if o.processed else t.raw
    axis = "xyz".index(o.depth_axis)
    with open_bag(path) as reader:
        wl = _check_type(path, reader, wl_topic, FLOAT64_MULTI_ARRAY, True,
                         "wavelength shifts" if o.processed else "peak wavelengths")
        stage = _check_type(path, reader, t.stage, POSE_STAMPED, o.depth_mm is None, "insertion stage")
        gt = _check_type(path, reader, t.gt_shape, POSE_ARRAY, False, "ground truth")
        wl_times, stage_t, stage_d, truth, first = [], [], [], [], None
        for con, ns, raw in messages(reader, path, wl + stage + gt):
            if con.topic == wl_topic:
                if first is None:
                    first = deserialize(reader, path, con, raw)
                wl_times.append(ns)
            elif con.topic == t.stage:
                msg = deserialize(reader, path, con, raw)
                p = msg.pose.position
                stage_t.append(ns)
                stage_d.append(float((p.x, p.y, p.z)[axis]))
            else:
                msg = deserialize(reader, path, con, raw)
                truth.append((rm.stamp_ns(msg.header.stamp), rm.positions_of(msg)))
    if first is None:
        raise InputFileError(f"{path}: {wl_topic}: no messages")
    if o.depth_mm is None and not stage_t:
        raise DepthError(f"{path}: {t.stage}: no insertion stage messages; give --depth")
    _check_layout(path, wl_topic, first, needle)
    wt = np.asarray(wl_times, np.int64)
    if wt.min() < 0 or wt.max() >= 2**31 * 10**9:  # a header stamp holds int32 seconds
        raise InputFileError(f"{path}: {wl_topic}: log times outside 1970-2038 (a damaged bag?)")
    d = np.asarray(stage_d, dtype=float)
    if d.size and not np.all(np.isfinite(d)):
        raise DepthError(f"{path}: {t.stage}: non-finite stage positions")
    return _Scan(wl_topic, wt, np.asarray(stage_t, np.int64), d, truth, first)


def _check_layout(path, topic, msg, needle) -> None:
    where = f"{path}: {topic}"
    chans = rm.channels_of(msg, where)
    n_ch, n_aa = needle.n_channels, needle.n_aa
    total = sum(c.size for c in chans) if chans is not None else np.asarray(msg.data).size - int(msg.layout.data_offset)
    if chans is not None and len(chans) != n_ch:
        raise InputFileError(f"{where}: {len(chans)} channels in the message, the needle has {n_ch}")
    if total != n_ch * n_aa:
        raise InputFileError(f"{where}: {total} wavelengths in the first message, the needle has {n_ch * n_aa} "
                             f"({n_ch} channels x {n_aa} AAs)")


# ------------------------------------------------------------------------------------------- selection
def _selection(scan: _Scan, n_ref: int, o: SenseOptions) -> tuple[np.ndarray, dict]:
    """Selected samples (bool mask) and {sample: [truth indices]} of the ground truth."""
    t = scan.wl_times
    n = t.size
    sel = np.zeros(n, dtype=bool)
    if o.rate_hz is not None:
        step = int(round(1e9 / o.rate_hz))
        nxt = None
        for i in range(n_ref, n):
            if nxt is None or t[i] >= nxt:
                sel[i] = True
                nxt = t[i] + step
    else:
        sel[n_ref::o.every] = True
    paired: dict[int, list[int]] = {}
    if n > n_ref:
        tt = t[n_ref:]
        for k, (stamp_ns, _) in enumerate(scan.truth):
            j = int(np.searchsorted(tt, stamp_ns))
            cands = [c for c in (j - 1, j) if 0 <= c < tt.size]
            best = min(cands, key=lambda c: abs(int(tt[c]) - stamp_ns))
            if abs(int(tt[best]) - stamp_ns) <= MAX_TRUTH_GAP_S * 1e9:
                paired.setdefault(best + n_ref, []).append(k)
                sel[best + n_ref] = True
    return sel, paired


def _depths(scan: _Scan, o: SenseOptions) -> np.ndarray:
    """Depth of each sample (NaN before the first stage message)."""
    if o.depth_mm is not None:
        return np.full(scan.wl_times.size, float(o.depth_mm))
    k = np.searchsorted(scan.stage_times, scan.wl_times, side="right") - 1
    d = np.where(k >= 0, scan.stage_depths[np.maximum(k, 0)], np.nan)
    if o.depth_resolution_mm > 0:
        d = np.round(d / o.depth_resolution_mm) * o.depth_resolution_mm
    return d


def _reference_count(scan: _Scan, o: SenseOptions, path, needle) -> int:
    """Samples that go into the reference capture (0 when a reference is given)."""
    if o.processed or o.reference_nm is not None or needle.reference_wavelengths_nm is not None:
        return 0
    t_move = np.inf
    if o.depth_mm is None and scan.stage_depths.size:
        moved = np.nonzero(np.abs(scan.stage_depths - scan.stage_depths[0]) > STAGE_STILL_MM)[0]
        if moved.size:
            t_move = scan.stage_times[moved[0]]
    still = int(np.count_nonzero(scan.wl_times < t_move))
    if still == 0:
        raise InputFileError(f"{path}: {scan.wl_topic}: no samples before the stage moves to take the reference from; "
                             "give --reference or a needle file with reference wavelengths")
    return min(o.reference_samples, still)


# ------------------------------------------------------------------------------------------- main
def sense_bag(bag: str | Path, needle, output: str | Path, options: SenseOptions,
              progress: Callable[[int, int], None] | None = None, inputs=()) -> SenseReport:
    """Recompute the shapes of a bag and write them, with a copy of the input, to a new bag.

    Parameters
    ----------
    bag : path
        rosbag2 folder (or a bare ``.db3`` / ``.mcap`` file).
    needle : Needle
    output : path
        New bag folder (must not exist); written under a temporary name, renamed when complete.
    options : SenseOptions
    progress : callable(done, total), optional
        Called before each wavelength sample (``done`` samples finished) and once at the end.
    inputs : paths
        Other input files (needle, reference, ...) that the output must not overwrite.

    Returns
    -------
    SenseReport

    Raises
    ------
    NeedleShapeError
        Bad input (named with the bag and topic); nothing is left at ``output`` then.
    """
    from .. import evaluate as ev

    path = Path(bag)
    o = options
    from .. import methods

    if o.method not in methods.METHODS:
        raise NeedleShapeError(f"--method {o.method!r}: one of {', '.join(methods.METHODS)}")
    if o.every < 1:
        raise NeedleShapeError(f"--every {o.every}: must be >= 1")
    if o.rate_hz is not None and not (math.isfinite(o.rate_hz) and o.rate_hz > 0):
        raise NeedleShapeError(f"--rate {o.rate_hz}: must be > 0 Hz")
    storage = o.storage or storage_of(path)
    scan = _scan(path, needle, o)
    n_ref = _reference_count(scan, o, path, needle)
    selected, paired = _selection(scan, n_ref, o)
    depths = _depths(scan, o)
    shaper = _Shaper(needle, o)
    if o.processed:
        shaper.set_reference(np.full((needle.n_channels, needle.n_aa), PROCESSED_BASE_NM), "processed shifts")
        ref_text = f"{scan.wl_topic} (shifts against the interrogator node's reference)"
    elif o.reference_nm is not None:
        shaper.set_reference(o.reference_nm, o.reference_source)
        ref_text = o.reference_source
    elif needle.reference_wavelengths_nm is not None:
        shaper.set_reference(needle.reference_wavelengths_nm, needle.source)
        ref_text = f"{needle.source} (reference wavelengths)"
    else:
        ref_text = f"the first {n_ref} samples of {scan.wl_topic}, before the stage moved"
    t = o.topics
    out_topics = t.outputs
    no_shape: Counter = Counter()
    first_no_shape: dict[str, int] = {}
    dropped: Counter = Counter()
    truth: list[TruthComparison] = []
    shapes = radius = 0
    capture: list[np.ndarray] = []
    n = scan.wl_times.size

    def fail(i: int, reason: str) -> None:
        no_shape[reason] += 1
        first_no_shape.setdefault(reason, i)

    writer = BagWriter(output, storage, inputs=[path, *inputs], what="needleshape bag sense")
    try:
        with open_bag(path) as reader:
            for c in reader.connections:
                if c.topic in out_topics:
                    continue
                _copy_connection(writer, c, path)
            for topic, msgtype in out_topics.items():
                if topic != t.tip_radius95:  # added with its first message: most methods give none
                    writer.add_topic(topic, msgtype)
            i = -1
            for con, ns, raw in messages(reader, path, reader.connections):
                if con.topic in out_topics:
                    dropped[con.topic] += 1
                    continue
                writer.write_raw(con.topic, ns, raw)
                if con.topic != scan.wl_topic:
                    continue
                i += 1
                if progress is not None:
                    progress(i, n)  # before sample i
                if i >= n:
                    raise InputFileError(f"{path}: {scan.wl_topic}: more messages than on the first read (bag changed?)")
                if i >= n_ref and not selected[i]:
                    continue
                where = f"{path}: {scan.wl_topic}: sample {i}"
                try:
                    msg = deserialize(reader, path, con, raw)
                    chans = rm.channels_of(msg, where)
                except InputFileError:  # one damaged sample: no shape for it, counted
                    fail(i, "the message does not decode or its layout does not add up")
                    continue
                flat = np.asarray(msg.data, dtype=float)[int(msg.layout.data_offset):]
                if i < n_ref:
                    capture.append(shaper.grid(chans, flat))
                    continue
                if shaper.decoder is None:  # the capture ends here (a sample that did not decode is left out)
                    _finish_capture(shaper, capture, path, scan.wl_topic, ref_text)
                grid = shaper.grid(chans, flat)
                depth = float(depths[i])
                if not math.isfinite(depth):
                    fail(i, f"before the first message on {t.stage}")
                    continue
                res, curv, reason = shaper.shape(grid, depth)
                if res is None:
                    fail(i, reason)
                    continue
                writer.write(t.shape, ns, rm.shape_message(res, ns, o.frame_id))
                writer.write(t.curvatures, ns, rm.curvatures_message(curv))
                writer.write(t.kappac, ns, rm.float64_array(np.atleast_1d(res.kappa_c)))
                writer.write(t.winit, ns, rm.float64_array(res.w_init))
                r95 = float(res.tip_radius95_mm)
                if math.isfinite(r95):  # NaN: the method computed no error bar; nothing is published
                    writer.add_topic(t.tip_radius95, out_topics[t.tip_radius95])
                    writer.write(t.tip_radius95, ns, rm.float64(r95))
                    radius += 1
                shapes += 1
                for k in paired.get(i, ()):
                    stamp_ns, pts = scan.truth[k]
                    try:
                        with np.errstate(all="ignore"):
                            errs = ev.compare(res.positions_mm, ev.Truth(pts, source=f"{t.gt_shape}@{stamp_ns}"),
                                              s_mm=res.s_mm, method=o.method)
                    except InputFileError:
                        continue
                    truth.append(TruthComparison(stamp_ns, i, depth, errs))
        if progress is not None:
            progress(n, n)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    return SenseReport(writer.path, n, shapes, ref_text, dict(no_shape), first_no_shape, radius, dict(dropped),
                       truth, len(scan.truth) - len(truth))


def _finish_capture(shaper: _Shaper, capture: list, path, topic: str, ref_text: str) -> None:
    if not capture:
        raise InputFileError(f"{path}: {topic}: no sample of the reference capture could be read; give --reference")
    with np.errstate(all="ignore"):
        ref = fbg.average(np.array(capture), source=str(path))
    if not np.all(np.isfinite(ref)):
        raise InputFileError(f"{path}: {topic}: a grating is lost in all {len(capture)} samples of the reference "
                             "capture; give --reference")
    shaper.set_reference(ref, ref_text)


def _copy_connection(writer: BagWriter, con, path) -> None:
    from rosbags.interfaces import MessageDefinitionFormat

    ext = con.ext
    fmt = getattr(ext, "serialization_format", "cdr")
    qos = getattr(ext, "offered_qos_profiles", ())
    if isinstance(qos, str):  # older bags keep the QoS as YAML text
        qos = ()
    try:
        if con.msgdef.format == MessageDefinitionFormat.MSG and con.msgdef.data and con.digest:
            writer.add_topic(con.topic, con.msgtype, msgdef=con.msgdef.data, rihs01=con.digest,
                             serialization_format=fmt, qos=qos)
        else:  # no (or an IDL) definition in the bag: the standard one
            writer.add_topic(con.topic, con.msgtype, serialization_format=fmt, qos=qos)
    except Exception as exc:
        raise InputFileError(f"{path}: {con.topic}: type {con.msgtype} cannot be copied "
                             f"({' '.join(str(exc).split())[:120] or type(exc).__name__})") from None


# ------------------------------------------------------------------------------------------- report
def depth_table(truth: list[TruthComparison], digits: int = 3) -> list[dict]:
    """Per-depth statistics of the comparisons: depth (mm, to 0.1), n, tip error and RMSE mean/std."""
    from ..evaluate import Stat

    groups: dict[float, list] = {}
    for c in truth:
        groups.setdefault(round(c.depth_mm, 1), []).append(c.errors)
    rows = []
    for depth in sorted(groups):
        es = groups[depth]
        rows.append({"depth_mm": depth, "n": len(es),
                     "tip_error_mm": Stat.of(e.tip_error_mm for e in es),
                     "rmse_mm": Stat.of(e.rmse_mm for e in es),
                     "tip_distance_mm": Stat.of(e.tip_distance_mm for e in es)})
    return rows


def depth_markdown(truth: list[TruthComparison], title: str, digits: int = 4) -> str:
    """A markdown table of :func:`depth_table` (``mean ± std``), like ``evaluate``'s."""
    lines = [f"**{title}**", "", "| depth [mm] | n | Tip error [mm] | RMSE [mm] | Tip distance [mm] |",
             "| ---: | ---: | ---: | ---: | ---: |"]
    for r in depth_table(truth):
        lines.append(f"| {r['depth_mm']:g} | {r['n']} | {r['tip_error_mm'].format(digits)} | "
                     f"{r['rmse_mm'].format(digits)} | {r['tip_distance_mm'].format(digits)} |")
    return "\n".join(lines) + "\n"


def depth_csv(truth: list[TruthComparison]) -> str:
    import csv
    import io

    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    keys = ("tip_error_mm", "rmse_mm", "tip_distance_mm")
    w.writerow(["depth_mm", "n"] + [f"{k}_{s}" for k in keys for s in ("mean", "std")])
    for r in depth_table(truth):
        w.writerow([f"{r['depth_mm']:g}", r["n"]] + [f"{getattr(r[k], s):.6g}" for k in keys for s in ("mean", "std")])
    return out.getvalue()


def errors_csv(truth: list[TruthComparison]) -> str:
    """One row per ground-truth message: its stamp, the paired sample, depth and every metric."""
    from ..evaluate import errors_csv as ev_errors_csv

    body = ev_errors_csv([c.errors for c in truth], [str(c.stamp_ns) for c in truth]).splitlines()
    rows = [body[0].replace("label,", "truth_stamp_ns,sample,depth_mm,", 1)]
    for c, line in zip(truth, body[1:]):
        stamp, rest = line.split(",", 1)
        rows.append(f"{stamp},{c.sample},{c.depth_mm:g},{rest}")
    return "\n".join(rows) + "\n"
