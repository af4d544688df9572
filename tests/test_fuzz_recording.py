"""Fuzzing the recording readers (the interrogator's text log and CSV): only needleshape errors escape."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, strategies as st

from _fuzz import BUNDLED, assert_held, fuzz_settings, guard, mutated_bytes, shared_data
from needleshape import fbg
from needleshape.errors import RecordingError


def _head(path, lines: int = 8) -> bytes:
    return b"".join(path.read_bytes().splitlines(keepends=True)[:lines])


def originals() -> dict[str, tuple[bytes, int, int]]:
    """(content, n_channels, n_aa): real jig logs, the bundled logs, and CSV forms of them."""
    out = {"example_insertion.txt": (_head(BUNDLED / "example_insertion.txt"), 3, 3),
           "beam.txt": (_head(next(iter(sorted((BUNDLED / "beam_example" / "recordings").glob("*.txt"))))), 3, 3)}
    data = shared_data()
    if data is not None:
        logs = sorted((data / "jig-calibration").glob("*/calibration/*/*/fbgdata_*.txt"))
        for p in logs[:: max(1, len(logs) // 3)]:
            out[p.name] = (_head(p), 3, 4)
    for name, (content, c, a) in list(out.items()):
        t = np.arange(3) * 1e-3
        w = np.array([float(v) for v in content.splitlines()[0].split(b": ", 1)[1].split(b",")]).reshape(c, a)
        header = "time_s,depth_mm," + ",".join(f"CH{i}_AA{j}" for i in range(1, c + 1) for j in range(1, a + 1))
        rows = [f"{ti:.6f},{90 + ti:.3f}," + ",".join(f"{v:.10f}" for v in w.ravel()) for ti in t]
        out[name.replace(".txt", ".csv")] = ("\n".join([header, *rows]).encode() + b"\n", c, a)
    return out


ORIGINALS = originals()
CSV_SOUP = st.lists(st.sampled_from(["CH1_AA1", "ch2_aa1", "time_s", "depth_mm", ",", "\n", "\r", '"', "1550.1",
                                     "0", "nan", "-1e400", "x" * 140_000, '"a\nb"', " ", "CH9_AA9"]), max_size=40).map("".join)
CASES = st.one_of(
    st.sampled_from(sorted(ORIGINALS)).flatmap(lambda n: mutated_bytes(ORIGINALS[n][0]).map(
        lambda b: (n, b, ORIGINALS[n][1], ORIGINALS[n][2]))),
    st.tuples(st.just("soup.csv"), CSV_SOUP.map(str.encode), st.integers(1, 4), st.integers(1, 4)),
    st.tuples(st.just("random.bin"), st.binary(max_size=3000), st.integers(1, 4), st.integers(1, 4)),
)


def run(case, folder) -> None:
    name, content, n_channels, n_aa = case
    path = folder / name
    path.write_bytes(content)
    rec = fbg.read_recording(path, n_channels, n_aa)
    assert rec.wavelengths_nm.shape[1:] == (n_channels, n_aa)
    # lost peaks are NaN, everything else a plausible wavelength: nothing huge passes as a shift
    w = rec.wavelengths_nm
    assert np.all(np.isnan(w) | ((w >= fbg.PLAUSIBLE_NM[0]) & (w <= fbg.PLAUSIBLE_NM[1])))
    rec.mean()


def test_originals_load(tmp_path):
    for name, (content, c, a) in ORIGINALS.items():
        run((name, content, c, a), tmp_path)


@fuzz_settings(300)
@given(case=CASES)
def test_fuzz_recordings(tmp_path_factory, case):
    assert_held(lambda: run(case, tmp_path_factory.mktemp("rec")))


HEADER = "time_s," + ",".join(f"CH{c}_AA{a}" for c in (1, 2, 3) for a in (1, 2, 3))


@pytest.mark.parametrize("body, message", [
    # a bare CR ends a row, as in a CSV with classic Mac line endings (a csv.Error before)
    (HEADER + "\n0.0,1550\r1,1550,1550,1550,1550,1550,1550,1550,1550\n", ":2: 2 values, the header has 10"),
    (HEADER + '\n0.0,"15\r50",1,1550,1550,1550,1550,1550,1550,1550\n', ":2: a value is not a number"),
    (HEADER + "\n0.0," + "1" * 140_000 + ",1550,1550,1550,1550,1550,1550,1550,1550\n", ":2: not a CSV row (field larger than"),
    (HEADER + ",CH1_aa1\n", "CH1_aa1 appear more than once"),
    (HEADER + "\n0.0,1550,1550\n", ":2: 3 values, the header has 10"),
    ("12-00-00.0: 1550, 1550\n", ":1: 2 wavelengths, expected 9"),
    ("12-61-00.0: " + ", ".join(["1550"] * 9) + "\n", ":1: 12-61-00.0 is not a time of day"),
])
def test_bad_recordings(tmp_path, body, message):
    f = tmp_path / "r.csv"
    f.write_bytes(body.encode())
    with pytest.raises(RecordingError) as info:
        fbg.read_recording(f, 3, 3)
    msg = str(info.value)
    assert msg.startswith(str(f)) and message in msg and "\n" not in msg and len(msg) < 400


def test_lost_peaks_stay_nan(tmp_path):
    f = tmp_path / "r.txt"
    f.write_text("12-00-00.0: " + ", ".join(["0", "nan", "1e400"] + ["1550"] * 6) + "\n")
    w = fbg.read_recording(f, 3, 3).wavelengths_nm
    assert np.isnan(w[0, 0]).all() and np.isfinite(w[0, 1:]).all()


def test_special_files_are_refused(tmp_path):
    fifo = tmp_path / "r.txt"
    os.mkfifo(fifo)
    with guard("read_recording of a FIFO", 10):
        with pytest.raises(RecordingError, match="not a regular file"):
            fbg.read_recording(fifo, 3, 3)
    if os.path.exists("/proc/self/mem"):
        with pytest.raises(RecordingError, match=r"cannot read recording \(Input/output error\)"):
            fbg.read_recording("/proc/self/mem", 3, 3)
