"""``needleshape bench``: the core update benchmark."""

from __future__ import annotations

import argparse
import json

from ._args import integer, real


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark one full shape update",
                       description="Time wavelengths -> curvatures -> 3D shape by a method's stream (median and p99).")
    p.add_argument("--json", action="store_true", help="print one JSON line (default: a table)")
    p.add_argument("--needle", metavar="NEEDLE.json", help="needle file (default: the bundled example)")
    p.add_argument("-n", type=integer(1, 10_000_000), default=20000, metavar="N",
                   help="number of timed updates (1-10000000, default 20000)")
    p.add_argument("--depth", type=real(0.0, 10_000.0, lo_open=True), default=90.0, metavar="MM",
                   help="insertion depth (mm, default 90)")
    p.add_argument("--ds", type=real(0.01, 10.0), default=0.5, metavar="MM",
                   help="spacing of the output points along the needle (mm, 0.01-10, default 0.5)")
    from ..methods import DEFAULT_METHOD, METHODS

    p.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"shape method to time (default {DEFAULT_METHOD})")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from .. import benchmark
    from ..needle import Needle

    needle = Needle.from_file(args.needle) if args.needle else None
    result = benchmark.run(needle, depth_mm=args.depth, ds_mm=args.ds, n=args.n, method=args.method)
    print(json.dumps(result) if args.json else benchmark.format_result(result))
    return 0
