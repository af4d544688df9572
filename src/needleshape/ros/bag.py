"""rosbag2 bags (sqlite3 ``.db3`` and MCAP) through rosbags: opening, summaries, atomic writing.

Every failure of the bag layer (not a bag, truncated, corrupted, a message that does not decode)
becomes an :class:`~needleshape.errors.InputFileError` naming the bag, and the topic when there
is one: a bag is hostile input, and rosbags raises many kinds of exceptions on it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputFileError, NeedleShapeError
from . import require_rosbags, typestore

STORAGES = ("sqlite3", "mcap")
_SUFFIX = {".db3": "sqlite3", ".mcap": "mcap"}


def _fail(path, exc: BaseException, topic: str | None = None) -> InputFileError:
    where = f"{path}" + (f": {topic}" if topic else "")
    text = " ".join(str(a) for a in getattr(exc, "args", ()) if a is not None) or type(exc).__name__
    text = " ".join(text.split())[:200]  # one line, bounded
    return InputFileError(f"{where}: not a readable ROS 2 bag ({text})")


def storage_of(path: str | os.PathLike) -> str:
    """``"sqlite3"`` or ``"mcap"``: the storage of a bag folder (by its files) or of a bare storage file."""
    p = Path(path)
    if not os.path.lexists(p):
        raise InputFileError(f"{p}: bag not found")
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise InputFileError(f"{p}: not a ROS 2 bag folder (no metadata.yaml)")
        kinds = {_SUFFIX[f.suffix] for f in p.iterdir() if f.suffix in _SUFFIX}
        if len(kinds) != 1:
            raise InputFileError(f"{p}: a ROS 2 bag folder holds .db3 or .mcap files; found "
                                 f"{'both' if kinds else 'neither'}")
        return kinds.pop()
    if p.suffix in _SUFFIX:
        return _SUFFIX[p.suffix]
    raise InputFileError(f"{p}: not a ROS 2 bag (a bag folder with metadata.yaml, or a .db3 / .mcap file)")


@contextlib.contextmanager
def open_bag(path: str | os.PathLike) -> Iterator[object]:
    """An open :class:`rosbags.highlevel.AnyReader` of one rosbag2 bag; errors as InputFileError."""
    require_rosbags()
    from rosbags.highlevel import AnyReader

    p = Path(path)
    if not p.exists():
        raise InputFileError(f"{p}: bag not found")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise InputFileError(f"{p}: not a ROS 2 bag folder (no metadata.yaml)")
    if not p.is_dir():
        storage_of(p)  # a bare .db3 / .mcap, else a clear error
    try:
        reader = AnyReader([p], default_typestore=typestore())
        reader.open()
    except NeedleShapeError:
        raise
    except Exception as exc:  # rosbags, sqlite3, mcap, yaml, struct ... on a damaged file
        raise _fail(p, exc) from None
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def messages(reader, path, connections) -> Iterator[tuple[object, int, bytes]]:
    """(connection, log time ns, raw CDR) in time order; a damaged bag raises InputFileError."""
    it = reader.messages(connections=connections)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as exc:
            raise _fail(path, exc) from None
        con, ns, raw = item
        if type(ns) is not int or not isinstance(raw, (bytes, bytearray, memoryview)):  # a damaged index
            raise InputFileError(f"{path}: {con.topic}: a message without a valid log time or data (a damaged bag?)")
        yield item


def deserialize(reader, path, connection, raw: bytes):
    """One message; a message that does not decode raises InputFileError naming the topic."""
    try:
        return reader.deserialize(raw, connection.msgtype)
    except Exception as exc:
        raise InputFileError(f"{path}: {connection.topic}: a {connection.msgtype} message does not decode "
                             f"({' '.join(str(exc).split())[:160] or type(exc).__name__})") from None


# ------------------------------------------------------------------------------------------- info
@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag: name, type, message count, mean rate (Hz; NaN for < 2 messages)."""

    name: str
    msgtype: str
    count: int
    rate_hz: float


@dataclass(frozen=True)
class BagInfo:
    """What ``needleshape bag info`` prints.

    Attributes
    ----------
    path : str
    storage : {"sqlite3", "mcap"}
    start_ns, end_ns : int
        First and last message log times, ns (0 when empty).
    message_count : int
    topics : tuple of TopicSummary, sorted by name
    """

    path: str
    storage: str
    start_ns: int
    end_ns: int
    message_count: int
    topics: tuple[TopicSummary, ...]

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9

    def topic(self, name: str) -> TopicSummary | None:
        return next((t for t in self.topics if t.name == name), None)


def bag_info(path: str | os.PathLike) -> BagInfo:
    """Summarise a bag; the rates are measured from the messages' log times (every message is read)."""
    import numpy as np

    p = Path(path)
    storage = storage_of(p)
    with open_bag(p) as reader:
        times: dict[str, list[int]] = {}
        types: dict[str, str] = {}
        for c in reader.connections:
            times.setdefault(c.topic, [])
            types[c.topic] = c.msgtype
        for con, t, _ in messages(reader, p, reader.connections):
            times[con.topic].append(t)
    topics = []
    for name in sorted(times):
        ts = np.asarray(times[name], dtype=np.int64)
        rate = (ts.size - 1) / ((ts.max() - ts.min()) * 1e-9) if ts.size > 1 and ts.max() > ts.min() else float("nan")
        topics.append(TopicSummary(name, types[name], int(ts.size), float(rate)))
    all_t = [t for v in times.values() for t in v]
    return BagInfo(str(p), storage, min(all_t, default=0), max(all_t, default=0), len(all_t), tuple(topics))


# ------------------------------------------------------------------------------------------- writing
def check_output_bag(output: str | os.PathLike, inputs: Sequence[str | os.PathLike | None] = ()) -> Path:
    """Check an output bag folder before any work (:func:`needleshape._io.check_outputs`).

    A bag is written as a record folder: it may be new, empty, or a folder needleshape wrote
    (replaced whole on success); it must not hold an input, lie inside an input bag or be one.
    """
    from .._io import check_outputs

    out = Path(output)
    check_outputs(list(inputs), [], records=[out])
    real = out.resolve(strict=False)
    for item in inputs:
        if item is None:
            continue
        inp = Path(item).resolve(strict=False)
        if inp.is_dir() and (real == inp or inp in real.parents or real in inp.parents):
            raise NeedleShapeError(f"{out}: is, holds or lies inside the input bag {item}; refusing to overwrite an input")
    return out


class BagWriter:
    """Write a new bag in a staging folder and swap it into place on :meth:`close`.

    Built with :func:`needleshape._io.atomic_folder`: the bag goes to ``.<name>.<pid>.tmp`` beside
    the target and replaces it only when complete (with needleshape's marker file, so a rerun may
    replace it); :meth:`abort` (or an exception in a ``with`` block) removes it, so no half-written
    bag ever appears under the target's name.

    Parameters
    ----------
    path : path-like
        The bag folder (new, empty, or one needleshape wrote).
    storage : {"sqlite3", "mcap"}
    inputs : paths the bag must not overwrite.
    what : str
        Who wrote it (in the marker file).
    """

    def __init__(self, path: str | os.PathLike, storage: str = "sqlite3", *, inputs: Sequence = (),
                 what: str = "needleshape") -> None:
        require_rosbags()
        from rosbags.rosbag2 import StoragePlugin, Writer

        from .._io import atomic_folder

        if storage not in STORAGES:
            raise NeedleShapeError(f"--storage {storage!r}: one of {', '.join(STORAGES)}")
        self.path = check_output_bag(path, inputs)
        self._cm = atomic_folder(self.path, what=what)
        self._staging = self._cm.__enter__()
        # rosbags creates the bag folder itself: build it one level down, lift its files up on close
        self._inner = self._staging / self.path.name
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        try:
            # format version 8: the oldest rosbags writes (type hashes, no Jazzy-only fields)
            self._writer = Writer(self._inner, version=8, storage_plugin=plugin)
            self._writer.open()
        except Exception as exc:
            self._cm.__exit__(type(exc), exc, None)
            raise NeedleShapeError(f"{self.path}: cannot create the bag ({exc})") from None
        self.storage = storage
        self._connections: dict[str, object] = {}
        self.closed = False

    def add_topic(self, topic: str, msgtype: str, *, msgdef: str | None = None, rihs01: str | None = None,
                  serialization_format: str = "cdr", qos=()) -> object:
        """Add a topic (a standard type from the typestore, or a copied definition); returns its connection."""
        if topic in self._connections:
            return self._connections[topic]
        if msgdef is not None:
            con = self._writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs01 or "",
                                              serialization_format=serialization_format, offered_qos_profiles=qos)
        else:
            con = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                              serialization_format=serialization_format, offered_qos_profiles=qos)
        self._connections[topic] = con
        return con

    def write_raw(self, topic: str, ns: int, raw: bytes) -> None:
        self._writer.write(self._connections[topic], int(ns), raw)

    def write(self, topic: str, ns: int, msg) -> None:
        """Serialize a message (CDR, by rosbags) and write it at log time ``ns``."""
        con = self._connections[topic]
        self._writer.write(con, int(ns), typestore().serialize_cdr(msg, con.msgtype))

    def close(self) -> Path:
        """Finish the bag and move it to its name."""
        if self.closed:
            return self.path
        try:
            self._writer.close()
            for f in self._inner.iterdir():
                os.rename(f, self._staging / f.name)
            self._inner.rmdir()
        except BaseException as exc:
            self.closed = True
            self._cm.__exit__(type(exc), exc, None)
            raise
        self.closed = True
        self._cm.__exit__(None, None, None)
        return self.path

    def abort(self) -> None:
        """Drop everything written (the target is left as it was)."""
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(Exception):
            self._writer.close()
        err = RuntimeError("aborted")
        with contextlib.suppress(BaseException):
            self._cm.__exit__(RuntimeError, err, None)
        shutil.rmtree(self._staging, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
