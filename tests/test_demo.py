"""The demo end to end on a reduced trial count, and the simulate / evaluate commands."""

import csv
import io
import sys

import numpy as np
import pytest

from needleshape import demo
from needleshape.cli import main
from needleshape.demo import Scenario

DEEP = (Scenario("soft", 120.0), Scenario("hard", 120.0))
RUN = (Scenario("soft", 90.0), *DEEP)


@pytest.fixture(scope="module")
def deep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    progress, stdout = io.StringIO(), io.StringIO()
    res = demo.run_demo(out, n_trials=3, seed=0, figures=False, progress=progress, scenarios=RUN, stdout=stdout)
    return res, progress.getvalue(), stdout.getvalue()


def test_model_beats_interpolation_on_deep_insertions(deep_run):
    # at 120 mm the interpolation extrapolates the curvature over the 50 mm before the first AA
    res, _, _ = deep_run

    def rmse(sc, c, m):
        return np.mean([r.errors_true_theta0.rmse_mm for r in res.select(sc, c, m)])

    def tip(sc, c, m):
        return np.mean([r.errors_true_theta0.tip_error_mm for r in res.select(sc, c, m)])

    for sc in DEEP:
        model = np.mean([rmse(sc, c, "model") for c in demo.CALIBRATIONS])
        interp = np.mean([rmse(sc, c, "interpolation") for c in demo.CALIBRATIONS])
        assert model < 0.7 * interp, sc
        assert np.mean([tip(sc, c, "model") for c in demo.CALIBRATIONS]) < \
            np.mean([tip(sc, c, "interpolation") for c in demo.CALIBRATIONS]), sc
        for c in demo.CALIBRATIONS:
            # a circular arc is worse than both
            assert rmse(sc, c, "constant curvature") > max(rmse(sc, c, "model"), rmse(sc, c, "interpolation"))
            if sc.tissue == "hard":  # soft with this jig draw: 0.45 vs 0.39 mm in the 10-trial demo
                assert rmse(sc, c, "model") < rmse(sc, c, "interpolation"), (sc, c)


def test_demo_outputs(deep_run):
    res, progress, stdout = deep_run
    out = res.out_dir
    assert len(res.results) == 3 * 3 * len(demo.CALIBRATIONS) * 3  # single layers: 3 methods
    assert "9/9 trials" in progress
    assert str(out) in stdout and "figures skipped" in stdout
    for name in ("kappa_c_vs_L", "errors_fbg_only", "verdict"):
        assert (out / "tables" / f"{name}.md").is_file()
    assert (out / "README.md").read_text().count("|") > 20
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == len(res.results)
    # the fitted theta0 lands near the simulation's (a degree or so)
    model_rows = [r for r in rows if r["method"] == "model"]
    diff = [abs(float(r["theta0_fit_deg"]) - float(r["theta0_true_deg"])) for r in model_rows]
    assert np.median(diff) < 1.0
    # every trial went through an interpolator log that the readers parse
    logs = sorted(out.glob("data/*/trial_*/fbg.txt"))
    assert len(logs) == 9 and logs[0].read_text().count("\n") == 200
    kc = list(csv.DictReader((out / "tables" / "kappa_c_vs_L.csv").open()))
    assert [(r["tissue"], r["depth_mm"]) for r in kc] == [("soft", "90"), ("soft", "120")]
    # numbers are computed: the kappa_c table holds the mean of the fitted values
    soft = [r.shape.kappa_c[0] for r in res.select(DEEP[0], "jig", "model")]
    assert float(kc[1]["kappa_c_mean"]) == pytest.approx(np.mean(soft), rel=1e-5)
    assert res.kc_exponent["soft"] == pytest.approx(
        np.log(float(kc[1]["kappa_c_mean"]) / float(kc[0]["kappa_c_mean"])) / np.log(120 / 90), rel=1e-4)


def test_demo_figures(tmp_path):
    pytest.importorskip("matplotlib")
    scen = (Scenario("soft", 90.0), Scenario("soft", 60.0))
    res = demo.run_demo(tmp_path, n_trials=2, figures=True, progress=None, scenarios=scen, stdout=None)
    pngs = sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    assert pngs == ["fig10_kappa_c_vs_L.png", "fig7_curvature_soft.png", "fig9_shapes_soft.png"]
    assert all((tmp_path / "figures" / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)
    assert "table2_kappa_c" in res.tables and "table5_theta0" in res.tables


def test_demo_without_matplotlib(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    out = io.StringIO()
    res = demo.run_demo(tmp_path, n_trials=2, progress=None, scenarios=(Scenario("soft", 90.0),), stdout=out)
    assert "pip install needleshape[plot]" in out.getvalue()
    assert not list((tmp_path / "figures").glob("*.png")) and (tmp_path / "tables" / "table2_kappa_c.md").is_file()
    assert any("matplotlib" in n for n in res.notes)


def test_cli_simulate_then_evaluate(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["simulate", "--tissue", "hard", "--depth", "80", "--trials", "2", "-o", str(sim),
                 "--samples", "20"]) == 0
    assert (sim / "needle.json").is_file() and (sim / "trial_02" / "fbg.txt").is_file()
    capsys.readouterr()
    shapes = [str(sim / f"trial_0{i}" / "shape_true.csv") for i in (1, 2)]
    truths = [str(sim / f"trial_0{i}" / "truth_xyz.csv") for i in (1, 2)]
    rep = tmp_path / "rep"
    assert main(["evaluate", "truth=", *shapes, "--truth", *truths, "-o", str(rep)]) == 0
    text = capsys.readouterr().out
    assert "| truth | 2 | 0.0000 ± 0.0000" in text
    assert (rep / "summary.csv").is_file() and (rep / "errors.csv").read_text().count("\n") == 3
    # mismatched truth count and bad input: one line, exit 2
    assert main(["evaluate", *shapes, str(sim / "trial_01" / "truth_xyz.csv"), "--truth", *truths]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "truth" in err
    assert main(["simulate", "--tissue", str(tmp_path / "none.json"), "-o", str(sim)]) == 2
    assert main(["simulate", "--trials", "0", "-o", str(sim)]) == 2
    assert main(["demo", "--trials", "1", "-o", str(tmp_path / "d")]) == 2
    assert "error" in capsys.readouterr().err


def test_layered_tissue_uses_the_single_layer_kappa_c(tmp_path):
    pytest.importorskip("needleshape.tissue")
    scen = (Scenario("soft", 90.0), Scenario("hard", 90.0), Scenario("soft-hard", 90.0))
    res = demo.run_demo(tmp_path, n_trials=2, figures=False, progress=None, scenarios=scen, stdout=None)
    layered = Scenario("soft-hard", 90.0)
    assert {r.method for r in res.select(layered)} == {"model", "model, one layer", "interpolation",
                                                      "constant curvature"}
    for c in demo.CALIBRATIONS:
        soft = np.mean([r.shape.kappa_c[0] for r in res.select(scen[0], c, "model")])
        hard = np.mean([r.shape.kappa_c[0] for r in res.select(scen[1], c, "model")])
        for r in res.select(layered, c, "model"):
            # the paper's procedure: kappa_c fixed at the Table II means, omega_init fitted
            assert np.allclose(r.shape.kappa_c, [soft, hard])
    assert any("eq. (3)" in n and "p = 1.00" in n for n in res.notes)  # no depth runs: the paper's law
    assert "model, one layer (jig)" in res.tables["errors_soft-hard-90mm"]
