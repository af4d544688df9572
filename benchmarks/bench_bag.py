"""``needleshape bag sense`` throughput: a 60 s, 1 kHz simulated bag of the lab's topics.

The bag (written first, not timed) holds the raw wavelengths at 1 kHz (3 channels x 4 AAs of the
lab's 3CH-4AA-0004 layout), the processed shifts, the stage pose at 100 Hz and a camera frame every
5 s, from a scripted insertion (40 -> 120 mm with pauses, noise, drift, lost peaks). Then
:func:`needleshape.ros.reprocess.sense_bag` reprocesses it into a new bag, and the time of each
wavelength sample is taken from its progress callback: reading, copying the sample (and the stage
and camera messages between samples), decoding, the fit, building and writing the PoseArray and
the state topics.

Reported: per-sample time (median, p99, max), throughput (samples/s), the CPU time per sample
(the throughput a free core would give: on a shared machine the wall clock includes waiting for
one), shapes written, the output's size; with ``--every N`` or ``--rate HZ`` as ``bag sense``
takes them.

Usage::

    python benchmarks/bench_bag.py                     # 60 s at 1 kHz, a shape per sample, sqlite3
    python benchmarks/bench_bag.py --storage mcap --rate 20
    python benchmarks/bench_bag.py --duration 10       # quicker
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="bag length after the still phase, s (default 60)")
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="interrogator rate, Hz (default 1000)")
    ap.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="storage (default sqlite3)")
    ap.add_argument("--every", type=int, default=1, help="shape for every N-th sample (default 1)")
    ap.add_argument("--rate", type=float, default=None, help="at most HZ shapes per second of bag time (default: --every)")
    ap.add_argument("--method", default=None, help="shape method (default: needleshape.methods.DEFAULT_METHOD)")
    args = ap.parse_args(argv)

    from needleshape import methods
    from needleshape.interrogators.scenario import Scenario
    from needleshape.needle import Needle
    from needleshape.ros.reprocess import SenseOptions, sense_bag
    from needleshape.ros.simulated import write_simulated_bag

    from importlib import resources

    needle_path = resources.files("needleshape") / "data" / "needles"
    candidates = sorted(Path(str(needle_path)).glob("*3CH-4AA-0004*.json")) if Path(str(needle_path)).is_dir() else []
    shared = Path(os.environ.get("NEEDLESHAPE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
    candidates += [shared / "data" / "needles" / "needle_params_3CH-4AA-0004.json"]
    needle_file = next((c for c in candidates if c.is_file()), None)
    if needle_file is None:
        from needleshape.needle import example_needle

        needle = example_needle()
    else:
        needle = Needle.from_file(needle_file)
    d = args.duration
    scenario = Scenario(keyframes=((0.0, 40.0), (0.3 * d, 80.0), (0.5 * d, 80.0), (0.8 * d, 120.0)),
                        noise_nm=3e-4, temperature_drift_nm_per_s=1e-3, lost_peak_probability=1e-3, seed=1)
    tmp = Path(tempfile.mkdtemp(prefix="bench_bag_"))
    try:
        t0 = time.perf_counter()
        bag = write_simulated_bag(tmp / "in", needle, scenario, duration_s=d, rate_hz=args.rate_hz, still_s=0.5,
                                  truth_times_s=tuple(np.arange(5.0, d, 5.0)), storage=args.storage)
        t_write = time.perf_counter() - t0
        stamps: list[float] = []

        def progress(done: int, total: int) -> None:
            stamps.append(time.perf_counter())

        from needleshape.ros.bag import bag_info

        ref = bag_info(bag)  # warm: imports, compiled code (first-run compile is not a bag cost)
        method = args.method or methods.DEFAULT_METHOD
        options = SenseOptions(method=method, every=args.every, rate_hz=args.rate, reference_samples=200)
        warm = write_simulated_bag(tmp / "warm", needle, scenario, duration_s=0.3, still_s=0.25, storage=args.storage)
        sense_bag(warm, needle, tmp / "warm_out", options)
        t0, c0 = time.perf_counter(), time.process_time()
        rep = sense_bag(bag, needle, tmp / "out", options, progress=progress)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        per = np.diff(np.array(stamps)) * 1e3  # ms per wavelength sample (and the messages between)
        n = rep.samples
        print(f"bench_bag: {n} samples ({d:g} s at {args.rate_hz:g} Hz, {args.storage}), "
              f"{ref.message_count} messages in the input bag ({t_write:.1f} s to write it)")
        print(f"  method {method}, every={args.every} rate={args.rate}; reference: {rep.reference}")
        print(f"  shapes written: {rep.shapes} (with tip_radius95: {rep.tip_radius95}); samples without a shape: "
              f"{sum(rep.no_shape.values())}; "
              f"ground truth compared: {len(rep.truth)}")
        print(f"  per-sample time: median {np.median(per):.3f} ms, p99 {np.percentile(per, 99):.3f} ms, "
              f"max {per.max():.1f} ms")
        print(f"  throughput: {n / total:.0f} samples/s ({total:.1f} s for {n} samples; "
              f"{n / total / args.rate_hz:.2f}x real time)")
        # on a shared machine the wall clock includes waiting for a core; the CPU time does not
        print(f"  CPU time: {cpu / n * 1e3:.3f} ms per sample ({n / cpu:.0f} samples/s of CPU; "
              f"{cpu / total:.0%} of the wall time on a core)")
        print(f"  output bag: {_size(tmp / 'out') / 2**20:.1f} MiB (input {_size(bag) / 2**20:.1f} MiB)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
