"""Micron Optics sm130: the TCP protocol, an asyncio client and a simulator.

Requests are ASCII lines (``#IDN?``, ``#GET_SN``, ``#GET_DATA``, ``#GET_UNBUFFERED_DATA``, ...)
on port 1852. Every reply starts with its length as 10 ASCII digits, then that many bytes: text
for most commands, and for the data commands an 88-byte binary header followed by int32 peaks
(wavelength x granularity). The header is 22 little-endian 32-bit words; the fields used here
(as read by the lab's MATLAB ``FBGInterrogator.parse_data_header`` and other public sm130 clients):

======  ========================================================
bytes   field
======  ========================================================
16-23   int16 peak count of channels 1, 2, 3, 4
28-31   serial number (uint32)
32-35   time stamp, microseconds part (uint32)
36-39   time stamp, seconds (uint32)
46      error code (uint8; 0 = none)
48      buffer fill (uint8, %), 49 header version, 50-51 header length (88)
72-75   granularity (uint32): peaks are int32 wavelength x granularity
80-87   scan start and end wavelength x granularity (uint32)
======  ========================================================

``#GET_DATA`` returns the oldest sample in the instrument's buffer (so a client polling it sees
every sample once); ``#GET_UNBUFFERED_DATA`` returns the newest. The simulator also understands
``#SIM_SET_DEPTH MM`` and ``#SIM_DISCONNECT SECONDS`` for tests.
"""

from __future__ import annotations

import asyncio
import collections
import struct
import time
from collections.abc import AsyncIterator

import numpy as np

from .frame import InterrogatorProtocolError, PeakFrame
from .link import TcpLink
from .simulator import PeakSource, SimulatedInstrument

PORT = 1852
HEADER_BYTES = 88
N_CHANNELS = 4
GRANULARITY = 1_000_000  # the lab's readers divide by 1e6
MAX_REPLY_BYTES = 1 << 20
BUFFER_SAMPLES = 10_000


class SM130Error(RuntimeError):
    """The instrument reported an error (non-zero error code or an error reply)."""


def encode_reply(payload: bytes) -> bytes:
    """Length-prefixed reply: 10 ASCII digits, then the payload."""
    return b"%010d" % len(payload) + payload


def encode_data(frame: PeakFrame, serial: int, granularity: int = GRANULARITY, error_code: int = 0) -> bytes:
    """Binary payload of a data reply (header + int32 peaks), without the length prefix."""
    if frame.counts.size > N_CHANNELS:
        raise ValueError(f"the sm130 has {N_CHANNELS} channels, frame has {frame.counts.size}")
    counts = np.zeros(N_CHANNELS, dtype="<i2")
    counts[: frame.counts.size] = frame.counts
    header = bytearray(HEADER_BYTES)
    sec = int(np.floor(frame.timestamp_s))
    usec = min(int(round((frame.timestamp_s - sec) * 1e6)), 999_999)
    header[16:24] = counts.tobytes()
    struct.pack_into("<III", header, 28, serial & 0xFFFFFFFF, usec, sec & 0xFFFFFFFF)
    header[46] = error_code
    struct.pack_into("<BBH", header, 48, 0, 1, HEADER_BYTES)
    struct.pack_into("<I", header, 72, granularity)
    struct.pack_into("<II", header, 80, 1510 * granularity, 1590 * granularity)
    peaks = np.rint(np.nan_to_num(frame.wavelengths_nm) * granularity).astype("<i4")
    return bytes(header) + peaks.tobytes()


def decode_data(payload: bytes, receipt_s: float = float("nan")) -> PeakFrame:
    """Parse a data reply payload (without the 10-byte length prefix).

    Raises
    ------
    InterrogatorProtocolError
        If the payload is too short, its peak counts do not match its length, or its
        granularity is zero.
    SM130Error
        If the header carries a non-zero error code.
    """
    if len(payload) < HEADER_BYTES:
        raise InterrogatorProtocolError(f"sm130: data reply of {len(payload)} bytes is shorter than its header")
    counts = np.frombuffer(payload, dtype="<i2", count=N_CHANNELS, offset=16).astype(np.int64)
    serial, usec, sec = struct.unpack_from("<III", payload, 28)
    error_code = payload[46]
    (granularity,) = struct.unpack_from("<I", payload, 72)
    if error_code:
        raise SM130Error(f"sm130: instrument error code {error_code}")
    if np.any(counts < 0) or granularity == 0 or usec >= 1_000_000:
        raise InterrogatorProtocolError("sm130: invalid header (negative peak count, zero granularity or "
                                        "a time stamp of 1e6 microseconds or more)")
    n = int(counts.sum())
    if len(payload) != HEADER_BYTES + 4 * n:
        raise InterrogatorProtocolError(f"sm130: {n} peaks need {HEADER_BYTES + 4 * n} bytes, reply has {len(payload)}")
    wl = np.frombuffer(payload, dtype="<i4", count=n, offset=HEADER_BYTES) / float(granularity)
    return PeakFrame(sec + usec * 1e-6, counts, wl, str(serial), receipt_s)


async def _read_reply(reader: asyncio.StreamReader) -> bytes:
    prefix = await reader.readexactly(10)
    try:
        n = int(prefix.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise InterrogatorProtocolError(f"sm130: reply length prefix {prefix!r} is not a number") from None
    if not 0 <= n <= MAX_REPLY_BYTES:
        raise InterrogatorProtocolError(f"sm130: reply length {n} is out of range")
    return await reader.readexactly(n)


class SM130Client(TcpLink):
    """asyncio client of an sm130 on ``host:port``.

    :meth:`stream` polls ``#GET_DATA`` and yields each new sample once (a repeated time stamp
    is skipped); :attr:`bad_frames` counts replies dropped as malformed.
    """

    protocol = "sm130"

    def __init__(self, host: str, port: int = PORT, *, timeout_s: float = 2.0):
        super().__init__(host, port, timeout_s=timeout_s)

    async def command(self, command: str) -> bytes:
        """Send one command line and return the reply payload."""
        return await self._exchange(command.encode("ascii") + b"\n", _read_reply)

    async def idn(self) -> str:
        return (await self.command("#IDN?")).decode("ascii", "replace").strip()

    async def serial_number(self) -> str:
        return (await self.command("#GET_SN")).decode("ascii", "replace").strip()

    async def peaks(self, buffered: bool = False) -> PeakFrame:
        """One sample: the newest (``#GET_UNBUFFERED_DATA``) or the oldest buffered (``#GET_DATA``)."""
        payload = await self.command("#GET_DATA" if buffered else "#GET_UNBUFFERED_DATA")
        return decode_data(payload, time.perf_counter())

    async def stream(self) -> AsyncIterator[PeakFrame]:
        """Yield every sample once, by polling ``#GET_DATA``, until the connection ends."""
        if self._writer is None:
            await self.connect()
        last = None
        while True:
            try:
                payload = await self.command("#GET_DATA")
            except asyncio.IncompleteReadError:
                return
            try:
                frame = decode_data(payload, time.perf_counter())
            except (InterrogatorProtocolError, SM130Error):
                # the length prefix kept the framing: drop this reply, keep the connection
                self.bad_frames += 1
                continue
            if frame.timestamp_s == last:
                continue
            last = frame.timestamp_s
            yield frame


class SM130Simulator(SimulatedInstrument):
    """An sm130 on loopback (one port; see :class:`SimulatedInstrument` for the parameters)."""

    protocol = "sm130"

    def __init__(self, source: PeakSource, **kwargs) -> None:
        if source.n_channels > N_CHANNELS:
            raise ValueError(f"the sm130 has {N_CHANNELS} channels; the needle needs {source.n_channels}")
        super().__init__(source, **kwargs)
        self._buffers: list[tuple[collections.deque, asyncio.Event]] = []

    async def _start_protocol_servers(self) -> None:
        self.port = await self._serve(self._handle, self.port)

    def _on_samples(self, frames: list[PeakFrame]) -> None:
        for buffer, event in self._buffers:
            buffer.extend(frames)
            event.set()

    def _data(self, frame: PeakFrame) -> bytes:
        return encode_reply(encode_data(frame, self.serial))

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self._accept(writer):
            return
        # each connection sees the instrument's buffer from the moment it connected
        entry = (collections.deque(maxlen=BUFFER_SAMPLES), asyncio.Event())
        self._buffers.append(entry)
        buffer, event = entry
        try:
            while True:
                line = await reader.readline()
                if not line:
                    return
                parts = line.decode("ascii", "replace").strip().split()
                if not parts:
                    continue
                cmd, args = parts[0].upper(), parts[1:]
                if cmd == "#GET_DATA":
                    while not buffer:
                        if writer.is_closing():
                            return
                        event.clear()
                        try:
                            await asyncio.wait_for(event.wait(), 0.1)
                        except TimeoutError:
                            pass
                    reply = self._data(buffer.popleft())
                elif cmd == "#GET_UNBUFFERED_DATA":
                    reply = self._data(self.latest or self._make_frame(0))
                elif cmd == "#IDN?":
                    reply = encode_reply(b"Micron Optics sm130 (needleshape simulator)")
                elif cmd == "#GET_SN":
                    reply = encode_reply(str(self.serial).encode())
                elif cmd == "#FLUSH_BUFFER":
                    buffer.clear()
                    reply = encode_reply(b"Buffer flushed")
                elif cmd == "#SIM_SET_DEPTH" and args:
                    try:
                        self.set_depth(float(args[0]))
                        reply = encode_reply(b"Depth set")
                    except ValueError as exc:
                        reply = encode_reply(f"ERROR {exc}".encode())
                elif cmd == "#SIM_DISCONNECT":
                    self.drop_connections(float(args[0]) if args else 0.0)
                    return
                else:
                    reply = encode_reply(f"ERROR unknown command {cmd}".encode())
                writer.write(reply)
                await writer.drain()
        except (ConnectionError, OSError, asyncio.IncompleteReadError):
            pass
        finally:
            self._buffers.remove(entry)
            self._forget(writer)
