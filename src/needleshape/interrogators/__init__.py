"""FBG interrogators: their real wire protocols, asyncio clients and simulated servers.

- :mod:`.hyperion`: Luna / Micron Optics Hyperion (si155, ...), command port 51971, peak stream 51972.
- :mod:`.sm130`: Micron Optics sm130, port 1852.
- :mod:`.frame`: :class:`PeakFrame` (one sample off the wire) and the mapping of peaks onto gratings.
- :mod:`.simulator`: clock, faults and insertion stage shared by the simulated servers.
- :mod:`.scenario`: a scripted insertion (depth ramp, pauses, temperature drift, noise, lost
  peaks, disconnects) producing the peaks of a needle through the rod model.

:func:`open_client` turns ``hyperion://HOST[:PORT]`` or ``sm130://HOST[:PORT]`` into a client.
"""

from __future__ import annotations

from urllib.parse import urlsplit

from ..errors import NeedleShapeError
from .frame import InterrogatorProtocolError, PeakFrame, assign_peaks, frame_to_grid
from .hyperion import HyperionClient, HyperionSimulator
from .sm130 import SM130Client, SM130Simulator

PROTOCOLS = {"hyperion": (HyperionClient, HyperionSimulator, 51971), "sm130": (SM130Client, SM130Simulator, 1852)}

__all__ = [
    "PROTOCOLS",
    "HyperionClient",
    "HyperionSimulator",
    "InterrogatorProtocolError",
    "PeakFrame",
    "SM130Client",
    "SM130Simulator",
    "assign_peaks",
    "frame_to_grid",
    "open_client",
    "parse_url",
]


def parse_url(url: str) -> tuple[str, str, int]:
    """Split ``PROTOCOL://HOST[:PORT]`` into (protocol, host, port); the port defaults to the instrument's.

    Raises
    ------
    NeedleShapeError
        If the protocol is unknown or the URL has no host.
    """
    try:
        parts = urlsplit(url)
    except ValueError:  # urlsplit itself refuses e.g. 'hyperion://[::1'
        raise NeedleShapeError(f"{url}: not a valid URL (expected PROTOCOL://HOST[:PORT])") from None
    protocol = parts.scheme.lower()
    if protocol not in PROTOCOLS:
        raise NeedleShapeError(f"{url}: unknown interrogator protocol {protocol!r} (expected one of {', '.join(PROTOCOLS)})")
    try:
        port = parts.port
        host = parts.hostname
    except ValueError:  # 'hyperion://[::1' (an unclosed bracket), a port past 65535, ...
        raise NeedleShapeError(f"{url}: not a valid URL (expected {protocol}://HOST[:PORT], port 1..65535)") from None
    if not host:
        raise NeedleShapeError(f"{url}: no host (expected {protocol}://HOST[:PORT])")
    if port == 0:
        raise NeedleShapeError(f"{url}: port 0 is not an instrument's port (expected 1..65535)")
    if parts.path not in ("", "/") or parts.query or parts.fragment or parts.username is not None:
        raise NeedleShapeError(f"{url}: expected {protocol}://HOST[:PORT], without path, query or user")
    return protocol, host, port if port is not None else PROTOCOLS[protocol][2]


def open_client(url: str, *, timeout_s: float = 2.0) -> HyperionClient | SM130Client:
    """A (not yet connected) client for ``hyperion://HOST[:PORT]`` or ``sm130://HOST[:PORT]``."""
    protocol, host, port = parse_url(url)
    return PROTOCOLS[protocol][0](host, port, timeout_s=timeout_s)
