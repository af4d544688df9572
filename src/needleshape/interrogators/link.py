"""What every interrogator client shares: one TCP command connection, opened with a timeout,
closed quietly, aborted at once, and one command at a time.

The protocol clients (:class:`~needleshape.interrogators.hyperion.HyperionClient`,
:class:`~needleshape.interrogators.sm130.SM130Client`) subclass :class:`TcpLink` and add their
encoding, their commands and ``stream()``.
"""

from __future__ import annotations

import asyncio
import math

from ..errors import NeedleShapeError


class TcpLink:
    """A client's command connection to ``host:port``.

    Parameters
    ----------
    host : str
    port : int
        1..65535.
    timeout_s : float
        Timeout of a connection attempt and of a command's reply, s.

    Attributes
    ----------
    bad_frames : int
        Frames or replies dropped as malformed (counted by the subclass).
    """

    protocol = ""

    def __init__(self, host: str, port: int, *, timeout_s: float = 2.0) -> None:
        if not 1 <= int(port) <= 65535:
            raise NeedleShapeError(f"{self.protocol or 'interrogator'} port must be in 1..65535, got {port}")
        if not (math.isfinite(timeout_s) and 0 < timeout_s <= 600):
            raise NeedleShapeError(f"timeout_s must be in (0, 600] s, got {timeout_s}")
        self.host = host
        self.port = int(port)
        self.timeout_s = float(timeout_s)
        self.bad_frames = 0
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()  # one command and its reply at a time

    async def connect(self) -> None:
        """Open the command connection (``TimeoutError`` after ``timeout_s``)."""
        self._reader, self._writer = await asyncio.wait_for(asyncio.open_connection(self.host, self.port),
                                                            self.timeout_s)

    async def close(self) -> None:
        """Close every connection of the client; a link that is already gone is no error."""
        for writer in self._writers():
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass
        self._reader = self._writer = None

    def abort(self) -> None:
        """Close every connection now: a ``stream()`` waiting for data ends (a link that went
        silent without closing, e.g. a pulled cable, never ends by itself)."""
        for writer in self._writers():
            writer.close()

    def _writers(self) -> list[asyncio.StreamWriter]:
        """The open connections (subclasses with a second one, e.g. a stream port, add it)."""
        return [self._writer] if self._writer is not None else []

    async def _exchange(self, request: bytes, read_reply):
        """Send a request and read its reply with ``read_reply(reader)``, within ``timeout_s``."""
        if self._writer is None:
            await self.connect()
        async with self._lock:
            self._writer.write(request)
            await self._writer.drain()
            return await asyncio.wait_for(read_reply(self._reader), self.timeout_s)

    async def __aenter__(self):
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
