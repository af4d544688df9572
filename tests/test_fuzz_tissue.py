"""Fuzzing the tissue readers (the model's kappa_c file, the simulator's physical tissue) and
``--rotations``: only needleshape errors escape, and what loads is usable."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from hypothesis import given, strategies as st

from _fuzz import BUNDLED, assert_held, fuzz_settings, input_case, mutated_bytes
from needleshape import simulate as sm
from needleshape import tissue as tm
from needleshape.errors import InputFileError

MODEL = {p.name: p.read_bytes() for p in sorted((BUNDLED / "tissues").glob("*.json"))}
PHYSICAL = {f"{name}.json": json.dumps(t.to_dict()).encode() for name, t in sm.TISSUES.items()}


def run_model(case, folder) -> None:
    name, content = case
    path = folder / name
    path.write_bytes(content)
    t = tm.load_tissue(str(path))
    lengths = t.layer_lengths(90.0)
    assert lengths.shape == (t.n_layers,) and np.all(np.isfinite(lengths))
    assert tm.Tissue.from_dict(json.loads(json.dumps(t.to_dict()))) == t


def run_physical(case, folder) -> None:
    name, content = case
    path = folder / name
    path.write_bytes(content)
    t = sm.load_physical_tissue(path)
    sm.sample_insertion(t, np.random.default_rng(0))
    t.layer_index(50.0)
    assert sm.Tissue.from_dict(json.loads(json.dumps(t.to_dict()))) == t


def _events(pairs) -> str:
    return ",".join(f"{d}:{a}" for d, a in pairs)


NUMBER = st.one_of(st.floats(0, 300, allow_nan=False), st.integers(-5, 400),
                   st.sampled_from(["1e400", "nan", "-inf", "9" * 400, "", "x", "1_0", "0x10"]))
ROTATION_TEXT = st.one_of(
    st.lists(st.tuples(NUMBER, NUMBER), min_size=0, max_size=3000).map(_events),  # long lists used to be tried as files
    st.lists(st.sampled_from(["60", ":", "180", ",", "\n", "#", " ", "-", ".", "e", "depth_mm,angle_deg", "\x00", "/"]),
             max_size=40).map("".join),
)
ROTATION_FILE = mutated_bytes(b"# depth_mm, angle_deg\ndepth_mm,angle_deg\n60,180\n75.5,-90\n")
ROTATION_CASES = st.one_of(st.tuples(st.just("text"), ROTATION_TEXT), st.tuples(st.just("file"), ROTATION_FILE))


def run_rotations(case, folder) -> None:
    kind, value = case
    if kind == "file":
        path = folder / "rotations.csv"
        path.write_bytes(value)
        value = str(path)
    r = tm.load_rotations(value)
    assert np.all(np.isfinite(r.depths_mm)) and np.all(np.isfinite(r.angles_rad)) and np.all(r.depths_mm >= 0)


def test_originals_load(tmp_path):
    for item in MODEL.items():
        run_model(item, tmp_path)
    for item in PHYSICAL.items():
        run_physical(item, tmp_path)
    run_rotations(("text", "60:180,75:-90"), tmp_path)


def test_rotations_text_or_file(tmp_path):
    long = ",".join(f"{d}:10" for d in range(2000))  # 17 KB: once tried as a file name first
    assert len(tm.load_rotations(long)) == 2000
    f = tmp_path / "60:180"  # a file whose name reads as an event list: ./ makes it a path
    f.write_text("30:90\n")
    assert tm.load_rotations(f"{f}").depths_mm.tolist() == [30.0]
    assert tm.load_rotations("60:180").depths_mm.tolist() == [60.0]
    with pytest.raises(InputFileError, match="no such rotations file"):
        tm.load_rotations(str(tmp_path / "none.csv"))
    with pytest.raises(InputFileError, match="not a regular file"):
        tm.load_rotations("/dev/zero")
    if os.path.exists("/proc/self/mem"):
        with pytest.raises(InputFileError, match=r"/proc/self/mem: cannot read rotations file \(Input/output error\)"):
            tm.load_rotations("/proc/self/mem")


@fuzz_settings(200)
@given(case=input_case(MODEL))
def test_fuzz_model_tissue_files(tmp_path_factory, case):
    assert_held(lambda: run_model(case, tmp_path_factory.mktemp("tissue")))


@fuzz_settings(200)
@given(case=input_case(PHYSICAL))
def test_fuzz_physical_tissue_files(tmp_path_factory, case):
    assert_held(lambda: run_physical(case, tmp_path_factory.mktemp("tissue")))


@fuzz_settings(200)
@given(case=ROTATION_CASES)
def test_fuzz_rotations(tmp_path_factory, case):
    assert_held(lambda: run_rotations(case, tmp_path_factory.mktemp("rot")))
