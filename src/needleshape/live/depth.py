"""Where the insertion depth of each sample comes from.

- :class:`FixedDepth`: one depth for the whole session.
- :class:`ScheduleDepth`: a CSV file ``time_s,depth_mm[,theta0_deg]``, linear in between, time
  counted from the start of the session.
- :class:`StreamDepth`: JSON lines from the insertion stage over TCP (the stage is the server) or
  UDP (datagrams sent to us), each ``{"depth_mm": 42.0}`` with optional ``"theta0_deg"``. When
  nothing arrives for ``stale_after_s`` the last depth is held and readings are marked stale. The
  stage is a network peer and is not trusted: a line longer than :data:`MAX_LINE_BYTES`, nested,
  not a JSON object, or with a depth or theta0 that is not a finite number in its bounds is
  rejected on its own (counted in ``bad_messages``, the reason of the last one in
  ``last_rejection``) and the reader goes on with the next line.

Every source has ``read(t_s) -> DepthReading`` (``t_s`` in seconds since the session started) and
an async ``run()`` that the session keeps running (it returns at once for the static sources).
"""

from __future__ import annotations

import asyncio
import csv
import json
import logging
import math
import os
import time
from urllib.parse import urlsplit

import numpy as np

from ..errors import InputFileError, NeedleShapeError
from .pipeline import DepthReading

log = logging.getLogger(__name__)


#: The longest line (bytes) taken from an insertion stage; a depth message is ~40 bytes.
MAX_LINE_BYTES = 1024
#: The largest depth (mm) and |theta0| (degrees) a message may carry.
MAX_DEPTH_MM = 10_000.0
MAX_THETA0_DEG = 3600.0


class FixedDepth:
    """A constant depth (mm) and optional theta0 (degrees)."""

    def __init__(self, depth_mm: float, theta0_deg: float | None = None) -> None:
        if not (math.isfinite(depth_mm) and 0 < depth_mm <= MAX_DEPTH_MM):
            raise NeedleShapeError(f"--depth must be a number of mm in (0, {MAX_DEPTH_MM:g}], got {depth_mm}")
        if theta0_deg is not None and not (math.isfinite(theta0_deg) and abs(theta0_deg) <= MAX_THETA0_DEG):
            raise NeedleShapeError(f"theta0 must be a finite angle in [-{MAX_THETA0_DEG:g}, {MAX_THETA0_DEG:g}] "
                                   f"degrees, got {theta0_deg}")
        self._reading = DepthReading(float(depth_mm), theta0_deg, False)

    def read(self, t_s: float) -> DepthReading:
        return self._reading

    async def run(self) -> None:
        return None

    def describe(self) -> str:
        return f"fixed {self._reading.depth_mm} mm"


class ScheduleDepth:
    """Depth against time from a CSV file with columns ``time_s,depth_mm`` (and ``theta0_deg``)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = str(path)
        try:
            with open(path, newline="", encoding="utf-8") as fh:
                rows = list(csv.DictReader(fh))
        except FileNotFoundError:
            raise InputFileError(f"{path}: depth schedule not found") from None
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise InputFileError(f"{path}: unreadable depth schedule ({exc})") from None
        if not rows or not {"time_s", "depth_mm"} <= set(rows[0]):
            raise InputFileError(f"{path}: a depth schedule needs columns time_s,depth_mm")
        try:
            self.t = np.array([float(r["time_s"]) for r in rows])
            self.d = np.array([float(r["depth_mm"]) for r in rows])
            self.theta = np.array([float(r["theta0_deg"]) for r in rows]) if "theta0_deg" in rows[0] else None
        except (TypeError, ValueError):
            raise InputFileError(f"{path}: non-numeric value in the depth schedule") from None
        if not (np.all(np.isfinite(self.t)) and np.all(np.isfinite(self.d))
                and (self.theta is None or np.all(np.isfinite(self.theta)))):
            raise InputFileError(f"{path}: a time, depth or theta0 in the depth schedule is not a finite number")
        if np.any(np.diff(self.t) < 0) or np.any(self.d <= 0) or np.any(self.d > MAX_DEPTH_MM):
            raise InputFileError(f"{path}: times must not decrease and depths must be in (0, {MAX_DEPTH_MM:g}] mm")
        if self.theta is not None and np.any(np.abs(self.theta) > MAX_THETA0_DEG):
            raise InputFileError(f"{path}: theta0_deg must be in [-{MAX_THETA0_DEG:g}, {MAX_THETA0_DEG:g}] degrees")

    def read(self, t_s: float) -> DepthReading:
        theta = None if self.theta is None else float(np.interp(t_s, self.t, self.theta))
        return DepthReading(float(np.interp(t_s, self.t, self.d)), theta, False)

    async def run(self) -> None:
        return None

    def describe(self) -> str:
        return f"schedule {self.path}"


class StreamDepth:
    """Depth from the insertion stage as JSON lines over ``tcp://HOST:PORT`` or ``udp://HOST:PORT``.

    For TCP the stage is the server and the connection is retried with backoff; for UDP we bind
    ``HOST:PORT`` and the stage sends datagrams (one JSON object each, or several lines).

    Parameters
    ----------
    url : str
    stale_after_s : float
        Silence after which the depth is held and marked stale, s.
    initial_depth_mm : float, optional
        Depth to report before the first message (marked stale); without it, samples before the
        first message get no shape.
    """

    def __init__(self, url: str, *, stale_after_s: float = 0.5, initial_depth_mm: float | None = None) -> None:
        try:
            parts = urlsplit(url)
            host, port = parts.hostname, parts.port
        except ValueError:
            raise NeedleShapeError(f"{url}: depth source must be tcp://HOST:PORT or udp://HOST:PORT "
                                   "(port 1..65535)") from None
        if parts.scheme not in ("tcp", "udp") or not host:
            raise NeedleShapeError(f"{url}: depth source must be tcp://HOST:PORT or udp://HOST:PORT")
        if port is None or port == 0:
            raise NeedleShapeError(f"{url}: depth source needs a port (1..65535)")
        if not (math.isfinite(stale_after_s) and 0 < stale_after_s <= 3600):
            raise NeedleShapeError(f"stale_after_s must be in (0, 3600] s, got {stale_after_s}")
        if initial_depth_mm is not None and not (math.isfinite(initial_depth_mm) and 0 < initial_depth_mm <= MAX_DEPTH_MM):
            raise NeedleShapeError(f"initial_depth_mm must be in (0, {MAX_DEPTH_MM:g}] mm, got {initial_depth_mm}")
        self.url, self.scheme, self.host, self.port = url, parts.scheme, host, port
        self.stale_after_s = float(stale_after_s)
        self.depth_mm = initial_depth_mm
        self.theta0_deg: float | None = None
        self.last_message = -math.inf  # time.perf_counter() of the last good message
        self.messages = 0
        self.bad_messages = 0
        self.last_rejection = ""
        self.connected = False

    def feed(self, line: bytes | str) -> None:
        """Take one JSON line from the stage; a bad one is counted and ignored (never raises)."""
        try:
            depth, theta = _parse_depth_line(line)
        except ValueError as exc:
            self.bad_messages += 1
            self.last_rejection = str(exc)
            if self.bad_messages <= 3 or self.bad_messages % 1000 == 0:
                log.warning("%s: depth message rejected (%d so far): %s", self.url, self.bad_messages, exc)
            return
        self.depth_mm, self.theta0_deg = depth, theta
        self.last_message = time.perf_counter()
        self.messages += 1

    def read(self, t_s: float) -> DepthReading | None:
        if self.depth_mm is None:
            return None
        stale = time.perf_counter() - self.last_message > self.stale_after_s
        return DepthReading(self.depth_mm, self.theta0_deg, stale)

    async def run(self) -> None:
        if self.scheme == "udp":
            await self._run_udp()
        else:
            await self._run_tcp()

    async def _run_tcp(self) -> None:
        backoff = 0.1
        while True:
            try:
                reader, writer = await asyncio.open_connection(self.host, self.port)
            except OSError:
                await asyncio.sleep(backoff)
                backoff = min(2.0, backoff * 2)
                continue
            self.connected, backoff = True, 0.1
            try:
                await self._read_lines(reader)
            except (ConnectionError, OSError):
                pass
            finally:
                self.connected = False
                writer.close()
            await asyncio.sleep(backoff)

    async def _read_lines(self, reader: asyncio.StreamReader) -> None:
        """Feed every line until the stage closes; a line past MAX_LINE_BYTES is one rejected
        message, skipped up to its newline (never buffered whole)."""
        pending = b""
        skipping = False  # inside an over-long line
        while chunk := await reader.read(65536):
            lines = (pending + chunk).split(b"\n")
            pending = lines.pop()
            for line in lines:
                if skipping:
                    skipping = False  # the rest of the long line, already counted
                elif line.strip():
                    self.feed(line)
            if len(pending) > MAX_LINE_BYTES:
                if not skipping:
                    self._reject(f"a line of more than {MAX_LINE_BYTES} bytes")
                pending, skipping = b"", True
        if pending.strip() and not skipping:
            self.feed(pending)

    def _reject(self, why: str) -> None:
        self.bad_messages += 1
        self.last_rejection = why

    async def _run_udp(self) -> None:
        source = self

        class _Protocol(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                for line in data.split(b"\n"):
                    if len(line) > MAX_LINE_BYTES:
                        source._reject(f"a line of more than {MAX_LINE_BYTES} bytes")
                    elif line.strip():
                        source.feed(line)

        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(_Protocol, local_addr=(self.host, self.port))
        self.connected = True
        try:
            await asyncio.Future()  # until cancelled
        finally:
            transport.close()
            self.connected = False

    def describe(self) -> str:
        return f"stream {self.url}"


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number")


def _number(msg: dict, key: str) -> float:
    value = msg[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key} is not a number")
    try:
        value = float(value)
    except OverflowError:  # a 400-digit integer
        raise ValueError(f"{key} is too large") from None
    if not math.isfinite(value):
        raise ValueError(f"{key} is not finite")
    return value


def _parse_depth_line(line: bytes | str) -> tuple[float, float | None]:
    """(depth_mm, theta0_deg or None) of one stage message; ValueError says what is wrong."""
    if len(line) > MAX_LINE_BYTES:
        raise ValueError(f"a line of more than {MAX_LINE_BYTES} bytes")
    text = line.decode("utf-8", "replace") if isinstance(line, bytes) else line
    # a depth message is one flat object: nesting is refused before the parser recurses into it
    if text.count("{") + text.count("[") > 1:
        raise ValueError("a depth message is one flat JSON object")
    try:
        msg = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError, NaN, a number of more than 4300 digits
        raise ValueError(f"not JSON ({str(exc)[:80]})") from None
    if not isinstance(msg, dict):
        raise ValueError("not a JSON object")
    if "depth_mm" not in msg:
        raise ValueError("no depth_mm")
    depth = _number(msg, "depth_mm")
    if not 0 < depth <= MAX_DEPTH_MM:
        raise ValueError(f"depth_mm {depth:g} is not in (0, {MAX_DEPTH_MM:g}] mm")
    theta = None
    if msg.get("theta0_deg") is not None:
        theta = _number(msg, "theta0_deg")
        if abs(theta) > MAX_THETA0_DEG:
            raise ValueError(f"theta0_deg {theta:g} is not in [-{MAX_THETA0_DEG:g}, {MAX_THETA0_DEG:g}]")
    return depth, theta
