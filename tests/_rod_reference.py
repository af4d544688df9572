"""The rod kernels as they were before the register-resident rewrite (commit 731d5d2), kept to pin the
compiled kernels of needleshape.rod bitwise (tests/test_rod_kernels.py). Not used by the library."""

import math

import numpy as np
from numba import njit

from needleshape.rod import GAUSS_1, GAUSS_2

@njit(cache=False, inline="always")
def _w0(phi, kc, which, k, out):
    out[0] = 0.0
    out[1] = 0.0
    out[2] = 0.0
    for i in range(kc.size):
        out[0] += kc[i] * phi[i, which, k, 0]
        out[1] += kc[i] * phi[i, which, k, 1]
        out[2] += kc[i] * phi[i, which, k, 2]


@njit(cache=False, inline="always")
def _fs(u0, u1, u2, w0, w1, w2, b0, b1, b2, i0, i1, i2):
    # scalar u' = -B^{-1} (w x B u) with w = u + w0: the inner loop of integrate_u
    wa, wb, wc = u0 + w0, u1 + w1, u2 + w2
    bu0, bu1, bu2 = b0 * u0, b1 * u1, b2 * u2
    return -(wb * bu2 - wc * bu1) * i0, -(wc * bu0 - wa * bu2) * i1, -(wa * bu1 - wb * bu0) * i2


@njit(cache=False)
def _hermite(theta, h, ya, yb, da, db):
    t2 = theta * theta
    t3 = t2 * theta
    return ((2 * t3 - 3 * t2 + 1) * ya + (t3 - 2 * t2 + theta) * h * da
            + (-2 * t3 + 3 * t2) * yb + (t3 - t2) * h * db)


@njit(cache=False)
def _expm_so3(v, out):
    # Rodrigues: exp(hat(v)), with a series for tiny angles so that R stays exactly orthonormal
    th2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    if th2 < 1e-4:
        # Taylor series, exact to rounding for |theta| < 1e-2 (the next terms are < 1e-22)
        a = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0 * (1.0 - th2 / 42.0))
        bb = 0.5 * (1.0 - th2 / 12.0 * (1.0 - th2 / 30.0 * (1.0 - th2 / 56.0)))
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        bb = (1.0 - math.cos(th)) / th2
    x, y, z = v[0], v[1], v[2]
    out[0, 0] = 1.0 - bb * (y * y + z * z)
    out[0, 1] = -a * z + bb * x * y
    out[0, 2] = a * y + bb * x * z
    out[1, 0] = a * z + bb * x * y
    out[1, 1] = 1.0 - bb * (x * x + z * z)
    out[1, 2] = -a * x + bb * y * z
    out[2, 0] = -a * y + bb * x * z
    out[2, 1] = a * x + bb * y * z
    out[2, 2] = 1.0 - bb * (x * x + y * y)


@njit(cache=False, inline="always")
def _f_aug(u, sens, w0, phi, which, k, b, bi, fu, fs):
    # u' = -B^{-1} (w x B u). Its variation is linear: du' = A du + G dw0, with
    # A = B^{-1} ([Bu]x - [w]x B) and G = B^{-1} [Bu]x (dw0 = phi_i for the kappa_c columns)
    wa = u[0] + w0[0]
    wb = u[1] + w0[1]
    wc = u[2] + w0[2]
    bu0, bu1, bu2 = b[0] * u[0], b[1] * u[1], b[2] * u[2]
    i0, i1, i2 = bi[0], bi[1], bi[2]
    fu[0] = -(wb * bu2 - wc * bu1) * i0
    fu[1] = -(wc * bu0 - wa * bu2) * i1
    fu[2] = -(wa * bu1 - wb * bu0) * i2
    # G = B^{-1} [Bu]x
    g01, g02 = -bu2 * i0, bu1 * i0
    g10, g12 = bu2 * i1, -bu0 * i1
    g20, g21 = -bu1 * i2, bu0 * i2
    # A = G - B^{-1} [w]x B
    a00 = 0.0
    a01 = g01 + wc * b[1] * i0
    a02 = g02 - wb * b[2] * i0
    a10 = g10 - wc * b[0] * i1
    a11 = 0.0
    a12 = g12 + wa * b[2] * i1
    a20 = g20 + wb * b[0] * i2
    a21 = g21 - wa * b[1] * i2
    a22 = 0.0
    n = sens.shape[1]
    for c in range(n):
        d0, d1, d2 = sens[0, c], sens[1, c], sens[2, c]
        f0 = a00 * d0 + a01 * d1 + a02 * d2
        f1 = a10 * d0 + a11 * d1 + a12 * d2
        f2 = a20 * d0 + a21 * d1 + a22 * d2
        if c >= 3:
            p0 = phi[c - 3, which, k, 0]
            p1 = phi[c - 3, which, k, 1]
            p2 = phi[c - 3, which, k, 2]
            f0 += g01 * p1 + g02 * p2
            f1 += g10 * p0 + g12 * p2
            f2 += g20 * p0 + g21 * p1
        fs[0, c] = f0
        fs[1, c] = f1
        fs[2, c] = f2


@njit(cache=False)
def curvature_and_jacobian(eta, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, omega, jac):
    """omega_{1,2} at the sensors and its exact derivative in eta = [omega_init, kappa_c].

    The variational equations of (6) are integrated with the same Runge-Kutta stages as u itself,
    so the Jacobian is exact for the discrete model; integration stops after the deepest sensor.

    Parameters
    ----------
    eta : ndarray, shape (3 + P,)
        [omega_init (1/mm), kappa_c].
    phi, h, n_steps : a :class:`Grid`'s ``phi``, ``h`` and ``n_steps``.
    b : ndarray, shape (3,)
        Stiffness [EI, EI, GJ].
    sens_step : ndarray of int, shape (m,)
        Grid step holding each sensor (sorted, non-decreasing).
    sens_theta : ndarray, shape (m,)
        Its position within the step, in [0, 1].
    phi_sens : ndarray, shape (P, m, 3)
        The intrinsic basis at the sensors.
    omega : ndarray, shape (2 m,), output
        omega_1, omega_2 of sensor j at rows 2 j, 2 j + 1 (1/mm).
    jac : ndarray, shape (2 m, 3 + P), output
        d omega / d eta.
    """
    if eta.size == 4:
        # the single layer of eq. (2), the lie-group default: with the column count a constant the
        # compiler unrolls and vectorizes the sensitivity loops (~1.4x faster, the same arithmetic)
        _curvature_and_jacobian(eta, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, omega, jac, 4)
    else:
        _curvature_and_jacobian(eta, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, omega, jac, eta.size)


@njit(cache=False, inline="always")
def _curvature_and_jacobian(eta, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, omega, jac, n):
    # the body of curvature_and_jacobian, for n = eta.size columns
    p = n - 3
    kc = eta[3:]
    u = np.empty(3)
    sens = np.zeros((3, n))
    w0 = np.empty(3)
    for j in range(3):
        w0[j] = 0.0
        for i in range(p):
            w0[j] += kc[i] * phi[i, 1, 0, j]
        u[j] = eta[j] - w0[j]
        sens[j, j] = 1.0
        for i in range(p):
            sens[j, 3 + i] = -phi[i, 1, 0, j]
    m = sens_step.size
    last = sens_step[m - 1] if m > 0 else -1
    k1 = np.empty(3)
    k2 = np.empty(3)
    k3 = np.empty(3)
    k4 = np.empty(3)
    s1 = np.empty((3, n))
    s2 = np.empty((3, n))
    s3 = np.empty((3, n))
    s4 = np.empty((3, n))
    ut = np.empty(3)
    st = np.empty((3, n))
    un = np.empty(3)
    sn = np.empty((3, n))
    w0m = np.empty(3)
    w0b = np.empty(3)
    bi = 1.0 / b
    _w0(phi, kc, 1, 0, w0)
    _f_aug(u, sens, w0, phi, 1, 0, b, bi, k1, s1)
    jsens = 0
    for k in range(last + 1):
        _w0(phi, kc, 0, k, w0m)
        _w0(phi, kc, 1, k + 1, w0b)
        for j in range(3):
            ut[j] = u[j] + 0.5 * h * k1[j]
            for c in range(n):
                st[j, c] = sens[j, c] + 0.5 * h * s1[j, c]
        _f_aug(ut, st, w0m, phi, 0, k, b, bi, k2, s2)
        for j in range(3):
            ut[j] = u[j] + 0.5 * h * k2[j]
            for c in range(n):
                st[j, c] = sens[j, c] + 0.5 * h * s2[j, c]
        _f_aug(ut, st, w0m, phi, 0, k, b, bi, k3, s3)
        for j in range(3):
            ut[j] = u[j] + h * k3[j]
            for c in range(n):
                st[j, c] = sens[j, c] + h * s3[j, c]
        _f_aug(ut, st, w0b, phi, 1, k + 1, b, bi, k4, s4)
        for j in range(3):
            un[j] = u[j] + h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            for c in range(n):
                sn[j, c] = sens[j, c] + h / 6.0 * (s1[j, c] + 2.0 * s2[j, c] + 2.0 * s3[j, c] + s4[j, c])
        # derivative at the step's end: the next step's first stage
        _f_aug(un, sn, w0b, phi, 1, k + 1, b, bi, k2, s2)
        while jsens < m and sens_step[jsens] == k:
            th = sens_theta[jsens]
            for comp in range(2):
                val = _hermite(th, h, u[comp], un[comp], k1[comp], k2[comp])
                for i in range(p):
                    val += kc[i] * phi_sens[i, jsens, comp]
                omega[2 * jsens + comp] = val
                for c in range(n):
                    d = _hermite(th, h, sens[comp, c], sn[comp, c], s1[comp, c], s2[comp, c])
                    if c >= 3:
                        d += phi_sens[c - 3, jsens, comp]
                    jac[2 * jsens + comp, c] = d
            jsens += 1
        for j in range(3):
            u[j] = un[j]
            k1[j] = k2[j]
            for c in range(n):
                sens[j, c] = sn[j, c]
                s1[j, c] = s2[j, c]


@njit(cache=False)
def solve_into(w_init, kc, phi, h, n_steps, b, r0, w, w0n, frames, pos):
    """:func:`solve_kernel` into given arrays ``w, w0n, frames, pos`` (a compiled caller's own buffers)."""
    for i in range(3):
        pos[0, i] = 0.0
    wa = np.empty(3)
    wm = np.empty(3)
    wb = np.empty(3)
    g = np.empty(3)
    omega = np.empty(3)
    e = np.empty((3, 3))
    b0, b1, b2 = b[0], b[1], b[2]
    i0, i1, i2 = 1.0 / b0, 1.0 / b1, 1.0 / b2
    _w0(phi, kc, 1, 0, wa)
    x0, x1, x2 = w_init[0] - wa[0], w_init[1] - wa[1], w_init[2] - wa[2]
    k10, k11, k12 = _fs(x0, x1, x2, wa[0], wa[1], wa[2], b0, b1, b2, i0, i1, i2)
    for j in range(3):
        w0n[0, j] = wa[j]
        w[0, j] = w_init[j]
        for i in range(3):
            frames[0, i, j] = r0[i, j]
    hh = 0.5 * h
    h6 = h / 6.0
    c = math.sqrt(3.0) / 12.0 * h * h
    for k in range(n_steps):
        _w0(phi, kc, 0, k, wm)
        _w0(phi, kc, 1, k + 1, wb)
        m0, m1, m2 = wm[0], wm[1], wm[2]
        k20, k21, k22 = _fs(x0 + hh * k10, x1 + hh * k11, x2 + hh * k12, m0, m1, m2, b0, b1, b2, i0, i1, i2)
        k30, k31, k32 = _fs(x0 + hh * k20, x1 + hh * k21, x2 + hh * k22, m0, m1, m2, b0, b1, b2, i0, i1, i2)
        k40, k41, k42 = _fs(x0 + h * k30, x1 + h * k31, x2 + h * k32, wb[0], wb[1], wb[2], b0, b1, b2, i0, i1, i2)
        y0 = x0 + h6 * (k10 + 2.0 * k20 + 2.0 * k30 + k40)
        y1 = x1 + h6 * (k11 + 2.0 * k21 + 2.0 * k31 + k41)
        y2 = x2 + h6 * (k12 + 2.0 * k22 + 2.0 * k32 + k42)
        n0, n1_, n2 = _fs(y0, y1, y2, wb[0], wb[1], wb[2], b0, b1, b2, i0, i1, i2)
        w0n[k + 1, 0], w0n[k + 1, 1], w0n[k + 1, 2] = wb[0], wb[1], wb[2]
        w[k + 1, 0], w[k + 1, 1], w[k + 1, 2] = y0 + wb[0], y1 + wb[1], y2 + wb[2]
        # omega at the two Gauss points of the step
        _w0(phi, kc, 2, k, g)
        p0 = _hermite(GAUSS_1, h, x0, y0, k10, n0) + g[0]
        p1 = _hermite(GAUSS_1, h, x1, y1, k11, n1_) + g[1]
        p2 = _hermite(GAUSS_1, h, x2, y2, k12, n2) + g[2]
        _w0(phi, kc, 3, k, g)
        q0 = _hermite(GAUSS_2, h, x0, y0, k10, n0) + g[0]
        q1 = _hermite(GAUSS_2, h, x1, y1, k11, n1_) + g[1]
        q2 = _hermite(GAUSS_2, h, x2, y2, k12, n2) + g[2]
        # fourth-order Magnus: Omega = h/2 (w_g1 + w_g2) + sqrt(3) h^2 / 12 (w_g1 x w_g2)
        omega[0] = hh * (p0 + q0) + c * (p1 * q2 - p2 * q1)
        omega[1] = hh * (p1 + q1) + c * (p2 * q0 - p0 * q2)
        omega[2] = hh * (p2 + q2) + c * (p0 * q1 - p1 * q0)
        _expm_so3(omega, e)
        for i in range(3):
            f0, f1, f2 = frames[k, i, 0], frames[k, i, 1], frames[k, i, 2]
            frames[k + 1, i, 0] = f0 * e[0, 0] + f1 * e[1, 0] + f2 * e[2, 0]
            frames[k + 1, i, 1] = f0 * e[0, 1] + f1 * e[1, 1] + f2 * e[2, 1]
            frames[k + 1, i, 2] = f0 * e[0, 2] + f1 * e[1, 2] + f2 * e[2, 2]
        # r' = t = R e3, t' = R (w x e3) = R [w2, -w1, 0]: end-point corrected trapezoid (4th order)
        for i in range(3):
            ta = frames[k, i, 2]
            tb = frames[k + 1, i, 2]
            dta = frames[k, i, 0] * w[k, 1] - frames[k, i, 1] * w[k, 0]
            dtb = frames[k + 1, i, 0] * w[k + 1, 1] - frames[k + 1, i, 1] * w[k + 1, 0]
            pos[k + 1, i] = pos[k, i] + hh * (ta + tb) + h * h / 12.0 * (dta - dtb)
        x0, x1, x2 = y0, y1, y2
        k10, k11, k12 = n0, n1_, n2

