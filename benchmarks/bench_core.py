"""Core benchmark: `python benchmarks/bench_core.py [NEEDLE ...]` (as `needleshape bench [--method M]`).

Times the default method and the lie-group fit (median and p99 per full update).
"""

import sys

from needleshape import benchmark, methods
from needleshape.needle import Needle

if __name__ == "__main__":
    needles = [None] + [Needle.from_file(p) for p in sys.argv[1:]]
    for n in needles:
        for m in dict.fromkeys([methods.DEFAULT_METHOD, "lie-group"]):
            print(benchmark.format_result(benchmark.run(n, method=m)))
