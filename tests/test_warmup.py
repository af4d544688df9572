"""The first run's compile notice and `needleshape warm-up` (issue 12 item 1).

A real cold compile takes tens of seconds, so it is measured in benchmarks/bench_first_run.py,
not here. These tests check the mechanism: the notice comes once, exactly when numba compiles a
needleshape kernel, and after a warm-up `sense` compiles nothing.
"""

from __future__ import annotations

import contextlib
import io

import numba
import pytest
from numba.core import event

from needleshape import warmup
from needleshape.cli import main
from needleshape.needle import example_needle_path


def _kernel(module: str):
    """A fresh (uncompiled, uncached) jitted function that claims to live in ``module``."""
    ns: dict = {}
    exec("def kernel(x):\n    return x + 1\n", ns)  # noqa: S102 - a new function object per call
    ns["kernel"].__module__ = module
    return numba.njit(cache=False)(ns["kernel"])


@pytest.fixture
def announcer(monkeypatch):
    """A fresh announcer for the test, unregistered afterwards."""
    monkeypatch.setattr(warmup, "_announcer", None)
    yield
    if warmup._announcer is not None:
        event.unregister("numba:compile", warmup._announcer)


def test_the_notice_comes_once_when_a_needleshape_kernel_compiles(announcer, capsys):
    warmup.announce_compilation("needleshape sense")
    _kernel("somebody.else")(1)
    assert capsys.readouterr().err == ""  # other people's kernels are not ours to announce
    _kernel("needleshape.rod")(1)
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("needleshape sense: compiling the numerical kernels (first run only, about ")
    assert "needleshape warm-up" in err
    _kernel("needleshape.estimate")(2.0)
    warmup.announce_compilation("needleshape demo")  # a second call registers nothing new
    _kernel("needleshape.fbg")(3)
    assert capsys.readouterr().err == ""


def test_no_notice_for_a_compiled_kernel(announcer, capsys):
    k = _kernel("needleshape.rod")
    k(1)  # compiled before anyone listens
    warmup.announce_compilation("needleshape sense")
    k(2)  # in memory: no compile event
    assert capsys.readouterr().err == ""


def _sense_args(tmp_path) -> list[str]:
    data = example_needle_path().parent
    needle, fbg, ref = (str(data / n) for n in ("example_needle.json", "example_insertion.txt", "example_reference.txt"))
    helptext = io.StringIO()
    with contextlib.redirect_stdout(helptext), contextlib.suppress(SystemExit):
        main(["sense", "--help"])
    # the needle as `--needle PATH` or positionally, whichever this version takes
    needle_args = ["--needle", needle, fbg] if "--needle" in helptext.getvalue() else [needle, fbg]
    out = ["-o", str(tmp_path / "shape.csv"), "--params-json", str(tmp_path / "fit.json")]
    return ["sense", *needle_args, "--reference", ref, "--depth", "90", *out]


def test_warm_up_compiles_what_sense_needs(tmp_path, capsys):
    assert main(["warm-up"]) == 0
    out = capsys.readouterr().out
    from needleshape.methods import METHODS

    for step in ("decode", *METHODS, "uncertainty", "rod"):
        assert f"{step}: " in out
    assert "kernels ready in" in out
    compiled = []

    class Count(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            func = ev.data["dispatcher"].py_func
            if func.__module__.startswith("needleshape."):
                compiled.append(func.__qualname__)

        def on_end(self, ev: event.Event) -> None:
            pass

    with event.install_listener("numba:compile", Count()):
        assert main(_sense_args(tmp_path)) == 0
    assert compiled == []  # every kernel sense calls was compiled by the warm-up, for sense's types
    assert (tmp_path / "shape.csv").read_text().startswith("s_mm,x_mm,y_mm,z_mm")
    assert main(["warm-up", "--quiet"]) == 0 and capsys.readouterr().out == ""


def test_kernels_module_names_are_ours():
    # the notice filters on the kernels' module names: they must live in needleshape's modules
    from needleshape import estimate, fbg, rod

    mods = {rod, estimate, fbg}
    kernels = [v for m in mods for v in vars(m).values() if isinstance(v, numba.core.registry.CPUDispatcher)]
    assert kernels and all(k.py_func.__module__.startswith("needleshape.") for k in kernels)
    assert isinstance(warmup.COLD_COMPILE_S, int) and warmup.COLD_COMPILE_S > 0
