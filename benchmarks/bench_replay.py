"""Peak memory of ``needleshape replay`` for a short and a long recording: the two must be about the same.

Before streaming, replay held every recomputed shape (~32 kB each): 58k samples peaked at 2.7 GB
and an hour at 1 kHz would have needed ~115 GB. It now reads the recording in blocks and hands each
shape to the output as it is made.

The recordings are written with the recording writer (:class:`needleshape.live.recording.Recorder`)
from the simulator's peaks (the paper's needle, a scripted insertion 40 -> 120 mm with pauses, noise
0.2 pm, drift 1 pm/s, 0.1 % lost peaks), at 1 kHz. The recorded shapes are not fitted while the file is made
(that would double the run time): their tips are the simulator's truth, so the "largest tip
difference" printed is the estimation error, not a replay mismatch (tests/test_live.py and
tests/test_recording.py check that replay reproduces recorded fits exactly).

Each replay runs as ``needleshape replay REC -o track.csv`` in a fresh process; its peak resident
memory is that process's ``ru_maxrss``. A process that replays a 1 s recording gives the floor (after
one unmeasured run, so that no measured run compiles the numerical kernels).

Usage::

    python benchmarks/bench_replay.py                     # 20 s and 10 min at 1 kHz
    python benchmarks/bench_replay.py --long-s 120        # a shorter long one
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHILD = """
import json, resource, sys, time
from needleshape.cli import main
t = time.perf_counter()
code = main(["replay", sys.argv[1], "-o", sys.argv[2]])
elapsed = time.perf_counter() - t
print(json.dumps({"code": code, "elapsed_s": elapsed,
                  "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


class _TruthShape:
    """What Recorder.add_shape reads of a shape, from the simulator's truth (no fit)."""

    def __init__(self, index, depth_mm, tip_mm, curvatures, n_eta):
        self.index, self.depth_mm, self.theta0_deg, self.latency_s = index, depth_mm, 0.0, 0.0
        self.tip_mm, self.curvatures, self.flags = tip_mm, curvatures, ()
        self.eta = np.full(n_eta, np.nan)


def make_recording(path: Path, duration_s: float, rate_hz: float) -> int:
    from needleshape.interrogators.frame import PeakFrame
    from needleshape.interrogators.scenario import Scenario, ScenarioSource
    from needleshape.live import DepthReading, ShapePipeline
    from needleshape.live.recording import Recorder
    from needleshape.needle import example_needle

    needle = example_needle()
    d = duration_s
    scenario = Scenario(keyframes=((0.0, 40.0), (0.3 * d, 80.0), (0.4 * d, 80.0), (0.8 * d, 120.0), (d, 120.0)),
                        noise_nm=2e-4, temperature_drift_nm_per_s=1e-3, lost_peak_probability=1e-3, seed=1)
    source = ScenarioSource(needle, scenario)
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm, depth_resolution_mm=0.1)
    rec = Recorder(path, needle, pipe.config(), n_eta=pipe.n_eta)
    rec.add_event("connected", 0, interrogator="simulator")
    tips: dict[float, np.ndarray] = {}
    n = int(round(duration_s * rate_hz))
    for i in range(n):
        t = i / rate_hz
        depth = round(source.depth_mm(t), 1)
        frame = PeakFrame.from_channels(source.peaks(t), 1.7e9 + t)
        rec.add_sample(frame, DepthReading(depth), time.time(), False)
        if depth not in tips:
            tips[depth] = source.solve(depth)[1].tip_mm
        rec.add_shape(_TruthShape(i, depth, tips[depth], np.zeros((needle.n_aa, 2)), pipe.n_eta))
        if i % 1000 == 999:
            rec.flush()
    rec.close()
    return n


def run_replay(path: Path, out: Path) -> dict:
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(out)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    stdout, stderr = child.communicate()
    if child.returncode != 0:
        raise SystemExit(f"replay of {path} failed:\n{stderr}")
    info = json.loads(stdout.strip().splitlines()[-1])
    info["summary"] = [line for line in stdout.splitlines() if line.startswith(str(path))]
    return info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--short-s", type=float, default=20.0, help="short recording, s (default 20)")
    ap.add_argument("--long-s", type=float, default=600.0, help="long recording, s (default 600)")
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="sample rate (default 1000)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recordings in this folder")
    args = ap.parse_args()
    folder = args.keep or Path(tempfile.mkdtemp(prefix="bench-replay-"))
    folder.mkdir(exist_ok=True)
    rows = []
    try:
        for label, seconds in (("floor", 1.0), ("short", args.short_s), ("long", args.long_s)):
            rec = folder / f"{label}.h5"
            if not rec.exists():
                t = time.perf_counter()
                n = make_recording(rec, seconds, args.rate_hz)
                print(f"made {rec.name}: {n:,} samples, {rec.stat().st_size / 1e6:.1f} MB in "
                      f"{time.perf_counter() - t:.0f} s", flush=True)
            if label == "floor":  # once unmeasured: a first run may compile the kernels (numba's cache)
                run_replay(rec, folder / f"{label}.csv")
            info = run_replay(rec, folder / f"{label}.csv")
            n = int(round(seconds * args.rate_hz))
            rows.append((label, seconds, n, rec.stat().st_size / 1e6, info))
            print(f"replayed {rec.name}: peak RSS {info['maxrss_mb']:.0f} MB, {info['elapsed_s']:.1f} s "
                  f"({1e6 * info['elapsed_s'] / n:.0f} us/sample)", flush=True)
    finally:
        if args.keep is None:
            for p in folder.iterdir():
                p.unlink()
            folder.rmdir()
    floor = rows[0][4]["maxrss_mb"]
    print()
    print(f"{'recording':>12} {'samples':>9} {'file MB':>8} {'peak RSS MB':>12} {'above floor':>12} {'replay s':>9} "
          f"{'us/sample':>10}")
    for label, seconds, n, size, info in rows:
        print(f"{label + f' ({seconds:g} s)':>12} {n:>9,} {size:>8.1f} {info['maxrss_mb']:>12.0f} "
              f"{info['maxrss_mb'] - floor:>12.0f} {info['elapsed_s']:>9.1f} {1e6 * info['elapsed_s'] / n:>10.0f}")
    short, long_ = rows[1][4]["maxrss_mb"], rows[2][4]["maxrss_mb"]
    ratio = long_ / short
    print(f"\nlong / short peak RSS: {ratio:.2f} for {rows[2][2] / rows[1][2]:.0f}x the samples "
          f"({'about the same' if ratio < 1.2 else 'NOT bounded'}); before streaming: ~32 kB per sample, "
          f"i.e. ~{32e3 * rows[1][2] / 1e9:.1f} GB and ~{32e3 * rows[2][2] / 1e9:.0f} GB")
    for label, *_rest, info in rows:
        for line in info["summary"]:
            print(f"  {label}: {line.split(': ', 1)[1]}")
    if not math.isfinite(ratio) or ratio > 1.2:
        sys.exit(1)


if __name__ == "__main__":
    main()
