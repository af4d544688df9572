"""Core benchmark: `python benchmarks/bench_core.py` (same as `needleshape bench`)."""

import sys

from needleshape import benchmark
from needleshape.needle import Needle

if __name__ == "__main__":
    needles = [None] + [Needle.from_file(p) for p in sys.argv[1:]]
    for n in needles:
        print(benchmark.format_result(benchmark.run(n)))
