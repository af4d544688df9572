"""Publishing shapes: a WebSocket server at ``ws://HOST:PORT/shapes`` that also serves the browser
view at ``http://HOST:PORT/``, and optionally a ZeroMQ PUB socket for robot software.

Messages are JSON text, one per shape::

    {"type": "shape", "index": 1234, "time_s": 1700000000.123, "depth_mm": 90.0, "theta0_deg": 0.0,
     "tip_mm": [x, y, z], "s_mm": [...], "points_mm": [[x, y, z], ...],
     "curvature_per_mm": [[w1, w2], ...],            # model curvature at s_mm
     "aa_s_mm": [...], "aa_curvature_per_mm": [[w1, w2] | null, ...],   # measured, per AA
     "kappa_c_per_mm": [...], "w_init_per_mm": [w1, w2, w3],
     "flags": ["lost_peaks", ...], "message": "", "latency_ms": 0.61}

and, whenever the state changes and every 0.25 s, a status message::

    {"type": "status", "connected": true, "stale": false, "reference": "ready" | "capturing",
     "depth_source": "...", "depth_stale": false, "samples": n, "shapes": n, "bad_frames": n,
     "reconnects": n, "interrogator": "hyperion://..."}

A client may ask for fewer shapes with ``/shapes?max_hz=30`` (the browser view does) and may send
``{"command": "capture_reference"}`` to start a new reference capture.
"""

from __future__ import annotations

import asyncio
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
MAX_POINTS = 121


def _websockets():
    try:
        import websockets  # noqa: F401
        from websockets.asyncio.server import broadcast, serve
        from websockets.datastructures import Headers
        from websockets.http11 import Response
    except ImportError:  # pragma: no cover - depends on the environment
        raise NeedleShapeError("publishing needs websockets: pip install needleshape[live]") from None
    return serve, broadcast, Headers, Response


def _r(values, digits: int = 5):
    """Rounded nested lists with NaN as null (JSON has no NaN)."""
    a = np.round(np.asarray(values, dtype=float), digits)
    out = a.tolist()
    if np.isnan(a).any():
        def fix(x):
            return [fix(v) for v in x] if isinstance(x, list) else (None if isinstance(x, float) and math.isnan(x) else x)
        out = fix(out)
    return out


def shape_message(shape: LiveShape, aa_s_mm: np.ndarray | None = None, max_points: int = MAX_POINTS) -> dict:
    """The JSON-ready message of one shape (see the module docstring)."""
    msg = {"type": "shape", "index": shape.index, "time_s": shape.timestamp_s, "depth_mm": shape.depth_mm,
           "theta0_deg": shape.theta0_deg, "flags": list(shape.flags), "message": shape.message,
           "latency_ms": round(shape.latency_s * 1e3, 4)}
    curv = shape.curvatures
    msg["aa_curvature_per_mm"] = [None if not np.all(np.isfinite(c)) else _r(c, 7) for c in curv]
    r = shape.result
    if r is None:
        msg.update(tip_mm=None, s_mm=[], points_mm=[], curvature_per_mm=[], kappa_c_per_mm=None, w_init_per_mm=None,
                   aa_s_mm=None if aa_s_mm is None else _r(aa_s_mm, 3))
        return msg
    step = max(1, int(math.ceil((r.s_mm.size - 1) / (max_points - 1))))
    idx = np.r_[np.arange(0, r.s_mm.size - 1, step), r.s_mm.size - 1]
    msg.update(tip_mm=_r(r.tip_mm, 4), s_mm=_r(r.s_mm[idx], 3), points_mm=_r(r.positions_mm[idx], 4),
               curvature_per_mm=_r(r.curvature[idx, :2], 7), kappa_c_per_mm=_r(r.kappa_c, 7),
               w_init_per_mm=_r(r.w_init, 7), aa_s_mm=_r(r.aa_s_mm if aa_s_mm is None else aa_s_mm, 3))
    return msg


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
        self.port = self._server.sockets[0].getsockname()[1] if hasattr(self._server, "sockets") else self.port
        for sock in self._server.sockets:
            self.port = sock.getsockname()[1]
            break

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
        except ValueError:
            max_hz = 0.0
        self._subscribers[connection] = [1.0 / max_hz if max_hz > 0 else 0.0, -math.inf]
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

    def publish(self, shape: LiveShape, aa_s_mm=None) -> int:
        """Send a shape to every subscriber that is due one; returns how many got it."""
        if not self._subscribers:
            return 0
        _, broadcast, _, _ = _websockets()
        now = time.perf_counter()
        due = [c for c, (interval, last) in self._subscribers.items() if now - last >= interval]
        if not due:
            return 0
        text = json.dumps(shape_message(shape, aa_s_mm), separators=(",", ":"))
        for c in due:
            self._subscribers[c][1] = now
        broadcast(due, text)
        self.sent += len(due)
        return len(due)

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

    def publish(self, message: dict) -> None:
        try:
            self.socket.send_string(json.dumps(message, separators=(",", ":")), self._zmq.NOBLOCK)
        except self._zmq.Again:  # no room: a slow subscriber must not stall the stream
            pass

    def close(self) -> None:
        self.socket.close(linger=0)
