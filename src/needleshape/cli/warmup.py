"""``needleshape warm-up``: compile the numerical kernels ahead of the first real run."""

from __future__ import annotations

import argparse
import sys
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "warm-up",
        help="compile the numerical kernels now (once after installing), so the first sense is fast",
        description="Compile numba's kernels for every command on the bundled example and cache them (in the "
        "package's __pycache__, or under NUMBA_CACHE_DIR). Run once after installing; later runs load the "
        "cached code in well under a second. Prints the seconds per step.",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing (default: one line per step)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ..warmup import warm_up

    t0 = time.perf_counter()
    warm_up(stream=None if args.quiet else sys.stdout)
    if not args.quiet:
        print(f"kernels ready in {time.perf_counter() - t0:.1f} s")
    return 0
