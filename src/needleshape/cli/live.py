"""``needleshape simulate-interrogator`` and ``needleshape live`` (``needleshape replay``: :mod:`.replay`).

Examples::

    needleshape simulate-interrogator --protocol hyperion --port 51971 --depth 90 \\
        --write-reference ref.txt                        # peaks on 51972, insertion stage on 51973
    needleshape live --interrogator hyperion://127.0.0.1:51971 --reference ref.txt \\
        --depth-source tcp://127.0.0.1:51973 --serve 127.0.0.1:8765 --record run.h5
    # browse http://127.0.0.1:8765/ ; shapes as JSON on ws://127.0.0.1:8765/shapes
    needleshape replay run.h5 -o shapes.csv
"""

from __future__ import annotations

import asyncio
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from .._io import check_outputs
from . import _args
from ..errors import NeedleShapeError


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise NeedleShapeError(f"{what} {text!r}: expected HOST:PORT")
    return host, int(port)


def _load_needle(path):
    from ..needle import Needle, example_needle

    return example_needle() if path is None else Needle.from_file(path)


def register(subparsers) -> None:
    sim = subparsers.add_parser(
        "simulate-interrogator", help="a simulated Hyperion or sm130 on loopback, fed by a scripted insertion",
        description="Serve the real wire protocol of a Hyperion (command port PORT, peak stream PORT+1) or an "
                    "sm130 (PORT) with peaks of a needle in a scripted insertion (elastic-rod model, temperature "
                    "drift, noise, lost peaks, disconnects), plus the insertion stage's depth as JSON lines.")
    sim.add_argument("--protocol", choices=("hyperion", "sm130"), default="hyperion",
                     help="wire protocol to serve (default hyperion)")
    sim.add_argument("--host", default="127.0.0.1", metavar="ADDR", help="address to bind (default 127.0.0.1)")
    sim.add_argument("--port", type=_args.port(), default=None, metavar="PORT",
                     help="command port, 1-65535 (default 51971 hyperion, 1852 sm130)")
    sim.add_argument("--needle", type=Path, default=None, metavar="NEEDLE.json",
                     help="needle file (default: the bundled example, the paper's needle)")
    where = sim.add_mutually_exclusive_group()
    where.add_argument("--depth", type=_args.real(0.0, 10_000.0, lo_open=True), default=None, metavar="MM",
                       help="steady insertion depth (mm, default 90)")
    where.add_argument("--scenario", type=Path, default=None, metavar="SCENARIO.json",
                       help="scenario JSON file (default: a steady insertion at --depth)")
    sim.add_argument("--rate-hz", type=_args.real(0.0, 100_000.0, lo_open=True), default=1000.0, metavar="HZ",
                     help="sample rate (Hz, default 1000)")
    sim.add_argument("--stage-port", type=_args.integer(-1, 65535), default=None, metavar="PORT",
                     help="port of the simulated insertion stage's depth stream (default PORT+2; -1: none)")
    sim.add_argument("--write-reference", type=Path, default=None, metavar="REF.txt",
                     help="write the unstrained wavelengths as an interrogator log, for `live --reference` "
                          "(default: none)")
    sim.add_argument("--duration", type=_args.real(0.0, 1e7, lo_open=True), default=None, metavar="S",
                     help="stop after S seconds (s, default: run until Ctrl-C)")
    sim.set_defaults(handler=_simulate_interrogator)

    live = subparsers.add_parser(
        "live", help="live shape sensing: interrogator stream -> shape per sample -> WebSocket, browser, HDF5",
        description="Compute the needle shape for every interrogator sample, publish it on ws://HOST:PORT/shapes "
                    "(browser view at http://HOST:PORT/), record every raw sample and shape to HDF5.")
    live.add_argument("--interrogator", required=True, metavar="URL", help="hyperion://HOST[:PORT] or sm130://HOST[:PORT]")
    live.add_argument("--needle", type=Path, required=True, metavar="NEEDLE.json",
                      help="calibrated needle file (the lab's JSON or needleshape's own)")
    depth = live.add_mutually_exclusive_group(required=True)
    depth.add_argument("--depth", type=float, metavar="MM", help="fixed insertion depth (mm)")
    depth.add_argument("--depth-source", metavar="URL", help="insertion stage: tcp://HOST:PORT or udp://HOST:PORT (JSON lines)")
    depth.add_argument("--depth-schedule", type=Path, metavar="FILE", help="CSV time_s,depth_mm[,theta0_deg]")
    live.add_argument("--reference", type=Path, default=None, metavar="FILE",
                      help="unstrained wavelengths (interrogator log or CSV, averaged); default the needle's, "
                           "else the first --reference-samples samples (needle straight)")
    live.add_argument("--reference-samples", type=int, default=200, metavar="N",
                      help="samples of a reference capture (default 200)")
    _args.add_theta0(live, 3600.0, "initial rotation angle theta0 (deg, default 0)")
    from ..methods import DEFAULT_METHOD, METHODS

    live.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                      help=f"shape method (default {DEFAULT_METHOD}; see needleshape.methods)")
    live.add_argument("--tissue", default=None, metavar="TISSUE",
                      help="model tissue (as for sense --tissue): a tissue JSON file or a preset such as soft-hard-jig; "
                           "kappa_c fixed at its values (default: one layer, kappa_c fitted)")
    live.add_argument("--fit-kappa-c", action="store_true",
                      help="with --tissue: fit the reached layers' kappa_c too (default: fixed)")
    _args.add_entry_stiffness(live)
    _args.add_error_bar_scale(live)
    live.add_argument("--rotations", default=None, metavar="DEPTH:DEG[,...]|FILE",
                      help="rotations of the needle about its axis at given depths (mm:deg; default: none)")
    live.add_argument("--depth-resolution", type=float, default=0.0, metavar="MM",
                      help="round the depth to this step before fitting (default 0: exact)")
    live.add_argument("--max-jump", type=float, default=None, metavar="NM",
                      help="plausibility: a peak moving more than NM nm between consecutive samples is left out "
                           "of the fit and the shape flagged 'implausible' (default 0.02; 0: no check)")
    live.add_argument("--serve", default="127.0.0.1:8765", metavar="HOST:PORT",
                      help="WebSocket/HTTP address (default 127.0.0.1:8765; 'none' to disable)")
    live.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                      help="a web origin (http://HOST[:PORT]) whose pages may also subscribe; repeatable "
                           "(default: only the served page; programs without an Origin header may always subscribe)")
    live.add_argument("--read-only", action="store_true",
                      help="accept no command from any client (default: commands carrying the page's token)")
    live.add_argument("--max-clients", type=int, default=16, metavar="N",
                      help="WebSocket subscribers at a time (default 16)")
    live.add_argument("--status-every", type=float, default=5.0, metavar="S",
                      help="print a one-line status on stderr every S seconds (default 5; 0: never)")
    live.add_argument("--zmq", default=None, metavar="URL",
                      help="also publish on a ZeroMQ PUB socket, e.g. tcp://127.0.0.1:5556 (default: none)")
    live.add_argument("--record", type=Path, default=None, metavar="REC.h5",
                      help="HDF5 recording of every sample and shape (default: none)")
    live.add_argument("--record-bag", type=Path, default=None, metavar="OUT",
                      help="also record a ROS 2 bag (MCAP) on the lab's topics, for ros2 bag play "
                           "(`needleshape docs ros2`; default: none)")
    live.add_argument("--record-bag-shape-rate", type=float, default=20.0, metavar="HZ",
                      help="shapes per second written to --record-bag (Hz, default 20, as the lab's node)")
    live.add_argument("--stale-after", type=float, default=0.5, metavar="S", help="silence that marks output stale (s, default 0.5)")
    live.add_argument("--duration", type=float, default=None, metavar="S",
                      help="stop after S seconds (s, default: run until Ctrl-C)")
    live.set_defaults(handler=_live)


def _on_signals(callback) -> None:
    """Call ``callback`` on SIGINT and SIGTERM (where the event loop supports it)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, callback)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread, or Windows
            pass


# -- simulate-interrogator -----------------------------------------------------------------------------
def _simulate_interrogator(args) -> int:
    from .. import fbg
    from ..interrogators import PROTOCOLS
    from ..interrogators.scenario import Scenario, ScenarioSource

    needle = _load_needle(args.needle)
    if args.scenario is not None:
        scenario = Scenario.from_file(args.scenario)
    else:
        depth = 90.0 if args.depth is None else args.depth
        if not (math.isfinite(depth) and 0 < depth <= needle.length_mm):
            raise NeedleShapeError(f"--depth {depth}: must be in (0, {needle.length_mm}] mm")
        scenario = Scenario.steady(depth)
    if not args.rate_hz > 0:
        raise NeedleShapeError(f"--rate-hz {args.rate_hz}: must be > 0")
    port = PROTOCOLS[args.protocol][2] if args.port is None else args.port
    stage = port + 2 if args.stage_port is None else (None if args.stage_port < 0 else args.stage_port)
    highest = max(port + (1 if args.protocol == "hyperion" else 0), stage or 0)
    if highest > 65535:
        raise NeedleShapeError(f"--port {port}: the {args.protocol} simulator also uses port {highest} (peak stream "
                               "PORT+1, stage PORT+2), above 65535; give a lower --port or --stage-port")
    source = ScenarioSource(needle, scenario)
    if args.write_reference is not None:
        check_outputs([args.needle, args.scenario], [args.write_reference])
        fbg.write_interrogator_log(args.write_reference, source.reference_nm[None])
    simulator_cls = PROTOCOLS[args.protocol][1]
    try:
        sim = simulator_cls(source, rate_hz=args.rate_hz, host=args.host, port=port, stage_port=stage)
    except ValueError as exc:
        raise NeedleShapeError(f"{args.protocol}: {exc}") from None

    async def main():
        stop = asyncio.Event()
        _on_signals(stop.set)
        await sim.start()
        extra = f", peak stream on {sim.stream_port}" if args.protocol == "hyperion" else ""
        stage_txt = f", insertion stage on tcp://{args.host}:{sim.stage_port}" if sim.stage_port is not None else ""
        print(f"simulated {args.protocol} on {args.host}:{sim.port}{extra}{stage_txt}; Ctrl-C to stop", flush=True)
        try:
            await asyncio.wait_for(stop.wait(), args.duration)
        except asyncio.TimeoutError:
            pass
        finally:
            await sim.stop()

    asyncio.run(main())
    return 0


# -- live ----------------------------------------------------------------------------------------------
def _finite_in(value: float, lo: float, hi: float, option: str, unit: str, *, open_lo: bool = True) -> float:
    ok = math.isfinite(value) and (lo < value if open_lo else lo <= value) and value <= hi
    if not ok:
        raise NeedleShapeError(f"{option} {value}: must be a number in {'(' if open_lo else '['}{lo:g}, {hi:g}] {unit}")
    return value


class _Console:
    """What ``live`` says on stderr: each state change of the link, and a periodic status line."""

    def __init__(self, url: str, stream=None) -> None:
        self.url = url
        self.stream = stream if stream is not None else sys.stderr
        self._last_retry: tuple | None = None
        self._last_retry_t = -math.inf
        self._last = None  # (time, samples, shapes, implausible) at the previous status line

    def say(self, text: str) -> None:
        print(f"needleshape live: {text}", file=self.stream, flush=True)

    def on_event(self, kind: str, detail: dict) -> None:
        if kind == "connecting":
            self.say(f"connecting to {self.url}")
        elif kind == "connected":
            self._last_retry = None
            self.say(f"connected to {self.url}")
        elif kind == "disconnected":
            self.say(f"lost {self.url} ({detail.get('reason', 'closed')})")
        elif kind == "retrying":
            key = (detail.get("reason"), detail.get("delay_s"))
            now = time.monotonic()
            # the backoff settles at 2 s: say an unchanged retry again only every 30 s
            if key != self._last_retry or now - self._last_retry_t >= 30:
                self._last_retry, self._last_retry_t = key, now
                self.say(f"no link to {self.url} ({detail.get('reason')}); retrying in {detail.get('delay_s', 0):.1f} s")
        elif kind == "stale":
            self.say(f"no data from {self.url} for {detail.get('silent_s', 0):.2f} s: shapes are stale")
        elif kind == "silent":
            self.say(f"{self.url} silent for {detail.get('silent_s', 0):.1f} s: reopening the link")
        elif kind == "capture_reference":
            self.say(f"capturing a reference over the next {detail.get('n_samples')} samples (needle straight, unloaded)")
        elif kind == "reference_ready":
            self.say("reference ready")

    def status_line(self, session) -> str:
        """One line: rate, latency, samples without a shape, stale, rejects, clients."""
        now = time.perf_counter()
        samples, shapes = session.samples, session.shapes
        implausible = session.pipeline.implausible_samples
        t0, s0, h0, i0 = self._last if self._last is not None else (session._t0, 0, 0, 0)
        self._last = (now, samples, shapes, implausible)
        dt = max(now - t0, 1e-9)
        lat = session.latencies_s.latest(shapes - h0) * 1e3
        lat_txt = f"latency {np.median(lat):.2f} / p99 {np.percentile(lat, 99):.2f} ms" if lat.size else "latency -"
        status = session.status()
        text = (f"{(samples - s0) / dt:.0f} samples/s, {lat_txt}, {samples - s0 - (shapes - h0)} without a shape, "
                f"{'STALE' if session.stale else 'live'}{', depth stale' if status['depth_stale'] else ''}; "
                f"rejected: {status['depth_rejects']} depth messages, {status['bad_frames']} frames, "
                f"{implausible - i0} implausible samples")
        if session.server is not None:
            stats = session.server.stats()
            text += (f"; {stats['clients']} clients, {stats['dropped_clients']} dropped, "
                     f"{stats['rejected_commands']} commands refused")
        return text


def _live(args) -> int:
    from .. import fbg
    from ..interrogators import open_client, parse_url
    from ..live import (
        FixedDepth,
        LiveSession,
        ScheduleDepth,
        ShapePipeline,
        StreamDepth,
    )
    from ..live.pipeline import MAX_JUMP_NM, MAX_REFERENCE_SAMPLES
    from ..live.session import MAX_SILENCE_S

    # every option is checked before anything is opened or computed
    parse_url(args.interrogator)
    _finite_in(args.stale_after, 0, MAX_SILENCE_S, "--stale-after", "s")
    _args.check_entry_stiffness(args)
    theta0_kw = _args.theta0_options(args)  # refused for a method without an error bar, before any work
    bar_kw = _args.error_bar_options(args)  # so is --error-bar-scale
    _finite_in(args.depth_resolution, 0, 10, "--depth-resolution", "mm", open_lo=False)
    _finite_in(args.status_every, 0, 3600, "--status-every", "s", open_lo=False)
    if args.duration is not None:
        _finite_in(args.duration, 0, 1e7, "--duration", "s")
    if args.max_jump is not None:
        _finite_in(args.max_jump, 0, 100, "--max-jump", "nm", open_lo=False)
    if not 1 <= args.reference_samples <= MAX_REFERENCE_SAMPLES:
        raise NeedleShapeError(f"--reference-samples {args.reference_samples}: must be in 1..{MAX_REFERENCE_SAMPLES}")
    if not 1 <= args.max_clients <= 256:
        raise NeedleShapeError(f"--max-clients {args.max_clients}: must be in 1..256")
    serve = None
    if args.serve.lower() != "none":
        from ..live.server import normalize_origin

        serve = _host_port(args.serve, "--serve")
        for origin in args.allow_origin:
            normalize_origin(origin)
    # the recording against every input and special files, before anything is read or started
    inputs = [args.needle, args.reference, args.depth_schedule, args.tissue, args.rotations, args.theta0_file]
    if args.record is not None:
        from ..live.recording import check_target

        check_target(args.record, inputs)
    needle = _load_needle(args.needle)
    if args.depth is not None:
        _finite_in(args.depth, 0, float(needle.length_mm), "--depth", "mm (the needle's length)")
        depth_source = FixedDepth(args.depth)
    elif args.depth_schedule is not None:
        depth_source = ScheduleDepth(args.depth_schedule)
    else:
        depth_source = StreamDepth(args.depth_source, stale_after_s=args.stale_after)
    reference = None
    if args.reference is not None:
        reference = fbg.read_recording(args.reference, needle.n_channels, needle.n_aa).mean()
    tissue = rotations = None
    if args.tissue is not None or args.rotations is not None:
        from .. import tissue as tm

        tissue = None if args.tissue is None else tm.load_tissue(args.tissue)
        rotations = None if args.rotations is None else tm.load_rotations(args.rotations)
    if args.fit_kappa_c and tissue is None:
        raise NeedleShapeError("--fit-kappa-c needs --tissue")
    pipeline = ShapePipeline(needle, reference_nm=reference, reference_samples=args.reference_samples,
                             theta0_deg=args.theta0, tissue=tissue, rotations=rotations, fit_kappa_c=args.fit_kappa_c,
                             depth_resolution_mm=args.depth_resolution, method=args.method,
                             max_jump_nm=MAX_JUMP_NM if args.max_jump is None else (args.max_jump or None),
                             **_args.entry_options(args), **theta0_kw, **bar_kw)
    recorder = server = zmq = None
    if serve is not None:
        from ..live.server import ShapeServer

        server = ShapeServer(*serve, allow_origins=args.allow_origin, allow_commands=not args.read_only,
                             max_clients=args.max_clients)
    if args.zmq:
        from ..live.server import ZmqPublisher

        zmq = ZmqPublisher(args.zmq)
    warm_depth = args.depth if args.depth is not None else needle.length_mm / 2
    pipeline.warm_up(warm_depth)
    console = _Console(args.interrogator)
    if args.record is not None:  # created last, just before the session that closes it
        from ..live.recording import Recorder

        recorder = Recorder(args.record, needle, pipeline.config(), n_eta=pipeline.n_eta, inputs=inputs)
        if recorder.moved_aside is not None:
            console.say(f"warning: {recorder.partial} is the unfinished recording of an earlier session; moved it "
                        f"to {recorder.moved_aside} (replay it with `needleshape replay {recorder.moved_aside}`)")
    bag = None
    if args.record_bag is not None:  # ROS 2 bag: a recorder from needleshape.ros, fed every published shape
        from ..ros import require_rosbags
        from ..ros.record import LiveBagRecorder

        require_rosbags()
        if not (math.isfinite(args.record_bag_shape_rate) and args.record_bag_shape_rate > 0):
            raise NeedleShapeError(f"--record-bag-shape-rate {args.record_bag_shape_rate}: must be > 0 Hz")
        bag = LiveBagRecorder(args.record_bag, shape_rate_hz=args.record_bag_shape_rate,
                              inputs=[*inputs, args.record])
    session = LiveSession(lambda: open_client(args.interrogator), pipeline, depth_source, recorder=recorder,
                          server=server, zmq=zmq, stale_after_s=args.stale_after, describe=args.interrogator,
                          on_event=console.on_event, on_shape=bag)

    async def report():
        while True:
            await asyncio.sleep(args.status_every)
            console.say(console.status_line(session))

    async def main():
        _on_signals(session.stop)  # Ctrl-C or SIGTERM: stop cleanly, the recording is closed
        task = asyncio.create_task(session.run(args.duration))
        reporter = asyncio.create_task(report()) if args.status_every > 0 else None
        await asyncio.sleep(0.2)
        if server is not None and not task.done():
            console.say(f"{args.interrogator} -> http://{server.host}:{server.port}/ "
                        f"(ws://{server.host}:{server.port}/shapes{'; read-only' if args.read_only else ''})")
        try:
            await task
        finally:
            if reporter is not None:
                reporter.cancel()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    finally:
        if bag is not None:
            bag.close()
            lost = f"; {bag.dropped} shapes dropped (writer behind)" if bag.dropped else ""
            failed = f"; stopped early: {bag.error}" if bag.error is not None else ""
            console.say(f"{bag.samples} samples, {bag.shapes} shapes in the bag {bag.path}{lost}{failed}")
    console.say(f"{session.samples} samples, {session.shapes} shapes, {session.reconnects} reconnects, "
                f"{session.bad_frames} bad frames, {pipeline.implausible_samples} implausible samples, "
                f"{getattr(depth_source, 'bad_messages', 0)} depth messages rejected"
                + (f"; recorded to {recorder.final_path}" if recorder is not None else ""))
    return 0
