"""Publishing shapes: a WebSocket server at ``ws://HOST:PORT/shapes`` that also serves the browser
view at ``http://HOST:PORT/``, and optionally a ZeroMQ PUB socket for robot software.

Messages are JSON text, one per shape::

    {"type": "shape", "index": 1234, "time_s": 1700000000.123, "depth_mm": 90.0, "theta0_deg": 0.0,
     "tip_mm": [x, y, z], "s_mm": [...], "points_mm": [[x, y, z], ...],
     "curvature_per_mm": [[w1, w2], ...],            # model curvature at s_mm (if asked for)
     "aa_s_mm": [...], "aa_curvature_per_mm": [[w1, w2] | null, ...],   # measured, per AA
     "aa_used": [1, 2, 3],                           # AAs in the fit (1-based numbers)
     "kappa_c_per_mm": [...], "w_init_per_mm": [w1, w2, w3],
     "flags": ["lost_peaks", ...], "message": "", "latency_ms": 0.61}

and, whenever the state changes and every 0.25 s, a status message::

    {"type": "status", "connected": true, "stale": false, "reference": "ready" | "capturing",
     "depth_source": "...", "depth_stale": false, "samples": n, "shapes": n, "bad_frames": n,
     "reconnects": n, "interrogator": "hyperion://...", "needle_length_mm": 200.0, "needle": "serial"}

A client may ask for fewer shapes with ``/shapes?max_hz=30`` (the browser view does) and for
more or fewer points along the needle with ``points=N`` (default 61, evenly spaced in s), and for
the model curvature along the needle with ``curvature=1`` (otherwise ``curvature_per_mm`` is
empty: formatting it costs as much as the shape itself), and may send
``{"command": "capture_reference"}`` to start a new reference capture.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import json
import math
import time
from importlib import resources
from urllib.parse import parse_qs, urlsplit

import numpy as np

from ..errors import NeedleShapeError
from .pipeline import LiveShape

_STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/index.html": ("index.html", "text/html; charset=utf-8"),
           "/view.js": ("view.js", "text/javascript; charset=utf-8")}
DEFAULT_POINTS = 61
MAX_POINTS = 1001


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
    parts = ['{"type":"shape","index":%d,"time_s":%.6f,"depth_mm":%.4f,"theta0_deg":%.4f,"flags":%s,"message":%s,'
             '"latency_ms":%s' % (shape.index, shape.timestamp_s, shape.depth_mm, shape.theta0_deg,
                                  json.dumps(list(shape.flags)), json.dumps(shape.message),
                                  "%.4f" % lat if math.isfinite(lat) else "null")]
    r = shape.result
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
        # one printf of every number: several times faster than json.dumps at 1000 messages/s
        parts.append(_body_template(idx.size, kc.size, shape.aa_s_mm.size, curvature) % tuple(values.tolist()))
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


class ShapeServer:
    """WebSocket + HTTP server of one live session.

    Parameters
    ----------
    host, port : where to listen (port 0: any free one; read :attr:`port` after :meth:`start`).
    on_command : callable(dict) -> None, optional
        Called with every JSON command a client sends.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, on_command=None) -> None:
        self.host, self.port = host, int(port)
        self.on_command = on_command
        self._server = None
        self._subscribers: dict = {}  # connection -> [min interval s, last sent perf_counter]
        self.sent = 0
        self.skipped = 0
        self.latencies_s: collections.deque[float] = collections.deque(maxlen=600_000)  # last 10 min at 1 kHz
        self._pending: list[float] = []
        self._dirty: set = set()
        self._flush_scheduled = False
        self.max_buffer_bytes = 4 << 20
        self.last_status: dict | None = None
        self._pages = {path: (resources.files("needleshape.web").joinpath(name).read_bytes(), ctype)
                       for path, (name, ctype) in _STATIC.items()}

    @property
    def clients(self) -> int:
        return len(self._subscribers)

    async def start(self) -> None:
        serve, _, _, _ = _websockets()
        self._server = await serve(self._handle, self.host, self.port, process_request=self._process_request,
                                   compression=None, max_queue=64, write_limit=1 << 20)
        self.port = next(iter(self._server.sockets)).getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    def _process_request(self, connection, request):
        _, _, Headers, Response = _websockets()
        path = urlsplit(request.path).path
        if path == "/shapes":
            return None
        page = self._pages.get(path)
        if page is None:
            return connection.respond(404, "Not found\n")
        body, ctype = page
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store")])
        return Response(200, "OK", headers, body)

    async def _handle(self, connection) -> None:
        query = parse_qs(urlsplit(connection.request.path).query)
        try:
            max_hz = float(query.get("max_hz", ["0"])[0])
            points = int(query.get("points", [str(DEFAULT_POINTS)])[0])
        except ValueError:
            max_hz, points = 0.0, DEFAULT_POINTS
        curvature = query.get("curvature", ["0"])[0] not in ("0", "false", "no")
        points = min(max(points, 2), MAX_POINTS)
        self._subscribers[connection] = [1.0 / max_hz if max_hz > 0 else 0.0, -math.inf, (points, curvature)]
        try:
            if self.last_status is not None:
                await connection.send(json.dumps(self.last_status))
            async for raw in connection:
                try:
                    command = json.loads(raw)
                except (TypeError, ValueError):
                    continue
                if isinstance(command, dict) and self.on_command is not None:
                    self.on_command(command)
        except Exception:  # a client that goes away is not an error of the session
            pass
        finally:
            self._subscribers.pop(connection, None)

    def publish(self, shape: LiveShape) -> int:
        """Queue a shape for every subscriber that is due one; returns how many will get it.

        The frames are written to the sockets once per turn of the event loop (one system call
        for every shape computed in that turn, instead of one per shape): on a busy machine the
        call costs more than encoding the message. :attr:`latencies_s` gets, per shape, the time
        from the frame's receipt to that write.
        """
        if not self._subscribers:
            return 0
        now = time.perf_counter()
        groups: dict[tuple, list] = {}
        for c, sub in self._subscribers.items():
            if now - sub[1] >= sub[0]:
                sub[1] = now
                groups.setdefault(sub[2], []).append(c)
        sent = 0
        for (points, curvature), conns in groups.items():  # encode once per kind of message asked for
            text = None
            for c in conns:
                # a client that does not keep up must not make the session buffer without bound:
                # it misses shapes until it has caught up (every shape is in the recording anyway)
                transport = c.transport
                if transport is not None and transport.get_write_buffer_size() > self.max_buffer_bytes:
                    self.skipped += 1
                    continue
                if text is None:
                    text = encode_shape(shape, points, curvature).encode()
                if self._queue(c, text):
                    sent += 1
        if sent:
            self._pending.append(shape.receipt_s)
            if not self._flush_scheduled:
                self._flush_scheduled = True
                asyncio.get_running_loop().call_soon(self._flush)
        self.sent += sent
        return sent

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
        self.latencies_s.extend(now - t for t in self._pending)
        self._pending.clear()

    def publish_status(self, status: dict) -> None:
        self.last_status = {"type": "status", **status}
        if self._subscribers:
            _, broadcast, _, _ = _websockets()
            broadcast(list(self._subscribers), json.dumps(self.last_status))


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
