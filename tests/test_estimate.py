import types

import numpy as np
import pytest

from needleshape import estimate, fbg, rod
from needleshape.baselines import constant_curvature_shape, interpolation_shape
from needleshape.errors import DepthError, EstimationError
from needleshape.needle import example_needle


def measured(needle, eta, depth, theta0=0.0):
    """Curvatures at the AAs of the model itself (fine grid, exact interpolation)."""
    s = needle.aa_s_mm(depth)
    sol = rod.integrate(eta[:3], eta[3], depth, needle.stiffness, ds_mm=0.01, theta0_rad=theta0)
    k = np.stack([np.interp(s, sol.s_mm, sol.curvature[:, j]) for j in range(2)], axis=1)
    k[s <= 0] = 0.0  # not inserted: whatever the sensor reads is not used
    return k


def test_recovers_eta_from_model_data(needle_0004):
    eta = np.array([0.0021, 0.0008, 0.0004, 0.0019])
    res = estimate.estimate_shape(needle_0004, measured(needle_0004, eta, 120.0), 120.0)
    assert res.converged
    np.testing.assert_allclose(res.eta, eta, rtol=2e-4, atol=2e-8)  # np.interp at 0.01 mm limits this
    assert res.aa_used.tolist() == [1, 2, 3, 4] and res.aa_index.tolist() == [0, 1, 2, 3]
    assert res.cost < 1e-16


def test_full_pipeline_planar_closed_form(needle_0004):
    # wavelengths built so the calibration decodes to w1 = kc (1 - s/L)^2, w2 = 0 at the AAs
    L, kc = 90.0, 0.002
    s = needle_0004.aa_s_mm(L)
    k = np.zeros((4, 2))
    k[:, 0] = np.where(s > 0, kc * (1 - s / L) ** 2, 0.0)
    ref = np.linspace(1530, 1565, 12).reshape(3, 4)
    w = fbg.wavelengths_for_curvatures(needle_0004, k, ref, temperature_shift_nm=0.3)
    res = estimate.estimate_shape(needle_0004, fbg.curvatures(needle_0004, w, ref), L)
    assert np.linalg.norm(res.tip_mm - [0, -4.048126, 89.895883]) < 5e-3  # 5 um
    np.testing.assert_allclose(res.eta, [kc, 0, 0, kc], atol=1e-9)
    assert res.s_mm[0] == 0 and res.s_mm[-1] == L


def test_numba_and_scipy_find_the_same_minimum(needle_0004):
    rng = np.random.default_rng(3)
    k = measured(needle_0004, np.array([0.002, 0.001, 0.0005, 0.002]), 100.0)
    k += 2e-5 * rng.standard_normal(k.shape)
    a = estimate.estimate_shape(needle_0004, k, 100.0, solver="numba")
    b = estimate.estimate_shape(needle_0004, k, 100.0, solver="scipy")
    assert a.converged and b.converged
    assert a.cost == pytest.approx(b.cost, rel=1e-6)
    np.testing.assert_allclose(a.eta, b.eta, rtol=1e-5, atol=1e-9)


def test_jacobian_is_exact_derivative_of_the_discrete_residuals(needle_0004):
    grid = rod.make_grid(110.0, 2.0, rod.SingleLayer(110.0))
    s = needle_0004.aa_s_mm(110.0)
    step = np.minimum((s / grid.h).astype(np.int64), grid.n_steps - 1)
    args = (grid.phi, grid.h, grid.n_steps, needle_0004.stiffness, step, s / grid.h - step,
            rod.SingleLayer(110.0).basis(s), np.zeros((4, 2)), np.array([1.0, 0.5, 2.0, 1.0]))

    def res(x):
        r, j = np.empty(8), np.empty((8, 4))
        estimate.residual_jacobian(x, *args, r, j)
        return r, j

    x = np.array([0.02, -0.015, 0.03, 0.025])  # strong curvature: a nonlinear regime
    _, jac = res(x)
    h = 1e-7
    fd = np.array([(res(x + h * e)[0] - res(x - h * e)[0]) / (2 * h) for e in np.eye(4)]).T
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-9)


def test_fit_grid_is_converged(needle_0004):
    k = measured(needle_0004, np.array([0.003, -0.001, 0.001, 0.0025]), 110.0)
    coarse = estimate.estimate_shape(needle_0004, k, 110.0, fit_ds_mm=2.0)
    fine = estimate.estimate_shape(needle_0004, k, 110.0, fit_ds_mm=0.25)
    np.testing.assert_allclose(coarse.eta, fine.eta, rtol=1e-8, atol=1e-12)


def test_weights_scale_residuals_linearly(needle_0004):
    rng = np.random.default_rng(4)
    k = measured(needle_0004, np.array([0.002, 0.0, 0.0, 0.002]), 120.0) + 1e-5 * rng.standard_normal((4, 2))
    w = np.array([0.1, 0.2, 0.3, 0.4])
    res = estimate.estimate_shape(needle_0004, k, 120.0, weights=w)
    sol_pred = (res.residuals.reshape(-1, 2) / np.sqrt(w[res.aa_index])[:, None]) + res.measured
    # the unweighted prediction equals the model's curvature at the AAs
    s = res.aa_s_mm
    model = np.stack([np.interp(s, res.s_mm, res.curvature[:, j]) for j in range(2)], axis=1)
    np.testing.assert_allclose(sol_pred, model, atol=1e-7)
    # zero weight removes an AA
    res0 = estimate.estimate_shape(needle_0004, k, 120.0, weights=[0, 1, 1, 1])
    assert 0 not in res0.aa_index and 1 not in res0.aa_used


def test_warm_start_and_stream(needle_0004):
    k = measured(needle_0004, np.array([0.002, 0.001, 0.0005, 0.002]), 90.0)
    cold = estimate.estimate_shape(needle_0004, k, 90.0)
    warm = estimate.estimate_shape(needle_0004, k * 1.001, 90.0, x0=cold.eta)
    colder = estimate.estimate_shape(needle_0004, k * 1.001, 90.0)
    assert warm.iterations < colder.iterations
    np.testing.assert_allclose(warm.eta, colder.eta, rtol=1e-6, atol=2 * estimate.XATOL)
    # both stop once a step is below XATOL (1e-8 1/mm): they agree to that
    est = estimate.ShapeEstimator(needle_0004)
    first = est.update(k, 90.0)
    second = est.update(k, 90.0)
    assert second.iterations <= 1 and np.allclose(first.eta, second.eta)
    # the stream reuses the last fit's prediction and Jacobian: exactly the same as a plain warm start
    rng = np.random.default_rng(7)
    prev = second
    for _ in range(5):
        ki = k + 2e-6 * rng.standard_normal(k.shape)
        streamed = est.update(ki, 90.0)
        plain = estimate.estimate_shape(needle_0004, ki, 90.0, x0=prev.eta)
        np.testing.assert_array_equal(streamed.eta, plain.eta)
        np.testing.assert_array_equal(streamed.positions_mm, plain.positions_mm)
        prev = streamed


def _same_result(a, b):
    import dataclasses

    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if f.name == "_fit":
            continue
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        else:
            assert va == vb or (va != va and vb != vb), (f.name, va, vb)


def test_stream_equals_plain_warm_starts_field_by_field(needle_0004):
    # the stream's prepared warm path (estimate._WarmFit) against estimate_shape from the previous eta,
    # through depth changes, a lost peak, one AA (the prior) and back
    rng = np.random.default_rng(11)
    est = estimate.ShapeEstimator(needle_0004)
    prev = None
    for depth in (90.0, 90.0, 90.0, 120.0, 120.0, 90.0, 90.0, 20.0, 20.0, 90.0, 90.0):
        k = measured(needle_0004, np.array([0.002, 0.001, 0.0005, 0.002]), depth)
        for i in range(3):
            ki = k + 2e-6 * rng.standard_normal(k.shape)
            if depth == 120.0 and i == 1:
                ki[1] = np.nan
            streamed = est.update(ki, depth)
            x0 = prev.eta if prev is not None and prev.eta.size == streamed.eta.size else None
            _same_result(streamed, estimate.estimate_shape(needle_0004, ki, depth, x0=x0))
            assert vars(streamed).keys() == vars(estimate.estimate_shape(needle_0004, ki, depth)).keys()
            prev = streamed
    assert "prior" in est.update(measured(needle_0004, np.array([0.002, 0.0, 0.0, 0.002]), 20.0), 20.0).message
    with pytest.raises(EstimationError, match="shape"):
        est.update(np.zeros((3, 2)), 20.0)  # the prepared path hands a wrong shape to the checks


def test_fixed_kappa_fits_w_init_only(needle_0004):
    k = measured(needle_0004, np.array([0.002, 0.001, 0.0005, 0.002]), 90.0)
    res = estimate.estimate_shape(needle_0004, k, 90.0, kappa_c=0.0015)
    assert res.kappa_c.tolist() == [0.0015]
    assert res.converged


def test_lost_peak_aa_is_left_out(needle_0004):
    k = measured(needle_0004, np.array([0.002, 0.001, 0.0005, 0.002]), 120.0)
    k[2] = np.nan
    res = estimate.estimate_shape(needle_0004, k, 120.0)
    assert 3 not in res.aa_used and "AA 3 left out" in res.message


def test_one_aa_is_underdetermined_but_regularised(needle_0004):
    k = measured(needle_0004, np.array([0.002, 0.0, 0.0, 0.002]), 20.0)
    res = estimate.estimate_shape(needle_0004, k, 20.0)
    assert res.aa_used.tolist() == [4] and "prior" in res.message
    assert np.all(np.isfinite(res.positions_mm))


def test_baselines_share_the_output_format(needle_0004):
    k = measured(needle_0004, np.array([0.002, 0.0, 0.0, 0.002]), 90.0)
    model = estimate.estimate_shape(needle_0004, k, 90.0)
    for fn in (interpolation_shape, constant_curvature_shape):
        res = fn(needle_0004, k, 90.0)
        assert res.positions_mm.shape == model.positions_mm.shape
        assert res.s_mm[-1] == 90.0 and np.all(np.isfinite(res.positions_mm))
    # the interpolation passes through the AA curvatures and is zero at the tip
    interp = interpolation_shape(needle_0004, k, 90.0)
    at = np.stack([np.interp(interp.aa_s_mm, interp.s_mm, interp.curvature[:, j]) for j in range(2)], 1)
    np.testing.assert_allclose(at, interp.measured, atol=1e-12)
    assert interp.curvature[-1, 0] == 0.0
    const = constant_curvature_shape(needle_0004, k, 90.0)
    assert np.ptp(const.curvature[:, 0]) < 1e-15


@pytest.mark.parametrize("depth, err, msg", [
    (0.0, DepthError, "> 0"),
    (-3.0, DepthError, "> 0"),
    (float("nan"), DepthError, "> 0"),
    (200.0, DepthError, "exceeds the needle length"),
    (5.0, DepthError, "no active area"),
])
def test_bad_depths(needle_0004, depth, err, msg):
    with pytest.raises(err, match=msg):
        estimate.estimate_shape(needle_0004, np.zeros((4, 2)), depth)


def test_bad_shapes_and_all_lost():
    n = example_needle()
    with pytest.raises(EstimationError, match="expected \\(3, 2\\)"):
        estimate.estimate_shape(n, np.zeros((4, 2)), 90.0)
    with pytest.raises(EstimationError, match="lost peak"):
        estimate.estimate_shape(n, np.full((3, 2), np.nan), 90.0)
    with pytest.raises(EstimationError, match="solver"):
        estimate.estimate_shape(n, np.zeros((3, 2)), 90.0, solver="magic")


def test_uncertainty_matches_monte_carlo(needle_0004):
    # the linearised covariance of the tip against the spread of fits to noisy data
    eta = np.array([0.002, 0.0005, 0.0, 0.002])
    clean = measured(needle_0004, eta, 120.0)
    sigma = 2e-5
    rng = np.random.default_rng(11)
    tips, unc = [], None
    for i in range(150):
        res = estimate.estimate_shape(needle_0004, clean + sigma * rng.standard_normal(clean.shape), 120.0,
                                      x0=eta)
        tips.append(res.tip_mm)
        if unc is None:
            unc = res.uncertainty(sigma_per_mm=sigma)
    spread = np.std(tips, axis=0)
    np.testing.assert_allclose(unc.tip_std_mm[:2], spread[:2], rtol=0.25)
    assert unc.positions_std_mm[0].max() == 0.0  # the insertion point is fixed
    est = res.uncertainty()  # sigma from the residuals: same order as the truth
    assert est.sigma_estimated and 0.3 * sigma < est.sigma_per_mm < 2.0 * sigma


def test_uncertainty_needs_a_fit_or_a_sigma(needle_0004):
    k = measured(needle_0004, np.array([0.002, 0.0, 0.0, 0.002]), 40.0)  # 2 AAs: 4 components, 4 parameters
    res = estimate.estimate_shape(needle_0004, k, 40.0)
    with pytest.raises(EstimationError, match="give sigma_per_mm"):
        res.uncertainty()
    assert np.all(np.isfinite(res.uncertainty(sigma_per_mm=1e-5).tip_std_mm))
    with pytest.raises(EstimationError, match="fits nothing"):
        interpolation_shape(needle_0004, k, 40.0).uncertainty()


def _lapack_solve(a, g, out):
    out[:] = np.linalg.solve(a, -g)


def _python(fn, **names):
    """The Python source of compiled ``fn`` as a plain function, with some of its globals replaced."""
    py = fn.py_func
    return types.FunctionType(py.__code__, {**py.__globals__, **names}, py.__name__, py.__defaults__)


def test_fit_matches_the_lapack_path(needle_0004):
    # The compiled fit solves its damped normal equations with estimate._solve_small (LU with
    # partial pivoting written out). The path before it, np.linalg.solve (LAPACK), is run here as
    # plain Python: the same fit from every kernel's Python source (the same IEEE operations as the
    # compiled code, which fuses no multiply-adds) with LAPACK's solve. They differ in rounding only,
    # and must agree to 1e-12 relative with the same iteration counts, for 4 and 3 free parameters.
    inner = _python(rod._curvature_and_jacobian, _f_stage=_python(rod._f_stage), _w0_scalars=_python(rod._w0_scalars),
                    _hermite=_python(rod._hermite))
    rod_py = types.SimpleNamespace(curvature_and_jacobian=_python(rod.curvature_and_jacobian, _curvature_and_jacobian=inner))
    lm = _python(estimate._lm_into, residual_jacobian=_python(estimate.residual_jacobian, rod=rod_py),
                 _solve_small=_lapack_solve)
    rng = np.random.default_rng(5)
    for depth, kappa_c in ((90.0, None), (120.0, None), (60.0, 0.0015)):
        setup = estimate._setup(needle_0004, depth, ds_mm=0.5, fit_ds_mm=estimate.FIT_DS_MM, intrinsic=None,
                                weights=None, bounds=None, kappa_c=kappa_c, theta0_deg=0.0)
        x0 = np.array([0.0018, 0.0006, 0.0, 0.0017])
        for _ in range(4):
            k = measured(needle_0004, np.array([0.0021, 0.0008, 0.0004, 0.0019]), depth)
            k += 1e-5 * rng.standard_normal(k.shape)
            fit = estimate.estimate_shape(needle_0004, k, depth, x0=x0, kappa_c=kappa_c)
            meas = np.ascontiguousarray(k[setup.order])
            n, m2 = x0.size, 2 * setup.order.size
            x, r, jac, pred = np.empty(n), np.empty(m2), np.empty((m2, n)), np.empty(m2)
            cost, it, status = lm(
                x0, setup.free, setup.lo, setup.hi, 0.0, setup.grid.phi, setup.grid.h, setup.grid.n_steps,
                setup.stiffness, setup.step, setup.theta, setup.phi_sens, meas, setup.sqrtw, 100, estimate.XTOL,
                estimate.FTOL, False, *estimate._NO_CACHE, x, r, jac, pred)
            assert (it, status == 1) == (fit.iterations, fit.converged)
            np.testing.assert_allclose(fit.eta, x, rtol=1e-12, atol=0)
            np.testing.assert_allclose(fit.residuals, r, rtol=1e-9, atol=1e-12 * np.abs(k).max())
            assert fit.cost == pytest.approx(cost, rel=1e-9, abs=1e-30)
            x0 = fit.eta


def test_small_solver_agrees_with_lapack():
    # the damped normal equations of the fit: J^T J + lam diag + 1e-30, conditioning up to ~1e12
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 4, 7):
        for scale in (1.0, 1e-3, 1e3):
            j = rng.standard_normal((2 * n + 2, n)) * np.logspace(0, -6 * (n > 1), n) * scale
            a = j.T @ j
            a[np.diag_indices(n)] *= 1.0 + 1e-6
            a[np.diag_indices(n)] += 1e-30
            g = rng.standard_normal(n)
            out = np.empty(n)
            estimate._solve_small(a.copy(), g, out)
            np.testing.assert_allclose(out, np.linalg.solve(a, -g), rtol=1e-12 * np.linalg.cond(a), atol=0)
    out = np.empty(2)
    estimate._solve_small(np.zeros((2, 2)), np.ones(2), out)  # singular: no step, not an exception
    assert np.isnan(out).all()
