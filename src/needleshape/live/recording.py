"""The recording of a live session: an HDF5 file written by :class:`Recorder`, read back by
:class:`RecordingReader`.

HDF5 (through h5py) because a session is a set of long numeric arrays appended at 1 kHz that
must be readable by anyone (MATLAB, h5py, HDFView) and that compress well; chunked, resizable
datasets take appends cheaply. The file is written as ``FILE.partial`` and flushed every few
hundred milliseconds, so a crash loses at most the last block and leaves no file under the final
name; :meth:`Recorder.close` renames it into place. :func:`needleshape.live.replay.replay` reads both.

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
JSON), ``format`` = ``needleshape-live-recording``, ``version``, and ``finished`` (True, written by
:meth:`Recorder.close`; absent from a file whose session did not end).

Recordings never lose data (a session cannot be recomputed):

- ``FILE`` is never overwritten: :func:`check_target` refuses an existing one, and
  :meth:`Recorder.close` links the finished file into place, which fails rather than replace a
  ``FILE`` that appeared meanwhile (the data then stay in ``FILE.partial``).
- A ``FILE.partial`` left by a session that did not end (crash, SIGKILL, power loss) is moved aside
  to ``STEM.unfinished-<its UTC time>SUFFIX.partial``, never truncated, and the new name is logged
  (``needleshape live`` prints it). One still being written by a running session (HDF5's file lock)
  is refused.
- ``FILE`` and ``FILE.partial`` are checked against every input of the session and against
  special files (FIFO, device, socket, symlink) before anything starts.
- The finished file is fsynced before its rename, and the folder after it.

Reading an untrusted file: :class:`RecordingReader` checks every dataset it reads before reading
it (hard links inside the file only: no soft or external links; no external storage, no virtual
datasets; the expected kind of number and shape; declared sizes no larger than the file itself,
or 100 times it when compressed; chunks of at most 64 MB), then reads in blocks of bounded size, checking the values
(channel and peak counts, the chain of peak offsets, shape indices) as it goes. Anything wrong is an
:class:`~needleshape.errors.InputFileError` naming the file and the dataset or attribute.
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from .._io import _kind, check_outputs, parse_json
from ..errors import InputFileError, NeedleShapeError, OutputError
from ..interrogators.frame import PeakFrame
from ..methods import METHODS
from .pipeline import MAX_REFERENCE_SAMPLES, DepthReading, LiveShape, flags_to_mask

log = logging.getLogger(__name__)

FORMAT = "needleshape-live-recording"
VERSION = 1
MAX_CHANNELS = 16
#: Peaks a channel may report in one sample (the Hyperion's counts are 16-bit).
MAX_PEAKS_PER_CHANNEL = 32767
#: A compressed dataset may declare at most this many times the file's size.
MAX_COMPRESSION = 100
_MAX_ATTR_CHARS = 1 << 20    # needle and config JSON: a few kB in practice
_MAX_EVENT_CHARS = 1 << 16
ROWS_PER_BLOCK = 4096        # samples read at once
PEAKS_PER_BLOCK = 1 << 20    # peaks read at once (8 MB)
MAX_CHUNK_BYTES = 64 << 20   # the writer's chunks are 64 kB; h5repack's default is 1 MB


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - depends on the environment
        raise NeedleShapeError("recording needs h5py: pip install needleshape[live]") from None
    return h5py


def partial_path(path: str | os.PathLike) -> Path:
    """``FILE.partial``: where the recording ``FILE`` is written until its session ends."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


# -- the target of a recording ---------------------------------------------------------------------------
def _special(mode: int) -> str | None:
    # _io's names for special files, and a folder: a recording target must be a regular file
    return "a folder" if stat.S_ISDIR(mode) else _kind(mode)


def _lstat(path: Path) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise OutputError(f"{path}: cannot check the recording target ({exc.strerror})") from None


def _in_use(partial: Path) -> bool:
    """Whether a running session holds ``partial`` open for writing (HDF5's file lock)."""
    h5py = _h5py()
    try:
        h5py.File(partial, "r", locking="best-effort").close()
    except BlockingIOError:
        return True
    except Exception:  # not (yet) an HDF5 file, e.g. cut off right after its creation: not locked
        return False
    return False


def check_target(path: str | os.PathLike, inputs: Sequence[str | os.PathLike | None] = ()) -> Path:
    """Check where a recording will go, before anything starts; creates and moves nothing.

    Parameters
    ----------
    path : path-like
        The recording ``FILE`` (written as ``FILE.partial`` until the session ends).
    inputs : paths
        Every file the session reads (needle, reference, depth schedule, tissue, rotations, ...);
        ``None`` and names that are not files are skipped.

    Returns
    -------
    Path

    Raises
    ------
    OutputError
        If ``FILE`` exists (a recording is never overwritten), ``FILE`` or ``FILE.partial`` is an
        input (:func:`needleshape._io.check_outputs`) or a special file (FIFO, device, socket,
        symlink, folder), ``FILE.partial`` is being written by a running session, or the folder is
        missing or not writable.
    """
    path = Path(path)
    partial = partial_path(path)
    for target, what in ((path, "the recording"), (partial, "its working file")):
        st = _lstat(target)
        if st is not None and _special(st.st_mode):
            raise OutputError(f"--record {path}: {what} {target} is {_special(st.st_mode)}; a recording is "
                              "written to a new regular file only")
    try:  # inputs (same path or same inode), the folder (exists, takes a new file)
        check_outputs(list(inputs), [path, partial])
    except OutputError as exc:
        raise OutputError(f"--record {path}: {exc}") from None
    if os.path.lexists(path):
        raise OutputError(f"--record {path}: exists; a recording is never overwritten: give a new name")
    if os.path.lexists(partial) and _in_use(partial):
        raise OutputError(f"--record {path}: {partial} is being written by a running session")
    return path


def _move_aside(partial: Path) -> Path:
    """Give a previous session's ``FILE.partial`` a free name of its own (never replacing a file)."""
    final = Path(str(partial)[: -len(".partial")])
    try:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(os.lstat(partial).st_mtime))
    except OSError:
        stamp = "unknown-time"
    for k in range(1, 10_000):
        tag = stamp if k == 1 else f"{stamp}-{k}"
        new = final.with_name(f"{final.stem}.unfinished-{tag}{final.suffix}.partial")
        try:
            os.link(partial, new)  # fails if the name is taken: nothing is ever replaced
        except FileExistsError:
            continue
        except OSError:  # no hard links on this file system
            if os.path.lexists(new):
                continue
            os.rename(partial, new)
            return new
        os.unlink(partial)
        return new
    raise OutputError(f"{partial}: no free name to move this unfinished recording aside")


def _fsync(path: Path, *, folder: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if folder else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems do not sync folders
        pass
    finally:
        os.close(fd)


# -- writing ---------------------------------------------------------------------------------------------
class Recorder:
    """Append raw samples, shapes and events of a session to an HDF5 file.

    Parameters
    ----------
    path : path-like
        Final file name; data go to ``path + '.partial'`` until :meth:`close`. Checked by
        :func:`check_target`; a previous session's ``.partial`` is moved aside
        (:attr:`moved_aside`), never truncated.
    needle : Needle
    config : dict
        Pipeline settings (JSON-serialisable) needed to replay.
    n_eta : int
        Length of the recorded eta.
    inputs : paths that must not be overwritten (the needle file, the reference, ...).

    Attributes
    ----------
    moved_aside : Path or None
        Where a previous session's ``.partial`` went.
    final_path : Path or None
        Where the recording is after :meth:`close`: ``path``, or ``path + '.partial'`` if a file
        named ``path`` appeared meanwhile (it is not replaced).
    """

    def __init__(self, path, needle, config: dict, *, n_eta: int = 4, inputs=()) -> None:
        h5py = _h5py()
        self.path = check_target(path, inputs)
        self.partial = partial_path(self.path)
        self.moved_aside: Path | None = None
        if os.path.lexists(self.partial):
            self.moved_aside = _move_aside(self.partial)
            log.warning("%s is the unfinished recording of an earlier session: moved it to %s", self.partial,
                        self.moved_aside)
        try:
            self.file = h5py.File(self.partial, "x")  # "x": fails rather than truncate a file that appeared
        except OSError as exc:
            raise OutputError(f"--record {self.path}: cannot create {self.partial} ({exc})") from None
        self.final_path: Path | None = None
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
                                     # 4096 rows a chunk (32 k peaks): what the library keeps in memory
                                     # grows per chunk written (1024-row chunks: ~9 B per sample, +32 MB an
                                     # hour at 1 kHz); each chunk stays well under the 1 MB chunk cache
                                     chunks=(32768,) if name == "raw/peaks_nm" else
                                     (16, *shape) if name.startswith("references") else (4096, *shape))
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
        """Flush, mark finished, close, fsync and move the file to its final name (never replacing a file)."""
        if self.closed:
            return self.final_path
        self.flush()
        self.file.attrs["finished"] = True
        self.file.close()
        self.closed = True
        _fsync(self.partial)  # the data reach the disk before the name says the recording is complete
        folder = self.path.parent if str(self.path.parent) else Path(".")
        try:
            os.link(self.partial, self.path)  # fails if the name is taken: an existing file is never replaced
            os.unlink(self.partial)
            self.final_path = self.path
        except FileExistsError:
            log.warning("%s appeared during the session and is kept; the recording stays in %s", self.path, self.partial)
            self.final_path = self.partial
        except OSError:  # no hard links on this file system
            if os.path.lexists(self.path):
                log.warning("%s appeared during the session and is kept; the recording stays in %s", self.path,
                            self.partial)
                self.final_path = self.partial
            else:
                os.replace(self.partial, self.path)
                self.final_path = self.path
        _fsync(folder, folder=True)
        return self.final_path


# -- reading ---------------------------------------------------------------------------------------------
def resolve_recording(path: str | os.PathLike) -> Path:
    """The file that holds the recording ``path``: ``path`` itself or, if the session did not end
    cleanly, ``path + '.partial'``."""
    path = Path(path)
    if not os.path.lexists(path) and os.path.lexists(partial_path(path)):
        return partial_path(path)  # the session did not end cleanly: replay what was flushed
    return path


#: Dataset -> (kind of number, trailing shape) of what the reader uses. Kinds: "f" a float (integers
#: accepted), "i" an integer, "b" a bool (integers accepted, nonzero is True). None: checked later.
_RAW = {"timestamp_s": ("f", ()), "n_channels": ("i", ()), "counts": ("i", None), "peak_offset": ("i", ()),
        "depth_mm": ("f", ()), "theta0_deg": ("f", ()), "depth_stale": ("b", ()), "reconnected": ("b", ())}
_KINDS = {"f": "fiu", "i": "iu", "b": "biu"}
_TYPE_NAMES = {"f": "numbers", "i": "integers", "b": "booleans"}


class RecordingReader:
    """A live recording opened for reading, its structure checked before any data is read.

    Parameters
    ----------
    path : path-like
        The recording ``FILE`` (or ``FILE.partial`` when its session did not end: see
        :func:`resolve_recording`).

    Attributes
    ----------
    path : Path
        The file read.
    needle : Needle
    config : dict
        Pipeline settings (:meth:`needleshape.live.ShapePipeline.config`), checked.
    finished : bool
        False for the ``.partial`` of a session that did not end: its last block may be cut off,
        and the complete samples before it are read.
    n_samples, n_shapes, n_events : int
        Raw samples, recorded shapes and events declared in the file.
    captures : dict of int -> int
        Reference captures requested during the session: sample index -> samples averaged.

    Raises
    ------
    InputFileError
        If the file is missing, not a needleshape recording, or anything in it is malformed,
        naming the file and the dataset or attribute.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        h5py = self._h5py = _h5py()
        self.path = resolve_recording(path)
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            raise InputFileError(f"{path}: recording not found") from None
        except OSError as exc:
            raise InputFileError(f"{path}: cannot read the recording ({exc.strerror})") from None
        if not stat.S_ISREG(st.st_mode):
            raise InputFileError(f"{self.path}: not a regular file ({_special(st.st_mode) or 'special file'})")
        self.file_size = st.st_size
        try:
            self._f = h5py.File(self.path, "r", locking="best-effort")  # a lock conflict still raises
        except BlockingIOError:
            raise InputFileError(f"{self.path}: locked by another program (a live session still recording it?)") from None
        except Exception as exc:  # h5py raises OSError, and others on some corruptions
            raise InputFileError(f"{self.path}: not an HDF5 recording ({_short(exc)})") from None
        try:
            self._check()
        except BaseException:
            self.close()
            raise

    # -- context manager -------------------------------------------------------------------------------
    def close(self) -> None:
        try:
            self._f.close()
        except Exception:  # closing a damaged file: nothing left to save
            pass

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- structure ------------------------------------------------------------------------------------
    def _error(self, where: str, what: str) -> InputFileError:
        return InputFileError(f"{self.path}: {where}: {what}")

    def _attr(self, name: str, *, required: bool = True):
        try:
            if name not in self._f.attrs:
                if required:
                    raise self._error(f"attribute {name!r}", "missing")
                return None
            value = self._f.attrs[name]
        except InputFileError:
            raise
        except Exception as exc:
            raise self._error(f"attribute {name!r}", f"cannot be read ({_short(exc)})") from None
        return value

    def _text_attr(self, name: str) -> str:
        value = self._attr(name)
        if isinstance(value, bytes):
            try:
                value = value.decode("utf-8")
            except UnicodeDecodeError:
                raise self._error(f"attribute {name!r}", "not UTF-8 text") from None
        if not isinstance(value, str):
            raise self._error(f"attribute {name!r}", f"expected text, found {type(value).__name__}")
        if len(value) > _MAX_ATTR_CHARS:
            raise self._error(f"attribute {name!r}", f"{len(value)} characters (at most {_MAX_ATTR_CHARS})")
        return value

    def _json_attr(self, name: str) -> dict:
        # the one JSON parser (bounded nesting, numbers within float range, no NaN, unique keys)
        return parse_json(self._text_attr(name), str(self.path), f"attribute {name!r}")

    def _node(self, name: str):
        """The object at ``name`` ('a/b'), reached through hard links inside the file only."""
        h5py = self._h5py
        node = self._f
        parts = name.split("/")
        for i, part in enumerate(parts):
            here = "/".join(parts[: i + 1])
            try:
                link = node.get(part, getlink=True)
            except Exception as exc:
                raise self._error(here, f"cannot be read ({_short(exc)})") from None
            if link is None:
                raise self._error(here, "missing")
            if isinstance(link, h5py.SoftLink):
                raise self._error(here, f"is a soft link (to {link.path!r}); a recording holds its data itself")
            if isinstance(link, h5py.ExternalLink):
                raise self._error(here, f"is a link into another file ({link.filename!r}); a recording holds its "
                                        "data itself")
            if not isinstance(link, h5py.HardLink):
                raise self._error(here, "is a user-defined link; a recording holds its data itself")
            try:
                node = node[part]
            except Exception as exc:
                raise self._error(here, f"cannot be opened ({_short(exc)})") from None
            if i < len(parts) - 1 and not isinstance(node, h5py.Group):
                raise self._error(here, "expected a group")
        return node

    def _dataset(self, name: str, kind: str | None, trailing: tuple | None):
        h5py = self._h5py
        ds = self._node(name)
        if not isinstance(ds, h5py.Dataset):
            raise self._error(name, "expected a dataset, found a group")
        try:
            plist = ds.id.get_create_plist()
            layout = plist.get_layout()
            n_external = plist.get_external_count()
            n_filters = plist.get_nfilters()
            shape, dtype = ds.shape, ds.dtype
        except Exception as exc:
            raise self._error(name, f"cannot be read ({_short(exc)})") from None
        if layout == h5py.h5d.VIRTUAL:
            raise self._error(name, "is a virtual dataset (its data live in other files); not a recording's")
        if n_external:
            raise self._error(name, "is stored in external files; a recording holds its data itself")
        if layout not in (h5py.h5d.CONTIGUOUS, h5py.h5d.CHUNKED, h5py.h5d.COMPACT):
            raise self._error(name, f"unknown storage layout {layout}")
        if shape is None or len(shape) < 1:
            raise self._error(name, "expected rows, found a scalar or empty dataset")
        if trailing is not None and tuple(shape[1:]) != trailing:
            raise self._error(name, f"shape {shape}, expected (rows, {', '.join(map(str, trailing))})"
                              if trailing else f"shape {shape}, expected (rows,)")
        if kind == "text":
            if h5py.check_string_dtype(dtype) is None:
                raise self._error(name, f"expected text, found {dtype}")
        elif kind is not None and (dtype.kind not in _KINDS[kind] or dtype.fields is not None or dtype.subdtype):
            raise self._error(name, f"expected {_TYPE_NAMES[kind]}, found {dtype}")
        chunk_bytes = math.prod(ds.chunks) * dtype.itemsize if ds.chunks else 0
        if chunk_bytes > MAX_CHUNK_BYTES:  # one chunk is read whole, whatever the block asked for
            raise self._error(name, f"chunks of {chunk_bytes:,} bytes (at most {MAX_CHUNK_BYTES:,})")
        declared = math.prod(shape) * dtype.itemsize
        limit = self.file_size * (MAX_COMPRESSION if n_filters else 1)
        if declared > limit:
            raise self._error(name, f"declares {shape[0]:,} rows ({declared:,} bytes) in a file of "
                                    f"{self.file_size:,} bytes")
        return ds

    def _check(self) -> None:
        from ..needle import Needle

        fmt = self._attr("format", required=False)
        if isinstance(fmt, bytes):
            fmt = fmt.decode("utf-8", "replace")
        if not isinstance(fmt, str) or fmt != FORMAT:
            raise InputFileError(f"{self.path}: not a needleshape live recording (attribute 'format' is not {FORMAT!r})")
        version = self._attr("version")
        if not (isinstance(version, (int, np.integer)) and not isinstance(version, (bool, np.bool_))
                and int(version) == VERSION):
            raise self._error("attribute 'version'", f"{_clip(version)}; this needleshape reads version {VERSION}")
        finished = self._attr("finished", required=False)
        if finished is None:  # written before the attribute existed: the name tells
            self.finished = not self.path.name.endswith(".partial")
        elif isinstance(finished, (bool, np.bool_)):
            self.finished = bool(finished)
        else:
            raise self._error("attribute 'finished'", f"expected true or false, found {_clip(finished)}")
        needle_dict = self._json_attr("needle")
        try:
            self.needle = Needle.from_dict(needle_dict, source=f"{self.path}: attribute 'needle'")
        except NeedleShapeError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError, RecursionError) as exc:
            # the needle parser's own checks come first; this is the file boundary's safety net
            raise self._error("attribute 'needle'", f"not a usable needle ({type(exc).__name__}: {_short(exc)})") from None
        self.config = _checked_config(self._json_attr("config"), self.needle, lambda what: self._error(
            "attribute 'config'", what))

        self._raw = {name: self._dataset(f"raw/{name}", kind, trailing) for name, (kind, trailing) in _RAW.items()}
        counts = self._raw["counts"]
        if counts.ndim != 2 or not 1 <= counts.shape[1] <= MAX_CHANNELS:
            raise self._error("raw/counts", f"shape {counts.shape}, expected (rows, at most {MAX_CHANNELS})")
        self._peaks = self._dataset("raw/peaks_nm", "f", ())
        rows = {name: ds.shape[0] for name, ds in self._raw.items()}
        self.n_samples = min(rows.values())
        self._index_limit = max(rows.values())  # shapes of an unfinished file may outlive its cut-off raw rows
        if self.finished and len(set(rows.values())) > 1:
            raise self._error("raw", f"datasets of different lengths ({_lengths(rows)}) in a finished recording")
        self._index = self._dataset("shapes/index", "i", ())
        self._tip = self._dataset("shapes/tip_mm", "f", (3,))
        self.n_shapes = min(self._index.shape[0], self._tip.shape[0])
        if self.finished and self._index.shape[0] != self._tip.shape[0]:
            raise self._error("shapes", f"index has {self._index.shape[0]} rows, tip_mm {self._tip.shape[0]}")
        events = self._dataset("events", "text", ())
        self.n_events = events.shape[0]
        self.captures = self._read_captures(events)

    def _read(self, ds, name: str, a: int, b: int) -> np.ndarray:
        try:
            return ds[a:b]
        except Exception as exc:  # h5py raises OSError, ValueError, RuntimeError, ... on damaged data
            raise self._error(name, f"rows {a}-{b - 1} cannot be read ({_short(exc)})") from None

    def _read_captures(self, events) -> dict[int, int]:
        captures: dict[int, int] = {}
        text = events.asstr()
        for a in range(0, self.n_events, ROWS_PER_BLOCK):
            b = min(self.n_events, a + ROWS_PER_BLOCK)
            block = self._read(text, "events", a, b)
            for i, line in enumerate(block, start=a):
                where = f"events[{i}]"
                if not isinstance(line, str) or len(line) > _MAX_EVENT_CHARS:
                    raise self._error(where, f"expected a JSON line of at most {_MAX_EVENT_CHARS} characters")
                event = parse_json(line, str(self.path), where)
                if not isinstance(event, dict) or not isinstance(event.get("event"), str) or not _is_int(event.get("index")):
                    raise self._error(where, 'expected {"event": NAME, "index": SAMPLE, ...}')
                if event["event"] != "capture_reference":
                    continue
                index, n = event["index"], event.get("n_samples")
                if not 0 <= index <= self.n_samples:
                    raise self._error(where, f"sample {index} is not in 0..{self.n_samples}")
                if n is not None and not (_is_int(n) and 1 <= n <= MAX_REFERENCE_SAMPLES):
                    raise self._error(where, f"n_samples {_clip(n)} is not an integer in 1..{MAX_REFERENCE_SAMPLES}")
                captures[index] = self.config["reference_samples"] if n is None else n
        return captures

    # -- data -----------------------------------------------------------------------------------------
    def samples(self) -> Iterator[tuple[PeakFrame, DepthReading | None, bool]]:
        """The raw samples in order, as (frame, depth reading or None, reconnected), read in blocks.

        Stops early (setting :attr:`torn`) at a sample whose peaks are cut off at the end of an
        unfinished recording.

        Raises
        ------
        InputFileError
            At the first malformed sample, naming it.
        """
        self.torn = False
        raw, n = self._raw, self.n_samples
        n_peaks = self._peaks.shape[0]
        expected = 0  # where the next sample's peaks start: the writer chains them
        for a in range(0, n, ROWS_PER_BLOCK):
            b = min(n, a + ROWS_PER_BLOCK)
            col = {name: self._read(ds, f"raw/{name}", a, b) for name, ds in raw.items()}
            nch = col["n_channels"].astype(np.int64)
            bad = np.flatnonzero((nch < 0) | (nch > col["counts"].shape[1]))
            if bad.size:
                raise self._error(f"raw/n_channels[{a + bad[0]}]", f"{nch[bad[0]]} is not in 0..{col['counts'].shape[1]}")
            used = np.arange(col["counts"].shape[1]) < nch[:, None]
            counts = np.where(used, col["counts"], 0)
            bad = np.flatnonzero(((counts < 0) | (counts > MAX_PEAKS_PER_CHANNEL)).any(axis=1))
            if bad.size:
                raise self._error(f"raw/counts[{a + bad[0]}]", f"peak counts {counts[bad[0]][used[bad[0]]].tolist()} "
                                  f"not in 0..{MAX_PEAKS_PER_CHANNEL}")
            counts = counts.astype(np.int64)
            sums = counts.sum(axis=1)
            offsets = col["peak_offset"]
            starts = expected + np.concatenate(([0], np.cumsum(sums)[:-1]))
            bad = np.flatnonzero(offsets != starts)
            if bad.size:
                raise self._error(f"raw/peak_offset[{a + bad[0]}]", f"{offsets[bad[0]]}, expected {starts[bad[0]]} "
                                  "(the end of the previous sample's peaks)")
            ends = starts + sums
            complete = int(np.searchsorted(ends, n_peaks, side="right"))
            if complete < b - a:
                if self.finished:
                    raise self._error(f"raw/peak_offset[{a + complete}]", f"peaks up to {ends[complete]}, beyond the "
                                      f"{n_peaks} in raw/peaks_nm")
                b, self.torn = a + complete, True
            depth, theta = col["depth_mm"].astype(float), col["theta0_deg"].astype(float)
            stale, rec = col["depth_stale"].astype(bool), col["reconnected"].astype(bool)
            ts = col["timestamp_s"].astype(float)
            # peaks in sub-blocks of at most PEAKS_PER_BLOCK (one sample may hold 16 x 32767)
            i = 0
            while i < b - a:
                lo = starts[i]
                j = max(i + 1, int(np.searchsorted(ends, lo + PEAKS_PER_BLOCK, side="right")))
                j = min(j, b - a)
                peaks = self._read(self._peaks, "raw/peaks_nm", int(lo), int(ends[j - 1])).astype(float)
                for k in range(i, j):
                    c = counts[k, : nch[k]]
                    frame = PeakFrame(float(ts[k]), c, peaks[starts[k] - lo : ends[k] - lo])
                    reading = None if math.isnan(depth[k]) else DepthReading(
                        float(depth[k]), None if math.isnan(theta[k]) else float(theta[k]), bool(stale[k]))
                    yield frame, reading, bool(rec[k])
                i = j
            if self.torn:
                return
            expected = int(ends[-1])

    def recorded_tips(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The shapes published live, as blocks of (sample index (k,), tip (k, 3) mm), in order.

        Raises
        ------
        InputFileError
            If the indices are not increasing sample numbers of this recording.
        """
        previous = -1
        for a in range(0, self.n_shapes, ROWS_PER_BLOCK):
            b = min(self.n_shapes, a + ROWS_PER_BLOCK)
            index = self._read(self._index, "shapes/index", a, b)
            tip = self._read(self._tip, "shapes/tip_mm", a, b).astype(float)
            if index.dtype.kind == "u" and index.max(initial=0) >= self._index_limit:  # also beyond int64
                k = int(np.argmax(index >= self._index_limit))
                raise self._error(f"shapes/index[{a + k}]", f"sample {index[k]} is not below {self._index_limit}")
            index = index.astype(np.int64)
            seq = np.concatenate(([previous], index))
            bad = np.flatnonzero((np.diff(seq) <= 0) | (seq[1:] >= self._index_limit))
            if bad.size:
                raise self._error(f"shapes/index[{a + bad[0]}]", f"sample {index[bad[0]]}: indices must increase and "
                                  f"be below {self._index_limit}")
            previous = int(index[-1])
            yield index, tip


def _checked_config(cfg: dict, needle, error) -> dict:
    """The pipeline settings of a recording, each checked for type and range."""

    def number(key, lo=-math.inf, hi=math.inf, *, optional=False, default=None):
        v = cfg.get(key, default)
        if v is None and optional:
            return None
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi):
            raise error(f"{key} {_clip(v)}: expected a number in [{lo:g}, {hi:g}]")
        return v

    out = dict(cfg)
    out["reference_samples"] = cfg.get("reference_samples", 200)
    if not (_is_int(out["reference_samples"]) and 1 <= out["reference_samples"] <= MAX_REFERENCE_SAMPLES):
        raise error(f"reference_samples {_clip(out['reference_samples'])}: expected an integer in 1..{MAX_REFERENCE_SAMPLES}")
    number("window_nm", 1e-6, 100.0, optional=True)
    number("ds_mm", 0.01, 10.0, default=0.5)
    number("theta0_deg", -1e6, 1e6, default=0.0)
    number("depth_resolution_mm", 0.0, 1e3, default=0.0)
    if not isinstance(cfg.get("fit_kappa_c", False), bool):
        raise error(f"fit_kappa_c {_clip(cfg.get('fit_kappa_c'))}: expected true or false")
    k = cfg.get("kappa_c")
    if k is not None:
        values = k if isinstance(k, list) else [k]
        if not (0 < len(values) <= 1000 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                               and math.isfinite(x) for x in values)):
            raise error(f"kappa_c {_clip(k)}: expected a finite number or a list of them (1/mm)")
    m = cfg.get("method", "lie-group")  # a recording made before methods were named: the lie-group fit
    if not (isinstance(m, str) and m in METHODS):
        raise error(f"method {_clip(m)}: not one of {', '.join(METHODS)}")
    r = cfg.get("rotations")
    if r is not None and not (isinstance(r, str) and len(r) <= 65536):
        raise error(f"rotations {_clip(r)}: expected DEPTH:DEG text")
    t = cfg.get("tissue")
    if t is not None and not isinstance(t, dict):
        raise error(f"tissue {_clip(t)}: expected a tissue object")
    ref = cfg.get("initial_reference_nm")
    if ref is not None:
        shape = (needle.n_channels, needle.n_aa)
        ok = (isinstance(ref, list) and len(ref) == shape[0]
              and all(isinstance(row, list) and len(row) == shape[1] for row in ref)
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and 0 < x < 1e4
                      for row in ref for x in row))
        if not ok:
            raise error(f"initial_reference_nm: expected {shape[0]} x {shape[1]} wavelengths in nm")
    return out


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _clip(value, n: int = 40) -> str:
    if isinstance(value, (np.generic, np.ndarray)):
        value = value.tolist()
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _short(exc: BaseException, n: int = 160) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= n else text[: n - 3] + "..."


def _lengths(rows: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in rows.items())
