"""Recording of a live session to HDF5, and its offline replay.

HDF5 (through h5py) because a session is a set of long numeric arrays appended at 1 kHz that
must be readable by anyone (MATLAB, h5py, HDFView) and that compress well; chunked, resizable
datasets take appends cheaply. The file is written as ``FILE.partial`` and flushed every few
hundred milliseconds, so a crash loses at most the last block and leaves no file under the final
name; :meth:`Recorder.close` renames it into place. :func:`replay` accepts both.

Layout (``n`` raw samples, ``m`` shapes, ``p`` peaks in all)::

    /raw/timestamp_s   (n,)  f8   instrument time stamp
    /raw/host_time_s   (n,)  f8   host wall clock at receipt (time.time())
    /raw/n_channels    (n,)  i1   channels in the frame
    /raw/counts        (n, 16) i2 peaks per channel
    /raw/peak_offset   (n,)  i8   start of the sample's peaks in /raw/peaks_nm
    /raw/peaks_nm      (p,)  f8   every peak, as received
    /raw/depth_mm      (n,)  f8   depth used (NaN: none available)
    /raw/theta0_deg    (n,)  f8   theta0 from the depth source (NaN: default)
    /raw/depth_stale   (n,)  ?    depth held
    /raw/reconnected   (n,)  ?    first sample after a reconnection
    /shapes/index      (m,)  i8   raw sample of the shape
    /shapes/depth_mm, /shapes/theta0_deg, /shapes/latency_s (m,) f8
    /shapes/tip_mm     (m, 3) f8
    /shapes/eta        (m, k) f8  [omega_init (1/mm), kappa_c (1/mm) per layer]: k = 3 + layers
    /shapes/curvatures (m, n_aa, 2) f8  measured, 1/mm
    /shapes/flags      (m,)  u4   bit mask, see needleshape.live.pipeline.FLAGS
    /events            (e,)  str  JSON lines: connections, reference captures (with sample index)
    /references        (r, n_channels, n_aa) f8 and /references_index (r,) i8

Root attributes: ``needle`` (the needle as JSON, own format), ``config`` (pipeline settings as
JSON), ``format`` = ``needleshape-live-recording``, ``version``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import check_output_path
from ..errors import InputFileError, NeedleShapeError
from ..interrogators.frame import PeakFrame
from .pipeline import DepthReading, LiveShape, ShapePipeline, flags_to_mask

FORMAT = "needleshape-live-recording"
VERSION = 1
MAX_CHANNELS = 16


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - depends on the environment
        raise NeedleShapeError("recording needs h5py: pip install needleshape[live]") from None
    return h5py


class Recorder:
    """Append raw samples, shapes and events of a session to an HDF5 file.

    Parameters
    ----------
    path : path-like
        Final file name; data go to ``path + '.partial'`` until :meth:`close`.
    needle : Needle
    config : dict
        Pipeline settings (JSON-serialisable) needed to replay.
    inputs : paths that must not be overwritten (e.g. the needle file).
    """

    def __init__(self, path, needle, config: dict, *, n_eta: int = 4, inputs=()) -> None:
        h5py = _h5py()
        self.path = check_output_path(path, inputs)
        if not self.path.parent.is_dir() and str(self.path.parent):
            raise NeedleShapeError(f"{self.path}: output folder {self.path.parent} does not exist")
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.file = h5py.File(self.partial, "w")
        self.file.attrs["format"] = FORMAT
        self.file.attrs["version"] = VERSION
        self.file.attrs["needle"] = json.dumps(needle.to_dict())
        self.file.attrs["config"] = json.dumps(config)
        n_aa, n_ch = needle.n_aa, needle.n_channels
        self._specs = {
            "raw/timestamp_s": ((), "f8"), "raw/host_time_s": ((), "f8"), "raw/n_channels": ((), "i1"),
            "raw/counts": ((MAX_CHANNELS,), "i2"), "raw/peak_offset": ((), "i8"), "raw/peaks_nm": ((), "f8"),
            "raw/depth_mm": ((), "f8"), "raw/theta0_deg": ((), "f8"), "raw/depth_stale": ((), "?"),
            "raw/reconnected": ((), "?"),
            "shapes/index": ((), "i8"), "shapes/depth_mm": ((), "f8"), "shapes/theta0_deg": ((), "f8"),
            "shapes/latency_s": ((), "f8"), "shapes/tip_mm": ((3,), "f8"), "shapes/eta": ((n_eta,), "f8"),
            "shapes/curvatures": ((n_aa, 2), "f8"), "shapes/flags": ((), "u4"),
            "references": ((n_ch, n_aa), "f8"), "references_index": ((), "i8"),
        }
        for name, (shape, dtype) in self._specs.items():
            self.file.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                     chunks=(1024, *shape) if name != "raw/peaks_nm" else (8192,))
        self.file.create_dataset("events", shape=(0,), maxshape=(None,), dtype=h5py.string_dtype(), chunks=(64,))
        self._buf: dict[str, list] = {name: [] for name in self._specs}
        self._events: list[str] = []
        self._n_peaks = 0
        self._n_eta = n_eta
        self.samples = 0
        self.shapes = 0
        self.closed = False

    def add_sample(self, frame: PeakFrame, depth: DepthReading | None, host_time_s: float, reconnected: bool) -> None:
        b = self._buf
        counts = np.zeros(MAX_CHANNELS, dtype=np.int16)
        k = min(frame.counts.size, MAX_CHANNELS)
        counts[:k] = frame.counts[:k]
        b["raw/timestamp_s"].append(frame.timestamp_s)
        b["raw/host_time_s"].append(host_time_s)
        b["raw/n_channels"].append(k)
        b["raw/counts"].append(counts)
        b["raw/peak_offset"].append(self._n_peaks)
        peaks = frame.wavelengths_nm[: int(counts.sum())]
        b["raw/peaks_nm"].extend(peaks.tolist())
        self._n_peaks += peaks.size
        b["raw/depth_mm"].append(np.nan if depth is None else depth.depth_mm)
        b["raw/theta0_deg"].append(np.nan if depth is None or depth.theta0_deg is None else depth.theta0_deg)
        b["raw/depth_stale"].append(bool(depth is not None and depth.stale))
        b["raw/reconnected"].append(bool(reconnected))
        self.samples += 1

    def add_shape(self, shape: LiveShape) -> None:
        b = self._buf
        eta = np.full(self._n_eta, np.nan)
        e = shape.eta[: self._n_eta]
        eta[: e.size] = e
        b["shapes/index"].append(shape.index)
        b["shapes/depth_mm"].append(shape.depth_mm)
        b["shapes/theta0_deg"].append(shape.theta0_deg)
        b["shapes/latency_s"].append(shape.latency_s)
        b["shapes/tip_mm"].append(shape.tip_mm)
        b["shapes/eta"].append(eta)
        b["shapes/curvatures"].append(shape.curvatures)
        b["shapes/flags"].append(flags_to_mask(shape.flags))
        self.shapes += 1

    def add_reference(self, index: int, reference_nm: np.ndarray) -> None:
        self._buf["references"].append(np.asarray(reference_nm, float))
        self._buf["references_index"].append(int(index))

    def add_event(self, kind: str, index: int, **detail) -> None:
        self._events.append(json.dumps({"event": kind, "index": int(index), **detail}))

    def take(self) -> tuple[dict, list]:
        """Hand over the rows buffered so far (cheap: swaps the buffers), for :meth:`write`.

        A session calls this in its event loop and :meth:`write` in a worker thread, so that
        the HDF5 writes do not hold up the samples (only one thread ever touches the file).
        """
        rows, events = self._buf, self._events
        self._buf = {name: [] for name in self._specs}
        self._events = []
        return rows, events

    def write(self, taken: tuple[dict, list]) -> None:
        """Append rows from :meth:`take` to the file and flush it to disk."""
        rows_by_name, events = taken
        for name, rows in rows_by_name.items():
            if not rows:
                continue
            ds = self.file[name]
            n = ds.shape[0]
            ds.resize(n + len(rows), axis=0)
            ds[n:] = np.asarray(rows, dtype=ds.dtype)
        if events:
            ds = self.file["events"]
            n = ds.shape[0]
            ds.resize(n + len(events), axis=0)
            ds[n:] = events
        self.file.flush()

    def flush(self) -> None:
        """Write the buffered rows and flush the file to disk."""
        self.write(self.take())

    def close(self) -> Path:
        """Flush, close and move the file to its final name."""
        if not self.closed:
            self.flush()
            self.file.close()
            os.replace(self.partial, self.path)
            self.closed = True
        return self.path


@dataclass(frozen=True)
class ReplayResult:
    """Shapes recomputed from a recording, next to the recorded ones.

    Attributes
    ----------
    shapes : list of LiveShape
        Recomputed, in order.
    recorded_index, recorded_tip_mm : ndarray (m,), (m, 3)
        What the live session published.
    max_tip_difference_mm : float
        Largest distance between a recomputed and a recorded tip (NaN-free shapes only), mm.
    needle : Needle
    n_samples : int
    events : list of dict
    """

    shapes: list
    recorded_index: np.ndarray
    recorded_tip_mm: np.ndarray
    max_tip_difference_mm: float
    needle: object
    n_samples: int
    events: list


def _frames(raw) -> list[tuple[PeakFrame, DepthReading | None, bool]]:
    ts = raw["timestamp_s"][:]
    nch = raw["n_channels"][:]
    counts = raw["counts"][:]
    off = raw["peak_offset"][:]
    peaks = raw["peaks_nm"][:]
    depth = raw["depth_mm"][:]
    theta = raw["theta0_deg"][:]
    stale = raw["depth_stale"][:]
    rec = raw["reconnected"][:]
    out = []
    for i in range(ts.size):
        c = counts[i, : nch[i]].astype(np.int64)
        frame = PeakFrame(float(ts[i]), c, peaks[off[i] : off[i] + int(c.sum())].astype(float))
        reading = None if np.isnan(depth[i]) else DepthReading(
            float(depth[i]), None if np.isnan(theta[i]) else float(theta[i]), bool(stale[i]))
        out.append((frame, reading, bool(rec[i])))
    return out


def replay(path: str | os.PathLike) -> ReplayResult:
    """Recompute every shape of a recording with the same pipeline and settings.

    Raises
    ------
    InputFileError
        If the file is missing or not a needleshape live recording.
    """
    from ..needle import Needle

    h5py = _h5py()
    path = str(path)
    if not os.path.exists(path) and os.path.exists(path + ".partial"):
        path += ".partial"  # the session did not end cleanly: replay what was flushed
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise InputFileError(f"{path}: recording not found") from None
    except OSError as exc:
        raise InputFileError(f"{path}: not an HDF5 recording ({exc})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise InputFileError(f"{path}: not a needleshape live recording")
        try:
            needle = Needle.from_dict(json.loads(f.attrs["needle"]), source=path)
            config = json.loads(f.attrs["config"])
            samples = _frames(f["raw"])
            events = [json.loads(e) for e in f["events"].asstr()[:]]
            rec_index = f["shapes/index"][:]
            rec_tip = f["shapes/tip_mm"][:]
        except (KeyError, ValueError, TypeError) as exc:
            raise InputFileError(f"{path}: incomplete recording ({exc})") from None
    try:
        pipeline = ShapePipeline.from_config(needle, config)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(f"{path}: unusable pipeline settings ({exc})") from None
    if config.get("initial_reference_nm") is None and not pipeline.capturing:
        pipeline.capture_reference()
    captures = {e["index"]: e.get("n_samples") for e in events if e["event"] == "capture_reference"}
    shapes = []
    for i, (frame, reading, reconnected) in enumerate(samples):
        if i in captures:
            pipeline.capture_reference(captures[i])
        if reading is None:
            if pipeline.capturing:
                pipeline.process(frame, DepthReading(float(needle.length_mm)))
            else:
                pipeline.samples += 1
            continue
        shape = pipeline.process(frame, reading, reconnected=reconnected)
        if shape is not None:
            shapes.append(shape)
    diff = np.nan
    by_index = {s.index: s for s in shapes}
    d = [np.linalg.norm(by_index[i].tip_mm - t) for i, t in zip(rec_index, rec_tip)
         if i in by_index and np.all(np.isfinite(t))]
    if d:
        diff = float(np.max(d))
    return ReplayResult(shapes, rec_index, rec_tip, diff, needle, len(samples), events)
