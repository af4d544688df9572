import numpy as np
import pytest
from scipy.integrate import solve_ivp

from needleshape import rod
from needleshape.errors import DepthError


def hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def reference_solution(w_init, kc, L, b, theta0=0.0):
    """Pure numpy/scipy reference: eqs. (6)-(8) as one ODE, solved by DOP853 at tight tolerance."""
    b = np.asarray(b, float)

    def w0(s):
        return np.array([kc * (1 - s / L) ** 2, 0.0, 0.0])

    def dw0(s):
        return np.array([-2 * kc / L * (1 - s / L), 0.0, 0.0])

    def f(s, y):
        w = y[:3]
        R = y[3:12].reshape(3, 3)
        u = w - w0(s)
        dw = dw0(s) - np.cross(w, b * u) / b  # eq. (6) solved for w'
        return np.r_[dw, (R @ hat(w)).ravel(), R[:, 2]]

    y0 = np.r_[w_init, rod.rot_x(theta0).ravel(), np.zeros(3)]
    return solve_ivp(f, (0, L), y0, method="DOP853", rtol=1e-13, atol=1e-15, dense_output=True)


def test_planar_closed_form():
    # w_init = w0(0): u stays 0 and w1 = kc (1 - s/L)^2 exactly (the closed form)
    sol = rod.integrate([0.002, 0, 0], 0.002, 90.0, [1.0, 1.0, 1 / 1.29])
    np.testing.assert_allclose(sol.curvature[:, 0], 0.002 * (1 - sol.s_mm / 90) ** 2, atol=1e-15)
    np.testing.assert_allclose(sol.curvature[:, 1:], 0, atol=1e-15)
    # tangent angle phi(s) = int w1 in closed form; the tip from its exact quadrature
    np.testing.assert_allclose(sol.tip_mm, [0, -4.048126, 89.895883], atol=5e-7)
    s = np.linspace(0, 90, 200001)
    phi = 0.002 * 90 / 3 * (1 - (1 - s / 90) ** 3)
    y = -np.trapezoid(np.sin(phi), s)
    assert sol.tip_mm[1] == pytest.approx(y, abs=1e-8)
    assert sol.tip_mm[0] == 0.0


def test_converged_non_planar_reference(needle_0004):
    sol = rod.integrate([0.002, 0.001, 0.0005], 0.002, 90.0, needle_0004.stiffness)
    np.testing.assert_allclose(sol.tip_mm, [4.133119, -3.999902, 89.771497], atol=1e-6)
    np.testing.assert_allclose(sol.curvature[-1], [9.073179e-6, 1.021402e-3, 4.217470e-4], rtol=1e-6, atol=1e-12)


def test_compiled_kernel_matches_numpy_reference(needle_0004):
    b = needle_0004.stiffness
    ref = reference_solution(np.array([0.01, -0.02, 0.005]), 0.03, 90.0, b, theta0=0.1)
    sol = rod.integrate([0.01, -0.02, 0.005], 0.03, 90.0, b, theta0_rad=0.1, ds_mm=0.25)
    y = ref.sol(sol.s_mm)
    np.testing.assert_allclose(sol.curvature, y[:3].T, atol=1e-10)
    np.testing.assert_allclose(sol.frames.reshape(-1, 9), y[3:12].T, atol=1e-9)
    np.testing.assert_allclose(sol.positions_mm, y[12:].T, atol=1e-7)


def test_observed_order_is_four(needle_0004):
    # strong curvatures so that the error stands far above rounding
    args = ([0.05, -0.03, 0.02], 0.06, 90.0, needle_0004.stiffness)
    exact = reference_solution(np.array(args[0]), args[1], args[2], args[3]).y[:, -1]
    errs = []
    steps = [6.0, 3.0, 1.5]
    for ds in steps:
        sol = rod.integrate(*args, ds_mm=ds)
        errs.append(np.linalg.norm(sol.tip_mm - exact[12:]))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.6), orders
    assert errs[-1] < 1e-4


def test_frames_stay_in_so3(needle_0004):
    sol = rod.integrate([0.05, -0.08, 0.3], 0.1, 150.0, needle_0004.stiffness, theta0_rad=0.7, ds_mm=0.5)
    rtr = np.einsum("kji,kjl->kil", sol.frames, sol.frames)
    assert np.abs(rtr - np.eye(3)).max() < 1e-12
    assert np.allclose(np.linalg.det(sol.frames), 1.0, atol=1e-12)
    # inextensible: consecutive points are at most one step apart, and nearly exactly for small curvature
    seg = np.linalg.norm(np.diff(sol.positions_mm, axis=0), axis=1)
    assert np.all(seg <= sol.s_mm[1] + 1e-12)


def test_signs_follow_the_conventions():
    b = [1.0, 1.0, 0.8]
    assert rod.integrate([0.01, 0, 0], 0.0, 50.0, b).tip_mm[1] < 0  # w1 > 0 -> tip towards -y
    assert rod.integrate([0, 0.01, 0], 0.0, 50.0, b).tip_mm[0] > 0  # w2 > 0 -> tip towards +x
    tip = rod.integrate([0, 0, 0], 0.0, 50.0, b, theta0_rad=np.radians(2)).tip_mm
    np.testing.assert_allclose(tip, [0, -50 * np.sin(np.radians(2)), 50 * np.cos(np.radians(2))], atol=1e-12)


def test_sensor_positions_off_grid_use_exact_interpolation(needle_0004):
    # w between nodes (Hermite of u plus exact w0) agrees with a fine-grid solution
    b = needle_0004.stiffness
    grid = rod.make_grid(90.0, 2.0, rod.SingleLayer(90.0))
    s = np.array([11.3, 47.77, 79.05])
    step = np.minimum((s / grid.h).astype(np.int64), grid.n_steps - 1)
    theta = s / grid.h - step
    eta = np.array([0.003, -0.001, 0.002, 0.002])
    r = np.empty(6)
    jac = np.empty((6, 4))
    rod.curvature_and_jacobian(eta, grid.phi, grid.h, grid.n_steps, b, step, theta, rod.SingleLayer(90.0).basis(s),
                               r, jac)
    fine = reference_solution(eta[:3], eta[3], 90.0, b).sol(s)[:2].T
    np.testing.assert_allclose(r.reshape(3, 2), fine, atol=1e-10)


@pytest.mark.parametrize("depth", [0.0, -5.0, float("nan"), float("inf")])
def test_bad_depth(depth):
    with pytest.raises(DepthError):
        rod.integrate([0, 0, 0], 0.001, depth, [1, 1, 1])
