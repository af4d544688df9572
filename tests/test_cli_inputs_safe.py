"""Issue 13 section 4 (all but live/replay recordings): no command writes onto its inputs or a special file.

Each case gave a overwritten input before; now the command exits 2 with one line, before any work,
and every input is byte for byte what it was.
"""

import hashlib
import os
import shutil
import stat
from pathlib import Path

import pytest

from needleshape.cli.sense import default_example
from _cli import run


def digest(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()




@pytest.fixture
def example(tmp_path):
    needle, rec, ref = default_example()
    d = tmp_path / "in"
    d.mkdir()
    for p in (needle, rec, ref):
        shutil.copy(p, d)
    return d / Path(needle).name, d / Path(rec).name, d / Path(ref).name


def _sense(example, *extra):
    needle, rec, ref = example
    return ["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", *extra]


def _refused(capsys, argv, protected, match="refusing to overwrite"):
    before = {p: digest(p) for p in protected}
    code, out, err = run(argv, capsys)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and match in err, err
    assert {p: digest(p) for p in protected} == before
    return err


def test_sense_tissue_file_as_output(tmp_path, example, capsys):
    tissue = tmp_path / "t.json"
    shutil.copy(Path(__file__).parents[1] / "src" / "needleshape" / "data" / "tissues" / "soft-jig.json", tissue)
    _refused(capsys, _sense(example, "--tissue", tissue, "-o", tissue), [tissue, *example])


def test_sense_rotations_file_as_params_json(tmp_path, example, capsys):
    rot = tmp_path / "rot.txt"
    rot.write_text("60:180\n")
    _refused(capsys, _sense(example, "--rotations", rot, "--params-json", rot), [rot, *example])


def test_sense_two_outputs_into_one_file(tmp_path, example, capsys):
    x = tmp_path / "x.csv"
    x.write_text("mine\n")
    err = _refused(capsys, _sense(example, "-o", x, "--params-json", x), [x, *example], match="two different outputs")
    assert str(x) in err
    _refused(capsys, _sense(example, "-o", x, "--plot", tmp_path / "." / "x.csv"), [x], match="two different outputs")


@pytest.mark.parametrize("kind", ["fifo", "chardev", "symlink"])
def test_sense_output_onto_a_special_file(tmp_path, example, capsys, kind):
    if kind == "fifo":
        target = tmp_path / "pipe.csv"
        os.mkfifo(target)
    elif kind == "chardev":
        target = Path("/dev/null")
    else:
        target = tmp_path / "link.csv"
        target.symlink_to(example[1])  # a symlink onto the recording itself
    _refused(capsys, _sense(example, "-o", target), list(example), match="special file")
    if kind == "fifo":
        assert stat.S_ISFIFO(os.lstat(target).st_mode)
    elif kind == "chardev":
        assert stat.S_ISCHR(os.stat(target).st_mode)
    else:
        assert target.is_symlink()


def test_sense_output_under_procfs_is_found_before_the_computation(example, capsys):
    code, out, err = run(_sense(example, "-o", "/proc/shape.csv"), capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "/proc" in err


def test_fit_theta0_output_folder_holding_an_input(tmp_path, example, capsys):
    needle, rec, ref = example
    truth = tmp_path / "in" / "truth.csv"
    truth.write_text("z_mm,y_mm\n0,0\n45,-1\n90,-4\n")
    _refused(capsys, ["fit-theta0", rec, "--needle", needle, "--reference", ref, "--depth", "90", "--truth", truth,
                      "-o", tmp_path / "in"], [*example, truth], match="holds the input")


def test_evaluate_output_folder_that_is_not_ours(tmp_path, capsys):
    mine = tmp_path / "results"
    mine.mkdir()
    (mine / "thesis.tex").write_text("months of work\n")
    shape = tmp_path / "s.csv"
    shape.write_text("s_mm,x_mm,y_mm,z_mm\n0,0,0,0\n1,0,0,1\n")
    truth = tmp_path / "t.csv"
    truth.write_text("z_mm,y_mm\n0,0\n1,0\n")
    _refused(capsys, ["evaluate", shape, "--truth", truth, "-o", mine], [mine / "thesis.tex"],
             match="not written by needleshape")


# ------------------------------------------------------------------------------------------- calibrate
@pytest.fixture
def jig(tmp_path, jig_dir):
    d = tmp_path / "jig"
    shutil.copytree(jig_dir, d)
    return d


def _recordings(folder: Path) -> list[Path]:
    from needleshape import calibration as cal

    return [row.path for row in cal.read_manifest(folder / "manifest.csv").rows]


@pytest.mark.parametrize("option", ["-o", "--csv", "--report"])
def test_calibrate_jig_outputs_onto_a_listed_recording(jig, capsys, option):
    recordings = _recordings(jig)
    victim = recordings[3]
    argv = ["calibrate", "jig", jig / "manifest.csv", "--needle", jig / "needle_params_3CH-4AA-0002.json"]
    argv += ["-o", victim] if option == "-o" else ["-o", jig / "new.json", option, victim]
    _refused(capsys, argv, [victim, jig / "manifest.csv"])
    assert not (jig / "new.json").exists()


def test_calibrate_validate_csv_onto_a_listed_recording(jig, capsys):
    victim = _recordings(jig)[-1]
    _refused(capsys, ["calibrate", "validate", jig / "manifest.csv", "--needle", jig / "needle_params_3CH-4AA-0002.json",
                      "--csv", victim], [victim])


def test_calibrate_plot_folder_is_created_one_level(jig, tmp_path, capsys):
    plots = tmp_path / "plots"  # as the doc says: --plot DIR
    pytest.importorskip("matplotlib")
    code, _, err = run(["calibrate", "validate", jig / "manifest.csv", "--needle",
                        jig / "needle_params_3CH-4AA-0002.json", "--plot", plots], capsys)
    assert code == 0, err
    assert [p.suffix for p in plots.iterdir()] == [".png"]


# ------------------------------------------------------------------------------------------- procfs
def _procfs_cases(example, jig_dir, tmp_path):
    needle, rec, ref = example
    shape = tmp_path / "s.csv"
    shape.write_text("s_mm,x_mm,y_mm,z_mm\n0,0,0,0\n1,0,0,1\n")
    truth = tmp_path / "t.csv"
    truth.write_text("z_mm,y_mm\n0,0\n1,0\n")
    jig_needle = jig_dir / "needle_params_3CH-4AA-0002.json"
    return {
        "sense": ["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", "-o", "/proc/s.csv"],
        "sense --plot": ["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", "--plot", "/proc/s.png"],
        "fit-theta0": ["fit-theta0", rec, "--needle", needle, "--reference", ref, "--depth", "90", "--truth", truth,
                       "-o", "/proc/fit"],
        "evaluate": ["evaluate", shape, "--truth", truth, "-o", "/proc/rep"],
        "simulate": ["simulate", "--trials", "1", "--samples", "2", "-o", "/proc/sim"],
        "demo": ["demo", "--trials", "2", "-o", "/proc/demo"],
        "calibrate jig": ["calibrate", "jig", jig_dir / "manifest.csv", "--needle", jig_needle, "-o", "/proc/n.json"],
        "calibrate validate --plot": ["calibrate", "validate", jig_dir / "manifest.csv", "--needle", jig_needle,
                                      "--plot", "/proc/plots"],
        "simulate-interrogator": ["simulate-interrogator", "--write-reference", "/proc/ref.txt", "--duration", "0.1"],
    }


@pytest.mark.parametrize("case", ["sense", "sense --plot", "fit-theta0", "evaluate", "simulate", "demo",
                                  "calibrate jig", "calibrate validate --plot", "simulate-interrogator"])
def test_an_unwritable_folder_is_found_before_the_computation(tmp_path, example, jig_dir, capsys, case):
    import time

    argv = _procfs_cases(example, jig_dir, tmp_path)[case]
    t0 = time.perf_counter()
    code, out, err = run(argv, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "/proc" in err, err
    assert err.startswith(f"needleshape {case.split(' --')[0]}: error:")
    assert time.perf_counter() - t0 < 10  # refused up front (the demo alone computes for longer)
