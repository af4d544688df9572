"""The part of a simulated interrogator that does not depend on its protocol.

A :class:`SimulatedInstrument` owns the sample clock (samples at exactly ``rate_hz`` on average,
time stamped by the schedule rather than by when the event loop woke up, so a late wake-up
emits the samples that are due in one burst and none is lost), a peak source, fault injection
(drop every connection, refuse new ones for a while) and, optionally, a simulated insertion stage
that publishes the depth as JSON lines over TCP. The protocol modules (:mod:`.hyperion`,
:mod:`.sm130`) subclass it and only encode bytes.

Everything binds to loopback by default: it is a test instrument.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from .frame import PeakFrame


class PeakSource(Protocol):
    """What a simulated instrument needs from whatever produces its peaks."""

    n_channels: int

    def peaks(self, t_s: float) -> list[np.ndarray]:
        """Peak wavelengths (nm) on each channel at time ``t_s`` (s since the start)."""


class SimulatedInstrument:
    """Clock, peak source and fault injection shared by the simulated servers.

    Parameters
    ----------
    source : PeakSource
        Produces the peaks; may also have ``depth_mm(t_s)``, ``set_depth(mm)`` and
        ``disconnects`` (a sequence of ``(t_s, down_s)``) for a scripted insertion.
    rate_hz : float
        Sample rate, Hz.
    host : str
        Address to bind (keep it on loopback).
    port : int
        Command port; 0 picks a free one (read it back from :attr:`port`).
    serial : int
        Instrument serial number carried in every frame.
    stage_port : int or None
        If not None, also serve the depth of the source as JSON lines on this port (0: any free).
    stage_rate_hz : float
        Rate of the depth messages, Hz.
    """

    def __init__(
        self,
        source: PeakSource,
        *,
        rate_hz: float = 1000.0,
        host: str = "127.0.0.1",
        port: int = 0,
        serial: int = 1001,
        stage_port: int | None = None,
        stage_rate_hz: float = 100.0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.source = source
        self.rate_hz = float(rate_hz)
        self.host = host
        self.port = port
        self.serial = int(serial)
        self.stage_port = stage_port
        self.stage_rate_hz = float(stage_rate_hz)
        self.samples_emitted = 0
        self.latest: PeakFrame | None = None
        self._servers: list[asyncio.AbstractServer] = []
        self._writers: set[asyncio.StreamWriter] = set()
        self._stage_writers: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task] = set()
        self._tasks: list[asyncio.Task] = []
        self._t0 = 0.0
        self._epoch0 = 0.0
        self._down_until = 0.0
        self._disconnects = sorted(getattr(source, "disconnects", ()) or ())
        self._listeners: list[Callable[[list[PeakFrame]], None]] = []

    # -- subclass hooks ------------------------------------------------------------------------------
    async def _start_protocol_servers(self) -> None:
        raise NotImplementedError

    def _on_samples(self, frames: list[PeakFrame]) -> None:
        """Called by the clock with every batch of new samples (in order)."""

    # -- lifecycle -------------------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind the servers and start the clock."""
        self._t0 = time.perf_counter()
        self._epoch0 = time.time()
        await self._start_protocol_servers()
        if self.stage_port is not None:
            server = await asyncio.start_server(self._handle_stage, self.host, self.stage_port)
            self.stage_port = server.sockets[0].getsockname()[1]
            self._servers.append(server)
        self._tasks.append(asyncio.create_task(self._clock()))

    async def stop(self) -> None:
        """Stop the clock, close every connection and server."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        self._close_all_connections()
        for writer in list(self._stage_writers):
            writer.close()
        # connection handlers still waiting for their clients: end them here rather than leave
        # them to be cancelled (and reported) when the event loop closes
        handlers = list(self._handlers)
        for task in handlers:
            task.cancel()
        for task in handlers:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        for server in self._servers:
            server.close()
        for server in self._servers:
            await server.wait_closed()
        self._servers.clear()

    async def __aenter__(self) -> SimulatedInstrument:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def _serve(self, handler, port: int) -> int:
        server = await asyncio.start_server(handler, self.host, port)
        self._servers.append(server)
        return server.sockets[0].getsockname()[1]

    # -- time and samples ------------------------------------------------------------------------------
    def elapsed_s(self) -> float:
        """Seconds since :meth:`start`."""
        return time.perf_counter() - self._t0

    def _make_frame(self, k: int) -> PeakFrame:
        t = k / self.rate_hz
        return PeakFrame.from_channels(self.source.peaks(t), self._epoch0 + t, str(self.serial))

    async def _clock(self) -> None:
        k = 0
        period = 1.0 / self.rate_hz
        while True:
            now = self.elapsed_s()
            while self._disconnects and self._disconnects[0][0] <= now:
                _, down_s = self._disconnects.pop(0)
                self.drop_connections(down_s)
            due = int(now * self.rate_hz) + 1 - k
            if due > 0:
                frames = [self._make_frame(k + i) for i in range(due)]
                k += due
                self.samples_emitted = k
                self.latest = frames[-1]
                self._on_samples(frames)
                for listener in self._listeners:
                    listener(frames)
            await asyncio.sleep(max(0.0, k * period - self.elapsed_s()))

    # -- connections and faults ------------------------------------------------------------------------
    def _track(self) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
            task.add_done_callback(self._handlers.discard)

    def _accept(self, writer: asyncio.StreamWriter) -> bool:
        """Register a new connection (from its handler); refuse it (close at once) while the
        instrument is 'down'."""
        if self.elapsed_s() < self._down_until:
            writer.close()
            return False
        self._writers.add(writer)
        self._track()
        return True

    def _forget(self, writer: asyncio.StreamWriter) -> None:
        self._writers.discard(writer)
        writer.close()

    def _close_all_connections(self) -> None:
        for writer in list(self._writers):
            writer.close()
        self._writers.clear()

    def drop_connections(self, down_s: float = 0.0) -> None:
        """Close every client connection, as a cable pull or a reboot would, and refuse new ones
        for ``down_s`` seconds."""
        self._down_until = self.elapsed_s() + max(0.0, float(down_s))
        self._close_all_connections()

    def set_depth(self, depth_mm: float) -> None:
        """Move the simulated needle (if the source supports it)."""
        setter = getattr(self.source, "set_depth", None)
        if setter is None:
            raise ValueError("this peak source has no settable depth")
        setter(float(depth_mm), self.elapsed_s())

    # -- simulated insertion stage ---------------------------------------------------------------------
    async def _handle_stage(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        # the stage is another device: dropping the interrogator's connections leaves it alone
        self._stage_writers.add(writer)
        self._track()
        depth_of = getattr(self.source, "depth_mm", None)
        try:
            while not writer.is_closing():
                t = self.elapsed_s()
                msg = {"time_s": round(self._epoch0 + t, 6)}
                if depth_of is not None:
                    msg["depth_mm"] = round(float(depth_of(t)), 4)
                writer.write((json.dumps(msg) + "\n").encode())
                await writer.drain()
                await asyncio.sleep(1.0 / self.stage_rate_hz)
        except (ConnectionError, OSError):
            pass
        finally:
            self._stage_writers.discard(writer)
            writer.close()
