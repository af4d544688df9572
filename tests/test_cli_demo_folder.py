"""demo's folder is the previous run or the new one, never a mix (issue 12 item 2)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from needleshape import _io
from needleshape.demo import Scenario, run_demo


def _old_run(folder: Path) -> dict:
    (folder / "tables").mkdir(parents=True)
    (folder / _io.MARKER).write_text("written by needleshape demo\n")
    (folder / "README.md").write_text("# the previous run\n")
    (folder / "tables" / "stale_table.md").write_text("| old |\n")
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _env():
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start_demo(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "needleshape", "demo", "--trials", "2", "--no-figures", "--quiet",
                             "-o", str(out)], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)


def _default_sigint():
    # a test run started in the background (`cmd &` without job control) hands its children SIGINT
    # ignored, and Python then never raises KeyboardInterrupt: give the demo a terminal's Ctrl-C
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_staging(parent: Path, name: str, proc: subprocess.Popen, timeout: float = 120.0) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for p in parent.iterdir():
            if p.name.startswith(f".{name}.") and p.name.endswith(".tmp") and (p / "data").is_dir() and any(
                    (p / "data").rglob("fbg.txt")):
                return p
        if proc.poll() is not None:
            pytest.fail(f"demo ended before it was interrupted: {proc.stderr.read()}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail("demo did not start writing in time")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_demo_leaves_the_previous_run(tmp_path, sig):
    out = tmp_path / "needleshape-demo"
    before = _old_run(out)
    proc = _start_demo(out)
    staging = _wait_for_staging(tmp_path, out.name, proc)
    proc.send_signal(sig)
    code = proc.wait(timeout=60)
    assert _snapshot(out) == before  # the previous run, untouched
    if sig == signal.SIGINT:
        assert code == 130, proc.stderr.read()
        assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # no half-built folder beside it
    else:
        assert staging.exists()  # SIGKILL cannot clean up; the next run does
        run_demo(out, n_trials=2, figures=False, progress=None, stdout=None, scenarios=(Scenario("soft", 90.0),))
        assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


def test_rerun_leaves_no_stale_file(tmp_path):
    out = tmp_path / "demo"
    _old_run(out)
    res = run_demo(out, n_trials=2, figures=False, progress=None, stdout=None, scenarios=(Scenario("soft", 90.0),))
    files = set(_snapshot(out))
    assert Path("tables/stale_table.md") not in files and Path("README.md") in files
    assert (out / "README.md").read_text().startswith("# needleshape demo")
    assert res.out_dir == out and all(p.is_file() and out in p.parents for p in res.files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]


def test_demo_refuses_a_folder_it_did_not_write(tmp_path):
    from needleshape.errors import OutputError

    mine = tmp_path / "data"
    mine.mkdir()
    (mine / "experiment.csv").write_text("1,2\n")
    with pytest.raises(OutputError, match="not written by needleshape"):
        run_demo(mine, n_trials=2, figures=False, progress=None, stdout=None, scenarios=(Scenario("soft", 90.0),))
    assert (mine / "experiment.csv").read_text() == "1,2\n"
