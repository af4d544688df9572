"""Sustained live shape sensing from a simulated Hyperion: dropped samples and latency.

The simulated interrogator runs in its own process (as the instrument is another machine), the
live session (pipeline, HDF5 recording, WebSocket server) in this one, and a full-rate WebSocket
subscriber in a third, which checks that it sees every shape in order.

Reported:

* samples received and shapes published, dropped samples (gaps in the instrument's sample
  clock, and samples without a published shape);
* latency **receipt -> published**: from the moment the client has read the frame off the socket
  to the moment its shape was handed to the WebSocket transport (median, p99, max);
* latency **sample -> published**: from the instrument's own time stamp of the sample (the
  simulator on the same host, same clock) to published; this includes any queueing in the
  socket buffers, so a session that does not keep up shows it here;
* with ``--search``, the highest sustained rate: short runs at increasing rates, sustained when
  nothing is dropped and the sample -> published p99 stays under 20 ms (no growing backlog).

Usage::

    python benchmarks/bench_live.py                      # 1 kHz for 60 s
    python benchmarks/bench_live.py --duration 10 --search
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time

import numpy as np

DEPTH = 90.0


def _simulator(rate_hz: float, conn) -> None:
    from needleshape.interrogators import HyperionSimulator
    from needleshape.interrogators.scenario import Scenario, ScenarioSource
    from needleshape.needle import example_needle

    source = ScenarioSource(example_needle(), Scenario.steady(DEPTH, noise_nm=2e-4, temperature_drift_nm_per_s=1e-3))

    async def main():
        async with HyperionSimulator(source, rate_hz=rate_hz) as sim:
            conn.send((sim.port, source.reference_nm.tolist()))
            while not conn.poll():
                await asyncio.sleep(0.05)
            conn.send(sim.samples_emitted)

    asyncio.run(main())


def _subscriber(url: str, duration_s: float, conn) -> None:
    import websockets

    async def main():
        n, gaps, last = 0, 0, None
        async with websockets.connect(url, max_queue=None, compression=None) as ws:
            conn.send("connected")
            t_end = time.perf_counter() + duration_s
            while time.perf_counter() < t_end:
                try:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:  # the session ended
                    break
                if msg["type"] != "shape":
                    continue
                if last is not None and msg["index"] != last + 1:
                    gaps += 1
                last = msg["index"]
                n += 1
        conn.send((n, gaps))

    asyncio.run(main())


def run(rate_hz: float, duration_s: float, record: bool, subscriber: bool) -> dict:
    from needleshape.interrogators import HyperionClient
    from needleshape.live import FixedDepth, LiveSession, ShapePipeline
    from needleshape.live.recording import Recorder
    from needleshape.live.server import ShapeServer
    from needleshape.needle import example_needle

    ctx = mp.get_context("spawn")
    sim_conn, child = ctx.Pipe()
    sim = ctx.Process(target=_simulator, args=(rate_hz, child), daemon=True)
    sim.start()
    port, reference = sim_conn.recv()
    needle = example_needle()
    pipeline = ShapePipeline(needle, reference_nm=np.array(reference))
    pipeline.warm_up(DEPTH)
    server = ShapeServer("127.0.0.1", 0)
    tmp = tempfile.TemporaryDirectory()
    recorder = Recorder(os.path.join(tmp.name, "bench.h5"), needle, {}) if record else None
    warmup_s = 1.0
    timestamps, published_wall = [], []

    def on_shape(shape):
        timestamps.append(shape.timestamp_s)
        published_wall.append(time.time())

    session = LiveSession(lambda: HyperionClient("127.0.0.1", port), pipeline, FixedDepth(DEPTH),
                          recorder=recorder, server=server, on_shape=on_shape)
    sub_conn = sub = None

    async def main():
        nonlocal sub_conn, sub
        task = asyncio.create_task(session.run(warmup_s + duration_s + 0.5))
        await asyncio.sleep(0.3)
        if subscriber:
            sub_conn, c2 = ctx.Pipe()
            sub = ctx.Process(target=_subscriber, args=(f"ws://127.0.0.1:{server.port}/shapes", duration_s + warmup_s, c2),
                              daemon=True)
            sub.start()
            while not sub_conn.poll():
                await asyncio.sleep(0.01)
            sub_conn.recv()
        await task

    asyncio.run(main())
    sim_conn.send("stop")
    emitted = sim_conn.recv()
    sim.join(5)
    sub_result = sub_conn.recv() if sub_conn is not None else None
    if sub is not None:
        sub.join(5)
    tmp.cleanup()
    ts = np.array(timestamps)
    # receipt -> written to the subscriber's socket when there is one, else -> shape queued; both
    # keep the latest shapes only, so align them with the end of the run
    source = server.latencies_s if subscriber and server.latencies_s else session.latencies_s
    lat = np.full(ts.size, np.nan)
    n = min(ts.size, len(source))
    lat[ts.size - n:] = np.array(list(source)[-n:]) * 1e3
    wall = np.array(published_wall)
    # measure after the warm-up (connection set-up, first status, caches)
    keep = ts >= ts[0] + warmup_s
    ts_k, lat_k, e2e = ts[keep], lat[keep], (wall[keep] - ts[keep]) * 1e3
    lat_k = lat_k[np.isfinite(lat_k)]
    expected = int(round((ts_k[-1] - ts_k[0]) * rate_hz)) + 1
    clock_gaps = int(np.count_nonzero(np.diff(ts_k) > 1.5 / rate_hz))
    return {
        "rate_hz": rate_hz, "seconds": float(ts_k[-1] - ts_k[0]), "samples": session.samples,
        "shapes": session.shapes, "emitted": emitted, "window_shapes": int(keep.sum()), "expected": expected,
        "dropped": expected - int(keep.sum()) + (session.samples - session.shapes), "clock_gaps": clock_gaps,
        "bad_frames": session.bad_frames, "errors": session.processing_errors,
        "lat_median_ms": float(np.median(lat_k)), "lat_p99_ms": float(np.percentile(lat_k, 99)),
        "lat_max_ms": float(lat_k.max()),
        "e2e_median_ms": float(np.median(e2e)), "e2e_p99_ms": float(np.percentile(e2e, 99)),
        "subscriber": sub_result, "skipped_ws": server.skipped,
    }


def report(r: dict) -> None:
    sub = r["subscriber"]
    sub_txt = f"; subscriber got {sub[0]} shapes, {sub[1]} gaps" if sub else ""
    print(f"{r['rate_hz']:.0f} Hz for {r['seconds']:.1f} s: {r['window_shapes']} shapes of {r['expected']} samples, "
          f"{r['dropped']} dropped, {r['clock_gaps']} clock gaps, {r['bad_frames']} bad frames, "
          f"{r['errors']} errors{sub_txt}")
    print(f"  receipt -> published: median {r['lat_median_ms']:.3f} ms, p99 {r['lat_p99_ms']:.3f} ms, "
          f"max {r['lat_max_ms']:.3f} ms")
    print(f"  sample  -> published: median {r['e2e_median_ms']:.3f} ms, p99 {r['e2e_p99_ms']:.3f} ms")
    sys.stdout.flush()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate, Hz (default 1000)")
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    p.add_argument("--search", action="store_true", help="also find the highest sustained rate")
    p.add_argument("--trial", type=float, default=5.0, help="seconds per rate of the search (default 5)")
    p.add_argument("--no-record", action="store_true", help="without the HDF5 recording")
    p.add_argument("--no-subscriber", action="store_true", help="without the WebSocket subscriber")
    args = p.parse_args(argv)
    print(f"needleshape live benchmark: simulated Hyperion -> pipeline (paper needle, {DEPTH} mm)"
          f"{'' if args.no_record else ' -> HDF5'} -> WebSocket{'' if args.no_subscriber else ' -> subscriber'}; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    r = run(args.rate, args.duration, not args.no_record, not args.no_subscriber)
    report(r)
    if args.search:
        best = None
        for rate in (1000, 1500, 2000, 2500, 3000, 4000, 5000, 6000, 8000):
            r = run(rate, args.trial, not args.no_record, not args.no_subscriber)
            report(r)
            ok = r["dropped"] == 0 and r["e2e_p99_ms"] < 20.0 and (r["subscriber"] is None or r["subscriber"][1] == 0)
            if not ok:
                break
            best = rate
        print(f"highest sustained rate: {best} Hz" if best else "highest sustained rate: below 1000 Hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
