"""Where the insertion depth of each sample comes from.

- :class:`FixedDepth`: one depth for the whole session.
- :class:`ScheduleDepth`: a CSV file ``time_s,depth_mm[,theta0_deg]``, linear in between, time
  counted from the start of the session.
- :class:`StreamDepth`: JSON lines from the insertion stage over TCP (the stage is the server) or
  UDP (datagrams sent to us), each ``{"depth_mm": 42.0}`` with optional ``"theta0_deg"``. When
  nothing arrives for ``stale_after_s`` the last depth is held and readings are marked stale; a
  line that does not parse is counted and ignored.

Every source has ``read(t_s) -> DepthReading`` (``t_s`` in seconds since the session started) and
an async ``run()`` that the session keeps running (it returns at once for the static sources).
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import os
import time
from urllib.parse import urlsplit

import numpy as np

from ..errors import InputFileError, NeedleShapeError
from .pipeline import DepthReading


class FixedDepth:
    """A constant depth (mm) and optional theta0 (degrees)."""

    def __init__(self, depth_mm: float, theta0_deg: float | None = None) -> None:
        if not (math.isfinite(depth_mm) and depth_mm > 0):
            raise NeedleShapeError(f"--depth must be a positive number of mm, got {depth_mm}")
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
        if np.any(np.diff(self.t) < 0) or not np.all(np.isfinite(self.d)) or np.any(self.d <= 0):
            raise InputFileError(f"{path}: times must not decrease and depths must be positive")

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
        parts = urlsplit(url)
        if parts.scheme not in ("tcp", "udp") or not parts.hostname:
            raise NeedleShapeError(f"{url}: depth source must be tcp://HOST:PORT or udp://HOST:PORT")
        try:
            port = parts.port
        except ValueError:
            port = None
        if port is None:
            raise NeedleShapeError(f"{url}: depth source needs a port")
        self.url, self.scheme, self.host, self.port = url, parts.scheme, parts.hostname, port
        self.stale_after_s = float(stale_after_s)
        self.depth_mm = initial_depth_mm
        self.theta0_deg: float | None = None
        self.last_message = -math.inf  # time.perf_counter() of the last good message
        self.messages = 0
        self.bad_messages = 0
        self.connected = False

    def feed(self, line: bytes | str) -> None:
        """Take one JSON line from the stage."""
        try:
            msg = json.loads(line)
            depth = float(msg["depth_mm"])
            if not (math.isfinite(depth) and depth > 0):
                raise ValueError
            theta = msg.get("theta0_deg")
            theta = None if theta is None else float(theta)
        except (ValueError, TypeError, KeyError, AttributeError):
            self.bad_messages += 1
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
                while line := await reader.readline():
                    self.feed(line)
            except (ConnectionError, OSError):
                pass
            finally:
                self.connected = False
                writer.close()
            await asyncio.sleep(backoff)

    async def _run_udp(self) -> None:
        source = self

        class _Protocol(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                for line in data.splitlines():
                    if line.strip():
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
