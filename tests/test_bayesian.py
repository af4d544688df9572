"""The default method (needleshape.bayesian), its error bar, and the 95 % sphere radius."""

import math
from dataclasses import replace

import numpy as np
import pytest

from needleshape import bayesian as bz
from needleshape import rod
from needleshape import simulate as sm
from needleshape.confidence import sphere_radius
from needleshape.errors import DepthError, EstimationError
from needleshape.needle import example_needle

EXACT_CAL = bz.CalibrationError(scale=0.0, angle_deg=0.0, common_angle_deg=0.0, floor_per_mm=1e-9)


def grating_average(fn, s_aa, depth, length=5.0):
    """Readings of a profile fn(s) -> (w1, w2): the average over each grating (5-point Gauss, as the model)."""
    x, w = np.polynomial.legendre.leggauss(5)
    pts = np.minimum(s_aa[:, None] + 0.5 * length * x[None, :], depth)
    vals = fn(pts)  # (m, 5, 2)
    vals = np.where((pts >= 0)[..., None], vals, 0.0)
    return np.einsum("mqc,q->mc", vals, w / w.sum())


def test_recovers_a_constant_curvature_arc_exactly():
    n = example_needle()
    L, kappa = 90.0, 0.002
    y = np.tile([kappa, 0.0], (3, 1))
    arc_only = bz.Prior("arc", arc_per_mm=0.004, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=0.0)
    res = bz.bayesian_shape(n, y, L, prior=arc_only, calibration_error=EXACT_CAL, noise_pm=0.0)
    # the circle of radius 1/kappa in the yz plane, bending towards -y (conventions)
    exact = np.array([0.0, -(1 - math.cos(kappa * L)) / kappa, math.sin(kappa * L) / kappa])
    assert np.linalg.norm(res.tip_mm - exact) < 1e-6
    # the default mixture finds the arc from the readings alone (with the default error model)
    mix = bz.bayesian_shape(n, y, L)
    assert np.linalg.norm(mix.tip_mm - exact) < 0.02
    assert 0.0 < mix.tip_radius95_mm < 1.0


def test_recovers_the_papers_model_exactly():
    # the paper's model with omega_init = omega_0(0): omega = kappa_c (1 - s/L)^2 exactly (the loaded family)
    n = example_needle()
    L, kc = 90.0, 0.0017
    s = n.aa_s_mm(L)
    y = grating_average(lambda p: np.stack([kc * (1 - p / L) ** 2, 0 * p], -1), s, L)
    load_only = bz.Prior("load", arc_per_mm=0.0, force_per_mm=0.0, load_per_mm=0.005, residual_per_mm=0.0)
    res = bz.bayesian_shape(n, y, L, prior=load_only, calibration_error=EXACT_CAL, noise_pm=0.0)
    truth = rod.integrate([kc, 0, 0], kc, L, n.stiffness, ds_mm=0.5)
    assert np.linalg.norm(res.tip_mm - truth.tip_mm) < 1e-6  # integration error of the same scheme
    np.testing.assert_allclose(res.curvature[:, 0], kc * (1 - res.s_mm / L) ** 2, atol=1e-9)


def test_recovers_a_path_cut_across_a_rotation_exactly():
    # a shaft on the path its bevel cut (truth model B without relaxation): constant curvature that
    # flips at a 180 deg rotation, in the FBGs' frame; the cut-path regime alone is exact for it
    from needleshape import tissue

    n = example_needle()
    L, kappa, turn = 100.0, 0.002, 50.0  # the turn lies between AA 1 (s = 30) and AA 2 (s = 74)
    rot = tissue.parse_rotations(f"{turn}:180")
    sim = sm.solve_path(L, [kappa], None, sm.Insertion(theta0_rad=0.0), rotations=rot, relaxation=0.0)
    s = n.aa_s_mm(L)
    y = sm.grating_curvatures(sim, n, grating_length_mm=5.0)
    cut_only = bz.Prior("cut path", arc_per_mm=0.0, cut_arc_per_mm=0.004, force_per_mm=0.0, load_per_mm=0.0,
                        residual_per_mm=0.0)
    res = bz.bayesian_shape(n, y, L, rotations=rot, prior=cut_only, calibration_error=EXACT_CAL, noise_pm=0.0)
    assert np.all(np.abs(s - turn) > 2.5)  # no grating straddles the turn: the readings are exact
    assert np.linalg.norm(res.tip_mm - sim.tip_mm) < 2e-3  # the rod's integration error
    # one arc along the whole shaft cannot do it (the pre-turn part bends the other way)
    arc_only = bz.Prior("arc", arc_per_mm=0.004, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=0.0)
    arc = bz.bayesian_shape(n, y, L, rotations=rot, prior=arc_only, calibration_error=EXACT_CAL, noise_pm=0.0)
    assert np.linalg.norm(arc.tip_mm - sim.tip_mm) > 1.0
    # the default mixture picks the cut path from the readings (within the calibration error model)
    mix = bz.bayesian_shape(n, y, L, rotations=rot)
    assert np.linalg.norm(mix.tip_mm - sim.tip_mm) < 0.1 < np.linalg.norm(arc.tip_mm - sim.tip_mm)


def test_recovers_a_free_tip_on_a_held_shaft_exactly():
    # curvature constant along the shaft, falling linearly to 0 over the last FREE_TIP_LENGTH_MM
    n = example_needle()
    L, kappa, lt = 110.0, 0.0015, bz.FREE_TIP_LENGTH_MM
    prof = lambda p: np.stack([kappa * np.minimum(1.0, (L - p) / lt), 0 * p], -1)  # noqa: E731
    y = grating_average(prof, n.aa_s_mm(L), L)
    tip_only = bz.Prior("free tip", arc_per_mm=0.004, free_tip=True, force_per_mm=0.0, load_per_mm=0.0,
                        residual_per_mm=0.0)
    res = bz.bayesian_shape(n, y, L, prior=tip_only, calibration_error=EXACT_CAL, noise_pm=0.0)
    np.testing.assert_allclose(res.curvature[:, 0], kappa * np.minimum(1.0, (L - res.s_mm) / lt), atol=1e-9)


def _planar_tip(curvature, L, n=200_001):
    """Tip (x, y, z) of a planar shaft in the yz plane bending towards -y with curvature(s) (1/mm), to ~1e-9 mm."""
    s = np.linspace(0.0, L, n)
    k = curvature(s)
    th = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(s))])
    f = np.stack([-np.sin(th), np.cos(th)])
    y, z = np.sum(0.5 * (f[:, 1:] + f[:, :-1]) * np.diff(s), axis=1)
    return np.array([0.0, y, z])


def test_recovers_a_cantilever_under_a_tip_force_with_two_aas_read():
    # early in an insertion two AAs are read; a needle held by springs bends there as a cantilever under the
    # bevel's force, curvature k0 (1 - s/L): the tip force term alone is exact for it, and the default mixture,
    # whose "loaded, tip force" regime lets the force be as large as the load, finds it where the loaded
    # picture alone (a load much larger than the force) bends the unread base too much
    n = example_needle()
    L, k0 = 55.0, 0.0012
    assert n.inserted(L).sum() == 2
    prof = lambda p: k0 * (1 - p / L)  # noqa: E731
    y = grating_average(lambda p: np.stack([prof(p), 0 * p], -1), n.aa_s_mm(L), L)
    exact = _planar_tip(prof, L)
    assert abs(exact[1] + k0 * L**2 / 3) < 0.01 * k0 * L**2  # the small-deflection closed form, k0 L^2 / 3
    force_only = bz.Prior("force", arc_per_mm=0.0, force_per_mm=0.005, load_per_mm=0.0, residual_per_mm=0.0)
    res = bz.bayesian_shape(n, y, L, prior=force_only, calibration_error=EXACT_CAL, noise_pm=0.0)
    np.testing.assert_allclose(res.curvature[:, 0], prof(res.s_mm), atol=1e-9)
    assert np.linalg.norm(res.tip_mm - exact) < 2e-3  # the rod's integration error at ds = 0.5 mm
    mix = bz.bayesian_shape(n, y, L)
    without = bz.bayesian_shape(n, y, L, prior=tuple(p for p in bz.DEFAULT_PRIOR if p.max_aas_read is None))
    deflection = abs(exact[1])  # 1.2 mm
    assert np.linalg.norm(mix.tip_mm - exact) < 0.08 * deflection  # 0.07 mm (the other regimes share the weight)
    assert np.linalg.norm(without.tip_mm - exact) > 0.25 * deflection  # 0.41 mm
    assert np.linalg.norm(mix.tip_mm - exact) < mix.tip_radius95_mm


def test_a_regime_of_few_aas_is_used_only_when_as_few_are_read():
    n = example_needle()
    few = next(p for p in bz.DEFAULT_PRIOR if p.max_aas_read is not None)
    assert few.max_aas_read == 2 and [p.name for p in bz.DEFAULT_PRIOR].count(few.name) == 1
    three = np.array([[0.002, 0.0], [0.001, 0.0], [0.0005, 0.0]])
    used = lambda y, L: bz._regime_log_evidence(n, y, L)[0]  # noqa: E731
    assert few.name not in used(three, 90.0)
    assert few.name in used(three, 55.0)  # the deepest AA is outside the tissue
    lost = three.copy()
    lost[0] = np.nan
    assert few.name in used(lost, 90.0)  # a lost peak leaves two AAs read (see the next test for why)
    only = replace(few, weight=1.0)
    with pytest.raises(EstimationError, match="needs rotations or layers or fewer AAs read"):
        bz.bayesian_shape(n, three, 90.0, prior=only)
    assert np.isfinite(bz.bayesian_shape(n, three, 55.0, prior=only).tip_mm).all()
    # the live stream keys its set-ups by the AAs read, so a lost peak switches the regime in and out
    est = bz.BayesianEstimator(n)
    for y in (three, lost, three):
        np.testing.assert_allclose(est.update(y, 90.0).tip_mm, bz.bayesian_shape(n, y, 90.0).tip_mm, atol=1e-12)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(EstimationError, match="max_aas_read"):
            bz.Prior(max_aas_read=bad)


def test_with_the_deepest_peak_lost_the_bar_holds_because_the_short_shaft_regime_comes_in():
    # two readings 11 and 26 mm from the tip of a 90 mm shaft pin the unread 64 mm of base no better than a
    # short shaft's: gated on the AAs read, the broad tip-force regime comes in and the bar widens to hold the
    # tip; gated on the AAs inside, the narrow loaded picture kept the bar at the error's size and missed
    # (truth model I, fibrous tissue loaded out of the bevel's plane, seed 3: 12 and 0 of 12)
    from needleshape import accuracy as acc

    without = tuple(p for p in bz.DEFAULT_PRIOR if p.max_aas_read is None)
    held = {"default": 0, "without": 0}
    for i in range(12):
        c = acc.draw_case("paper-90", "I", i, seed=3)
        y = np.array(c.curvatures, dtype=float)
        y[0] = np.nan  # AA 1, 70 mm from the tip
        for name, prior in (("default", None), ("without", without)):
            r = bz.bayesian_shape(c.needle, y, c.depth_mm, theta0_deg=c.theta0_deg, prior=prior)
            assert "AA 1 left out" in r.message
            held[name] += int(np.linalg.norm(r.tip_mm - c.truth.tip_mm) <= r.tip_radius95_mm)
    assert held["default"] >= 11 and held["without"] <= 3


@pytest.mark.parametrize("lt", [20.0, 60.0])
def test_each_regime_has_its_own_free_tip_length(lt):
    # a free tip falling over lt mm is exact for the regime of that length, and the evidence of a
    # two-length mixture picks it (both lengths' terms are in the basis at once)
    n = example_needle()
    L, kappa = 110.0, 0.0015
    prof = lambda p: np.stack([kappa * np.minimum(1.0, (L - p) / lt), 0 * p], -1)  # noqa: E731
    y = grating_average(prof, n.aa_s_mm(L), L)
    regimes = tuple(bz.Prior(f"free tip {v:g}", arc_per_mm=0.004, free_tip=True, free_tip_length_mm=v, force_per_mm=0.0,
                             load_per_mm=0.0, residual_per_mm=0.0) for v in (20.0, 60.0))
    own = regimes[0] if lt == 20.0 else regimes[1]
    res = bz.bayesian_shape(n, y, L, prior=(own,), calibration_error=EXACT_CAL, noise_pm=0.0)
    np.testing.assert_allclose(res.curvature[:, 0], kappa * np.minimum(1.0, (L - res.s_mm) / lt), atol=1e-9)
    mix = bz.bayesian_shape(n, y, L, prior=regimes, calibration_error=EXACT_CAL, noise_pm=0.01)
    np.testing.assert_allclose(mix.curvature[:, 0], kappa * np.minimum(1.0, (L - mix.s_mm) / lt), atol=2e-6)
    with pytest.raises(EstimationError, match="free_tip_length_mm"):
        bz.Prior("bad", free_tip_length_mm=0.0)


def test_relative_prior_weighs_regimes_by_shape_not_size():
    # with a relative prior, readings c*y give c times the posterior coefficients (regime weights
    # unchanged), whatever c: a stiff needle's small curvatures are judged like a thin one's
    n = example_needle()
    y = np.array([[0.0012, 0.0001], [0.0010, 0.0], [0.0011, -0.0001]])
    cal = bz.CalibrationError(scale=0.03, angle_deg=0.5, common_angle_deg=1.0, floor_per_mm=0.0)
    a = bz.bayesian_shape(n, y, 90.0, calibration_error=cal, noise_pm=0.0)
    for c in (0.1, 3.0):
        b = bz.bayesian_shape(n, c * y, 90.0, calibration_error=cal, noise_pm=0.0)
        np.testing.assert_allclose(b.eta, c * a.eta, rtol=1e-9, atol=1e-15)
    # an absolute prior (sd in 1/mm) is not scale free: the narrowest regime wins on small readings
    absolute = (bz.Prior("loaded", arc_per_mm=3e-4, force_per_mm=4e-4, load_per_mm=5e-3, residual_per_mm=3e-4),
                bz.Prior("arc", arc_per_mm=4e-3, force_per_mm=3e-4, load_per_mm=3e-4, residual_per_mm=3e-4))
    a2 = bz.bayesian_shape(n, y, 90.0, calibration_error=cal, noise_pm=0.0, prior=absolute)
    b2 = bz.bayesian_shape(n, 0.1 * y, 90.0, calibration_error=cal, noise_pm=0.0, prior=absolute)
    assert not np.allclose(b2.eta, 0.1 * a2.eta, rtol=1e-3)


def test_regimes_weights_and_rotation_only_regimes():
    n = example_needle()
    y = np.array([[0.002, 0.0], [0.001, 0.0], [0.0005, 0.0]])
    only_rot = bz.Prior("cut path", cut_arc_per_mm=0.004, needs_rotations=True)
    with pytest.raises(EstimationError, match="needs rotations"):
        bz.bayesian_shape(n, y, 90.0, prior=only_rot)
    with pytest.raises(EstimationError, match="needs rotations or layers"):
        bz.bayesian_shape(n, y, 90.0, prior=bz.Prior("layered", segment_arc_per_mm=0.004, needs_layers=True))
    # a layer boundary along the shaft lets a layers-only regime in (and only then)
    from needleshape import tissue as tm

    two = tm.Tissue((tm.Layer("soft", 0.0017, 40.0), tm.Layer("hard", 0.0027)), name="soft-hard")
    layered = bz.Prior("layered", arc_per_mm=0.0, segment_arc_per_mm=0.004, force_per_mm=0.0, load_per_mm=0.0,
                       residual_per_mm=0.0, needs_layers=True)
    res = bz.bayesian_shape(n, y, 90.0, tissue=two, prior=layered, calibration_error=EXACT_CAL, noise_pm=0.0)
    assert np.isfinite(res.tip_mm).all()
    with pytest.raises(EstimationError, match="needs rotations or layers"):
        bz.bayesian_shape(n, y, 30.0, tissue=two, prior=layered)  # the boundary is not reached
    with pytest.raises(EstimationError, match="weight"):
        bz.Prior(weight=0.0)
    # a regime's prior weight moves the mixture towards it
    load = bz.Prior("load", arc_per_mm=0.0, force_per_mm=0.0, load_per_mm=0.005, residual_per_mm=1e-5)
    arc = bz.Prior("arc", arc_per_mm=0.004, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=1e-5)
    tips = [bz.bayesian_shape(n, y, 90.0, prior=(replace(load, weight=w), arc)).tip_mm for w in (1e-200, 1.0, 1e200)]
    only = [bz.bayesian_shape(n, y, 90.0, prior=p).tip_mm for p in (arc, load)]
    np.testing.assert_allclose(tips[0], only[0], atol=1e-6)
    np.testing.assert_allclose(tips[2], only[1], atol=1e-6)


@pytest.mark.parametrize("temperature", [0.25, 0.423, 2.0])
def test_evidence_temperature_is_a_power_of_the_evidence(monkeypatch, temperature):
    # the mixture's coefficients are omega eta_1 + (1 - omega) eta_2, so omega is read off the result; its log odds
    # are log(w1 / w2) + log(evidence ratio) / T: at T = 1 (plain Bayes) they give the evidence ratio, and any other
    # T must scale it by 1 / T exactly
    n = example_needle()
    y = np.array([[0.0015, 0.0001], [0.0011, 0.0], [0.0009, -0.0001]])
    load = bz.Prior("load", arc_per_mm=0.5, force_per_mm=0.3, load_per_mm=2.0, residual_per_mm=0.05, relative=True,
                    weight=3.0)
    arc = bz.Prior("arc", arc_per_mm=1.0, force_per_mm=0.0, load_per_mm=0.1, residual_per_mm=0.05, relative=True,
                   weight=0.5)
    eta1, eta2 = (bz.bayesian_shape(n, y, 90.0, prior=(p,)).eta for p in (load, arc))
    d = eta1 - eta2

    def log_odds(t):
        monkeypatch.setattr(bz, "EVIDENCE_TEMPERATURE", t)
        omega = float((bz.bayesian_shape(n, y, 90.0, prior=(load, arc)).eta - eta2) @ d / (d @ d))
        assert 1e-9 < omega < 1 - 1e-9
        return math.log(omega / (1 - omega))

    log_prior = math.log(load.weight / arc.weight)
    log_evidence = log_odds(1.0) - log_prior
    assert abs(log_evidence) > 0.1  # the readings favour one regime: otherwise T changes nothing
    assert log_odds(temperature) == pytest.approx(log_prior + log_evidence / temperature, rel=1e-9, abs=1e-9)
    assert bz.EVIDENCE_TEMPERATURE == temperature


def test_default_prior_follows_the_needles_layout(monkeypatch):
    # three AAs: DEFAULT_PRIOR at EVIDENCE_TEMPERATURE; four: DEFAULT_PRIOR_4AA at EVIDENCE_TEMPERATURE_4AA, the same
    # regimes at other odds; a prior given explicitly is weighed at EVIDENCE_TEMPERATURE whatever the needle
    from needleshape.accuracy import _needle_4aa

    three, four = example_needle(), _needle_4aa()
    assert bz.default_prior(three) == (bz.DEFAULT_PRIOR, bz.EVIDENCE_TEMPERATURE)
    assert bz.default_prior(four) == (bz.DEFAULT_PRIOR_4AA, bz.EVIDENCE_TEMPERATURE_4AA)
    assert [p.name for p in bz.DEFAULT_PRIOR_4AA] == [p.name for p in bz.DEFAULT_PRIOR]
    assert [p.weight for p in bz.DEFAULT_PRIOR_4AA] != [p.weight for p in bz.DEFAULT_PRIOR]
    y = np.array([[0.0012, 0.0001], [0.0009, 0.0], [0.0005, -0.0001], [0.0002, 0.0]])
    default = bz.bayesian_shape(four, y, 120.0)
    stream = bz.BayesianEstimator(four).update(y, 120.0)
    assert np.array_equal(default.positions_mm, stream.positions_mm)
    assert default.tip_radius95_mm == stream.tip_radius95_mm
    as_3aa = bz.bayesian_shape(four, y, 120.0, prior=bz.DEFAULT_PRIOR)
    assert np.linalg.norm(as_3aa.tip_mm - default.tip_mm) > 1e-3  # the odds matter on these readings
    monkeypatch.setattr(bz, "EVIDENCE_TEMPERATURE", bz.EVIDENCE_TEMPERATURE_4AA)
    explicit = bz.bayesian_shape(four, y, 120.0, prior=bz.DEFAULT_PRIOR_4AA)
    assert np.array_equal(explicit.positions_mm, default.positions_mm)
    monkeypatch.undo()
    # three AAs with one inside not read (a lost peak, or weight 0): the lost-peak odds at their own T, per sample
    assert bz.default_prior(three, peak_lost=True) == (bz.DEFAULT_PRIOR_LOST, bz.EVIDENCE_TEMPERATURE_LOST)
    assert bz.default_prior(four, peak_lost=True) == (bz.DEFAULT_PRIOR_4AA, bz.EVIDENCE_TEMPERATURE_4AA)
    assert [p.name for p in bz.DEFAULT_PRIOR_LOST] == [p.name for p in bz.DEFAULT_PRIOR]
    y3 = np.array([[0.0012, 0.0001], [0.0009, 0.0], [0.0005, -0.0001]])
    lost = y3.copy()
    lost[0] = np.nan
    default = bz.bayesian_shape(three, lost, 90.0)
    by_weight = bz.bayesian_shape(three, y3, 90.0, weights=[0.0, 1.0, 1.0])
    assert np.array_equal(default.positions_mm, by_weight.positions_mm)
    est = bz.BayesianEstimator(three)
    for yy in (y3, lost, y3):
        np.testing.assert_array_equal(est.update(yy, 90.0).positions_mm, bz.bayesian_shape(three, yy, 90.0).positions_mm)
    as_read = bz.bayesian_shape(three, lost, 90.0, prior=bz.DEFAULT_PRIOR)
    assert np.linalg.norm(as_read.tip_mm - default.tip_mm) > 1e-3
    # nothing lost at 55 mm (two AAs inside, two read): the usual odds
    np.testing.assert_array_equal(bz.bayesian_shape(three, y3, 55.0).positions_mm,
                                  bz.bayesian_shape(three, y3, 55.0, prior=bz.DEFAULT_PRIOR).positions_mm)
    monkeypatch.setattr(bz, "EVIDENCE_TEMPERATURE", bz.EVIDENCE_TEMPERATURE_LOST)
    explicit = bz.bayesian_shape(three, lost, 90.0, prior=bz.DEFAULT_PRIOR_LOST)
    assert np.array_equal(explicit.positions_mm, default.positions_mm)


def test_four_aa_odds_follow_a_held_tip_and_keep_the_loaded_shaft():
    # the harness's 4-AA needle on cases of a seed used neither for tuning (100, 1) nor for docs/accuracy.md (0):
    # with the 3-AA odds the loaded shaft wins where the tissue holds the shaft and the tip is free (truths D, J:
    # the evidence favours a free tip by ~4.5 nats, the odds outweigh it); the 4-AA odds follow the evidence there
    # and keep the loaded shaft where it is right (A)
    from needleshape import accuracy as acc

    def mean_errors(truth):
        e_default, e_3aa = [], []
        for i in range(8):
            c = acc.draw_case("four-aa", truth, i, seed=7)
            kw = dict(theta0_deg=c.theta0_deg, tissue=c.tissue, rotations=c.rotations, noise_pm=c.noise_pm)
            for prior, out in ((None, e_default), (bz.DEFAULT_PRIOR, e_3aa)):
                res = bz.bayesian_shape(c.needle, c.curvatures, c.depth_mm, prior=prior, **kw)
                out.append(np.linalg.norm(res.tip_mm - c.truth.tip_mm))
        return np.mean(e_default), np.mean(e_3aa)

    for truth in ("D", "J"):
        default, three = mean_errors(truth)
        assert default < 0.9 * three, truth
    default, three = mean_errors("A")
    assert default < 1.1 * three


def test_tip_jacobian_matches_finite_differences():
    n = example_needle()
    L = 100.0
    g = rod.make_grid(L, 0.5, rod.SingleLayer(L))
    b = n.stiffness
    w0 = np.array([0.004, -0.002, 0.0])

    def tip(kc, dw):
        prof = np.zeros((1, 4, g.n_steps + 1, 3))
        prof[0] = kc * g.phi[0] + dw
        return rod.solve_kernel(prof[0, 1, 0].copy(), np.ones(1), prof, g.h, g.n_steps, b, rod.rot_x(0.02))

    base = np.zeros((4, g.n_steps + 1, 3))
    base[..., :] = w0
    _, _, frames, pos = tip(0.003, base)

    class Changes:  # any smooth change of omega_1, and a constant omega_2
        n_params = 2

        def basis(self, s):
            out = np.zeros((2, s.size, 3))
            out[0, :, 0] = np.cos(s / 20.0)
            out[1, :, 1] = 1.0
            return out

    dirs = rod.make_grid(L, 0.5, Changes()).phi
    jac = rod.tip_jacobian(g.s_mm, frames, pos, dirs[:, 1])
    eps = 1e-7
    for k in range(2):
        dp = (tip(0.003, base + eps * dirs[k])[3][-1] - tip(0.003, base - eps * dirs[k])[3][-1]) / (2 * eps)
        np.testing.assert_allclose(jac[:, k], dp, rtol=2e-3, atol=1e-4)  # trapezoid: second order in ds


@pytest.mark.parametrize("lam", [(1, 0, 0), (1, 1, 1), (1, 0.3, 0), (1, 0.5, 0.1), (4, 0.2, 0.05)])
def test_sphere_radius_matches_monte_carlo(lam):
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    cov = q @ np.diag(lam) @ q.T * 0.01
    x = rng.standard_normal((400_000, 3)) @ np.linalg.cholesky(cov + 1e-15 * np.eye(3)).T
    mc = np.quantile(np.linalg.norm(x, axis=1), 0.95)
    assert sphere_radius(cov) == pytest.approx(mc, rel=0.012)
    assert sphere_radius(cov, 0.5) < sphere_radius(cov) < sphere_radius(cov, 0.99)
    # exact cases: one axis (1.96 sigma), three equal axes (the chi distribution with 3 dof)
    assert sphere_radius(np.diag([4.0, 0, 0])) == pytest.approx(2 * 1.959964, rel=1e-4)
    assert sphere_radius(np.eye(3)) == pytest.approx(2.795483, rel=1e-4)
    assert sphere_radius(np.zeros((3, 3))) == 0.0 and math.isnan(sphere_radius(np.full((3, 3), np.nan)))


def _truth_a(needle, rng, depth):
    tissue = sm.TISSUES[rng.choice(["soft", "hard"])]
    ins = sm.sample_insertion(tissue, rng)
    sim = sm.solve_rod(needle.stiffness, depth, tissue, ins)
    return sim, ins


def _truth_b(needle, rng, depth):
    """Path following: the bevel cuts an arc (radius ~500 mm, 20 % spread) and the shaft lies on it."""
    kappa = 0.002 * math.exp(rng.normal(0.0, 0.2))
    theta0 = math.radians(rng.normal(1.3, 0.35))
    s = np.linspace(0.0, depth, int(depth / 0.25) + 1)
    frames = np.array([rod.rot_x(theta0) @ rod.rot_x(kappa * si) for si in s])
    pos = np.column_stack([np.zeros_like(s), -(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa])
    pos = pos @ rod.rot_x(theta0).T
    curv = np.tile([kappa, 0.0, 0.0], (s.size, 1))
    sim = sm.RodSimulation(depth, s, pos, frames, curv, np.zeros_like(pos), np.zeros_like(pos), theta0, "arc", 0)
    return sim, sm.Insertion(theta0_rad=theta0)


@pytest.mark.parametrize("truth", [_truth_a, _truth_b])
def test_error_bar_covers_the_true_tip(truth):
    # small simulated sets of both truth models, with a simulated jig calibration's error
    physical = example_needle()
    ref = sm.default_reference_wavelengths(physical)
    rng = np.random.default_rng(20)
    inside, radius, error = [], [], []
    for i in range(12):
        needle = sm.miscalibrate(physical, rng, "jig")
        depth = float(rng.uniform(60.0, 110.0))
        sim, ins = truth(physical, rng, depth)
        k = sm.grating_curvatures(sim, physical, grating_length_mm=5.0)
        w, _ = sm.fbg_samples(physical, k, rng, reference_nm=ref, n_samples=1)
        from needleshape import fbg

        res = bz.bayesian_shape(needle, fbg.curvatures(needle, w[0], ref), depth,
                                theta0_deg=math.degrees(ins.theta0_rad))
        e = np.linalg.norm(res.tip_mm - sim.tip_mm)
        inside.append(e <= res.tip_radius95_mm)
        radius.append(res.tip_radius95_mm)
        error.append(e)
    assert np.mean(inside) >= 10 / 12  # 95 % spheres: at most two misses in twelve
    assert np.median(radius) <= 6.0 * np.median(error)  # not uselessly wide
    assert np.median(error) < 0.5


@pytest.mark.parametrize("truth, entry", [("A", None), ("B", None), ("C", None), ("D", None), ("E", None),
                                          ("F", 3000.0), ("G", None)])
def test_error_bar_covers_the_true_tip_on_the_harness_truths(truth, entry):
    # the accuracy harness's truth models, on cases of a seed used neither for tuning (100) nor for docs/accuracy.md (0):
    # the 95 % sphere holds the tip in most cases and is not uselessly wide; F's guide gives, and the bar holds when
    # told its stiffness (the middle of F's range; untold, it holds in 10 of these 15)
    from needleshape import accuracy as acc

    told = {} if entry is None else {"entry_stiffness_nmm_per_rad": entry}

    inside, radius, error = [], [], []
    for fam in ("paper-90", "depth-sweep", "two-layers"):
        for i in range(5):
            case = acc.draw_case(fam, truth, i, seed=7)
            res = bz.bayesian_shape(case.needle, case.curvatures, case.depth_mm, theta0_deg=case.theta0_deg,
                                    tissue=case.tissue, rotations=case.rotations, noise_pm=case.noise_pm, **told)
            e = np.linalg.norm(res.tip_mm - case.truth.tip_mm)
            inside.append(e <= res.tip_radius95_mm)
            radius.append(res.tip_radius95_mm)
            error.append(e)
    assert np.mean(inside) >= 12 / 15
    assert np.median(radius) <= 5.0 * np.median(error)


def test_error_bar_widens_when_the_readings_strain_the_regime(monkeypatch):
    # an arc read by three AAs that agree keeps the regime's own residual in the error bar; an AA that
    # reads 30 % more than the others (a local feature the arc explains only with strain, e.g. a tissue
    # event) makes the readings favour a larger residual, and the bar widens where no AA reads the shaft
    n = example_needle()
    arc = bz.Prior("arc", arc_per_mm=2.0, force_per_mm=0.0, load_per_mm=0.1, residual_per_mm=0.0, relative=True,
                   error_bar_residual_per_mm=0.0)

    def radii(y):
        out = []
        for amplitudes in ((), (0.03, 0.1, 0.3)):
            monkeypatch.setattr(bz, "ERROR_BAR_AMPLITUDES", amplitudes)
            out.append(bz.bayesian_shape(n, y, 100.0, prior=(arc,)).tip_radius95_mm)
        return out

    y = np.tile([2e-3, 0.0], (3, 1))
    own, adaptive = radii(y)
    assert own <= adaptive < 1.1 * own
    y[1, 0] *= 1.3
    own, adaptive = radii(y)
    assert adaptive > 3.0 * own
    # the shape is not the bar's: the same tip either way
    monkeypatch.setattr(bz, "ERROR_BAR_AMPLITUDES", ())
    tip = bz.bayesian_shape(n, y, 100.0, prior=(arc,)).tip_mm
    monkeypatch.setattr(bz, "ERROR_BAR_AMPLITUDES", (0.3,))
    assert np.array_equal(bz.bayesian_shape(n, y, 100.0, prior=(arc,)).tip_mm, tip)
    monkeypatch.setattr(bz, "ERROR_BAR_AMPLITUDES", (float("nan"),))
    with pytest.raises(EstimationError, match="ERROR_BAR_AMPLITUDES"):
        bz.bayesian_shape(n, y, 100.0, prior=(arc,))


def test_the_entrys_give_turns_the_shape_and_its_uncertainty_widens_the_bar():
    # a guide of rotational stiffness k lets the base tilt by R(0) EI w(0) / k; on an arc of curvature kappa about e1
    # that turns the whole shaft about the base's e1 axis: the shape is the rigid hold's, turned by it about the
    # insertion point (closed form, scipy's rotation); the bar counts the tilt's sd, sd_k / k of the tilt, rank one,
    # so the 95 % sphere is 1.96 |sd tilt x (tip - base)| when nothing else is uncertain
    from scipy.spatial.transform import Rotation

    n = example_needle()
    L, kappa, k = 100.0, 2e-3, 500.0
    y = np.tile([kappa, 0.0], (3, 1))
    arc = bz.Prior("arc", arc_per_mm=2.0, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=0.0, relative=True,
                   error_bar_residual_per_mm=0.0)
    kw = dict(prior=(arc,), calibration_error=EXACT_CAL, noise_pm=0.01)
    rigid = bz.bayesian_shape(n, y, L, **kw)
    res = bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=k, **kw)
    tilt = rigid.frames[0] @ np.array([n.stiffness[0] * kappa / k, 0.0, 0.0])
    turn = Rotation.from_rotvec(tilt).as_matrix()
    base = rigid.positions_mm[0]
    np.testing.assert_allclose(res.positions_mm, base + (rigid.positions_mm - base) @ turn.T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.frames, turn @ rigid.frames, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", res.frames, res.frames), np.broadcast_to(np.eye(3), res.frames.shape),
                               atol=1e-12)  # frames stay in SO(3)
    assert np.linalg.det(res.frames).min() == pytest.approx(1.0, abs=1e-12)
    assert np.array_equal(res.curvature, rigid.curvature)  # a rigid turn: the readings see nothing of it
    assert np.linalg.norm(res.tip_mm - rigid.tip_mm) > 1.0  # 0.46 deg over 100 mm
    expected = 1.959964 * np.linalg.norm(np.cross(tilt, rigid.tip_mm - base))
    assert rigid.tip_radius95_mm < 1e-3 * expected
    assert res.tip_radius95_mm == pytest.approx(expected, rel=1e-3)  # default sd: k, the tilt itself
    calibrated = bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=k, entry_stiffness_sd_nmm_per_rad=k / 4, **kw)
    assert np.array_equal(calibrated.tip_mm, res.tip_mm)
    assert calibrated.tip_radius95_mm == pytest.approx(expected / 4, rel=1e-3)
    known = bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=k, entry_stiffness_sd_nmm_per_rad=0.0, **kw)
    assert known.tip_radius95_mm < 1e-3 * expected
    # twice as stiff, half the give; the stream does the same
    stiffer = bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=2 * k, **kw)
    assert stiffer.tip_radius95_mm == pytest.approx(expected / 2, rel=1e-3)
    np.testing.assert_allclose(stiffer.tip_mm - base, Rotation.from_rotvec(tilt / 2).apply(rigid.tip_mm - base), atol=1e-9)
    stream = bz.BayesianEstimator(n, entry_stiffness_nmm_per_rad=k, entry_stiffness_sd_nmm_per_rad=k / 4, **kw)
    got = stream.update(y, L)
    assert got.tip_radius95_mm == pytest.approx(calibrated.tip_radius95_mm, rel=1e-12)
    np.testing.assert_array_equal(got.positions_mm, calibrated.positions_mm)
    for bad in (0.0, -1.0, float("nan"), "stiff", True):
        with pytest.raises(EstimationError, match="entry_stiffness_nmm_per_rad"):
            bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=bad)
    for bad in (-1.0, float("nan"), float("inf"), "x", True):
        with pytest.raises(EstimationError, match="entry_stiffness_sd_nmm_per_rad"):
            bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=k, entry_stiffness_sd_nmm_per_rad=bad)
    with pytest.raises(EstimationError, match="rigid hold"):
        bz.bayesian_shape(n, y, L, entry_stiffness_sd_nmm_per_rad=10.0)


def test_the_give_turns_the_shaft_the_way_it_bends_also_when_the_needle_was_turned():
    # the guide yields to the base's moment: the base's tangent turns further the way the shaft bends there,
    # in the insertion frame, whether or not the needle was turned (the turn is undone about the nominal base)
    from needleshape import tissue

    n = example_needle()
    y = np.tile([2e-3, 0.5e-3], (3, 1))
    for rotations in (None, tissue.Rotations.from_degrees([(30.0, 180.0)]), tissue.Rotations.from_degrees([(20.0, 90.0)])):
        rigid = bz.bayesian_shape(n, y, 100.0, rotations=rotations)
        gives = bz.bayesian_shape(n, y, 100.0, rotations=rotations, entry_stiffness_nmm_per_rad=2000.0)
        t0 = rigid.frames[0][:, 2]
        bend = rigid.frames[1][:, 2] - rigid.frames[0][:, 2]  # dt/ds h at the base: the way it bends
        turn = gives.frames[0][:, 2] - t0
        assert turn @ bend > 0.9 * np.linalg.norm(turn) * np.linalg.norm(bend)
        np.testing.assert_allclose(np.linalg.norm(gives.positions_mm, axis=1), np.linalg.norm(rigid.positions_mm, axis=1),
                                   atol=1e-9)  # a turn about the insertion point


def test_the_bar_carries_the_base_curvatures_uncertainty_through_the_give():
    # one uncertain number, an arc's curvature about e1 (no out-of-plane term): the tip's error is rank one,
    # 1.96 sigma |d tip / d kappa|; with the give the tip also turns with kappa, and the bar's gain is the shape's
    # own derivative (finite differences of the tilted shapes)
    n = example_needle()
    L, kappa, k = 100.0, 2e-3, 500.0
    arc = bz.Prior("arc", arc_per_mm=20.0, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=0.0, relative=True,
                   perpendicular=0.0, error_bar_residual_per_mm=0.0)
    kw = dict(prior=(arc,), calibration_error=EXACT_CAL, noise_pm=1.0)

    def tip(kap, **extra):
        return bz.bayesian_shape(n, np.tile([kap, 0.0], (3, 1)), L, **kw, **extra).tip_mm

    d = 1e-7
    g_rigid = (tip(kappa + d) - tip(kappa - d)) / (2 * d)
    g_gives = (tip(kappa + d, entry_stiffness_nmm_per_rad=k) - tip(kappa - d, entry_stiffness_nmm_per_rad=k)) / (2 * d)
    assert np.linalg.norm(g_gives) > 1.2 * np.linalg.norm(g_rigid)
    y = np.tile([kappa, 0.0], (3, 1))
    rigid = bz.bayesian_shape(n, y, L, **kw)
    gives = bz.bayesian_shape(n, y, L, entry_stiffness_nmm_per_rad=k, entry_stiffness_sd_nmm_per_rad=0.0, **kw)
    # the bar's gain is the small-angle turn (w x lever): first order in the tilt, 0.026 rad here
    assert gives.tip_radius95_mm / rigid.tip_radius95_mm == pytest.approx(
        np.linalg.norm(g_gives) / np.linalg.norm(g_rigid), rel=3e-3)


def test_error_bar_counts_a_turned_uninstrumented_base():
    # a regime that ignores the rotations says nothing about which way the shaft cut before the turn
    # bends where no AA reads it: a constant curvature of std f * max|y| about either axis over
    # [0, s_b] moves a near-straight needle's tip by f max|y| (L s_b - s_b^2 / 2) in x and y
    from needleshape import tissue

    n = example_needle()
    L, turn, kappa, f = 100.0, 60.0, 1e-5, 1000.0
    y = np.tile([kappa, 0.0], (3, 1))
    s_b = min(turn, float(n.aa_s_mm(L).min()) - 2.5)  # short of the deepest AA's grating
    arc = bz.Prior("arc", arc_per_mm=2.0, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=0.0, relative=True,
                   error_bar_turned_base=f)
    kw = dict(prior=(arc,), calibration_error=EXACT_CAL, noise_pm=0.01)
    turned = tissue.Rotations.from_degrees([(turn, 180.0)])
    res = bz.bayesian_shape(n, y, L, rotations=turned, **kw)
    sigma = f * kappa * (L * s_b - 0.5 * s_b**2)
    expected = bz.ERROR_BAR_MODEL_SCALE * math.sqrt(-2.0 * math.log(0.05)) * sigma  # chi-square, 2 dof
    assert res.tip_radius95_mm == pytest.approx(expected, rel=0.01)
    # nothing turned, or a turn beyond the readings' reach of the base: no such term
    plain = bz.bayesian_shape(n, y, L, **kw)
    assert plain.tip_radius95_mm < 1e-3 * expected
    early = bz.bayesian_shape(n, y, L, rotations=tissue.Rotations.from_degrees([(0.0, 180.0)]), **kw)
    assert early.tip_radius95_mm < 1e-3 * expected
    # a regime that follows the rotations carries no such term
    follows = bz.bayesian_shape(n, y, L, rotations=turned, **{**kw, "prior": (replace(arc, error_bar_turned_base=0.0),)})
    assert follows.tip_radius95_mm < 1e-3 * expected


def test_stream_is_the_function():
    n = example_needle()
    rng = np.random.default_rng(1)
    est = bz.BayesianEstimator(n, theta0_deg=1.0)
    for depth in (90.0, 60.0, 90.0):
        y = 0.002 * (1 + 0.1 * rng.standard_normal((3, 2)))
        a = est.update(y, depth)
        b = bz.bayesian_shape(n, y, depth, theta0_deg=1.0)
        np.testing.assert_array_equal(a.positions_mm, b.positions_mm)
        assert a.tip_radius95_mm == b.tip_radius95_mm
    est.reset()
    assert est.update(y, 90.0).method == "bayesian"


def test_lost_peaks_weights_and_rotations():
    n = example_needle()
    y = np.array([[0.002, 0.0], [0.001, 0.0], [0.0005, 0.0]])
    lost = y.copy()
    lost[1] = np.nan
    res = bz.bayesian_shape(n, lost, 90.0)
    assert res.aa_used.tolist() == [1, 3] and "AA 2 left out" in res.message
    # weight 0 leaves an AA out; a small weight makes it count less
    assert bz.bayesian_shape(n, y, 90.0, weights=[1, 0, 1]).aa_used.tolist() == [1, 3]
    # rotations: returned in the insertion frame, as the lie-group method's
    from needleshape import tissue

    rot = tissue.parse_rotations("45:180")
    turned = bz.bayesian_shape(n, y, 90.0, rotations=rot)
    assert np.all(np.isfinite(turned.positions_mm)) and math.isfinite(turned.tip_radius95_mm)
    np.testing.assert_allclose(turned.frames[0], rod.rot_x(0.0) @ np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_bad_input_is_refused():
    n = example_needle()
    with pytest.raises(DepthError):
        bz.bayesian_shape(n, np.zeros((3, 2)), 5.0)
    with pytest.raises(EstimationError, match="expected \\(3, 2\\)"):
        bz.bayesian_shape(n, np.zeros((4, 2)), 90.0)
    with pytest.raises(EstimationError, match="lost peak"):
        bz.bayesian_shape(n, np.full((3, 2), np.nan), 90.0)
    with pytest.raises(EstimationError, match="not a needle"):
        bz.bayesian_shape(n, np.full((3, 2), 5.0), 90.0)
    with pytest.raises(EstimationError, match="noise_pm"):
        bz.bayesian_shape(n, np.zeros((3, 2)), 90.0, noise_pm=-1)
    with pytest.raises(EstimationError, match="prior"):
        bz.bayesian_shape(n, np.zeros((3, 2)), 90.0, prior="flat")
    with pytest.raises(EstimationError, match="arc_per_mm"):
        bz.Prior(arc_per_mm=float("nan"))


def test_calibration_error_comes_from_the_caller_then_the_needle_file():
    from needleshape.needle import CalibrationError

    n = example_needle()
    y = np.array([[0.0012, 0.0001], [0.0010, 0.0], [0.0011, -0.0001]])
    assert n.calibration_error is None
    default = bz.bayesian_shape(n, y, 90.0)
    poor = CalibrationError(scale=0.12, angle_deg=3.9, common_angle_deg=1.5, floor_per_mm=7e-5, source="a validation run")
    from_file = bz.bayesian_shape(replace(n, calibration_error=poor), y, 90.0)
    given = bz.bayesian_shape(n, y, 90.0, calibration_error=poor)
    # a needle file that states a poor calibration widens the error bar; the caller's figures win
    assert from_file.tip_radius95_mm > 1.5 * default.tip_radius95_mm
    assert given.tip_radius95_mm == from_file.tip_radius95_mm
    assert bz.bayesian_shape(replace(n, calibration_error=poor), y, 90.0,
                             calibration_error=bz.DEFAULT_CALIBRATION_ERROR).tip_radius95_mm == default.tip_radius95_mm
    est = bz.BayesianEstimator(replace(n, calibration_error=poor))
    assert est.update(y, 90.0).tip_radius95_mm == from_file.tip_radius95_mm


def test_a_singular_measurement_model_is_an_estimation_error():
    # no noise, no calibration error and a prior that cannot explain two readings: a clear error
    n = example_needle()
    y = np.array([[0.002, 0.0], [0.001, 0.0], [0.0005, 0.0]])
    none = bz.CalibrationError(scale=0.0, angle_deg=0.0, common_angle_deg=0.0, floor_per_mm=0.0)
    arc_only = bz.Prior("arc", arc_per_mm=0.004, force_per_mm=0.0, load_per_mm=0.0, residual_per_mm=0.0)
    with pytest.raises(EstimationError, match="singular"):
        bz.bayesian_shape(n, y, 90.0, prior=arc_only, calibration_error=none, noise_pm=0.0)
