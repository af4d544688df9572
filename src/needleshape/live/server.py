"""Publishing shapes: a WebSocket server at ``ws://HOST:PORT/shapes`` that also serves the browser
view at ``http://HOST:PORT/``, and optionally a ZeroMQ PUB socket for robot software.

Messages are JSON text, one per shape::

    {"type": "shape", "index": 1234, "time_s": 1700000000.123, "depth_mm": 90.0, "theta0_deg": 0.0,
     "tip_mm": [x, y, z], "tip_radius95_mm": 0.8 | null,   # 95 % error bar of the tip (null: none)
     "s_mm": [...], "points_mm": [[x, y, z], ...],
     "curvature_per_mm": [[w1, w2], ...],            # model curvature at s_mm (if asked for)
     "aa_s_mm": [...], "aa_curvature_per_mm": [[w1, w2] | null, ...],   # measured, per AA
     "aa_used": [1, 2, 3],                           # AAs in the fit (1-based numbers)
     "kappa_c_per_mm": [...], "w_init_per_mm": [w1, w2, w3],
     "flags": ["lost_peaks", ...], "message": "", "latency_ms": 0.61}

and, whenever the state changes and every 0.25 s, a status message::

    {"type": "status", "connected": true, "stale": false, "reference": "ready" | "capturing",
     "depth_source": "...", "depth_stale": false, "samples": n, "shapes": n, "bad_frames": n,
     "reconnects": n, "interrogator": "hyperion://...", "needle_length_mm": 200.0, "needle": "serial",
     "clients": n, ...}

A client may ask for fewer shapes with ``/shapes?max_hz=30`` (the browser view does) and for
more or fewer points along the needle with ``points=N`` (default 61, evenly spaced in s), and for
the model curvature along the needle with ``curvature=1`` (otherwise ``curvature_per_mm`` is
empty: formatting it costs as much as the shape itself).

Security model (docs/live.md says it for users):

- **Who may connect.** Every request must name this server in its ``Host`` header: the bound
  address, a loopback name when bound to loopback, an IP literal or this machine's name when bound
  to every interface, or a host of ``allow_origins`` (a DNS-rebinding page names its own domain
  and is refused). A WebSocket handshake that carries an ``Origin`` (every browser sends one) must
  come from this server's own page (``Origin`` = ``http://`` + ``Host``) or from ``allow_origins``;
  a foreign page is refused with 403. Programs (no ``Origin``) may connect. At most
  ``max_clients`` subscribers at a time (503 beyond).
- **Who may command.** A command must carry the session's token, a random string made at start-up
  and embedded in the served page (``<meta name="needleshape-token">``): the page can read it, a
  page of another origin cannot (the same-origin policy, with the ``Host`` check against DNS
  rebinding), and a local program can read it from ``GET /``. With ``allow_commands=False`` no
  command is accepted at all. Every command's fields are checked by the session (names, types,
  bounds); a bad command gets ``{"type": "error", "message": ...}`` and changes nothing, a good one
  ``{"type": "reply", "command": ..., "ok": true}``. At most 20 commands per second per client.
- **Limits.** Incoming messages are at most 4 KiB. What is queued for a client is bounded
  (``max_buffer_bytes`` unsent): a client over it misses shapes, and one that stays over it for
  ``slow_client_timeout_s`` is disconnected, so a client that does not read costs neither memory
  nor the other clients' latency.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import hmac
import html
import ipaddress
import json
import logging
import math
import re
import secrets
import socket
import time
from dataclasses import dataclass, field
from importlib import resources
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numba import njit

from ..errors import NeedleShapeError
from .pipeline import LiveShape
from .window import Window

log = logging.getLogger(__name__)

_STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/index.html": ("index.html", "text/html; charset=utf-8"),
           "/view.js": ("view.js", "text/javascript; charset=utf-8")}
DEFAULT_POINTS = 61
MAX_POINTS = 1001
MAX_CLIENTS = 256  # the most --max-clients may ask for
MAX_MESSAGE_BYTES = 4096  # of a message from a client (a command)
COMMANDS_PER_SECOND = 20  # per client
LATENCY_WINDOW = 600_000  # latencies kept for statistics: 10 min at 1 kHz
#: A shape waits for the event loop's turn (one write for every shape of the turn) only while it
#: is younger than this, s; an older one (a burst of buffered frames, a slow fit) is written at
#: once with the shapes before it: receipt -> written stays about one shape's processing time.
FLUSH_AFTER_S = 0.25e-3


@functools.lru_cache(maxsize=1)
def _websockets():
    try:
        import websockets  # noqa: F401
        from websockets.asyncio.server import broadcast, serve
        from websockets.datastructures import Headers
        from websockets.http11 import Response
    except ImportError:  # pragma: no cover - depends on the environment
        raise NeedleShapeError("publishing needs websockets: pip install needleshape[live]") from None
    return serve, broadcast, Headers, Response


@functools.lru_cache(maxsize=256)
def _format(shape: tuple[int, ...], digits: int) -> str:
    cell = f"%.{digits}f"
    if len(shape) == 1:
        return "[" + ",".join([cell] * shape[0]) + "]"
    row = "[" + ",".join([cell] * shape[1]) + "]"
    return "[" + ",".join([row] * shape[0]) + "]"


def _num(x: float, digits: int) -> str:
    """JSON text of one number with fixed decimals; NaN and infinities become null."""
    return f"%.{digits}f" % x if math.isfinite(x) else "null"


def _arr(values, digits: int) -> str:
    """JSON text of a 1-D or 2-D float array with fixed decimals; NaN becomes null.

    Printf-style formatting of the whole array in one operation is several times faster than
    ``json.dumps`` of nested lists, which matters at 1000 messages per second.
    """
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return "[]"
    if np.isfinite(a).all():
        return _format(a.shape, digits) % tuple(a.ravel().tolist())
    rounded = np.round(a, digits).tolist()

    def fix(x):
        return [fix(v) for v in x] if isinstance(x, list) else (None if not math.isfinite(x) else x)

    return json.dumps(fix(rounded), separators=(",", ":"))


@functools.lru_cache(maxsize=256)
def _point_index(n: int, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` grid nodes, evenly spaced, last node included."""
    step = max(1, int(math.ceil((n - 1) / max(1, max_points - 1))))
    idx = np.r_[np.arange(0, n - 1, step), n - 1]
    idx.setflags(write=False)
    return idx


_SPLIT = 134217729.0  # 2^27 + 1 (Veltkamp)
_LIMIT = 4503599627370496.0  # 2^52: x * 10^d below it keeps frac(x * 10^d) exact


@njit(cache=True)
def _render(values, digits, segments, seg_start, out):
    """printf's "%.{d}f" of every value between the template's literal segments, as ASCII into ``out``.

    Correctly rounded like printf (half to even on the exact binary value): x * 10^d is formed
    with its exact rounding error (Dekker's product), so no decimal is ever off by one. Returns the
    length written, or -1 when a value is outside |x| 10^d < 2^52 (the caller then uses printf).
    """
    n = values.size
    pos = 0
    for i in range(n + 1):
        for j in range(seg_start[i], seg_start[i + 1]):
            out[pos] = segments[j]
            pos += 1
        if i == n:
            break
        x = values[i]
        d = digits[i]
        a = abs(x)
        p = 1.0
        for _ in range(d):
            p *= 10.0
        s = a * p
        if not s < _LIMIT:
            return -1
        # exact error of the product a * p (Dekker, no fused multiply-add needed)
        c = _SPLIT * a
        ahi = c - (c - a)
        alo = a - ahi
        c = _SPLIT * p
        phi = c - (c - p)
        plo = p - phi
        err = ((ahi * phi - s) + ahi * plo + alo * phi) + alo * plo
        fl = math.floor(s)
        frac = s - fl
        q = np.int64(fl)
        if frac > 0.5 or (frac == 0.5 and (err > 0.0 or (err == 0.0 and q % 2 == 1))):
            q += 1
        if math.copysign(1.0, x) < 0.0:
            out[pos] = 45  # '-'
            pos += 1
        ip = q
        scale = np.int64(1)
        for _ in range(d):
            scale *= 10
        ip = q // scale
        fp = q - ip * scale
        # integer part
        start = pos
        if ip == 0:
            out[pos] = 48
            pos += 1
        else:
            while ip > 0:
                out[pos] = 48 + ip % 10
                ip //= 10
                pos += 1
            k, m = start, pos - 1
            while k < m:
                t = out[k]
                out[k] = out[m]
                out[m] = t
                k += 1
                m -= 1
        if d > 0:
            out[pos] = 46  # '.'
            pos += 1
            for k in range(d - 1, -1, -1):
                out[pos + k] = 48 + fp % 10
                fp //= 10
            pos += d
    return pos


@functools.lru_cache(maxsize=64)
def _compiled_template(template: str) -> tuple:
    """A printf template of ``%.Nf`` fields as :func:`_render`'s literal segments and digit counts."""
    parts = re.split(r"%\.(\d)f", template)
    literals = [t.encode() for t in parts[0::2]]
    segments = np.frombuffer(b"".join(literals), dtype=np.uint8).copy()
    start = np.zeros(len(literals) + 1, dtype=np.int64)
    start[1:] = np.cumsum([len(t) for t in literals])
    digits = np.array([int(v) for v in parts[1::2]], dtype=np.int64)
    return segments, start, digits, segments.size + 24 * digits.size  # 24 bytes hold any value under 2^52


def _fill(template: str, values: np.ndarray) -> str:
    """``template % tuple(values)`` for a template of ``%.Nf`` fields only, ~6x faster (same text)."""
    segments, start, digits, size = _compiled_template(template)
    out = np.empty(size, dtype=np.uint8)
    n = _render(values, digits, segments, start, out)
    if n < 0:  # a value too large for the exact fixed-point path
        return template % tuple(values.tolist())
    return out[:n].tobytes().decode("ascii")


@functools.lru_cache(maxsize=64)
def _body_template(n_points: int, n_kc: int, n_aa: int, curvature: bool) -> str:
    """printf template of the numeric part of a shape message (all values finite)."""
    def vec(n, d):
        return "[" + ",".join([f"%.{d}f"] * n) + "]"

    def mat(n, k, d):
        return "[" + ",".join([vec(k, d)] * n) + "]"

    return ('"tip_mm":' + vec(3, 4) + ',"s_mm":' + vec(n_points, 3) + ',"points_mm":' + mat(n_points, 3, 4)
            + ',"curvature_per_mm":' + (mat(n_points, 2, 8) if curvature else "[]")
            + ',"kappa_c_per_mm":' + vec(n_kc, 8) + ',"w_init_per_mm":' + vec(3, 8)
            + ',"aa_s_mm":' + vec(n_aa, 3) + ',"aa_curvature_per_mm":' + mat(n_aa, 2, 8))


def encode_shape(shape: LiveShape, max_points: int = DEFAULT_POINTS, curvature: bool = True) -> str:
    """JSON text of the message of one shape (see the module docstring), with at most
    ``max_points`` points along the needle (evenly spaced in s, tip included); ``curvature=False``
    leaves out the model curvature along the needle (``curvature_per_mm`` is then [])."""
    lat = shape.latency_s * 1e3
    r = shape.result
    # the 95 % error bar of the tip, when the method computed one (JSON has no NaN: null)
    radius = float(r.tip_radius95_mm) if r is not None else math.nan
    parts = ['{"type":"shape","index":%d,"time_s":%s,"depth_mm":%s,"theta0_deg":%s,"flags":%s,"message":%s,'
             '"latency_ms":%s,"tip_radius95_mm":%s'
             % (shape.index, _num(shape.timestamp_s, 6), _num(shape.depth_mm, 4), _num(shape.theta0_deg, 4),
                json.dumps(list(shape.flags)), json.dumps(shape.message), _num(lat, 4), _num(radius, 4))]
    if r is None:
        aa = ",".join("null" if not np.all(np.isfinite(c)) else _arr(c, 8) for c in shape.curvatures)
        parts.append('"tip_mm":null,"s_mm":[],"points_mm":[],"curvature_per_mm":[],"kappa_c_per_mm":null,'
                     f'"w_init_per_mm":null,"aa_s_mm":{_arr(shape.aa_s_mm, 3)},"aa_curvature_per_mm":[{aa}],'
                     '"aa_used":[]')
        return ",".join(parts) + "}"
    idx = _point_index(r.s_mm.size, max_points)
    kc = np.atleast_1d(r.kappa_c)
    pieces = [r.tip_mm, r.s_mm[idx], r.positions_mm[idx].ravel()]
    if curvature:
        pieces.append(r.curvature[idx, :2].ravel())
    pieces += [kc, r.w_init, shape.aa_s_mm, shape.curvatures.ravel()]
    values = np.concatenate(pieces)
    if np.isfinite(values).all():
        # every number in one compiled pass (printf's text): json.dumps of lists took ~10x, a
        # printf of the whole template ~6x as long (0.12 ms of the ~0.3 ms a sample costs)
        parts.append(_fill(_body_template(idx.size, kc.size, shape.aa_s_mm.size, curvature), values))
    else:  # a lost peak (NaN curvature of an AA) or a diverged fit: the slower path with nulls
        aa = ",".join("null" if not np.all(np.isfinite(c)) else _arr(c, 8) for c in shape.curvatures)
        parts.append(f'"tip_mm":{_arr(r.tip_mm, 4)},"s_mm":{_arr(r.s_mm[idx], 3)},'
                     f'"points_mm":{_arr(r.positions_mm[idx], 4)},'
                     f'"curvature_per_mm":{_arr(r.curvature[idx, :2], 8) if curvature else "[]"},'
                     f'"kappa_c_per_mm":{_arr(kc, 8)},"w_init_per_mm":{_arr(r.w_init, 8)},'
                     f'"aa_s_mm":{_arr(shape.aa_s_mm, 3)},"aa_curvature_per_mm":[{aa}]')
    parts.append(f'"aa_used":{json.dumps(r.aa_used.tolist())}')
    return ",".join(parts) + "}"


def shape_message(shape: LiveShape, max_points: int = DEFAULT_POINTS, curvature: bool = True) -> dict:
    """The message of one shape as a dict (what :func:`encode_shape` sends)."""
    return json.loads(encode_shape(shape, max_points, curvature))


class CommandRejected(NeedleShapeError):
    """A client command that is refused (unknown, malformed, out of bounds, without the token)."""


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``host[:port]`` of a Host header (IPv6 in brackets) as (lower-case host, port); None if malformed."""
    try:
        parts = urlsplit("//" + value)
        host, port = parts.hostname, parts.port
    except ValueError:
        return None
    if not host or parts.path or parts.query or parts.fragment or parts.username is not None:
        return None
    return host.lower(), port


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


@dataclass
class _Subscriber:
    min_interval_s: float  # 0: every shape
    kind: tuple[int, bool]  # (points, curvature): what is encoded for it
    last_sent: float = -math.inf
    behind_since: float | None = None  # perf_counter() since which its unsent data is over the limit
    commands: collections.deque = field(default_factory=lambda: collections.deque(maxlen=COMMANDS_PER_SECOND))


class ShapeServer:
    """WebSocket + HTTP server of one live session.

    Parameters
    ----------
    host, port : where to listen (port 0: any free one; read :attr:`port` after :meth:`start`).
    on_command : callable(dict) -> None, optional
        Called with every authenticated command (the token removed); raises
        :class:`CommandRejected` (or any :class:`~needleshape.errors.NeedleShapeError`) to refuse it.
    allow_origins : sequence of str
        Origins (``http://host:port``) whose pages may connect besides this server's own page.
    allow_commands : bool
        False: no command is accepted from anyone.
    max_clients : int
        Subscribers at a time.
    max_buffer_bytes : int
        Unsent bytes a client may have before it misses shapes.
    slow_client_timeout_s : float
        A client over ``max_buffer_bytes`` for this long is disconnected, s.
    token : str, optional
        The command token (default: a fresh random one; read :attr:`token`).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, on_command=None, allow_origins=(),
                 allow_commands: bool = True, max_clients: int = 16, max_buffer_bytes: int = 1 << 20,
                 slow_client_timeout_s: float = 2.0, token: str | None = None) -> None:
        if not 1 <= int(max_clients) <= MAX_CLIENTS:
            raise NeedleShapeError(f"max_clients must be in 1..{MAX_CLIENTS}, got {max_clients}")
        if not (math.isfinite(slow_client_timeout_s) and 0 < slow_client_timeout_s <= 3600):
            raise NeedleShapeError(f"slow_client_timeout_s must be in (0, 3600] s, got {slow_client_timeout_s}")
        if int(max_buffer_bytes) < 1024:
            raise NeedleShapeError(f"max_buffer_bytes must be >= 1024, got {max_buffer_bytes}")
        self.host, self.port = host, int(port)
        self.on_command = on_command
        self.allow_origins = tuple(normalize_origin(o) for o in allow_origins)
        self.allow_commands = bool(allow_commands)
        self.max_clients = int(max_clients)
        self.max_buffer_bytes = int(max_buffer_bytes)
        self.slow_client_timeout_s = float(slow_client_timeout_s)
        self.token = token or secrets.token_urlsafe(24)
        self._server = None
        self._subscribers: dict = {}  # connection -> _Subscriber
        self.sent = 0
        self.skipped = 0  # shapes a client missed because it was behind
        self.dropped_clients = 0  # clients disconnected for not reading
        self.refused = collections.Counter()  # refused requests by reason: host, origin, full
        self.commands = 0
        self.rejected_commands = 0
        self.latencies_s = Window(LATENCY_WINDOW)  # receipt -> written to the sockets, last 10 min at 1 kHz
        self._pending: list[float] = []
        self._dirty: set = set()
        self._flush_scheduled = False
        self.last_status: dict | None = None
        self._allowed_hosts = self._hosts()
        token_html = html.escape(self.token, quote=True).encode()
        self._pages = {}
        for path, (name, ctype) in _STATIC.items():
            body = resources.files("needleshape.web").joinpath(name).read_bytes()
            self._pages[path] = (body.replace(b"__NEEDLESHAPE_TOKEN__", token_html), ctype)

    @property
    def clients(self) -> int:
        return len(self._subscribers)

    def stats(self) -> dict:
        """Counters of the server, for the status messages."""
        return {"clients": self.clients, "dropped_clients": self.dropped_clients, "skipped_shapes": self.skipped,
                "refused_connections": sum(self.refused.values()), "commands": self.commands,
                "rejected_commands": self.rejected_commands}

    # -- who may connect -------------------------------------------------------------------------------
    def _hosts(self) -> set[str]:
        bound = self.host.strip("[]").lower()
        hosts = {bound}
        if bound in _LOOPBACK_NAMES or bound.startswith("127.") or bound in ("", "0.0.0.0", "::"):
            hosts |= _LOOPBACK_NAMES
        if bound in ("", "0.0.0.0", "::"):
            name = socket.gethostname().lower()
            hosts |= {name, socket.getfqdn().lower(), name.split(".")[0]}
        for origin in self.allow_origins:
            hosts.add(urlsplit(origin).hostname)
        return hosts

    def _host_allowed(self, value: str | None) -> bool:
        if value is None:
            return False
        split = _split_host(value)
        if split is None:
            return False
        host, _ = split
        if host in self._allowed_hosts or host.endswith(".localhost") and "localhost" in self._allowed_hosts:
            return True
        # bound to every interface, a browser that typed one of our addresses names it as a literal;
        # a rebinding page always names its own domain
        return self.host.strip("[]") in ("", "0.0.0.0", "::") and _is_ip(host)

    def _origin_allowed(self, origin: str, host_header: str) -> bool:
        try:
            origin = normalize_origin(origin)
        except NeedleShapeError:
            return False
        if origin in self.allow_origins:
            return True
        own = {normalize_origin(f"{scheme}://{host_header}") for scheme in ("http", "https")}
        return origin in own

    def _process_request(self, connection, request):
        _, _, Headers, Response = _websockets()
        hosts = request.headers.get_all("Host")
        if len(hosts) != 1 or not self._host_allowed(hosts[0]):
            self.refused["host"] += 1
            return connection.respond(403, "Forbidden: this server does not answer to that host name\n")
        path = urlsplit(request.path).path
        if path == "/shapes":
            origins = request.headers.get_all("Origin")
            if len(origins) > 1 or (origins and not self._origin_allowed(origins[0], hosts[0])):
                self.refused["origin"] += 1
                return connection.respond(403, "Forbidden: pages of this origin may not connect\n")
            if len(self._subscribers) >= self.max_clients:
                self.refused["full"] += 1
                return connection.respond(503, f"Too many clients (at most {self.max_clients})\n")
            return None
        page = self._pages.get(path)
        if page is None:
            return connection.respond(404, "Not found\n")
        body, ctype = page
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store"),
                           ("X-Content-Type-Options", "nosniff"), ("X-Frame-Options", "DENY"),
                           ("Referrer-Policy", "no-referrer"),
                           ("Content-Security-Policy", "default-src 'self'; style-src 'self' 'unsafe-inline'; connect-src 'self'; frame-ancestors 'none'")])
        return Response(200, "OK", headers, body)

    async def start(self) -> None:
        _fill("%.1f", np.zeros(1))  # compile (or load) the message kernel before the first shape
        serve, _, _, _ = _websockets()
        self._server = await serve(self._handle, self.host, self.port, process_request=self._process_request,
                                   compression=None, max_size=MAX_MESSAGE_BYTES, max_queue=16, write_limit=1 << 20,
                                   ping_interval=10, ping_timeout=10, close_timeout=2, server_header=None)
        self.port = next(iter(self._server.sockets)).getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    # -- one client ------------------------------------------------------------------------------------
    async def _handle(self, connection) -> None:
        if len(self._subscribers) >= self.max_clients:  # two handshakes raced past the check
            self.refused["full"] += 1
            await connection.close(1013, "too many clients")
            return
        query = parse_qs(urlsplit(connection.request.path).query)
        try:
            max_hz = float(query.get("max_hz", ["0"])[0])
            points = int(query.get("points", [str(DEFAULT_POINTS)])[0])
        except ValueError:
            max_hz, points = 0.0, DEFAULT_POINTS
        if not math.isfinite(max_hz):
            max_hz = 0.0
        curvature = query.get("curvature", ["0"])[0] not in ("0", "false", "no")
        points = min(max(points, 2), MAX_POINTS)
        sub = _Subscriber(1.0 / max_hz if max_hz > 0 else 0.0, (points, curvature))
        self._subscribers[connection] = sub
        try:
            if self.last_status is not None:
                self._send(connection, json.dumps(self.last_status).encode())
            async for raw in connection:
                self._send(connection, json.dumps(self._command(raw, sub)).encode())
        except Exception:  # a client that goes away is not an error of the session
            pass
        finally:
            self._subscribers.pop(connection, None)

    def _command(self, raw, sub: _Subscriber) -> dict:
        """The reply to one message of a client."""
        now = time.monotonic()
        try:
            if len(sub.commands) == sub.commands.maxlen and now - sub.commands[0] < 1.0:
                raise CommandRejected(f"too many commands (at most {COMMANDS_PER_SECOND} per second)")
            sub.commands.append(now)
            if not isinstance(raw, str):
                raise CommandRejected("a command is a JSON text message")
            try:
                command = json.loads(raw, parse_constant=_no_constant)
            except (ValueError, RecursionError):
                raise CommandRejected("a command is a JSON object, e.g. {\"command\": \"capture_reference\", "
                                      "\"token\": ...}") from None
            if not isinstance(command, dict):
                raise CommandRejected("a command is a JSON object")
            if not self.allow_commands or self.on_command is None:
                raise CommandRejected("this session accepts no commands (live --read-only)")
            token = command.pop("token", None)
            if not isinstance(token, str) or not hmac.compare_digest(token.encode(), self.token.encode()):
                raise CommandRejected("missing or wrong token (it is in the page this server serves)")
            self.on_command(command)
        except NeedleShapeError as exc:
            self.rejected_commands += 1
            return {"type": "error", "message": str(exc)}
        self.commands += 1
        return {"type": "reply", "command": command.get("command"), "ok": True}

    # -- sending ---------------------------------------------------------------------------------------
    def _can_send(self, connection, sub: _Subscriber, now: float) -> bool:
        """Whether a client has room; a client that stays over its limit is disconnected."""
        transport = connection.transport
        if transport is None or transport.is_closing():
            return False
        if transport.get_write_buffer_size() <= self.max_buffer_bytes:
            sub.behind_since = None
            return True
        if sub.behind_since is None:
            sub.behind_since = now
        elif now - sub.behind_since > self.slow_client_timeout_s:
            # it does not read: hang up without a closing handshake (its buffer is full anyway)
            self.dropped_clients += 1
            self._subscribers.pop(connection, None)
            log.warning("WebSocket client %s dropped: it did not read for %.1f s",
                        getattr(connection, "remote_address", "?"), now - sub.behind_since)
            transport.abort()
        return False

    def publish(self, shape: LiveShape) -> int:
        """Queue a shape for every subscriber that is due one; returns how many will get it.

        The frames are written to the sockets once per turn of the event loop (one system call
        for every shape computed in that turn, instead of one per shape): on a busy machine the
        call costs more than encoding the message. A shape older than :data:`FLUSH_AFTER_S`
        (since its frame's receipt) is written at once, with the ones before it: a turn that
        works off a burst of frames must not hold the first shapes back for the whole burst.
        :attr:`latencies_s` gets, per shape, the time from the frame's receipt to that write.
        """
        if not self._subscribers:
            return 0
        now = time.perf_counter()
        groups: dict[tuple, list] = {}
        for c, sub in list(self._subscribers.items()):
            if now - sub.last_sent >= sub.min_interval_s:
                # a client that does not keep up must not make the session buffer without bound:
                # it misses shapes until it has caught up (every shape is in the recording anyway)
                if not self._can_send(c, sub, now):
                    self.skipped += 1
                    continue
                sub.last_sent = now
                groups.setdefault(sub.kind, []).append(c)
        sent = 0
        for (points, curvature), conns in groups.items():  # encode once per kind of message asked for
            text = encode_shape(shape, points, curvature).encode()
            for c in conns:
                if self._queue(c, text):
                    sent += 1
        if sent:
            self._pending.append(shape.receipt_s)
            if time.perf_counter() - self._pending[0] >= FLUSH_AFTER_S:
                self._flush()
            else:
                self._schedule_flush()
        self.sent += sent
        return sent

    def _schedule_flush(self) -> None:
        if not self._flush_scheduled:
            self._flush_scheduled = True
            asyncio.get_running_loop().call_soon(self._flush)

    def _send(self, connection, data: bytes) -> None:
        """Queue one message for one client (status, reply), within its limit."""
        sub = self._subscribers.get(connection)
        if sub is not None and self._can_send(connection, sub, time.perf_counter()) and self._queue(connection, data):
            self._schedule_flush()

    def _queue(self, connection, data: bytes) -> bool:
        # what websockets.broadcast does, minus the write: frame the message into the
        # connection's protocol buffer; _flush writes all buffered frames at once
        from websockets.protocol import State

        if connection.protocol.state is not State.OPEN:
            return False
        try:
            connection.protocol.send_text(data)
        except Exception:  # closing under our feet: it will be dropped by its handler
            return False
        self._dirty.add(connection)
        return True

    def _flush(self) -> None:
        self._flush_scheduled = False
        for connection in self._dirty:
            try:
                connection.send_data()
            except Exception:
                pass
        self._dirty.clear()
        now = time.perf_counter()
        for t in self._pending:
            self.latencies_s.append(now - t)
        self._pending.clear()

    def publish_status(self, status: dict) -> None:
        self.last_status = {"type": "status", **status, **self.stats()}
        if self._subscribers:
            data = json.dumps(self.last_status).encode()
            for c in list(self._subscribers):
                self._send(c, data)


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number")


def normalize_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case, without the default port; raises
    :class:`~needleshape.errors.NeedleShapeError` if ``origin`` is not an http(s) origin."""
    try:
        parts = urlsplit(origin.strip())
        port = parts.port
    except (ValueError, AttributeError):
        raise NeedleShapeError(f"{origin!r}: not an origin (expected http://HOST[:PORT])") from None
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") or parts.query \
            or parts.fragment or parts.username is not None:
        raise NeedleShapeError(f"{origin!r}: not an origin (expected http://HOST[:PORT])")
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    if port is None or port == {"http": 80, "https": 443}[scheme]:
        return f"{scheme}://{host}"
    return f"{scheme}://{host}:{port}"


class ZmqPublisher:
    """ZeroMQ PUB socket sending the same JSON messages (topic-less), never blocking."""

    def __init__(self, url: str) -> None:
        try:
            import zmq
        except ImportError:  # pragma: no cover
            raise NeedleShapeError("ZeroMQ publishing needs pyzmq: pip install needleshape[live]") from None
        self._zmq = zmq
        self._ctx = zmq.Context.instance()
        self.socket = self._ctx.socket(zmq.PUB)
        self.socket.setsockopt(zmq.SNDHWM, 10000)
        try:
            self.socket.bind(url)
        except zmq.ZMQError as exc:
            raise NeedleShapeError(f"{url}: cannot bind ZeroMQ socket ({exc})") from None

    def publish(self, message: dict | str) -> None:
        text = message if isinstance(message, str) else json.dumps(message, separators=(",", ":"))
        try:
            self.socket.send_string(text, self._zmq.NOBLOCK)
        except self._zmq.Again:  # no room: a slow subscriber must not stall the stream
            pass

    def close(self) -> None:
        self.socket.close(linger=0)
