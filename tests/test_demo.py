"""The demo end to end on a reduced trial count, and the simulate / evaluate commands."""

import csv
import io
import sys

import numpy as np
import pytest

from needleshape import demo
from needleshape.cli import main
from needleshape.demo import Scenario
from needleshape.errors import NeedleShapeError
from needleshape.rod import rot_x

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
    extra = 1 if demo._default_method() is not None else 0  # the library's default joins the tables
    assert len(res.results) == 3 * 3 * len(demo.CALIBRATIONS) * (3 + extra)  # single layers: 3 methods (+ default)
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
    for argv in (["simulate", "--trials", "0", "-o", str(sim)], ["demo", "--trials", "1", "-o", str(tmp_path / "d")]):
        with pytest.raises(SystemExit) as exc:  # a usage error: argparse exits
            main(argv)
        assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_layered_tissue_uses_the_single_layer_kappa_c(tmp_path):
    pytest.importorskip("needleshape.tissue")
    scen = (Scenario("soft", 90.0), Scenario("hard", 90.0), Scenario("soft-hard", 90.0))
    res = demo.run_demo(tmp_path, n_trials=2, figures=False, progress=None, scenarios=scen, stdout=None)
    layered = Scenario("soft-hard", 90.0)
    default = {f"default ({demo._default_method()})"} if demo._default_method() else set()
    assert {r.method for r in res.select(layered)} == {"model", "model, one layer", "interpolation",
                                                      "constant curvature"} | default
    for c in demo.CALIBRATIONS:
        soft = np.mean([r.shape.kappa_c[0] for r in res.select(scen[0], c, "model")])
        hard = np.mean([r.shape.kappa_c[0] for r in res.select(scen[1], c, "model")])
        for r in res.select(layered, c, "model"):
            # the paper's procedure: kappa_c fixed at the Table II means, omega_init fitted
            assert np.allclose(r.shape.kappa_c, [soft, hard])
    assert any("eq. (3)" in n and "p = 1.00" in n for n in res.notes)  # no depth runs: the paper's law
    assert "model, one layer (jig)" in res.tables["errors_soft-hard-90mm"]


def test_leave_one_out_theta0_is_the_mean_of_the_others():
    assert np.allclose(demo.leave_one_out_theta0([1.0, 2.0, 6.0]), [4.0, 3.5, 1.5])
    with pytest.raises(NeedleShapeError):
        demo.leave_one_out_theta0([1.0])
    with pytest.raises(NeedleShapeError):
        demo.leave_one_out_theta0([1.0, float("nan")])


def test_leave_one_out_theta0_uses_no_trial_own_truth():
    # fit theta0 on three simulated trials; then perturb trial 0's image truth (turn it by 1.5 deg):
    # its own fit moves, its leave-one-out theta0 does not, the others' do
    from needleshape import simulate as sm
    from needleshape.estimate import estimate_shape

    needle = sm.miscalibrate(demo.example_needle(), np.random.default_rng(1), "jig")
    physical = demo.example_needle()
    trials = sm.simulate_trials(physical, sm.tissue_preset("soft"), 90.0, 3, np.random.default_rng(2), n_samples=5)
    ref = sm.default_reference_wavelengths(physical)
    shapes = [estimate_shape(needle, sm.fbg.curvatures(needle, t.wavelengths_nm.mean(axis=0), ref), 90.0)
              for t in trials]

    def fits(truths):
        return np.array([demo.fit_theta0(sh.positions_mm, tr) for sh, tr in zip(shapes, truths)])

    truths = [t.truth_yz for t in trials]
    before = fits(truths)
    turned = truths[0].copy()
    zy = np.column_stack([np.zeros(len(turned)), turned[:, 1], turned[:, 0]]) @ rot_x(np.radians(1.5)).T
    truths[0] = np.column_stack([zy[:, 2], zy[:, 1]])
    after = fits(truths)
    assert abs(after[0] - before[0]) > 1.0  # the trial's own fit follows its truth
    loo_b, loo_a = demo.leave_one_out_theta0(before), demo.leave_one_out_theta0(after)
    assert loo_a[0] == loo_b[0]  # ... its theta0 in the primary tables does not
    assert np.all(np.abs(loo_a[1:] - loo_b[1:]) > 0.3)


def test_leave_one_out_theta0_sd_by_hand():
    # the others' sample sd, times sqrt(1 + 1/m) (a new trial about the mean of m), times t_{0.975, m-1} / z_{0.975}
    sd = demo.leave_one_out_theta0_sd([0.0, 1.0, 2.0, 3.0])
    widen = np.sqrt(1 + 1 / 3) * 4.302652729911275 / 1.959963984540054  # m = 3: t with 2 dof
    np.testing.assert_allclose(sd, [1.0 * widen, np.std([0, 2, 3], ddof=1) * widen, np.std([0, 1, 3], ddof=1) * widen,
                                    1.0 * widen], rtol=1e-9)
    assert np.isnan(demo.leave_one_out_theta0_sd([1.0, 2.0])).all()  # one other trial: no spread to go by
    with pytest.raises(NeedleShapeError):
        demo.leave_one_out_theta0_sd([1.0, float("nan"), 2.0])


def test_the_default_error_bar_counts_the_other_trials_theta0_spread(deep_run):
    # the primary shapes' 95 % sphere counts how far theta0 from the other trials may be off (their spread), and
    # the error-bar table says how often it held against the exact 3D tip
    from needleshape.bayesian import bayesian_shape
    from needleshape.needle import Needle

    res, _, _ = deep_run
    rows = [r for r in res.results if r.method == "default (bayesian)"]
    assert rows
    for r in rows:
        needle = Needle.from_file(res.out_dir / "data" / f"needle_{r.calibration}.json")
        group = res.select(r.scenario, r.calibration, r.method)
        own = next(i for i, x in enumerate(group) if x is r)
        assert r.theta0_loo_sd_deg == pytest.approx(demo.leave_one_out_theta0_sd([x.theta0_deg for x in group])[own],
                                                    rel=1e-12)
        known = bayesian_shape(needle, r.measured, r.scenario.depth_mm, theta0_deg=r.theta0_loo_deg)
        told = bayesian_shape(needle, r.measured, r.scenario.depth_mm, theta0_deg=r.theta0_loo_deg,
                              theta0_sd_deg=r.theta0_loo_sd_deg)
        assert r.shape_loo.tip_radius95_mm == pytest.approx(told.tip_radius95_mm, rel=1e-9)
        assert told.tip_radius95_mm > known.tip_radius95_mm
        assert r.radius_loo_theta0_known_mm == pytest.approx(known.tip_radius95_mm, rel=1e-9)
        np.testing.assert_allclose(r.shape_loo.positions_mm, known.positions_mm, atol=1e-9)
    tab = res.tables["error_bar"]
    assert "| **all** |" in tab and "theta0 from other trials" in tab
    table_rows = list(csv.DictReader((res.out_dir / "tables" / "error_bar.csv").open()))
    assert len(table_rows) == len(RUN) * len(demo.CALIBRATIONS)
    assert all(0.0 <= float(t["coverage_loo_without_sd"]) <= float(t["coverage_loo"]) <= 1.0 for t in table_rows)
    rows_csv = list(csv.DictReader((res.out_dir / "results.csv").open()))
    assert {"theta0_loo_sd_deg", "tip_radius95_loo_mm"} <= set(rows_csv[0])


def test_demo_primary_tables_take_theta0_from_the_other_trials(deep_run):
    res, _, _ = deep_run
    for sc in RUN:
        for c in demo.CALIBRATIONS:
            for m in ("model", "interpolation"):
                rs = sorted(res.select(sc, c, m), key=lambda r: r.trial.index)
                fitted = np.array([r.theta0_deg for r in rs])
                for i, r in enumerate(rs):
                    assert r.theta0_loo_deg == pytest.approx(np.delete(fitted, i).mean(), abs=1e-12)
                    # one layer: the primary shape is the paper-protocol shape turned by the difference
                    turn = rot_x(np.radians(r.theta0_loo_deg - r.theta0_deg))
                    assert np.allclose(r.shape_loo.positions_mm, r.shape.positions_mm @ turn.T, atol=1e-9)
                    assert r.errors_loo.rmse_mm >= r.errors.rmse_mm - 1e-9  # the own-image fit is the best rotation
    tab = res.tables["errors_soft-90mm"]
    assert "leave-one-trial-out" in tab
    assert "peeks at" in res.tables["errors_paper_protocol"]
    rows = list(csv.DictReader((res.out_dir / "results.csv").open()))
    assert {"theta0_loo_deg", "tip_error_loo_mm", "tip_error_fit_mm"} <= set(rows[0])


def test_the_library_default_method_joins_the_tables(tmp_path, monkeypatch):
    from needleshape import baselines, methods

    monkeypatch.setitem(methods.METHODS, "test-default", baselines.interpolation_shape)
    monkeypatch.setattr(methods, "DEFAULT_METHOD", "test-default")
    res = demo.run_demo(tmp_path, n_trials=2, figures=False, progress=None, scenarios=(Scenario("soft", 60.0),),
                        stdout=None)
    rows = res.select(method="default (test-default)")
    assert len(rows) == 2 * len(demo.CALIBRATIONS)
    # it is the interpolation under another name: the same shapes and errors
    for r in rows:
        twin = next(x for x in res.select(r.scenario, r.calibration, "interpolation") if x.trial is r.trial)
        assert np.allclose(r.shape_loo.positions_mm, twin.shape_loo.positions_mm)
    assert "default (test-default) (jig)" in res.tables["errors_depths"].split("\n")[4]  # listed first
