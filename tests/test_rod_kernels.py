"""The compiled rod kernels against their previous implementation (tests/_rod_reference.py), bitwise.

The kernels were rewritten for speed (the state of a step in scalars instead of small arrays, the
Runge-Kutta stage inputs formed inside the stage, the zero diagonal of the variational matrix
left out of its products: ``0 * d + y`` is ``y`` for finite d). The arithmetic is the same
operation for operation, so every output must be the same to the last bit: on planar and
non-planar rods, small and large turns per step (both branches of the SO(3) exponential), one
and several intrinsic-curvature parameters.
"""

import numpy as np
import pytest

import _rod_reference as ref
from needleshape import rod


class _Smooth:
    """A non-planar intrinsic curvature with three parameters (all three components used)."""

    n_params = 3

    def __init__(self, depth_mm):
        self.depth_mm = depth_mm

    def basis(self, s_mm):
        t = np.asarray(s_mm, float).reshape(-1) / self.depth_mm
        out = np.zeros((3, t.size, 3))
        out[0, :, 0] = (1 - t) ** 2
        out[1, :, 1] = np.sin(3 * t)
        out[2, :, 0] = t * (1 - t)
        out[2, :, 2] = np.cos(2 * t)
        return out


def _cases(seed, n):
    rng = np.random.default_rng(seed)
    for trial in range(n):
        depth = rng.uniform(20, 150)
        intrinsic = rod.SingleLayer(depth) if trial % 3 else _Smooth(depth)
        grid = rod.make_grid(depth, rng.choice([0.25, 0.5, 2.0, 6.0]), intrinsic)
        big = trial % 2 == 0  # turns of > 0.01 rad per step: the sin/cos branch of the exponential
        eta = np.r_[rng.normal(0, 0.05 if big else 0.002, 3), np.abs(rng.normal(0, 0.05 if big else 0.002, intrinsic.n_params))]
        b = np.array([1.0, 1.0, rng.uniform(0.5, 1.5)])
        yield depth, intrinsic, grid, eta, b, rod.rot_x(rng.uniform(-3, 3)), rng


def test_solve_into_is_bitwise_the_previous_kernel():
    for depth, intrinsic, g, eta, b, r0, _ in _cases(0, 40):
        n1 = g.n_steps + 1
        mine = rod.solve_kernel(eta[:3].copy(), eta[3:].copy(), g.phi, g.h, g.n_steps, b, r0)
        before = (np.empty((n1, 3)), np.empty((n1, 3)), np.empty((n1, 3, 3)), np.empty((n1, 3)))
        ref.solve_into(eta[:3].copy(), eta[3:].copy(), g.phi, g.h, g.n_steps, b, r0, *before)
        for name, a, c in zip(("curvature", "omega_0", "frames", "positions"), mine, before):
            np.testing.assert_array_equal(a, c, err_msg=name)


@pytest.mark.parametrize("n_sensors", [1, 3, 4])
def test_curvature_and_jacobian_is_bitwise_the_previous_kernel(n_sensors):
    for depth, intrinsic, g, eta, b, _, rng in _cases(n_sensors, 40):
        s = np.sort(rng.uniform(0, depth, n_sensors))
        s[0] = 0.0 if n_sensors > 1 else s[0]  # a sensor on a node too
        step = np.minimum((s / g.h).astype(np.int64), g.n_steps - 1)
        theta = s / g.h - step
        phi_sens = np.ascontiguousarray(intrinsic.basis(s))
        m2, n = 2 * n_sensors, eta.size
        omega, jac = np.empty(m2), np.empty((m2, n))
        omega_ref, jac_ref = np.empty(m2), np.empty((m2, n))
        rod.curvature_and_jacobian(eta, g.phi, g.h, g.n_steps, b, step, theta, phi_sens, omega, jac)
        ref.curvature_and_jacobian(eta, g.phi, g.h, g.n_steps, b, step, theta, phi_sens, omega_ref, jac_ref)
        np.testing.assert_array_equal(omega, omega_ref)
        np.testing.assert_array_equal(jac, jac_ref)
