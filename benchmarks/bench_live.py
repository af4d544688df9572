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
  nothing is dropped and the sample -> published p99 stays under 20 ms (no growing backlog);
* with ``--memory``, the resident memory (RSS) of the live process every ``--rss-every`` seconds,
  its growth rate over the second half of the run (after the warm-up, once every preallocated
  buffer is in use) and what that rate would add in one hour. The bound stated for one hour at
  1 kHz (recording and a full-rate subscriber included) is :data:`HOUR_BOUND_MB` above the RSS
  after the first minute; the run says whether it held;
* the cost of one hostile frame (3 x 32,767 peaks) and of one normal frame through decode and
  pipeline.

Usage::

    python benchmarks/bench_live.py                      # 1 kHz for 60 s
    python benchmarks/bench_live.py --duration 10 --search
    python benchmarks/bench_live.py --memory --duration 600   # RSS over 10 min (an hour: 3600)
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
#: RSS a one-hour session at 1 kHz may add after its first minute, MB (see --memory).
HOUR_BOUND_MB = 20.0


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux /proc)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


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


def run(rate_hz: float, duration_s: float, record: bool, subscriber: bool, rss_every_s: float | None = None) -> dict:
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
    # preallocated (a list of floats would grow by ~64 B per shape and show up in the RSS measured)
    capacity = int((warmup_s + duration_s + 5.0) * rate_hz * 1.2) + 1000
    timestamps, published_wall = np.full(capacity, np.nan), np.full(capacity, np.nan)
    n_seen = 0

    def on_shape(shape):
        nonlocal n_seen
        if n_seen < capacity:
            timestamps[n_seen] = shape.timestamp_s
            published_wall[n_seen] = time.time()
        n_seen += 1

    session = LiveSession(lambda: HyperionClient("127.0.0.1", port), pipeline, FixedDepth(DEPTH),
                          recorder=recorder, server=server, on_shape=on_shape)
    sub_conn = sub = None
    rss: list[tuple[float, float, int]] = []  # (s since start, MB, samples)

    async def sample_rss():
        t0 = time.perf_counter()
        while True:
            rss.append((time.perf_counter() - t0, rss_mb(), session.samples))
            await asyncio.sleep(rss_every_s)

    async def main():
        nonlocal sub_conn, sub
        task = asyncio.create_task(session.run(warmup_s + duration_s + 0.5))
        sampler = asyncio.create_task(sample_rss()) if rss_every_s else None
        await asyncio.sleep(0.3)
        # the server binds its port (0: any free one) when the session starts it, after the first run's
        # compile on a cold cache: a subscriber that connected before would dial port 0
        deadline = time.perf_counter() + 120.0
        while subscriber and server.port == 0:
            if task.done():
                await task  # the session's own error, if it failed
                raise SystemExit("bench_live: the session ended before its shape server started")
            if time.perf_counter() > deadline:
                raise SystemExit("bench_live: the shape server did not start within 120 s")
            await asyncio.sleep(0.05)
        if subscriber:
            sub_conn, c2 = ctx.Pipe()
            sub = ctx.Process(target=_subscriber, args=(f"ws://127.0.0.1:{server.port}/shapes", duration_s + warmup_s, c2),
                              daemon=True)
            sub.start()
            while not sub_conn.poll():
                await asyncio.sleep(0.01)
            sub_conn.recv()
        await task
        if sampler is not None:
            sampler.cancel()

    asyncio.run(main())
    sim_conn.send("stop")
    emitted = sim_conn.recv()
    sim.join(5)
    sub_result = sub_conn.recv() if sub_conn is not None else None
    if sub is not None:
        sub.join(5)
    tmp.cleanup()
    ts = timestamps[:min(n_seen, capacity)]
    # receipt -> written to the subscriber's socket when there is one, else -> shape queued; both
    # keep the latest shapes only, so align them with the end of the run
    source = server.latencies_s if subscriber and server.latencies_s else session.latencies_s
    lat = np.full(ts.size, np.nan)
    n = min(ts.size, len(source))
    lat[ts.size - n:] = np.array(list(source)[-n:]) * 1e3
    wall = published_wall[:ts.size]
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
        "subscriber": sub_result, "skipped_ws": server.skipped, "rss": rss,
    }


def report_memory(r: dict) -> bool:
    """Print the RSS table and the growth; True if the one-hour bound holds."""
    rss = np.array(r["rss"])
    print("  RSS of the live process (s, MB, samples):")
    step = max(1, len(rss) // 20)
    for t, mb, n in rss[::step]:
        print(f"    {t:8.1f} s  {mb:8.1f} MB  {int(n):9d}")
    t, mb = rss[:, 0], rss[:, 1]
    after = t >= min(60.0, t[-1] / 2)  # past the first minute (or the first half of a short run)
    base = mb[after][0]
    half = t >= t[-1] / 2
    slope = np.polyfit(t[half], mb[half], 1)[0] if half.sum() >= 3 else float("nan")  # MB/s
    peak = mb.max()
    hour = base + max(0.0, slope) * 3600
    ok = bool(peak - base <= HOUR_BOUND_MB and hour - base <= HOUR_BOUND_MB)
    print(f"  RSS after the first minute {base:.1f} MB, peak {peak:.1f} MB; growth over the second half "
          f"{slope * 1e3:+.2f} KB/s, i.e. {slope * 3600:+.1f} MB per hour; one hour at this rate: {hour:.1f} MB "
          f"(bound: +{HOUR_BOUND_MB:.0f} MB) -> {'held' if ok else 'NOT held'}")
    sys.stdout.flush()
    return ok


def frame_costs(repeat: int = 200) -> None:
    """Decode + pipeline cost of a normal frame and of one with 3 x 32,767 peaks (median, max)."""
    from needleshape.interrogators import PeakFrame, hyperion
    from needleshape.interrogators.scenario import Scenario, ScenarioSource
    from needleshape.live import DepthReading, ShapePipeline
    from needleshape.needle import example_needle

    needle = example_needle()
    source = ScenarioSource(needle, Scenario.steady(DEPTH))
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    pipe.warm_up(DEPTH)
    wl = source.clean_wavelengths(0.0)
    normal = hyperion.encode_peaks(PeakFrame.from_channels(list(wl), 0.0), 1)
    flood = hyperion.encode_peaks(PeakFrame.from_channels(
        [np.r_[wl[c], np.linspace(1500, 1600, 32_767 - wl.shape[1])] for c in range(3)], 0.0), 1)
    for name, content in (("normal frame", normal), ("3 x 32,767 peaks", flood)):
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            pipe.process(hyperion.decode_peaks(content), DepthReading(DEPTH))
            times.append(time.perf_counter() - t)
            pipe.process(hyperion.decode_peaks(normal), DepthReading(DEPTH))  # back to a plausible state
        times = np.array(times) * 1e3
        print(f"  {name:18s} ({len(content):7d} bytes): decode + pipeline median {np.median(times):.3f} ms, "
              f"p99 {np.percentile(times, 99):.3f} ms, max {times.max():.3f} ms")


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
    p.add_argument("--memory", action="store_true", help="report RSS over the run and check the one-hour bound")
    p.add_argument("--rss-every", type=float, default=5.0, help="seconds between RSS samples (default 5)")
    p.add_argument("--frames", action="store_true", help="only the per-frame costs (normal and hostile frame)")
    args = p.parse_args(argv)
    if args.frames:
        frame_costs()
        return 0
    print(f"needleshape live benchmark: simulated Hyperion -> pipeline (paper needle, {DEPTH} mm)"
          f"{'' if args.no_record else ' -> HDF5'} -> WebSocket{'' if args.no_subscriber else ' -> subscriber'}; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    r = run(args.rate, args.duration, not args.no_record, not args.no_subscriber,
            rss_every_s=args.rss_every if args.memory else None)
    report(r)
    frame_costs()
    if args.memory and not report_memory(r):
        return 1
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
