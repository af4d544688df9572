"""The core benchmark: one full update, wavelengths -> curvatures -> 3D shape.

A stream of samples of a 90 mm insertion (the bundled 3-AA needle, or the lab's 4-AA needle
3CH-4AA-0004 when given), each sample perturbed by 1 pm interrogator noise, goes through
:class:`~needleshape.fbg.CurvatureDecoder` and the method's stream
(:func:`needleshape.methods.estimator`: warm-started for the lie-group fit, as in a live stream).
Times are per update, after warm-up (compilation excluded).
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np

from . import fbg, methods, rod
from .needle import Needle, example_needle


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def run(needle: Needle | None = None, *, depth_mm: float = 90.0, ds_mm: float = 0.5, n: int = 20000,
        warmup: int = 500, seed: int = 0, method: str = methods.DEFAULT_METHOD) -> dict:
    """Time ``n`` full updates of ``method``; returns median, p99 and more (microseconds)."""
    needle = example_needle() if needle is None else needle
    rng = np.random.default_rng(seed)
    ref = 1530.0 + 10.0 * np.arange(needle.n_channels * needle.n_aa, dtype=float).reshape(needle.n_channels, needle.n_aa) / needle.n_aa
    kc = 0.0017
    sol = rod.integrate([kc, 1e-4, 0.0], kc, depth_mm, needle.stiffness, ds_mm=0.05)
    s = needle.aa_s_mm(depth_mm)
    kappa = np.stack([np.interp(s, sol.s_mm, sol.curvature[:, j]) for j in range(2)], axis=1)
    clean = fbg.wavelengths_for_curvatures(needle, kappa, ref)
    samples = clean[None] + 1e-3 * rng.standard_normal((n + warmup, needle.n_channels, needle.n_aa))
    decode = fbg.CurvatureDecoder(needle, ref)
    est = methods.estimator(method, needle, ds_mm=ds_mm)
    times = np.empty(n)
    iters = np.empty(n)
    for i in range(n + warmup):
        t0 = time.perf_counter()
        res = est.update(decode(samples[i]), depth_mm)
        t1 = time.perf_counter()
        if i >= warmup:
            times[i - warmup] = t1 - t0
            iters[i - warmup] = res.iterations
    us = times * 1e6
    return {
        "benchmark": "full update (wavelengths -> curvatures -> shape)",
        "method": method,
        "needle": needle.serial,
        "aas_used": int(res.aa_used.size),
        "depth_mm": depth_mm,
        "ds_mm": ds_mm,
        "n": n,
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
        "min_us": float(us.min()),
        "mean_iterations": float(iters.mean()),
        "tip_mm": res.tip_mm.tolist(),
        "machine": machine(),
    }


def format_result(r: dict) -> str:
    return (f"{r['benchmark']}, method {r['method']}\n  needle {r['needle']} ({r['aas_used']} AAs inserted), L = {r['depth_mm']} mm, "
            f"ds = {r['ds_mm']} mm, {r['n']} updates\n"
            f"  median {r['median_us']:.1f} us   p99 {r['p99_us']:.1f} us   mean {r['mean_us']:.1f} us   "
            f"min {r['min_us']:.1f} us   ({r['mean_iterations']:.2f} iterations per update)\n"
            f"  machine: {r['machine']}")


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run()))
