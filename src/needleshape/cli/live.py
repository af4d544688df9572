"""``needleshape simulate-interrogator``, ``needleshape live`` and ``needleshape replay``.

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
import io
import math
import signal
import sys
from pathlib import Path

import numpy as np

from .._io import atomic_write_text, check_output_path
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
    sim.add_argument("--protocol", choices=("hyperion", "sm130"), default="hyperion")
    sim.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    sim.add_argument("--port", type=int, default=None, help="command port (default 51971 hyperion, 1852 sm130)")
    sim.add_argument("--needle", type=Path, default=None, help="needle file (default: the paper's needle)")
    where = sim.add_mutually_exclusive_group()
    where.add_argument("--depth", type=float, default=None, metavar="MM", help="steady insertion depth (default 90)")
    where.add_argument("--scenario", type=Path, default=None, metavar="FILE", help="scenario JSON file")
    sim.add_argument("--rate-hz", type=float, default=1000.0, help="sample rate (default 1000)")
    sim.add_argument("--stage-port", type=int, default=None,
                     help="port of the simulated insertion stage's depth stream (default PORT+2; -1: none)")
    sim.add_argument("--write-reference", type=Path, default=None, metavar="FILE",
                     help="write the unstrained wavelengths as an interrogator log (for `live --reference`)")
    sim.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    sim.set_defaults(handler=_simulate_interrogator)

    live = subparsers.add_parser(
        "live", help="live shape sensing: interrogator stream -> shape per sample -> WebSocket, browser, HDF5",
        description="Compute the needle shape for every interrogator sample, publish it on ws://HOST:PORT/shapes "
                    "(browser view at http://HOST:PORT/), record every raw sample and shape to HDF5.")
    live.add_argument("--interrogator", required=True, metavar="URL", help="hyperion://HOST[:PORT] or sm130://HOST[:PORT]")
    live.add_argument("--needle", type=Path, required=True, help="calibrated needle file")
    depth = live.add_mutually_exclusive_group(required=True)
    depth.add_argument("--depth", type=float, metavar="MM", help="fixed insertion depth")
    depth.add_argument("--depth-source", metavar="URL", help="insertion stage: tcp://HOST:PORT or udp://HOST:PORT (JSON lines)")
    depth.add_argument("--depth-schedule", type=Path, metavar="FILE", help="CSV time_s,depth_mm[,theta0_deg]")
    live.add_argument("--reference", type=Path, default=None, metavar="FILE",
                      help="unstrained wavelengths (interrogator log or CSV, averaged); default the needle's, "
                           "else the first --reference-samples samples (needle straight)")
    live.add_argument("--reference-samples", type=int, default=200, help="samples of a reference capture (default 200)")
    live.add_argument("--theta0", type=float, default=0.0, metavar="DEG", help="initial rotation angle (default 0)")
    from ..methods import DEFAULT_METHOD, METHODS

    live.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                      help=f"shape method (default {DEFAULT_METHOD}; see needleshape.methods)")
    live.add_argument("--tissue", default=None, metavar="TISSUE",
                      help="layered tissue: a tissue JSON file or a preset; kappa_c fixed at its values")
    live.add_argument("--fit-kappa-c", action="store_true", help="with --tissue: fit the reached layers' kappa_c too")
    live.add_argument("--rotations", default=None, metavar="DEPTH:DEG[,...]|FILE",
                      help="rotations of the needle about its axis at given depths")
    live.add_argument("--depth-resolution", type=float, default=0.0, metavar="MM",
                      help="round the depth to this step before fitting (default 0: exact)")
    live.add_argument("--serve", default="127.0.0.1:8765", metavar="HOST:PORT",
                      help="WebSocket/HTTP address (default 127.0.0.1:8765; 'none' to disable)")
    live.add_argument("--zmq", default=None, metavar="URL", help="also publish on a ZeroMQ PUB socket, e.g. tcp://127.0.0.1:5556")
    live.add_argument("--record", type=Path, default=None, metavar="FILE", help="HDF5 recording of every sample and shape")
    live.add_argument("--stale-after", type=float, default=0.5, metavar="S", help="silence that marks output stale (default 0.5)")
    live.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    live.set_defaults(handler=_live)

    rep = subparsers.add_parser(
        "replay", help="recompute the shapes of a live recording offline",
        description="Run the live pipeline again on every raw sample of a recording and compare with the "
                    "shapes published live; optionally write the shapes as CSV (sample,s_mm,x_mm,y_mm,z_mm).")
    rep.add_argument("recording", type=Path, help="HDF5 file written by `needleshape live --record`")
    rep.add_argument("-o", "--output", type=Path, default=None, help="shapes CSV to write")
    rep.add_argument("--every", type=int, default=1, metavar="N", help="write every N-th shape (default 1)")
    rep.set_defaults(handler=_replay)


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
    source = ScenarioSource(needle, scenario)
    if args.write_reference is not None:
        check_output_path(args.write_reference, [args.needle, args.scenario])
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

    needle = _load_needle(args.needle)
    parse_url(args.interrogator)
    if args.depth is not None:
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
                             depth_resolution_mm=args.depth_resolution, method=args.method)
    recorder = server = zmq = None
    if args.record is not None:
        from ..live.recording import Recorder

        recorder = Recorder(args.record, needle, pipeline.config(), n_eta=pipeline.n_eta,
                            inputs=[args.needle, args.reference, args.tissue, args.rotations])
    if args.serve.lower() != "none":
        from ..live.server import ShapeServer

        host, port = _host_port(args.serve, "--serve")
        server = ShapeServer(host, port)
    if args.zmq:
        from ..live.server import ZmqPublisher

        zmq = ZmqPublisher(args.zmq)
    warm_depth = args.depth if args.depth is not None else needle.length_mm / 2
    pipeline.warm_up(warm_depth)
    session = LiveSession(lambda: open_client(args.interrogator), pipeline, depth_source, recorder=recorder,
                          server=server, zmq=zmq, stale_after_s=args.stale_after, describe=args.interrogator)

    async def main():
        _on_signals(session.stop)  # Ctrl-C or SIGTERM: stop cleanly, the recording is closed
        task = asyncio.create_task(session.run(args.duration))
        await asyncio.sleep(0.2)
        if server is not None and not task.done():
            print(f"needleshape live: {args.interrogator} -> http://{server.host}:{server.port}/ "
                  f"(ws://{server.host}:{server.port}/shapes)", file=sys.stderr, flush=True)
        await task

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    print(f"needleshape live: {session.samples} samples, {session.shapes} shapes, {session.reconnects} reconnects, "
          f"{session.bad_frames} bad frames" + (f"; recorded to {args.record}" if args.record else ""), file=sys.stderr)
    return 0


# -- replay --------------------------------------------------------------------------------------------
def _replay(args) -> int:
    from ..live.recording import replay

    if args.every < 1:
        raise NeedleShapeError(f"--every {args.every}: must be >= 1")
    if args.output is not None:
        check_output_path(args.output, [args.recording])
    result = replay(args.recording)
    if args.output is not None:
        buf = io.StringIO()
        buf.write("sample,s_mm,x_mm,y_mm,z_mm\n")
        for shape in result.shapes[:: args.every]:
            if shape.result is None:
                continue
            r = shape.result
            block = np.column_stack([np.full(r.s_mm.size, shape.index), r.s_mm, r.positions_mm])
            np.savetxt(buf, block, fmt=["%d", "%.4f", "%.6f", "%.6f", "%.6f"], delimiter=",")
        atomic_write_text(args.output, buf.getvalue())
    diff = result.max_tip_difference_mm
    print(f"{args.recording}: {result.n_samples} samples, {len(result.shapes)} shapes recomputed, "
          f"{len(result.recorded_index)} recorded; largest tip difference "
          f"{'n/a' if math.isnan(diff) else f'{diff:.3g} mm'}")
    return 0
