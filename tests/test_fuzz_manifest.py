"""Fuzzing the calibration manifest reader (jig and beam CSV): only needleshape errors escape."""

from __future__ import annotations

import atexit
import csv
import io
import math
import shutil
import tempfile
from pathlib import Path

import os

import pytest
from hypothesis import given

from _fuzz import assert_held, fuzz_settings, input_case, shared_data
from needleshape import calibration as cal
from needleshape.errors import InputFileError


def originals() -> dict[str, bytes]:
    files = {"beam.csv": cal.beam_example_path()}
    data = shared_data()
    if data is not None:
        files["jig.csv"] = data / "jig-calibration" / "3CH-4AA-0002_2021-03-20" / "manifest.csv"
    return {name: p.read_bytes() for name, p in files.items()}


ORIGINALS = originals()
#: recordings the manifests name: empty stand-ins, since read_manifest only checks that they exist
RECORDINGS = sorted({row["path"] for content in ORIGINALS.values()
                     for row in csv.DictReader(io.StringIO(content.decode()))})


_STANDINS: list[Path] = []


def _standins() -> Path:
    """One folder holding the stand-ins, made on first use (the manifests are written beside them)."""
    if not _STANDINS:
        folder = Path(tempfile.mkdtemp(prefix="needleshape-fuzz-manifest-"))
        for rel in RECORDINGS:
            (folder / rel).parent.mkdir(parents=True, exist_ok=True)
            (folder / rel).touch()
        atexit.register(shutil.rmtree, folder, True)
        _STANDINS.append(folder)
    return _STANDINS[0]


def run(case, folder) -> None:
    name, content = case
    path = _standins() / f"{folder.name}-{name}"
    path.write_bytes(content)
    man = cal.read_manifest(path)
    for row in man.rows:
        for v in (row.angle_deg, row.curvature_1_per_m, row.deflection_mm, row.free_length_mm, row.weight):
            assert v is None or math.isfinite(v)
        assert row.samples is None or row.samples >= 0


def test_originals_load(tmp_path):
    for item in ORIGINALS.items():
        run(item, tmp_path)


@fuzz_settings(200)
@given(case=input_case(ORIGINALS, structured=False))
def test_fuzz_manifests(tmp_path_factory, case):
    assert_held(lambda: run(case, tmp_path_factory.mktemp("manifest")))


JIG_HEADER = "path,role,angle_deg,curvature_1_per_m,samples\n"


@pytest.mark.parametrize("rows, message", [
    ("r.txt,reference,0," + "1" * 140_000 + ",30\n", "line 2: not a CSV row (field larger than field limit"),
    ('r.txt,reference,0,0,30\n"r.txt",calibration,0,"1\n2",30\n', "line 3: curvature_1_per_m '1\\n2' is not a number"),
    ("r.txt,reference,0,0,-3\n", "line 2: samples must be a whole number >= 0, got -3"),
    ("r.txt,reference,0,0,2.5\n", "line 2: samples must be a whole number >= 0"),
    ("r.txt,reference,1e400,0,30\n", "line 2: angle_deg is 1e400, not a finite number"),
    ("x" * 5000 + ",reference,0,0,30\n", "line 2: recording xxxxxxxxxx"),
    ("fifo,reference,0,0,30\n", "line 2: recording fifo is not a regular file"),
    ("r.txt,referee,0,0,30\n", "line 2: role 'referee' is not one of"),
])
def test_bad_manifests(tmp_path, rows, message):
    (tmp_path / "r.txt").touch()
    os.mkfifo(tmp_path / "fifo")
    f = tmp_path / "manifest.csv"
    f.write_text(JIG_HEADER + rows)
    with pytest.raises(InputFileError) as info:
        cal.read_manifest(f)
    msg = str(info.value)
    assert msg.startswith("manifest.csv line ") and message in msg and "\n" not in msg and len(msg) < 400


def test_duplicate_columns_and_special_manifests(tmp_path):
    f = tmp_path / "manifest.csv"
    f.write_text("path,role,angle_deg,curvature_1_per_m,role\n")
    with pytest.raises(InputFileError, match="line 1: column.*'role'.* appear more than once"):
        cal.read_manifest(f)
    with pytest.raises(InputFileError, match="not a regular file"):
        cal.read_manifest("/dev/zero")
    with pytest.raises(InputFileError, match="no such manifest"):
        cal.read_manifest(tmp_path / "none.csv")
