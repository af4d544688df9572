"""The error bar's model-form scale (needleshape.errorbar, bayesian.tip_covariance, `calibrate error-bar`)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from needleshape import accuracy as acc
from needleshape import bayesian as bz
from needleshape import errorbar as eb
from needleshape.cli import main
from needleshape.errors import EstimationError
from needleshape.evaluate import Truth
from needleshape.needle import example_needle
from needleshape.tissue import parse_rotations


def _parts(readings, model):
    """TipCovariance of isotropic parts (mm^2)."""
    return bz.TipCovariance(np.zeros(3), np.diag(np.full(3, float(readings))), np.diag(np.full(3, float(model))))


def _reading(depth=90.0):
    n = example_needle()
    s = n.aa_s_mm(depth)
    return n, np.column_stack([1.2e-3 * (1 - s / depth) ** 2 + 3e-4, 1e-4 * np.ones(n.n_aa)])


def test_tip_covariance_splits_the_bar_that_bayesian_shape_reports():
    n, k = _reading()
    rot = parse_rotations("45:180")
    for kw in ({}, {"rotations": rot, "theta0_deg": 2.0}, {"theta0_sd_deg": 0.5, "entry_stiffness_nmm_per_rad": 3000.0}):
        tc = bz.tip_covariance(n, k, 90.0, **kw)
        for scale in (1.0, 0.3, 2.5):
            shape = bz.bayesian_shape(n, k, 90.0, error_bar_scale=scale, **kw)
            assert tc.radius95(scale) == pytest.approx(shape.tip_radius95_mm, rel=1e-9)
            np.testing.assert_allclose(shape.tip_mm, tc.tip_mm, atol=1e-12)  # the scale leaves the shape alone
        for c in (tc.readings_mm2, tc.model_form_mm2):
            np.testing.assert_allclose(c, c.T, atol=1e-15)
            assert np.linalg.eigvalsh(c).min() > -1e-12 * np.abs(c).max()
        assert tc.radius95(2.0) > tc.radius95(1.0) > tc.radius95(0.5)


def test_the_bar_is_rotation_equivariant_in_the_insertion_frame():
    # a half turn at 45 mm: the readings' and model-form parts are the kernel's turned into the insertion frame, so
    # the model-form part's largest axis lies across the tip's tangent there as the shape's own frame does
    n, k = _reading()
    res = bz.bayesian_shape(n, k, 90.0, rotations=parse_rotations("45:180"))
    tc = bz.tip_covariance(n, k, 90.0, rotations=parse_rotations("45:180"))
    tangent = res.frames[-1][:, 2]
    w, v = np.linalg.eigh(tc.model_form_mm2)
    assert abs(v[:, -1] @ tangent) < 0.2  # the tip moves sideways, not along the shaft


def test_estimator_and_function_agree_on_the_scale():
    n, k = _reading()
    est = bz.BayesianEstimator(n, error_bar_scale=1.7)
    a = est.update(k, 90.0)
    b = bz.bayesian_shape(n, k, 90.0, error_bar_scale=1.7)
    assert a.tip_radius95_mm == pytest.approx(b.tip_radius95_mm, rel=1e-12)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), 101.0, True, "2", None])
def test_bad_scales_are_refused(bad):
    n, k = _reading()
    with pytest.raises(EstimationError, match="error_bar_scale"):
        bz.bayesian_shape(n, k, 90.0, error_bar_scale=bad)
    with pytest.raises(EstimationError, match="error_bar_scale"):
        bz.BayesianEstimator(n, error_bar_scale=bad)
    with pytest.raises(TypeError, match="error_bar_scale"):  # its parts are at scale 1
        bz.tip_covariance(n, k, 90.0, error_bar_scale=1.0)


def test_the_fit_is_the_posterior_mode():
    # R = 0, M = I on three components: -log posterior(u = log c) = sum (3u + e^2 e^-2u / 2) + u^2 / (2 PRIOR_SD^2),
    # stationary where 3n - S / c^2 + log(c) / PRIOR_SD^2 = 0 (S = sum |e|^2): an exact condition
    rng = np.random.default_rng(3)
    for c_true, n in ((2.0, 12), (0.4, 40), (1.0, 5)):
        e = rng.normal(0.0, c_true, (n, 3))
        fit = eb.fit_error_bar_scale(e, [_parts(0.0, 1.0)] * n)
        s, c = float(np.sum(e**2)), fit.scale
        assert abs(3 * n - s / c**2 + math.log(c) / eb.PRIOR_SD**2) < 1e-4 * 3 * n
    # many trials: the data win over the prior, whatever the readings' part
    e = rng.normal(0.0, 1.0, (2000, 3)) * math.sqrt(0.5 + 3.0**2 * 2.0)
    fit = eb.fit_error_bar_scale(e, [_parts(0.5, 2.0)] * 2000)
    assert fit.scale == pytest.approx(3.0, rel=0.05)
    assert fit.coverage_after == pytest.approx(0.95, abs=0.02) and fit.coverage_before < 0.6


def test_the_prior_keeps_a_few_lucky_trials_from_shrinking_the_bar():
    # three trials well within the readings' own error: without a prior the model-form part would vanish
    e = np.full((3, 3), 0.01)
    fit = eb.fit_error_bar_scale(e, [_parts(0.04, 1.0)] * 3)
    assert 0.05 < fit.scale < 1.0 and not fit.at_bound
    assert fit.coverage_before == fit.coverage_after == fit.coverage_loo == 1.0


def test_unobserved_components_are_left_out():
    # a camera's (z, y) image: x is NaN and not observed; the error's other two components decide
    rng = np.random.default_rng(5)
    e = rng.normal(0.0, 2.0, (300, 3))
    obs = np.tile([False, True, True], (300, 1))
    e2 = np.where(obs, e, np.nan)
    fit = eb.fit_error_bar_scale(e2, [_parts(0.0, 1.0)] * 300, observed=obs)
    s = float(np.sum(e[:, 1:] ** 2))
    c = fit.scale  # stationary: 2n - S / c^2 + log(c) / PRIOR_SD^2 = 0
    assert abs(2 * 300 - s / c**2 + math.log(c) / eb.PRIOR_SD**2) < 1e-3 * 600
    np.testing.assert_allclose(fit.error_mm, np.linalg.norm(e[:, 1:], axis=1))


def test_the_truths_own_error_is_not_taken_for_the_models():
    # errors that are only the image's noise (sd 0.1 mm) on a bar whose model-form part is tiny: told the noise,
    # the fit keeps the scale near the prior's 1; not told, it widens the bar to explain the noise
    rng = np.random.default_rng(11)
    e = rng.normal(0.0, 0.1, (40, 3))
    covs = [_parts(1e-4, 1e-4)] * 40
    told = eb.fit_error_bar_scale(e, covs, truth_sd_mm=0.1)
    blind = eb.fit_error_bar_scale(e, covs)
    assert 0.3 < told.scale < 3.0 and blind.scale > 5.0
    for bad in (-0.1, float("nan"), True, "0.1"):
        with pytest.raises(EstimationError, match="truth_sd_mm"):
            eb.fit_error_bar_scale(e, covs, truth_sd_mm=bad)


def test_errors_far_beyond_any_model_are_flagged():
    fit = eb.fit_error_bar_scale(np.full((4, 3), 1e3), [_parts(1e-4, 1e-4)] * 4)
    assert fit.at_bound and fit.scale == pytest.approx(bz.ERROR_BAR_SCALE_MAX, rel=1e-3)
    assert "bound" in fit.summary()


def test_tip_errors_take_the_truths_last_point():
    tips = np.array([[0.5, 1.0, 90.0], [0.0, -2.0, 60.0]])
    truths = [Truth(np.array([[0.0, 0.0], [45.0, 0.3], [89.0, 0.8]])),  # in-plane (z, y)
              Truth(np.array([[0.0, 0.0, 0.0], [0.2, -1.5, 59.5]]))]
    err, obs = eb.tip_errors(tips, truths)
    np.testing.assert_allclose(err[0, 1:], [0.2, 1.0])
    assert np.isnan(err[0, 0]) and obs.tolist() == [[False, True, True], [True, True, True]]
    np.testing.assert_allclose(err[1], [-0.2, -0.5, 0.5])


@pytest.mark.parametrize("make, message", [
    (lambda: (np.zeros((2, 3)), [_parts(1, 1)] * 2, None), "at least 3"),
    (lambda: (np.zeros((3, 2)), [_parts(1, 1)] * 3, None), "shape"),
    (lambda: (np.zeros((4, 3)), [_parts(1, 1)] * 3, None), "shape"),
    (lambda: (np.full((3, 3), np.nan), [_parts(1, 1)] * 3, None), "non-finite"),
    (lambda: (np.zeros((3, 3)), [np.eye(3)] * 3, None), "TipCovariance"),
    (lambda: (np.zeros((3, 3)), [_parts(1, 1)] * 3, np.zeros((3, 3), dtype=bool)), "at least one component"),
    (lambda: (np.zeros((3, 3)), [_parts(1, 1)] * 3, np.ones((3, 2), dtype=bool)), "observed"),
    (lambda: (np.zeros((3, 3)), [_parts(np.inf, 1)] * 3, None), "not finite"),
    (lambda: (np.full((3, 3), 1e300), [_parts(1, 1)] * 3, None), "not a needle's tip error"),
    (lambda: (np.zeros((3, 3)), [_parts(1, 1e200)] * 3, None), "exceeds"),
])
def test_bad_fits_are_one_clear_error(make, message):
    e, covs, obs = make()
    with pytest.raises(EstimationError, match=message):
        eb.fit_error_bar_scale(e, covs, observed=obs)


def test_a_tissue_the_harness_bar_misses_is_covered_once_calibrated():
    # truth G (strain-stiffening tissue that relaxes) at 3x load: the tuned bar holds in few insertions, because
    # the unread base bends far more than any regime extrapolates while the readings look like a loaded shaft's.
    # Ten imaged insertions of the same kind (other seeds than the tables') make it hold.
    imaged = acc.draw_cases("large-deflection", "G", 10, seed=7)
    fresh = acc.draw_cases("large-deflection", "G", 10, seed=8)
    fit = acc.calibrated_error_bar(imaged, seed=7)
    assert fit.scale > 2.0 and fit.coverage_before < 0.5 <= fit.coverage_loo
    before = after = 0
    for c in fresh:
        kw = dict(theta0_deg=c.theta0_deg, tissue=c.tissue, rotations=c.rotations, noise_pm=c.noise_pm)
        tc = bz.tip_covariance(c.needle, c.curvatures, c.depth_mm, **kw)
        err = float(np.linalg.norm(tc.tip_mm - c.truth.tip_mm))
        before += err <= tc.radius95(1.0)
        after += err <= tc.radius95(fit.scale)
    assert before <= 4 and after >= 8


def test_calibrate_error_bar_cli(tmp_path, capsys):
    # the simulator's imaged insertions (`needleshape simulate`), then the scale they support
    assert main(["simulate", "-o", str(tmp_path / "sim"), "--trials", "6", "--samples", "20"]) == 0
    manifest, needle = tmp_path / "sim" / "entry_trials.csv", tmp_path / "sim" / "needle.json"
    out = tmp_path / "bar.json"
    assert main(["calibrate", "error-bar", str(manifest), "--needle", str(needle), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["n_trials"] == 6 and 0 < doc["error_bar_scale"] <= bz.ERROR_BAR_SCALE_MAX
    assert f"Use: --error-bar-scale {doc['error_bar_scale']:.3g}" in text and "| line |" in text
    assert len(doc["tip_error_mm"]) == 6 and 0.0 <= doc["coverage_leave_one_out"] <= 1.0
    # the options the insertions will be sensed with widen the readings' part
    out2 = tmp_path / "bar2.json"
    assert main(["calibrate", "error-bar", str(manifest), "--needle", str(needle), "--theta0-sd", "1",
                 "--json", str(out2)]) == 0
    capsys.readouterr()
    doc2 = json.loads(out2.read_text())
    assert min(a - b for a, b in zip(doc2["radius_before_mm"], doc["radius_before_mm"])) > 0
    # nothing the user gave is overwritten, and bad input is one line
    before = manifest.read_bytes()
    assert main(["calibrate", "error-bar", str(manifest), "--needle", str(needle), "--json", str(manifest)]) == 2
    assert manifest.read_bytes() == before
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    two = tmp_path / "sim" / "two.csv"
    two.write_text("\n".join(manifest.read_text().splitlines()[:3]) + "\n")
    assert main(["calibrate", "error-bar", str(two), "--needle", str(needle)]) == 2
    err = capsys.readouterr().err
    assert "at least 3" in err and err.count("\n") == 1
    for bad in ("-1", "nan", "abc", "1e9"):  # usage errors: argparse's exit 2
        with pytest.raises(SystemExit) as exc:
            main(["calibrate", "error-bar", str(manifest), "--needle", str(needle), "--truth-sd", bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--truth-sd" in err and "Traceback" not in err


_number = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-10**6, 10**6))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 6), st.lists(_number, min_size=0, max_size=30), st.lists(_number, min_size=2, max_size=12),
       st.one_of(st.none(), st.lists(st.booleans(), min_size=0, max_size=30)), _number)
def test_the_fit_takes_any_numbers_or_says_what_is_wrong(n, errs, parts, mask, truth_sd):
    # whatever the numbers: a fit within its bounds, or one EstimationError
    e = np.resize(np.array(errs, dtype=float), (n, 3)) if errs else np.zeros((n, 3))
    covs = [_parts(parts[(2 * i) % len(parts)], parts[(2 * i + 1) % len(parts)]) for i in range(n)]
    obs = None if mask is None else np.resize(np.array(mask or [True], dtype=bool), (n, 3))
    try:
        fit = eb.fit_error_bar_scale(e, covs, observed=obs, truth_sd_mm=truth_sd)
    except EstimationError:
        return
    assert eb.SCALE_MIN * (1 - 1e-9) <= fit.scale <= bz.ERROR_BAR_SCALE_MAX * (1 + 1e-9)
    assert 0.0 <= fit.coverage_loo <= 1.0 and math.isfinite(fit.scale_sd)
