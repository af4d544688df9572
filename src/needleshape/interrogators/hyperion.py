"""Luna / Micron Optics Hyperion (si155 and kin): the TCP protocol, an asyncio client and a simulator.

Byte layout (all little-endian; it follows Luna's MIT-licensed ``hyperion.py`` v2, which packs
with native x86 alignment that adds no padding to these structs):

request       ``<BBHI``  options, reserved (0), command length, argument length  (8 bytes)
              then the ASCII command (``#GetPeaks``...) and the ASCII argument
response      ``<BBHI``  status (0 = success), response type, message length, content length
              then the ASCII message, then the binary content
peak content  ``<HHIQII`` header length (24 + 2 n_channels), version, reserved, serial number,
              time stamp s, time stamp ns  (24 bytes)
              then int16 peak count per channel, then float64 peak wavelengths (nm), channel-major

The command port is 51971; the peak stream (port 51972) sends response frames carrying peak
content back to back, without any request, while streaming is enabled.

The simulator also understands two commands of its own, for tests: ``#SimSetDepth MM`` and
``#SimDisconnect SECONDS`` (drop every connection and refuse new ones for that long).
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np

from .frame import InterrogatorProtocolError, PeakFrame
from .link import TcpLink
from .simulator import PeakSource, SimulatedInstrument

COMMAND_PORT = 51971
STREAM_PEAKS_PORT = 51972

_HEADER = struct.Struct("<BBHI")
_PEAK_HEADER = struct.Struct("<HHIQII")
PEAK_VERSION = 1
# A peak frame of 16 channels x 64 peaks is ~8 kB; anything past this means the framing is lost.
MAX_CONTENT_BYTES = 1 << 20
MAX_MESSAGE_BYTES = 1 << 16
# The simulator hangs up on a stream client more than this far behind (~10 min of 1 kHz frames).
MAX_STREAM_BACKLOG_BYTES = 64 << 20


@dataclass(frozen=True)
class HyperionResponse:
    """A reply of the instrument: its status, human-readable message and binary content."""

    status: int
    message: str
    content: bytes


class HyperionError(RuntimeError):
    """The instrument answered a command with a non-zero status (its message says why)."""


# -- encoding ------------------------------------------------------------------------------------------
def encode_request(command: str, argument: str = "", options: int = 0) -> bytes:
    """Bytes of a request: header, ASCII command, ASCII argument."""
    cmd = command.encode("ascii")
    arg = argument.encode("ascii")
    return _HEADER.pack(options, 0, len(cmd), len(arg)) + cmd + arg


def encode_response(content: bytes = b"", message: str = "", status: int = 0, response_type: int = 0) -> bytes:
    """Bytes of a response: header, ASCII message, binary content."""
    msg = message.encode("ascii")
    return _HEADER.pack(status, response_type, len(msg), len(content)) + msg + content


def encode_peaks(frame: PeakFrame, serial: int | None = None) -> bytes:
    """Peak content (the payload of ``#GetPeaks`` and of each streamed frame) of a frame."""
    sec = int(np.floor(frame.timestamp_s))
    ns = int(round((frame.timestamp_s - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    if serial is None:
        serial = int(frame.serial) if frame.serial.isdigit() else 0
    n = frame.counts.size
    return (
        _PEAK_HEADER.pack(_PEAK_HEADER.size + 2 * n, PEAK_VERSION, 0, serial, sec, ns)
        + frame.counts.astype("<i2").tobytes()
        + frame.wavelengths_nm.astype("<f8").tobytes()
    )


def decode_peaks(content: bytes, receipt_s: float = float("nan")) -> PeakFrame:
    """Parse peak content.

    Raises
    ------
    InterrogatorProtocolError
        If the lengths inside the content do not agree with each other.
    """
    if len(content) < _PEAK_HEADER.size:
        raise InterrogatorProtocolError(f"hyperion: peak content of {len(content)} bytes is shorter than its header")
    header_len, _version, _reserved, serial, sec, ns = _PEAK_HEADER.unpack_from(content)
    n2 = header_len - _PEAK_HEADER.size
    if n2 < 0 or n2 % 2 or header_len > len(content):
        raise InterrogatorProtocolError(f"hyperion: peak header length {header_len} is invalid for {len(content)} bytes")
    counts = np.frombuffer(content, dtype="<i2", count=n2 // 2, offset=_PEAK_HEADER.size).astype(np.int64)
    if np.any(counts < 0):
        raise InterrogatorProtocolError("hyperion: negative peak count")
    if ns >= 1_000_000_000:
        raise InterrogatorProtocolError(f"hyperion: time stamp with {ns} ns is invalid")
    n_peaks = int(counts.sum())
    if len(content) != header_len + 8 * n_peaks:
        raise InterrogatorProtocolError(
            f"hyperion: {n_peaks} peaks need {header_len + 8 * n_peaks} bytes, frame has {len(content)}"
        )
    wl = np.frombuffer(content, dtype="<f8", count=n_peaks, offset=header_len).astype(np.float64)
    return PeakFrame(sec + ns * 1e-9, counts, wl, str(serial), receipt_s)


async def _read_response(reader: asyncio.StreamReader) -> HyperionResponse:
    status, _type, msg_len, content_len = _HEADER.unpack(await reader.readexactly(_HEADER.size))
    if msg_len > MAX_MESSAGE_BYTES or content_len > MAX_CONTENT_BYTES:
        raise InterrogatorProtocolError(
            f"hyperion: response header claims {msg_len} + {content_len} bytes; the stream is out of step"
        )
    message = (await reader.readexactly(msg_len)).decode("ascii", "replace") if msg_len else ""
    content = await reader.readexactly(content_len) if content_len else b""
    return HyperionResponse(status, message, content)


# -- client --------------------------------------------------------------------------------------------
class HyperionClient(TcpLink):
    """asyncio client of a Hyperion: commands on ``port``, peak stream on ``stream_port``.

    Parameters
    ----------
    host : str
        Instrument address.
    port : int
        Command port (51971 on the instrument).
    stream_port : int or None
        Peak-stream port; default ``port + 1`` (51972 on the instrument).
    timeout_s : float
        Timeout of a connection attempt and of a command's reply, s.

    Notes
    -----
    :attr:`bad_frames` counts streamed frames that were dropped because their content was
    inconsistent; a frame whose *header* is inconsistent ends the stream with
    :class:`InterrogatorProtocolError`, as the byte stream can no longer be trusted (reconnect).
    """

    protocol = "hyperion"

    def __init__(self, host: str, port: int = COMMAND_PORT, stream_port: int | None = None, *, timeout_s: float = 2.0):
        super().__init__(host, port, timeout_s=timeout_s)
        self.stream_port = int(stream_port) if stream_port is not None else self.port + 1
        self._stream_writer: asyncio.StreamWriter | None = None

    def _writers(self) -> list[asyncio.StreamWriter]:
        return super()._writers() + ([self._stream_writer] if self._stream_writer is not None else [])

    async def command(self, command: str, argument: str = "") -> HyperionResponse:
        """Send a command and return the reply.

        Raises
        ------
        HyperionError
            If the instrument reports a non-zero status.
        """
        response = await self._exchange(encode_request(command, argument), _read_response)
        if response.status != 0:
            raise HyperionError(f"hyperion {command}: {response.message or f'status {response.status}'}")
        return response

    async def serial_number(self) -> str:
        return (await self.command("#GetSerialNumber")).content.decode("ascii", "replace")

    async def channel_count(self) -> int:
        return struct.unpack("<I", (await self.command("#GetDutChannelCount")).content)[0]

    async def peaks(self) -> PeakFrame:
        """The latest sample (``#GetPeaks``)."""
        content = (await self.command("#GetPeaks")).content
        return decode_peaks(content, time.perf_counter())

    async def set_streaming_divider(self, divider: int) -> None:
        """Stream every ``divider``-th sample (``#SetPeakDataStreamingDivider``)."""
        await self.command("#SetPeakDataStreamingDivider", str(int(divider)))

    async def enable_streaming(self, enabled: bool = True) -> None:
        await self.command("#EnablePeakDataStreaming" if enabled else "#DisablePeakDataStreaming")

    async def stream(self) -> AsyncIterator[PeakFrame]:
        """Connect to the peak-stream port and yield every frame until the connection ends.

        Streaming is enabled first over the command connection. Ends quietly when the instrument
        closes the stream; raises :class:`InterrogatorProtocolError` on a frame whose header is
        out of step, ``ConnectionError``/``OSError`` on a broken link.
        """
        await self.enable_streaming(True)
        reader, writer = await asyncio.wait_for(asyncio.open_connection(self.host, self.stream_port), self.timeout_s)
        self._stream_writer = writer
        try:
            while True:
                try:
                    response = await _read_response(reader)
                except asyncio.IncompleteReadError:
                    return
                if response.status != 0:
                    self.bad_frames += 1
                    continue
                try:
                    yield decode_peaks(response.content, time.perf_counter())
                except InterrogatorProtocolError:
                    self.bad_frames += 1
        finally:
            self._stream_writer = None
            writer.close()


# -- simulator -----------------------------------------------------------------------------------------
class HyperionSimulator(SimulatedInstrument):
    """A Hyperion on loopback: command port ``port``, peak stream on ``port + 1``.

    See :class:`~needleshape.interrogators.simulator.SimulatedInstrument` for the parameters.
    """

    protocol = "hyperion"

    def __init__(self, source: PeakSource, **kwargs) -> None:
        super().__init__(source, **kwargs)
        self.streaming = True  # the instrument streams by default
        self.divider = 1
        self.stream_port = 0
        self._stream_writers: set[asyncio.StreamWriter] = set()

    async def _start_protocol_servers(self) -> None:
        if self.port != 0:
            self.port = await self._serve(self._handle_command, self.port)
            self.stream_port = await self._serve(self._handle_stream, self.port + 1)
            return
        # any free port: the one after it must be free too (the stream), else try another
        for _ in range(50):
            command = await asyncio.start_server(self._handle_command, self.host, 0)
            port = command.sockets[0].getsockname()[1]
            try:
                stream = await asyncio.start_server(self._handle_stream, self.host, port + 1)
            except OSError:
                command.close()
                await command.wait_closed()
                continue
            self._servers += [command, stream]
            self.port, self.stream_port = port, port + 1
            return
        raise OSError(f"no free pair of consecutive ports on {self.host}")

    def _on_samples(self, frames: list[PeakFrame]) -> None:
        if not (self.streaming and self._stream_writers):
            return
        first = self.samples_emitted - len(frames)
        payload = b"".join(
            encode_response(encode_peaks(f, self.serial))
            for i, f in enumerate(frames)
            if (first + i) % self.divider == 0
        )
        if not payload:
            return
        for writer in list(self._stream_writers):
            if writer.is_closing():
                self._stream_writers.discard(writer)
                continue
            if writer.transport.get_write_buffer_size() > MAX_STREAM_BACKLOG_BYTES:
                # a client that stopped reading: hang up on it rather than buffer without bound
                self._stream_writers.discard(writer)
                self._forget(writer)
                continue
            writer.write(payload)

    async def _handle_stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self._accept(writer):
            return
        self._stream_writers.add(writer)
        try:
            await reader.read()  # nothing is expected from the client: wait for it to go
        except (ConnectionError, OSError):
            pass
        finally:
            self._stream_writers.discard(writer)
            self._forget(writer)

    def _execute(self, command: str, argument: str) -> bytes:
        cmd = command.lower()
        if cmd == "#getserialnumber":
            return encode_response(str(self.serial).encode(), "Serial number retrieved")
        if cmd == "#getdutchannelcount":
            return encode_response(struct.pack("<I", self.source.n_channels))
        if cmd == "#isready":
            return encode_response(b"\x01")
        if cmd == "#getfirmwareversion":
            return encode_response(b"needleshape-simulator")
        if cmd == "#getlaserscanspeed":
            return encode_response(struct.pack("<I", int(self.rate_hz)))
        if cmd == "#getpeaks":
            frame = self.latest or self._make_frame(0)
            return encode_response(encode_peaks(frame, self.serial))
        if cmd == "#enablepeakdatastreaming":
            self.streaming = True
            return encode_response(message="Peak data streaming enabled")
        if cmd == "#disablepeakdatastreaming":
            self.streaming = False
            return encode_response(message="Peak data streaming disabled")
        if cmd == "#getpeakdatastreamingdivider":
            return encode_response(struct.pack("<I", self.divider))
        if cmd == "#setpeakdatastreamingdivider":
            try:
                divider = int(argument)
                if divider < 1:
                    raise ValueError
            except ValueError:
                return encode_response(message=f"Invalid divider {argument!r}", status=1)
            self.divider = divider
            return encode_response(message=f"Peak data streaming divider set to {divider}")
        if cmd == "#simsetdepth":
            try:
                self.set_depth(float(argument))
            except ValueError as exc:
                return encode_response(message=f"Cannot set depth: {exc}", status=1)
            return encode_response(message=f"Depth set to {float(argument)} mm")
        if cmd == "#simdisconnect":
            return b""  # handled by the caller, after the connection loop
        return encode_response(message=f"Unknown command {command}", status=1)

    async def _handle_command(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self._accept(writer):
            return
        try:
            while True:
                _options, _reserved, cmd_len, arg_len = _HEADER.unpack(await reader.readexactly(_HEADER.size))
                if cmd_len > MAX_MESSAGE_BYTES or arg_len > MAX_MESSAGE_BYTES:
                    break  # not a Hyperion client: hang up as the instrument would
                command = (await reader.readexactly(cmd_len)).decode("ascii", "replace")
                argument = (await reader.readexactly(arg_len)).decode("ascii", "replace") if arg_len else ""
                if command.lower() == "#simdisconnect":
                    writer.write(encode_response(message="Disconnecting"))
                    await writer.drain()
                    self.drop_connections(float(argument or 0.0))
                    return
                writer.write(self._execute(command, argument))
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        finally:
            self._forget(writer)
