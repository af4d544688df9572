"""Small file helpers shared by every writer: atomic writes, never clobbering an input."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from .errors import NeedleShapeError


def check_output_path(output: str | os.PathLike, inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """Check an output path before any work: its folder exists, it is not a folder, not an input.

    Raises
    ------
    NeedleShapeError
        If the folder is missing, ``output`` is a folder, or it is the same file as an input.
    """
    out = Path(output)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise NeedleShapeError(f"{out}: output folder {parent} does not exist")
    if out.is_dir():
        raise NeedleShapeError(f"{out}: is a folder, not an output file")
    for item in inputs:
        if item is None:
            continue
        p = Path(item)
        if p.exists() and out.exists() and os.path.samefile(p, out):
            raise NeedleShapeError(f"{out}: refusing to overwrite an input file")
    return out


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder, then rename.

    An exception while writing leaves an existing ``path`` untouched.
    """
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Bytes version of :func:`atomic_write_text`."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise NeedleShapeError(f"{path}: output folder {parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        # mkstemp makes the file private; give it the mode a plain open() would have
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path
