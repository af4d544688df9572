"""The error bar counts an uncertain theta0 (``theta0_sd_deg``): the guide's misalignment as known from calibration."""

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needleshape import bayesian as bz
from needleshape import fbg
from needleshape import simulate as sm
from needleshape import tissue as tm
from needleshape.confidence import sphere_radius
from needleshape.errors import EstimationError
from needleshape.needle import example_needle

Y = np.array([[2.0e-3, 0.4e-3], [1.2e-3, 0.2e-3], [0.6e-3, 0.1e-3]])
_NEEDLE = example_needle()


@functools.lru_cache(maxsize=1)
def _config() -> dict:
    from needleshape.live.pipeline import ShapePipeline

    return ShapePipeline(_NEEDLE, reference_nm=sm.default_reference_wavelengths(_NEEDLE)).config()


@pytest.mark.parametrize("rotations", [None, tm.Rotations.from_degrees([(30.0, 180.0)]),
                                       tm.Rotations.from_degrees([(20.0, 90.0)])])
def test_theta0_sd_adds_the_turn_that_theta0_makes(rotations):
    # the term added is sd^2 g g^T with g = d tip / d theta0 (the shape's own, by central differences, in the
    # insertion frame, also when the needle was turned): with a large sd it dwarfs the rest, and the 95 % sphere
    # is that of the line sd x g
    n = example_needle()
    depth, th = 100.0, 1.3
    base = bz.bayesian_shape(n, Y, depth, theta0_deg=th, rotations=rotations)
    d = 1e-3  # deg: g by central differences of the shape itself, in the insertion frame
    plus = bz.bayesian_shape(n, Y, depth, theta0_deg=th + d, rotations=rotations).tip_mm
    minus = bz.bayesian_shape(n, Y, depth, theta0_deg=th - d, rotations=rotations).tip_mm
    g = (plus - minus) / (2 * math.radians(d))  # mm per rad
    np.testing.assert_allclose(np.linalg.norm(g), np.linalg.norm(base.tip_mm[1:]), rtol=1e-3)  # |e_x x r| in yz
    sd = 10.0  # deg: the turn dwarfs the rest, so the sphere is that of a line
    wide = bz.bayesian_shape(n, Y, depth, theta0_deg=th, rotations=rotations, theta0_sd_deg=sd)
    line = sphere_radius(math.radians(sd) ** 2 * np.outer(g, g) + np.diag([1e-12, 1e-12, 1e-12]))
    assert line < wide.tip_radius95_mm <= line + base.tip_radius95_mm  # the line, plus at most the rest's sphere
    assert wide.tip_radius95_mm == pytest.approx(line, rel=0.05)
    np.testing.assert_array_equal(wide.positions_mm, base.positions_mm)  # the shape is unchanged


def test_the_radius_grows_with_the_sd_and_adds_in_quadrature():
    n = example_needle()
    r = [bz.bayesian_shape(n, Y, 90.0, theta0_sd_deg=sd).tip_radius95_mm for sd in (0.0, 0.1, 0.3, 1.0)]
    assert r[0] < r[1] < r[2] < r[3]
    # no more than the two added as independent spheres, no less than the larger of them
    line = sphere_radius(math.radians(1.0) ** 2 * np.diag([0.0, 90.0**2, 0.0]) + 1e-12 * np.eye(3))
    assert max(r[0], 0.9 * line) <= r[3] <= math.hypot(r[0], line) * 1.05
    assert bz.bayesian_shape(n, Y, 90.0, theta0_sd_deg=0.0).tip_radius95_mm == r[0]  # default: theta0 known


def test_the_stream_takes_it_too():
    n = example_needle()
    est = bz.BayesianEstimator(n, theta0_deg=0.5, theta0_sd_deg=0.4)
    one = bz.bayesian_shape(n, Y, 80.0, theta0_deg=0.5, theta0_sd_deg=0.4)
    assert est.update(Y, 80.0).tip_radius95_mm == pytest.approx(one.tip_radius95_mm, rel=1e-12)


def test_an_uncertain_theta0_keeps_the_bar_honest():
    # theta0 from calibration trials is off by its own spread: without that spread the 95 % sphere misses most
    # tips of a deep insertion, with it the sphere holds (the demo's leave-one-trial-out protocol in miniature)
    physical = example_needle()
    ref = sm.default_reference_wavelengths(physical)
    rng = np.random.default_rng(31)
    needle = sm.miscalibrate(physical, rng, "jig")
    sd_deg = 0.5
    known, told = [], []
    for _ in range(16):
        tissue = sm.TISSUES[rng.choice(["soft", "hard"])]
        ins = sm.sample_insertion(tissue, rng)
        depth = float(rng.uniform(80.0, 110.0))
        sim = sm.solve_rod(physical.stiffness, depth, tissue, ins)
        k = sm.grating_curvatures(sim, physical, grating_length_mm=5.0)
        w, _ = sm.fbg_samples(physical, k, rng, reference_nm=ref, n_samples=1)
        kappa = fbg.curvatures(needle, w[0], ref)
        guess = math.degrees(ins.theta0_rad) + rng.normal(0.0, sd_deg)  # what the calibration trials gave
        for sd, out in ((0.0, known), (sd_deg, told)):
            res = bz.bayesian_shape(needle, kappa, depth, theta0_deg=guess, theta0_sd_deg=sd)
            out.append(np.linalg.norm(res.tip_mm - sim.tip_mm) <= res.tip_radius95_mm)
    assert np.mean(known) <= 10 / 16
    assert np.mean(told) >= 13 / 16


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf, 25.0, True, "0.3", None])
def test_bad_theta0_sd_is_refused(bad):
    n = example_needle()
    with pytest.raises(EstimationError, match="theta0_sd_deg"):
        bz.bayesian_shape(n, Y, 90.0, theta0_sd_deg=bad)
    with pytest.raises(EstimationError, match="theta0_sd_deg"):
        bz.BayesianEstimator(n, theta0_sd_deg=bad)


def test_the_command_line_bound_is_the_methods():
    from needleshape.cli import _args

    assert _args.THETA0_SD_MAX_DEG == bz.THETA0_SD_MAX_DEG


def test_theta0_prediction_sd_of_calibration_trials():
    # a new draw about the mean of n: s sqrt(1 + 1/n), widened to Student's t (n - 1 dof); NaN for one trial
    from scipy.stats import norm, t

    fits = [1.1, 1.4, 0.9, 1.3, 1.6, 1.2]
    n = len(fits)
    expected = np.std(fits, ddof=1) * math.sqrt(1 + 1 / n) * t.ppf(0.975, n - 1) / norm.ppf(0.975)
    assert tm.theta0_prediction_sd(fits) == pytest.approx(expected, rel=1e-12)
    assert 1.3 < tm.theta0_prediction_sd(fits) / np.std(fits, ddof=1) < 1.5  # 1.42 for n = 6
    assert math.isnan(tm.theta0_prediction_sd([1.0]))
    with pytest.raises(Exception, match="finite"):
        tm.theta0_prediction_sd([1.0, math.nan])


@settings(max_examples=150, deadline=None)
@given(st.one_of(st.none(), st.floats(), st.integers(-10**30, 10**30), st.booleans(), st.text(max_size=6),
                 st.lists(st.floats(), max_size=2), st.dictionaries(st.text(max_size=3), st.floats(), max_size=2)))
def test_a_recordings_theta0_sd_is_taken_or_refused_in_one_error(value):
    # the recording's settings are a file's: any JSON value of theta0_sd_deg builds a pipeline or is refused
    from needleshape.errors import NeedleShapeError
    from needleshape.live.pipeline import ShapePipeline

    config = {**_config(), "theta0_sd_deg": value}
    try:
        pipe = ShapePipeline.from_config(_NEEDLE, config)
    except NeedleShapeError as exc:
        assert "theta0_sd_deg" in str(exc) and "\n" not in str(exc)
        return
    assert value is None or (0 <= float(value) <= bz.THETA0_SD_MAX_DEG and pipe.theta0_sd_deg == float(value))
