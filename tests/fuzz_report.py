"""Count, per parser, how many fuzz cases held (tried / held) and what escaped when one did not.

    NEEDLESHAPE_SHARED=/work/shared python tests/fuzz_report.py [--examples N] [--only NAME ...]

The cases are the strategies of tests/test_fuzz_*.py (the CI tests assert that all of them hold;
this script counts instead of stopping at the first failure, so it also measures older code: put
that code's ``src`` first on PYTHONPATH).
"""

from __future__ import annotations

import argparse
import collections
import shutil
import sys
import tempfile
import time
from pathlib import Path

from hypothesis import HealthCheck, Phase, given, settings

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _fuzz import outcome  # noqa: E402


def targets() -> dict:
    import needleshape.simulate as sm

    if not hasattr(sm, "load_physical_tissue"):  # older code: the name before issue 12 item 17
        sm.load_physical_tissue = sm.load_tissue
    import test_fuzz_manifest as man
    import test_fuzz_needle as needle
    import test_fuzz_recording as rec
    import test_fuzz_scenario as scen
    import test_fuzz_tissue as tis
    from _fuzz import input_case

    out = {
        "needle files": (needle.CASES, needle.run),
        "recordings (log, CSV)": (rec.CASES, rec.run),
        "model tissue files": (input_case(tis.MODEL), tis.run_model),
        "physical tissue files": (input_case(tis.PHYSICAL), tis.run_physical),
        "--rotations": (tis.ROTATION_CASES, tis.run_rotations),
        "scenario files": (input_case(scen.ORIGINALS), scen.run),
        "calibration manifests": (input_case(man.ORIGINALS, structured=False), man.run),
    }
    import importlib.util

    if importlib.util.find_spec("h5py") is not None:  # the live extra
        try:
            import test_recording as hdf5

            out["replay of HDF5 recordings (structure)"] = (hdf5.STRUCTURE_CASES, hdf5.run_structure)
            out["replay of HDF5 recordings (bytes)"] = (hdf5.BYTES_CASES, hdf5.run_bytes)
        except ImportError:  # code from before the checked reader (needleshape.live.replay)
            pass
    try:
        import test_fuzz_imaging_json as img

        out["camera/stereo calibration files"] = (input_case(img.ORIGINALS), img.run)
    except Exception:  # noqa: BLE001 (no imaging extra)
        pass
    return out


def count(strategy, run, examples: int) -> tuple[int, collections.Counter]:
    tally: collections.Counter = collections.Counter()
    tried = 0
    base = Path(tempfile.mkdtemp(prefix="fuzz-report-"))

    @settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def probe(case):
        nonlocal tried
        tried += 1
        folder = Path(tempfile.mkdtemp(dir=base))
        try:
            sig = outcome(lambda: run(case, folder))
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        if sig is not None:
            tally[sig] += 1

    try:
        probe()
    finally:
        shutil.rmtree(base, ignore_errors=True)
    return tried, tally


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=2000, help="cases per parser (default 2000)")
    ap.add_argument("--only", nargs="*", help="parsers whose name contains one of these words")
    args = ap.parse_args()
    import needleshape

    print(f"needleshape from {Path(needleshape.__file__).parent}")
    print(f"{'parser':34s} {'tried':>6s} {'held':>6s} {'failed':>6s}  {'seconds':>7s}")
    for name, (strategy, run) in targets().items():
        if args.only and not any(w in name for w in args.only):
            continue
        t0 = time.perf_counter()
        tried, tally = count(strategy, run, args.examples)
        failed = sum(tally.values())
        print(f"{name:34s} {tried:6d} {tried - failed:6d} {failed:6d}  {time.perf_counter() - t0:7.1f}")
        for sig, n in tally.most_common(12):
            print(f"    {n:5d}  {sig}")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
