"""``needleshape bench``: the core update benchmark."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark one full shape update",
                       description="Time wavelengths -> curvatures -> 3D shape by a method's stream (median and p99).")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument("--needle", metavar="NEEDLE", help="needle file (default: the bundled example)")
    p.add_argument("-n", type=int, default=20000, help="number of timed updates (default 20000)")
    p.add_argument("--depth", type=float, default=90.0, metavar="MM")
    p.add_argument("--ds", type=float, default=0.5, metavar="MM")
    from ..methods import DEFAULT_METHOD, METHODS

    p.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"shape method to time (default {DEFAULT_METHOD})")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from .. import benchmark
    from ..errors import NeedleShapeError
    from ..needle import Needle

    if args.n < 1:
        raise NeedleShapeError(f"-n must be >= 1, got {args.n}")
    needle = Needle.from_file(args.needle) if args.needle else None
    result = benchmark.run(needle, depth_mm=args.depth, ds_mm=args.ds, n=args.n, method=args.method)
    print(json.dumps(result) if args.json else benchmark.format_result(result))
    return 0
