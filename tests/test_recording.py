"""Live recordings: replay of hostile HDF5 files (only needleshape errors, no hang), recordings that
never lose data, replay output and its memory.

Hostile files are made from a small real recording (the paper's needle, a scripted insertion) by
h5py itself: missing and mistyped datasets and attributes, a 2**40-row dataset in a small file,
soft-link loops, external links, external storage (a system file, a FIFO), virtual datasets, values
that break the format's invariants; hypothesis mutates their structure and their bytes."""

from __future__ import annotations

import gc
import io
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
import weakref
from pathlib import Path

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from _fuzz import assert_held, dumps, fuzz_settings, guard, hostile_values, json_values
from hypothesis import given
from hypothesis import strategies as st

from needleshape.cli import main as cli_main
from needleshape.errors import InputFileError, NeedleShapeError
from needleshape.interrogators.frame import PeakFrame
from needleshape.interrogators.scenario import Scenario, ScenarioSource
from needleshape.live import DepthReading, ShapePipeline
from needleshape.live.recording import Recorder, RecordingReader, check_target, partial_path
from needleshape.live.replay import replay
from needleshape.needle import example_needle, example_needle_path

N_SAMPLES = 60


@pytest.fixture(scope="module")
def needle():
    return example_needle()


def record(path, needle, n=N_SAMPLES, *, close=True, capture_at=None, depth=90.0, flush_every=20):
    """A recording as a live session writes it: raw samples, shapes, events (one reference capture)."""
    src = ScenarioSource(needle, Scenario.steady(depth, noise_nm=2e-4, seed=3))
    pipe = ShapePipeline(needle, reference_nm=src.reference_nm, reference_samples=5)
    rec = Recorder(path, needle, pipe.config(), n_eta=pipe.n_eta)
    rec.add_event("connected", 0, interrogator="test")
    rng = np.random.default_rng(0)
    wl = src.clean_wavelengths(0.0)
    for i in range(n):
        if i == capture_at:
            rec.add_event("capture_reference", i, n_samples=5)
            pipe.capture_reference(5)
        w = wl + rng.normal(0, 2e-4, wl.shape)
        peaks = [row for row in w]
        if i % 7 == 3:
            peaks[1] = peaks[1][[0, 2]]  # a lost peak
        frame = PeakFrame.from_channels(peaks, 1000.0 + i * 1e-3)
        reading = DepthReading(depth)
        rec.add_sample(frame, reading, time.time(), False)
        shape = pipe.process(frame, reading)
        if shape is not None:
            rec.add_shape(shape)
        if i % flush_every == flush_every - 1:
            rec.flush()
    if close:
        rec.close()
    else:
        rec.flush()
    return rec


@pytest.fixture(scope="module")
def good():
    return good_recording()


@pytest.fixture()
def copy(good, tmp_path):
    def make(name="x.h5"):
        p = tmp_path / name
        shutil.copy(good, p)
        return p
    return make


def replay_cli(path, capsys, *extra):
    code = cli_main(["replay", str(path), *map(str, extra)])
    captured = capsys.readouterr()
    return code, captured.err


# -- the good file ---------------------------------------------------------------------------------------
def test_good_recording_replays_exactly(good, needle):
    result = replay(good)
    assert result.finished and not result.torn
    assert result.n_samples == N_SAMPLES
    assert result.n_shapes == result.n_recorded == result.n_compared == N_SAMPLES - 5  # 5 went into the capture
    assert result.max_tip_difference_mm == 0.0
    with RecordingReader(good) as r:
        assert r.captures == {30: 5} and r.n_events == 2


# -- hostile structure -----------------------------------------------------------------------------------
def _mutate(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


def _replace(f, name, data, **kw):
    del f[name]
    f.create_dataset(name, data=data, **kw)


def _deep(n):
    return "[" * n + "]" * n


HOSTILE = {
    "dataset missing": (lambda f: f.__delitem__("raw/counts"), "raw/counts: missing"),
    "group missing": (lambda f: f.__delitem__("shapes"), "shapes: missing"),
    "dataset of text": (lambda f: _replace(f, "raw/timestamp_s", np.array(["a"] * N_SAMPLES, dtype="S3")),
                        "raw/timestamp_s: expected numbers"),
    "float counts": (lambda f: _replace(f, "raw/counts", np.zeros((N_SAMPLES, 16))), "raw/counts: expected integers"),
    "compound dtype": (lambda f: _replace(f, "raw/depth_mm", np.zeros(N_SAMPLES, dtype=[("a", "f8"), ("b", "i4")])),
                       "raw/depth_mm: expected numbers"),
    "group for a dataset": (lambda f: (f.__delitem__("raw/depth_mm"), f.create_group("raw/depth_mm")),
                            "raw/depth_mm: expected a dataset"),
    "dataset for a group": (lambda f: (f.__delitem__("raw"), f.create_dataset("raw", data=[1, 2])), "raw: expected a group"),
    "scalar dataset": (lambda f: _replace(f, "raw/reconnected", True), "raw/reconnected: expected rows"),
    "tip of 2 columns": (lambda f: _replace(f, "shapes/tip_mm", np.zeros((5, 2))), "shapes/tip_mm: shape (5, 2)"),
    "counts of 40 channels": (lambda f: _replace(f, "raw/counts", np.zeros((N_SAMPLES, 40), "i2")), "raw/counts: shape"),
    "2**40 peaks declared": (lambda f: f["raw/peaks_nm"].resize((2**40,)), "raw/peaks_nm: declares 1,099,511,627,776 rows"),
    "2**40 samples declared": (lambda f: [f[f"raw/{k}"].resize(2**40, axis=0) for k in
                                          ("timestamp_s", "depth_mm", "counts")], "declares 1,099,511,627,776 rows"),
    "2**40 events declared": (lambda f: f["events"].resize((2**40,)), "events: declares"),
    "giant compressed chunks": (lambda f: (f.__delitem__("raw/peaks_nm"), f.create_dataset(
        "raw/peaks_nm", shape=(2**27,), chunks=(2**27,), dtype="f8", compression="gzip")),
        "raw/peaks_nm: chunks of 1,073,741,824 bytes"),
    "soft-link loop": (lambda f: (f.__delitem__("raw/depth_mm"), f.__setitem__("raw/depth_mm", h5py.SoftLink("/raw/depth_mm"))),
                       "raw/depth_mm: is a soft link"),
    "soft-link group loop": (lambda f: (f.__delitem__("raw"), f.__setitem__("raw", h5py.SoftLink("/raw"))), "raw: is a soft link"),
    "soft link elsewhere": (lambda f: (f.__delitem__("shapes/index"), f.__setitem__("shapes/index", h5py.SoftLink("/raw/peak_offset"))),
                            "shapes/index: is a soft link"),
    "external link": (lambda f: (f.__delitem__("raw/theta0_deg"), f.__setitem__("raw/theta0_deg", h5py.ExternalLink("/etc/passwd", "/x"))),
                      "raw/theta0_deg: is a link into another file ('/etc/passwd')"),
    "external link group": (lambda f: (f.__delitem__("raw"), f.__setitem__("raw", h5py.ExternalLink("other.h5", "/raw"))),
                            "raw: is a link into another file"),
    "external storage": (lambda f: (f.__delitem__("raw/peaks_nm"),
                                    f.create_dataset("raw/peaks_nm", shape=(64,), dtype="f8",
                                                     external=[("/etc/passwd", 0, 512)])),
                         "raw/peaks_nm: is stored in external files"),
    "attribute needle missing": (lambda f: f.attrs.__delitem__("needle"), "attribute 'needle': missing"),
    "attribute needle a number": (lambda f: f.attrs.__setitem__("needle", 3), "attribute 'needle': expected text"),
    "attribute needle an array": (lambda f: f.attrs.__setitem__("needle", np.arange(4)), "attribute 'needle': expected text"),
    "attribute needle not JSON": (lambda f: f.attrs.__setitem__("needle", "{no"), "attribute 'needle' is not valid JSON"),
    "attribute needle nested": (lambda f: f.attrs.__setitem__("needle", _deep(100_000)), "attribute 'needle' nests arrays/objects 100000 deep"),
    "attribute needle a list": (lambda f: f.attrs.__setitem__("needle", "[1, 2]"), "attribute 'needle' must be a JSON object"),
    "attribute needle NaN": (lambda f: f.attrs.__setitem__("needle", '{"x": NaN}'), "key 'x': NaN is not a finite number"),
    "attribute config 1e400": (lambda f: f.attrs.__setitem__("config", '{"ds_mm": 1e400}'), "key 'ds_mm': 1e400 is beyond"),
    "config method unknown": (lambda f: f.attrs.__setitem__("config", json.dumps(
        {**json.loads(f.attrs["config"]), "method": "magic"})), "method 'magic': not one of bayesian, lie-group"),
    "attribute needle wrong types": (lambda f: f.attrs.__setitem__("needle", json.dumps(
        {**json.loads(f.attrs["needle"]), "active_areas": 5})), "attribute 'needle'"),
    "attribute config missing": (lambda f: f.attrs.__delitem__("config"), "attribute 'config': missing"),
    "config ds 1e-12": (lambda f: f.attrs.__setitem__("config", json.dumps({**json.loads(f.attrs["config"]), "ds_mm": 1e-12})),
                        "attribute 'config': ds_mm 1e-12"),
    "config samples text": (lambda f: f.attrs.__setitem__("config", json.dumps(
        {**json.loads(f.attrs["config"]), "reference_samples": "x"})), "reference_samples 'x'"),
    "config reference shape": (lambda f: f.attrs.__setitem__("config", json.dumps(
        {**json.loads(f.attrs["config"]), "initial_reference_nm": [[1.0]]})), "initial_reference_nm"),
    "config tissue a list": (lambda f: f.attrs.__setitem__("config", json.dumps(
        {**json.loads(f.attrs["config"]), "tissue": [1]})), "tissue [1]"),
    "config theta0 1e300": (lambda f: f.attrs.__setitem__("config", json.dumps(
        {**json.loads(f.attrs["config"]), "theta0_deg": 1e300})), "theta0_deg 1e+300"),
    "version 2": (lambda f: f.attrs.__setitem__("version", 2), "attribute 'version': 2"),
    "version text": (lambda f: f.attrs.__setitem__("version", "1"), "attribute 'version'"),
    "format missing": (lambda f: f.attrs.__delitem__("format"), "not a needleshape live recording"),
    "finished a string": (lambda f: f.attrs.__setitem__("finished", "yes"), "attribute 'finished'"),
    "rows differ in a finished file": (lambda f: f["raw/depth_mm"].resize((N_SAMPLES - 3,)), "raw: datasets of different lengths"),
    "n_channels 99": (lambda f: f["raw/n_channels"].__setitem__(4, 99), "raw/n_channels[4]: 99"),
    "negative count": (lambda f: f["raw/counts"].__setitem__((7, 0), -5), "raw/counts[7]"),
    "offset chain broken": (lambda f: f["raw/peak_offset"].__setitem__(9, 3), "raw/peak_offset[9]: 3"),
    "offset past the peaks": (lambda f: f["raw/peaks_nm"].resize((100,)), "raw/peak_offset"),
    "huge offsets": (lambda f: f["raw/peak_offset"].__setitem__(slice(None), 2**62), "raw/peak_offset[0]"),
    "shape index backwards": (lambda f: f["shapes/index"].__setitem__(3, 1), "shapes/index[3]"),
    "shape index beyond samples": (lambda f: f["shapes/index"].__setitem__(-1, 10**9), "shapes/index"),
    "event not JSON": (lambda f: f["events"].__setitem__(0, "{oops"), "events[0] is not valid JSON"),
    "event not an object": (lambda f: f["events"].__setitem__(0, "[1]"), "events[0] must be a JSON object"),
    "event nested": (lambda f: f["events"].__setitem__(0, '{"a": ' + _deep(5000) + "}"), "events[0] nests"),
    "event index text": (lambda f: f["events"].__setitem__(1, '{"event": "capture_reference", "index": "3"}'), "events[1]"),
    "capture of 1e12 samples": (lambda f: f["events"].__setitem__(
        1, '{"event": "capture_reference", "index": 3, "n_samples": 1000000000000}'), "events[1]: n_samples"),
    "capture of -1 samples": (lambda f: f["events"].__setitem__(
        1, '{"event": "capture_reference", "index": 3, "n_samples": -1}'), "events[1]: n_samples"),
    "capture beyond the samples": (lambda f: f["events"].__setitem__(
        1, '{"event": "capture_reference", "index": 99999}'), "events[1]: sample 99999"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_recording_is_refused_in_one_line(case, copy, capsys):
    path = copy()
    mutate, message = HOSTILE[case]
    _mutate(path, mutate)
    assert path.stat().st_size < 2_000_000  # the declared sizes are not the file's
    with guard("replay"):
        with pytest.raises(NeedleShapeError) as err:  # InputFileError, or NeedleFileError for the needle
            replay(path)
        assert message in str(err.value) and str(path) in str(err.value)
        code, stderr = replay_cli(path, capsys)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("needleshape replay: error: ") and message in lines[0]


def test_virtual_dataset_is_refused(copy, tmp_path):
    path = copy()
    other = tmp_path / "source.h5"
    with h5py.File(other, "w") as f:
        f["d"] = np.full(N_SAMPLES, 90.0)
    layout = h5py.VirtualLayout(shape=(N_SAMPLES,), dtype="f8")
    layout[:] = h5py.VirtualSource(str(other), "d", shape=(N_SAMPLES,))
    with h5py.File(path, "r+") as f:
        del f["raw/depth_mm"]
        f["raw"].create_virtual_dataset("depth_mm", layout)
    with pytest.raises(InputFileError, match="raw/depth_mm: is a virtual dataset"):
        replay(path)


def test_external_storage_on_a_fifo_does_not_hang(copy, tmp_path):
    """Before: reading a dataset stored in a FIFO blocked forever. Run in a child, with a timeout."""
    path = copy()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with h5py.File(path, "r+") as f:
        del f["raw/peaks_nm"]
        f.create_dataset("raw/peaks_nm", shape=(64,), dtype="f8", external=[(str(fifo), 0, 512)])
    code = textwrap.dedent(f"""
        import sys
        from needleshape.cli import main
        sys.exit(main(["replay", {str(path)!r}]))
    """)
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("replay of a dataset stored in a FIFO hangs")
    assert out.returncode == 2, out.stderr
    assert "raw/peaks_nm: is stored in external files" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("kind", ["fifo", "folder", "missing", "empty", "text"])
def test_not_a_recording_file(kind, tmp_path, capsys):
    path = tmp_path / "x.h5"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "folder":
        path.mkdir()
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("not hdf5")
    with guard("replay", 10):
        code, err = replay_cli(path, capsys)
    assert code == 2 and err.count("\n") == 1
    assert {"fifo": "not a regular file (a FIFO)", "folder": "not a regular file (a folder)",
            "missing": "recording not found", "empty": "not an HDF5 recording",
            "text": "not an HDF5 recording"}[kind] in err


def test_torn_partial_replays_its_complete_samples(copy, needle, tmp_path):
    """A session killed mid-write: datasets of different lengths, peaks cut off. Not an error."""
    path = tmp_path / "cut.h5"
    rec = record(path, needle, close=False)
    rec.file.close()
    partial = partial_path(path)
    with h5py.File(partial, "r+") as f:
        assert f["raw/peaks_nm"].shape[0] == 9 * N_SAMPLES - len(range(3, N_SAMPLES, 7))
        f["raw/peaks_nm"].resize((f["raw/peaks_nm"].shape[0] - 12,))  # samples 58 (partly) and 59 cut off
        f["raw/reconnected"].resize((N_SAMPLES - 1,))
        f["shapes/tip_mm"].resize((N_SAMPLES - 1, 3))
    result = replay(path)  # the final name is missing: its .partial is read
    assert result.path == partial and not result.finished and result.torn
    assert result.n_samples == N_SAMPLES - 2
    assert result.n_recorded == N_SAMPLES - 1 and result.n_compared == N_SAMPLES - 2
    assert result.max_tip_difference_mm == 0.0


# -- fuzz: structure and bytes ----------------------------------------------------------------------------
# Cases and runners in the form of tests/_fuzz.py (a case holds when replay returns or raises a one-line
# needleshape error within _fuzz.HANG_S), so that a tried/held report can count them too.
_GOOD: list[Path] = []


def good_recording() -> Path:
    """The recording the fuzz cases mutate (made once per process, in a temporary folder)."""
    if not _GOOD:
        import atexit
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="fuzz-recording-"))
        atexit.register(shutil.rmtree, folder, True)
        path = folder / "run.h5"
        record(path, example_needle(), capture_at=30)
        _GOOD.append(path)
    return _GOOD[0]


_NAMES = ["raw/timestamp_s", "raw/n_channels", "raw/counts", "raw/peak_offset", "raw/peaks_nm", "raw/depth_mm",
          "raw/theta0_deg", "raw/depth_stale", "raw/reconnected", "shapes/index", "shapes/tip_mm", "events"]
_DTYPES = ["f8", "f4", "i1", "i2", "i8", "u8", "?", "S4", "f2"]
_values = st.one_of(st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, -1, 2**15, 2**31, 1e300, float("nan")]))
_json = json_values(12)

#: Structural mutations made with h5py: 1-4 of delete, retype, resize (up to 2**40 rows), poke a
#: value, replace an attribute, a setting or a needle key, an event, a link (soft loop, elsewhere, external).
STRUCTURE_CASES = st.lists(st.one_of(
    st.tuples(st.just("delete"), st.sampled_from(_NAMES)),
    st.tuples(st.just("retype"), st.sampled_from(_NAMES), st.sampled_from(_DTYPES)),
    st.tuples(st.just("resize"), st.sampled_from(_NAMES), st.sampled_from([0, 1, 5, N_SAMPLES - 1, N_SAMPLES + 7, 2**20, 2**40])),
    st.tuples(st.just("poke"), st.sampled_from(_NAMES), st.integers(0, N_SAMPLES + 10), _values),
    st.tuples(st.just("attr"), st.sampled_from(["needle", "config", "version", "format", "finished"]),
              st.one_of(_json.map(json.dumps), hostile_values().map(dumps), st.integers(), st.binary(max_size=20),
                        st.text(max_size=30))),
    st.tuples(st.just("config"), st.sampled_from(["ds_mm", "reference_samples", "window_nm", "kappa_c", "tissue",
                                                   "rotations", "initial_reference_nm", "theta0_deg", "fit_kappa_c",
                                                   "depth_resolution_mm", "method", "max_jump_nm"]), hostile_values()),
    st.tuples(st.just("needle"), st.text(max_size=12), hostile_values()),
    st.tuples(st.just("event"), st.integers(0, 3), st.one_of(_json.map(json.dumps), hostile_values().map(dumps))),
    st.tuples(st.just("link"), st.sampled_from(_NAMES + ["raw", "shapes"]),
              st.sampled_from(["soft-loop", "soft-other", "external", "external-self"])),
), min_size=1, max_size=4)

#: Byte mutations of the recording: 1-24 of flip a bit, set a byte, zero 64 bytes, cut the file
#: (positions as fractions of its length).
BYTES_CASES = st.lists(st.tuples(st.sampled_from(["flip", "set", "zero-run", "truncate"]), st.floats(0, 1),
                                 st.integers(0, 255)), min_size=1, max_size=24)


def _apply(f, op, path):
    kind, name = op[0], op[1]
    if kind == "delete" and name in f:
        del f[name]
    elif kind == "retype" and name in f:
        shape = f[name].shape
        del f[name]
        f.create_dataset(name, shape=shape, dtype=op[2], maxshape=(None, *shape[1:]), chunks=True)
    elif kind == "resize" and name in f and f[name].shape[0] < 2**30:  # HDF5 takes minutes to shrink 2**40 rows
        f[name].resize(op[2], axis=0)
    elif kind == "poke" and name in f:
        ds = f[name]
        if ds.shape[0] > op[2]:
            try:
                ds[op[2]] = op[3]
            except (TypeError, ValueError, OverflowError):
                pass
    elif kind == "attr":
        f.attrs[name] = op[2]
    elif kind == "config":
        f.attrs["config"] = dumps({**json.loads(f.attrs["config"]), name: op[2]})
    elif kind == "needle":
        d = json.loads(f.attrs["needle"])
        d[op[1] or sorted(d)[0]] = op[2]
        f.attrs["needle"] = dumps(d)
    elif kind == "event":
        if f["events"].shape[0] > op[1]:
            f["events"][op[1]] = op[2]
    elif kind == "link":
        if name in f:
            del f[name]
        target = op[2]
        if target == "soft-loop":
            f[name] = h5py.SoftLink("/" + name)
        elif target == "soft-other":
            f[name] = h5py.SoftLink("/raw/peak_offset")
        elif target == "external":
            f[name] = h5py.ExternalLink("/etc/passwd", "/x")
        else:
            f[name] = h5py.ExternalLink(str(path), "/" + name)


def run_structure(ops, folder: Path) -> None:
    path = Path(folder) / "fuzz.h5"
    shutil.copy(good_recording(), path)
    try:
        with h5py.File(path, "r+") as f:
            for op in ops:
                _apply(f, op, path)
    except (KeyError, ValueError, TypeError, OSError, RuntimeError):
        pass  # h5py refused to make this one; what was made so far is tried
    replay(path)


def run_bytes(ops, folder: Path) -> None:
    raw = bytearray(good_recording().read_bytes())
    for how, where, byte in ops:
        if not raw:
            break
        at = min(len(raw) - 1, int(where * len(raw)))
        if how == "flip":
            raw[at] ^= 1 << (byte % 8)
        elif how == "set":
            raw[at] = byte
        elif how == "truncate":
            del raw[max(at, 64):]
        else:
            raw[at: at + 64] = bytes(len(raw[at: at + 64]))
    path = Path(folder) / "bytes.h5"
    path.write_bytes(bytes(raw))
    replay(path)


@fuzz_settings(120)
@given(ops=STRUCTURE_CASES)
def test_fuzz_structure_only_needleshape_errors(tmp_path, ops):
    assert_held(lambda: run_structure(ops, tmp_path))


@fuzz_settings(120)
@given(ops=BYTES_CASES)
def test_fuzz_bytes_only_needleshape_errors(tmp_path, ops):
    assert_held(lambda: run_bytes(ops, tmp_path))


# -- recordings never lose data ---------------------------------------------------------------------------
def _live_args(needle_path, record, *extra):
    # refused before anything is read or connected: the interrogator address is never tried
    return ["live", "--interrogator", "hyperion://127.0.0.1:9", "--needle", str(needle_path), "--serve", "none",
            "--record", str(record), *map(str, extra)]


def test_live_record_onto_its_depth_schedule_is_refused(tmp_path, capsys):
    schedule = tmp_path / "schedule.csv"
    schedule.write_text("time_s,depth_mm\n0,40\n5,90\n")
    before = schedule.read_bytes()
    assert cli_main(_live_args(example_needle_path(), schedule, "--depth-schedule", schedule)) == 2
    err = capsys.readouterr().err
    assert f"--record {schedule}: {schedule}: is the input {schedule}; refusing to overwrite an input file" in err
    assert err.count("\n") == 1
    assert schedule.read_bytes() == before and not partial_path(schedule).exists()


def test_live_record_whose_partial_is_the_reference_is_refused(tmp_path, capsys, needle):
    """``live --reference A.partial --record A``: A.partial is the reference being read."""
    from needleshape import fbg

    src = ScenarioSource(needle, Scenario.steady(90.0))
    ref = tmp_path / "A.partial"
    fbg.write_interrogator_log(ref, src.reference_nm[None])
    before = ref.read_bytes()
    assert cli_main(_live_args(example_needle_path(), tmp_path / "A", "--depth", 90, "--reference", ref)) == 2
    assert f"{ref}: is the input {ref}; refusing to overwrite an input file" in capsys.readouterr().err
    assert ref.read_bytes() == before


def test_live_record_onto_the_needle_file_is_refused(tmp_path, capsys):
    needle_file = tmp_path / "needle.json"
    shutil.copy(example_needle_path(), needle_file)
    before = needle_file.read_bytes()
    assert cli_main(_live_args(needle_file, needle_file, "--depth", 90)) == 2
    assert "refusing to overwrite an input file" in capsys.readouterr().err
    assert needle_file.read_bytes() == before


@pytest.mark.parametrize("kind", ["device", "fifo", "symlink", "partial-fifo", "partial-symlink", "existing"])
def test_live_record_onto_special_or_existing_files_is_refused(kind, tmp_path, capsys, good):
    target = tmp_path / "run.h5"
    keep = tmp_path / "keep.txt"
    keep.write_text("mine")
    if kind == "device":
        target = Path(os.devnull)
    elif kind == "fifo":
        os.mkfifo(target)
    elif kind == "symlink":
        target.symlink_to(keep)
    elif kind == "partial-fifo":
        os.mkfifo(partial_path(target))
    elif kind == "partial-symlink":
        partial_path(target).symlink_to(keep)
    else:
        shutil.copy(good, target)
    before = os.lstat(target) if os.path.lexists(target) else None
    assert cli_main(_live_args(example_needle_path(), target, "--depth", 90)) == 2
    err = capsys.readouterr().err
    expected = {"device": "is a character device", "fifo": "is a FIFO", "symlink": "is a symlink",
                "partial-fifo": "its working file", "partial-symlink": "is a symlink",
                "existing": "exists; a recording is never overwritten"}[kind]
    assert expected in err and err.count("\n") == 1
    if before is not None:
        after = os.lstat(target)
        assert (after.st_mode, after.st_ino, after.st_size) == (before.st_mode, before.st_ino, before.st_size)
    assert keep.read_text() == "mine"
    if kind == "device":
        assert not os.path.lexists("/dev/null.partial")


_CRASHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from needleshape.interrogators.frame import PeakFrame
    from needleshape.live import DepthReading
    from needleshape.live.recording import Recorder
    from needleshape.needle import example_needle
    needle = example_needle()
    ref = np.asarray(needle.reference_wavelengths_nm if needle.reference_wavelengths_nm is not None
                     else 1530.0 + 8.0 * np.arange(needle.n_aa) + np.zeros((needle.n_channels, 1)))
    config = {{"reference_samples": 5, "initial_reference_nm": ref.tolist()}}
    rec = Recorder({path!r}, needle, config, n_eta=4)
    for i in range(%d):  # raw samples only: no shapes, so nothing is compiled
        rec.add_sample(PeakFrame.from_channels(list(ref), 1000.0 + i * 1e-3), DepthReading(90.0), 0.0, False)
    rec.flush()
    print("flushed", rec.samples, flush=True)
    time.sleep(60)
""")


def _killed_session(path, n=40):
    """A recording process killed with SIGKILL after its samples were flushed."""
    code = _CRASHER.format(path=str(path)) % n
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        line = child.stdout.readline()
        assert line.startswith("flushed"), line
    finally:
        child.kill()
        child.wait(10)
    return int(line.split()[1])


def test_restart_after_a_crash_moves_the_partial_aside(tmp_path, needle, caplog):
    """Before: ``live --record R`` after a crash truncated the crashed session's R.partial."""
    path = tmp_path / "run.h5"
    flushed = _killed_session(path)
    partial = partial_path(path)
    crashed = partial.read_bytes()
    rec = record(path, needle, n=10, close=False)  # the next session, same name
    aside = rec.moved_aside
    assert aside is not None and aside.parent == tmp_path
    assert aside.name.startswith("run.unfinished-") and aside.name.endswith(".h5.partial")
    assert aside.read_bytes() == crashed  # moved, not copied or cut
    assert str(aside) in caplog.text
    rec.close()
    old = replay(aside)
    assert not old.finished and old.n_samples == old.n_shapes == flushed == 40
    assert replay(path).n_samples == 10
    # a third session after another crash: a second name, nothing replaced
    path.unlink()
    _killed_session(path, n=5)
    second = record(path, needle, n=3).moved_aside
    assert second != aside and aside.read_bytes() == crashed and replay(second).n_samples == 5


def test_live_cli_says_where_the_crashed_partial_went(tmp_path, needle, capsys):
    path = tmp_path / "run.h5"
    _killed_session(path, n=20)
    assert cli_main(_live_args(example_needle_path(), path, "--depth", 90, "--duration", 0.3)) == 0
    err = capsys.readouterr().err
    moved = [p for p in tmp_path.iterdir() if ".unfinished-" in p.name]
    assert len(moved) == 1 and f"moved it to {moved[0]}" in err
    assert replay(moved[0]).n_samples == 20
    assert f"recorded to {path}" in err and path.exists()


def test_partial_of_a_running_session_is_refused(tmp_path):
    path = tmp_path / "run.h5"
    code = _CRASHER.format(path=str(path)) % 10
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().startswith("flushed")
        with pytest.raises(NeedleShapeError, match="is being written by a running session"):
            check_target(path)
        with pytest.raises(InputFileError, match="locked by another program"):
            replay(path)
    finally:
        child.kill()
        child.wait(10)
    assert partial_path(path).exists()


def test_finished_recording_is_fsynced_before_its_rename(tmp_path, needle, monkeypatch):
    path = tmp_path / "run.h5"
    calls = []
    real_fsync, real_link = os.fsync, os.link

    def fsync(fd):
        calls.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def link(src, dst, *a, **k):
        calls.append(("link", str(src), str(dst)))
        return real_link(src, dst, *a, **k)

    rec = record(path, needle, n=5, close=False)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "link", link)
    rec.close()
    partial = str(partial_path(path))
    assert calls.index(("fsync", partial)) < calls.index(("link", partial, str(path)))
    assert calls[-1] == ("fsync", str(tmp_path))  # the folder, after the rename
    with h5py.File(path) as f:
        assert f.attrs["finished"]


def test_close_never_replaces_a_file_that_appeared(tmp_path, needle):
    path = tmp_path / "run.h5"
    rec = record(path, needle, n=5, close=False)
    path.write_text("someone else's")
    assert rec.close() == partial_path(path) == rec.final_path
    assert path.read_text() == "someone else's"
    assert replay(partial_path(path)).n_samples == 5


# -- replay output ----------------------------------------------------------------------------------------
def test_replay_onto_the_partial_it_reads_is_refused(tmp_path, needle, capsys):
    """The crash case of the docs: x.h5 missing, x.h5.partial read; ``-o x.h5.partial`` destroyed it."""
    path = tmp_path / "x.h5"
    record(path, needle, n=10, close=False).file.close()
    partial = partial_path(path)
    before = partial.read_bytes()
    for out in (partial, path):
        code, err = replay_cli(path, capsys, "-o", out)
        assert code == 2 and "replay never writes onto a recording" in err
    code, err = replay_cli(partial, capsys, "-o", path)
    assert code == 2
    assert partial.read_bytes() == before and not path.exists()


def test_replay_writes_the_tip_track_by_default(good, tmp_path, capsys):
    out = tmp_path / "track.csv"
    code, err = replay_cli(good, capsys, "-o", out)
    assert code == 0
    assert (f"writing the tip track (sample, time_s, depth_mm, theta0_deg, tip xyz, flags, tip_radius95_mm) of every "
            f"shape to {out}") in err
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == ["sample", "time_s", "depth_mm", "theta0_deg", "tip_x_mm", "tip_y_mm", "tip_z_mm",
                                   "flags", "tip_radius95_mm"]
    table = np.genfromtxt(out, delimiter=",", skip_header=1)
    with h5py.File(good) as f:
        index, tip, flags = f["shapes/index"][:], f["shapes/tip_mm"][:], f["shapes/flags"][:]
        t = f["raw/timestamp_s"][:]
    assert table.shape[0] == index.size
    assert np.array_equal(table[:, 0], index)  # samples numbered from 0, as recorded
    assert table[0, 0] == 0 and index[30] == 35  # the capture (samples 30-34) has no shapes
    assert np.allclose(table[:, 1], t[index], atol=1e-6)
    assert np.allclose(table[:, 4:7], tip, atol=1e-6)
    assert np.array_equal(table[:, 7], flags) and (flags & 1).any()  # lost peaks are flagged
    radii = []
    replay(good, on_shape=lambda s: radii.append(s.result.tip_radius95_mm))
    assert np.allclose(table[:, 8], radii, equal_nan=True, atol=1e-6)
    # every N-th shape
    code, _ = replay_cli(good, capsys, "-o", out, "--every", 10)
    assert code == 0
    assert np.array_equal(np.genfromtxt(out, delimiter=",", skip_header=1)[:, 0], index[::10])


def test_replay_full_shapes_only_on_request(good, tmp_path, capsys):
    out = tmp_path / "shapes.csv"
    code, err = replay_cli(good, capsys, "-o", out, "--shapes", "--every", 20)
    assert code == 0 and "full shapes" in err and "of one shape in 20 to" in err
    table = np.genfromtxt(out, delimiter=",", skip_header=1)
    assert out.read_text().splitlines()[0] == "sample,s_mm,x_mm,y_mm,z_mm"
    with h5py.File(good) as f:
        index, tip = f["shapes/index"][:], f["shapes/tip_mm"][:]
    assert np.array_equal(np.unique(table[:, 0]), index[::20])
    last = table[table[:, 0] == index[20]][-1]
    assert np.allclose(last[2:], tip[20], atol=1e-5)  # a shape ends at its tip
    code, err = replay_cli(good, capsys, "--shapes")
    assert code == 2 and "--shapes: give -o" in err


def test_replay_shows_progress_on_a_terminal(good, tmp_path, monkeypatch, capsys):
    from needleshape.cli import replay as cli_replay

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    monkeypatch.setattr(cli_replay._Progress, "update", _every_update(cli_replay._Progress.update))
    assert cli_main(["replay", str(good), "-o", str(tmp_path / "t.csv")]) == 0
    text = term.getvalue()
    assert "\rreplay: [" in text and f"of {N_SAMPLES:,} samples" in text
    plain = io.StringIO()  # not a terminal: no bar
    monkeypatch.setattr(sys, "stderr", plain)
    assert cli_main(["replay", str(good), "-o", str(tmp_path / "t.csv")]) == 0
    assert "\r" not in plain.getvalue()


def _every_update(update):
    def always(self, done):
        self._last = -1.0  # no rate limit in the test
        update(self, done)
    return always


def test_interrupted_replay_leaves_no_output_and_the_next_run_cleans_leftovers(copy, tmp_path, capsys):
    path = copy()
    _mutate(path, lambda f: f["raw/peak_offset"].__setitem__(N_SAMPLES - 2, 7))  # found after rows were written
    out = tmp_path / "track.csv"
    out.write_text("previous")
    code, err = replay_cli(path, capsys, "-o", out)
    assert code == 2 and "raw/peak_offset" in err
    assert out.read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
    # what a SIGKILL leaves: a hidden .<name>.<pid>.tmp of a process that is gone
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".track.csv.{dead.pid}.tmp"
    stale.write_text("half")
    alive = tmp_path / f".track.csv.{os.getppid()}.tmp"  # another run still writing: kept
    alive.write_text("busy")
    code, _ = replay_cli(copy("ok.h5"), capsys, "-o", out)
    assert code == 0 and not stale.exists() and alive.exists()
    assert out.read_text().startswith("sample,")


def test_replay_takes_the_method_of_the_session_unless_told(tmp_path, needle, capsys):
    from needleshape.methods import DEFAULT_METHOD

    path = tmp_path / "interp.h5"
    src = ScenarioSource(needle, Scenario.steady(90.0))
    pipe = ShapePipeline(needle, reference_nm=src.reference_nm, method="interpolation")
    rec = Recorder(path, needle, pipe.config(), n_eta=pipe.n_eta)
    for i in range(20):
        frame = PeakFrame.from_channels(list(src.clean_wavelengths(0.0) + 1e-4 * i), 1000.0 + i * 1e-3)
        rec.add_sample(frame, DepthReading(90.0), 0.0, False)
        rec.add_shape(pipe.process(frame, DepthReading(90.0)))
    rec.close()
    assert replay(path).max_tip_difference_mm == 0.0  # the session's own method
    other = replay(path, method=DEFAULT_METHOD)
    assert DEFAULT_METHOD != "interpolation" and other.n_compared == 20 and other.max_tip_difference_mm > 0.01
    assert cli_main(["replay", str(path)]) == 0
    assert "20 compared); largest tip difference 0 mm" in capsys.readouterr().out
    assert cli_main(["replay", str(path), "--method", DEFAULT_METHOD]) == 0
    assert "largest tip difference 0 mm" not in capsys.readouterr().out
    with pytest.raises(NeedleShapeError, match="unknown method"):
        replay(path, method="magic")


# -- memory --------------------------------------------------------------------------------------------------
def test_replay_keeps_no_shapes(good):
    """Before: the result held every shape (~32 kB each: 2.7 GB for 58k samples). Now each shape is
    handed over and forgotten."""
    refs = []
    result = replay(good, on_shape=lambda s: refs.append(weakref.ref(s)))
    gc.collect()
    assert len(refs) == result.n_shapes > 50
    assert sum(r() is not None for r in refs) <= 1
    assert not any(isinstance(v, (list, tuple)) and len(v) > 10 for v in vars(result).values())


def test_reader_reads_in_bounded_blocks(good, monkeypatch):
    from needleshape.live import recording

    monkeypatch.setattr(recording, "ROWS_PER_BLOCK", 16)
    monkeypatch.setattr(recording, "PEAKS_PER_BLOCK", 40)
    sizes = []
    real = recording.RecordingReader._read

    def spy(self, ds, name, a, b):
        sizes.append((name, b - a))
        return real(self, ds, name, a, b)

    monkeypatch.setattr(recording.RecordingReader, "_read", spy)
    result = replay(good)
    assert result.max_tip_difference_mm == 0.0 and result.n_samples == N_SAMPLES
    assert max(n for name, n in sizes if name != "raw/peaks_nm") <= 16
    assert max(n for name, n in sizes if name == "raw/peaks_nm") <= 40
