"""A live session: interrogator -> :class:`ShapePipeline` -> recording and publishing, with faults.

- The interrogator link is reopened with exponential backoff (0.1 s doubling to 2 s) whenever
  it drops or sends a frame whose framing is lost; clients are told (status ``connected``), and
  the first shape after a reconnection is flagged ``reconnected``.
- No frame for ``stale_after_s`` (0.5 s) -> status ``stale``; for ``reconnect_after_s`` (3 s) ->
  the link is closed and reopened (a link that died without closing never ends by itself).
- Every received frame is recorded, with the depth used, before it is processed; every shape
  after. A frame that breaks the processing is counted (``processing_errors``), never fatal.
- The processing runs in the event loop right where the frame is read: the shape costs well under
  the 1 ms between samples, and while it is computed later frames wait in the socket buffer
  rather than in a queue of our own (nothing is dropped; a backlog shows as latency).
- While a session runs (:func:`latency_settings`), the interpreter hands the GIL over every
  0.5 ms instead of 5 ms, and the objects alive at the start are frozen out of the garbage
  collector: the recording's HDF5 writes run in a worker thread, which otherwise held the event
  loop for up to 5 ms per hand-over, and a full collection walked every object of numpy, scipy,
  numba and h5py (50-100 ms at a time). Measured in ``benchmarks/bench_live.py``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import logging
import math
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np

from ..errors import NeedleShapeError
from ..interrogators.frame import PeakFrame
from .pipeline import MAX_REFERENCE_SAMPLES, DepthReading, LiveShape, ShapePipeline
from .server import CommandRejected
from .window import Window

log = logging.getLogger(__name__)

#: Latencies kept for statistics (10 min at 1 kHz); older ones are forgotten, memory stays bounded.
LATENCY_WINDOW = 600_000
#: The longest silence thresholds (``stale_after_s``, ``reconnect_after_s``) accepted, s.
MAX_SILENCE_S = 3600.0
#: The interpreter's thread switch interval while a session runs, s (Python's default: 5 ms).
SWITCH_INTERVAL_S = 0.5e-3

_latency_users = 0  # sessions running in this process under latency_settings()
_saved_switch_interval = 0.0
_froze = False  # whether latency_settings() froze the collector (not if the application had)


@contextlib.contextmanager
def latency_settings() -> Iterator[None]:
    """Process-wide settings for a low-latency stream, restored when the last session using them ends.

    - ``sys.setswitchinterval(SWITCH_INTERVAL_S)`` (if shorter than the current one): the thread
      writing the recording gives the GIL back to the event loop within 0.5 ms, not 5 ms;
    - ``gc.freeze()``: the objects alive at the start (modules, compiled kernels,
      caches) leave the collector's generations, so a full collection looks at the session's own
      objects only; ``gc.unfreeze()`` at the end. Garbage collection stays on. An application
      that froze objects itself keeps its own arrangement (nothing is frozen or unfrozen).
    """
    global _latency_users, _saved_switch_interval, _froze
    if _latency_users == 0:
        _saved_switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(_saved_switch_interval, SWITCH_INTERVAL_S))
        _froze = gc.get_freeze_count() == 0
        if _froze:
            # no gc.collect() first: it takes 0.1-0.5 s with numba and scipy loaded, at the start of
            # the stream; garbage frozen now is only kept until the unfreeze at the end
            gc.freeze()
    _latency_users += 1
    try:
        yield
    finally:
        _latency_users -= 1
        if _latency_users == 0:
            sys.setswitchinterval(_saved_switch_interval)
            if _froze:
                gc.unfreeze()


class LiveSession:
    """Run a pipeline on an interrogator stream.

    Parameters
    ----------
    client_factory : callable() -> client
        Makes a fresh (unconnected) interrogator client with an async ``stream()`` and ``close()``.
    pipeline : ShapePipeline
    depth_source : FixedDepth, ScheduleDepth or StreamDepth
    recorder : Recorder, optional
    server : ShapeServer, optional
    zmq : ZmqPublisher, optional
    stale_after_s : float
        Silence of the interrogator after which the output is marked stale, s.
    reconnect_after_s : float
        Silence after which the link is closed and reopened, s: a link that died without closing
        (a pulled cable) would otherwise wait forever.
    on_shape : callable(LiveShape), optional
        Called after each shape is published (tests, benchmarks).
    on_event : callable(str, dict), optional
        Called with every state change: ``connecting``, ``connected``, ``disconnected`` (with
        ``reason``), ``retrying`` (with ``delay_s`` and ``reason``), ``stale``, ``silent``,
        ``capture_reference``, ``reference_ready`` (the terminal reporter of ``live``).
    describe : str
        How the interrogator is named in status messages.
    """

    def __init__(self, client_factory: Callable, pipeline: ShapePipeline, depth_source, *, recorder=None, server=None,
                 zmq=None, stale_after_s: float = 0.5, reconnect_after_s: float = 3.0, on_shape: Callable[[LiveShape], None] | None = None,
                 on_event: Callable[[str, dict], None] | None = None, describe: str = "") -> None:
        for name, value in (("stale_after_s", stale_after_s), ("reconnect_after_s", reconnect_after_s)):
            if not (math.isfinite(value) and 0 < value <= MAX_SILENCE_S):
                raise NeedleShapeError(f"{name} must be in (0, {MAX_SILENCE_S:g}] s, got {value}")
        self.client_factory = client_factory
        self.pipeline = pipeline
        self.depth_source = depth_source
        self.recorder = recorder
        self.server = server
        self.zmq = zmq
        self.stale_after_s = float(stale_after_s)
        self.reconnect_after_s = float(reconnect_after_s)
        self.on_shape = on_shape
        self.on_event = on_event
        self.describe = describe
        if server is not None and server.on_command is None:
            server.on_command = self.command
        self.connected = False
        self.stale = True
        self.samples = 0
        self.shapes = 0
        self.reconnects = 0
        self.processing_errors = 0
        self.connection_errors: collections.deque[str] = collections.deque(maxlen=100)  # the latest
        self._errors_seen = 0
        # receipt -> shape computed and queued for publishing, of the last LATENCY_WINDOW shapes
        self.latencies_s = Window(LATENCY_WINDOW)
        self.last_shape: LiveShape | None = None
        self._bad_frames_done = 0
        self._client = None
        self._last_frame = -np.inf
        self._t0 = time.perf_counter()
        self._pending_capture: int | None = None
        self._reconnected = False
        self._had_connection = False
        self._stop = asyncio.Event()
        self._reference_seen = pipeline.reference_nm
        self._write: asyncio.Future | None = None

    # -- control ---------------------------------------------------------------------------------------
    def command(self, command: dict) -> None:
        """Carry out a client command, after checking every field.

        ``{"command": "capture_reference", "n_samples": N}`` (``n_samples`` optional, an integer in
        1..MAX_REFERENCE_SAMPLES; default the pipeline's ``reference_samples``): average the next N
        samples into a new reference.

        Raises
        ------
        CommandRejected
            If the command is unknown, has unknown fields, or a field of the wrong type or out of
            its bounds; nothing is changed then.
        """
        if not isinstance(command, dict):
            raise CommandRejected("a command is a JSON object")
        name = command.get("command")
        if name != "capture_reference":
            raise CommandRejected(f"unknown command {str(name)[:40]!r} (known: capture_reference)")
        unknown = sorted(set(command) - {"command", "n_samples"})
        if unknown:
            raise CommandRejected(f"capture_reference: unknown field {str(unknown[0])[:40]!r} (known: n_samples)")
        n = command.get("n_samples", self.pipeline.reference_samples)
        if isinstance(n, float) and n.is_integer():
            n = int(n)
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_REFERENCE_SAMPLES:
            raise CommandRejected(f"capture_reference: n_samples must be an integer in 1..{MAX_REFERENCE_SAMPLES}, "
                                  f"got {str(n)[:40]}")
        self._pending_capture = n

    def stop(self) -> None:
        self._stop.set()

    def _connection_error(self, message: str) -> None:
        self.connection_errors.append(message)
        self._errors_seen += 1

    @property
    def bad_frames(self) -> int:
        return self._bad_frames_done + (getattr(self._client, "bad_frames", 0) if self._client else 0)

    def status(self) -> dict:
        depth = self.depth_source.read(time.perf_counter() - self._t0)
        return {"connected": self.connected, "stale": self.stale,
                "reference": "capturing" if self.pipeline.capturing else "ready",
                "depth_source": self.depth_source.describe(), "depth_stale": bool(depth is None or depth.stale),
                "samples": self.samples, "shapes": self.shapes, "bad_frames": self.bad_frames,
                "processing_errors": self.processing_errors, "reconnects": self.reconnects,
                "depth_rejects": int(getattr(self.depth_source, "bad_messages", 0)),
                "implausible": self.pipeline.implausible_samples,
                "interrogator": self.describe, "needle_length_mm": float(self.pipeline.needle.length_mm),
                "needle": self.pipeline.needle.serial}

    def _publish_status(self) -> None:
        status = self.status()
        if self.server is not None:
            self.server.publish_status(status)
        if self.zmq is not None:
            self.zmq.publish({"type": "status", **status})

    def _event(self, kind: str, record: bool = True, **detail) -> None:
        log.info("%s %s", kind, detail)
        if self.recorder is not None and record:
            self.recorder.add_event(kind, self.pipeline.samples, **detail)
        if self.on_event is not None:
            try:
                self.on_event(kind, detail)
            except Exception as exc:  # a reporter must not take the session down
                log.warning("event callback failed: %s", exc)

    # -- per frame -------------------------------------------------------------------------------------
    def handle_frame(self, frame: PeakFrame) -> LiveShape | None:
        """Record and process one frame, publish its shape."""
        self._last_frame = time.perf_counter()
        self.samples += 1
        if self.stale:
            self.stale = False
            self._publish_status()
        if self._pending_capture is not None:
            self._event("capture_reference", n_samples=self._pending_capture)
            self.pipeline.capture_reference(self._pending_capture)
            self._pending_capture = None
            self._publish_status()
        depth = self.depth_source.read(self._last_frame - self._t0)
        reconnected = self._reconnected
        if self.recorder is not None:
            self.recorder.add_sample(frame, depth, time.time(), reconnected)
        try:
            if depth is None:
                if self.pipeline.capturing:
                    self.pipeline.process(frame, DepthReading(float(self.pipeline.needle.length_mm)))
                else:
                    self.pipeline.samples += 1  # no depth yet: recorded, but no shape
                shape = None
            else:
                shape = self.pipeline.process(frame, depth, reconnected=reconnected)
        except Exception as exc:  # a frame must never take the session down
            self.processing_errors += 1
            if self.processing_errors <= 3 or self.processing_errors % 1000 == 0:
                log.warning("sample %d not processed (%d so far): %s", self.samples - 1, self.processing_errors, exc)
            return None
        if self.pipeline.reference_nm is not self._reference_seen:
            self._reference_seen = self.pipeline.reference_nm
            if self.recorder is not None:
                self.recorder.add_reference(self.pipeline.samples - 1, self.pipeline.reference_nm)
            self._event("reference_ready")
            self._publish_status()
        if shape is None:
            return None
        self._reconnected = False
        if self.recorder is not None:
            self.recorder.add_shape(shape)
        if self.server is not None:
            self.server.publish(shape)
        if self.zmq is not None:
            from .server import encode_shape
            self.zmq.publish(encode_shape(shape, curvature=False))
        self.latencies_s.append(time.perf_counter() - shape.receipt_s)
        self.shapes += 1
        self.last_shape = shape
        if self.on_shape is not None:
            self.on_shape(shape)
        return shape

    # -- tasks -----------------------------------------------------------------------------------------
    async def _interrogator(self) -> None:
        backoff = 0.1
        announce = True  # "connecting" once at the start and once after each loss, not every retry
        while not self._stop.is_set():
            client = self.client_factory()
            self._client = client
            last_yield = time.perf_counter()
            if announce:
                self._event("connecting", record=False, interrogator=self.describe)
                announce = False
            errors_before = self._errors_seen
            try:
                async for frame in client.stream():
                    if not self.connected:
                        self.connected = True
                        backoff = 0.1
                        if self._had_connection:
                            self.reconnects += 1
                            self._reconnected = True
                        self._had_connection = True
                        self._event("connected", interrogator=self.describe)
                        self._publish_status()
                    self.handle_frame(frame)
                    if self._stop.is_set():
                        break
                    # reading a buffered frame does not suspend: while a backlog is worked off,
                    # yield every 2 ms so that publishing, the watchdog and the depth source run
                    now = time.perf_counter()
                    if now - last_yield > 0.002:
                        last_yield = now
                        await asyncio.sleep(0)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # refused, reset, timed out, out-of-step frames: reconnect
                self._connection_error(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
            finally:
                self._bad_frames_done += getattr(client, "bad_frames", 0)
                self._client = None
                try:
                    await client.close()
                except Exception:
                    pass
            # what ended this attempt: an error (the watchdog's "no data" counts), or a clean close
            reason = self.connection_errors[-1] if self._errors_seen > errors_before else "closed by the instrument"
            if self.connected:
                self.connected = False
                self._event("disconnected", reason=reason)
                self._publish_status()
                announce = True
            if self._stop.is_set():
                break
            self._event("retrying", record=False, delay_s=backoff, reason=reason)
            await asyncio.sleep(backoff)
            backoff = min(2.0, backoff * 2)

    async def _watchdog(self) -> None:
        last_flush = time.perf_counter()
        last_status = 0.0
        while True:
            await asyncio.sleep(0.05)
            now = time.perf_counter()
            if not self.stale and now - self._last_frame > self.stale_after_s:
                self.stale = True
                self._event("stale", silent_s=round(now - self._last_frame, 3))
                self._publish_status()
            client = self._client
            if (self.connected and client is not None and now - self._last_frame > self.reconnect_after_s
                    and hasattr(client, "abort")):
                self._event("silent", silent_s=round(now - self._last_frame, 3))
                self._connection_error(f"no data for {now - self._last_frame:.1f} s")
                self._last_frame = now  # once per silence
                client.abort()
            if now - last_status >= 0.25:
                last_status = now
                self._publish_status()
            if self.recorder is not None and now - last_flush >= 0.25:
                last_flush = now
                # the HDF5 writes run in a worker thread, one at a time, off the sample path;
                # shielded so that a cancellation never leaves a write running behind close()
                self._write = asyncio.ensure_future(asyncio.to_thread(self.recorder.write, self.recorder.take()))
                await asyncio.shield(self._write)

    async def run(self, duration_s: float | None = None) -> None:
        """Run until :meth:`stop`, cancellation, or ``duration_s`` seconds (under :func:`latency_settings`)."""
        with latency_settings():
            await self._run(duration_s)

    async def _run(self, duration_s: float | None) -> None:
        self._t0 = time.perf_counter()
        if self.server is not None:
            await self.server.start()
        tasks = [asyncio.create_task(self._interrogator()), asyncio.create_task(self._watchdog()),
                 asyncio.create_task(self.depth_source.run())]
        self._publish_status()
        try:
            if duration_s is None:
                await self._stop.wait()
            else:
                try:
                    await asyncio.wait_for(self._stop.wait(), duration_s)
                except TimeoutError:
                    pass
        finally:
            self._stop.set()
            for task in tasks:
                task.cancel()
            for task in tasks:
                try:
                    await task
                except (asyncio.CancelledError, Exception):
                    pass
            if self.server is not None:
                await self.server.stop()
            if self.zmq is not None:
                self.zmq.close()
            if self.recorder is not None:
                if self._write is not None:
                    try:
                        await self._write
                    except Exception as exc:  # a failed write must not hide the rest of the data
                        log.warning("recording: %s", exc)
                self.recorder.close()
