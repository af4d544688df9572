"""Shape estimation: fit eta = [omega_init, kappa_c] to the FBG curvatures (eq. 9).

The residual of AA j is sqrt(weight_j) * (omega_{1,2}(s_j) - omega^m_{j,1,2}); the cost is half the
sum of squares. The Jacobian is exact for the discrete model: the variational equations of (6) are
integrated with the same Runge-Kutta stages as u itself. Two solvers give the same minimum:

- ``"numba"`` (default): a bounded Levenberg-Marquardt in compiled code, ~10 us per iteration;
- ``"scipy"``: :func:`scipy.optimize.least_squares` (trust-region reflective) with the same
  residuals and Jacobian, the reference path.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np
from numba import njit

from . import rod
from .errors import DepthError, EstimationError

#: Default bounds: |omega_init| <= 0.1 1/mm (radius 10 mm), 0 <= kappa_c <= 0.1 1/mm.
W_BOUND = 0.1
KC_BOUNDS = (0.0, 0.1)
#: Integration step inside the fit (mm); see :func:`estimate_shape`.
FIT_DS_MM = 2.0
#: Default optimiser tolerances: relative step of eta, relative decrease of the cost. 1e-7 of eta is
#: four orders below what 1 pm of interrogator noise moves it.
XTOL = 1e-7
FTOL = 1e-10
#: Absolute step (1/mm) below which eta has converged: 1e-8 1/mm moves a 100 mm needle's tip by
#: 0.05 um. Without it the weakly observable torsion omega_init[2] costs extra iterations.
XATOL = 1e-8
#: Weight of the prior rows added when fewer curvatures than free parameters are measured.
PRIOR_WEIGHT = 1e-3


@dataclass(frozen=True, eq=False)
class ShapeResult:
    """Everything a caller may want of one shape estimate.

    Attributes
    ----------
    method : str
        ``"lie-group"``, ``"interpolation"`` or ``"constant-curvature"``.
    depth_mm : float
        Insertion depth L.
    s_mm : ndarray, shape (N+1,)
        Arclength from the insertion point (0) to the tip (L).
    positions_mm : ndarray, shape (N+1, 3)
        Needle centreline in the insertion frame.
    frames : ndarray, shape (N+1, 3, 3)
        Body frames R(s).
    curvature : ndarray, shape (N+1, 3)
        omega(s), 1/mm.
    w_init : ndarray, shape (3,)
        Fitted omega(0), 1/mm (NaN for the baselines).
    kappa_c : ndarray, shape (n_params,)
        Intrinsic-curvature parameters, 1/mm (empty for the baselines).
    eta : ndarray
        [w_init, kappa_c], the optimisation vector.
    residuals : ndarray, shape (2 m,)
        Weighted residuals at the used AAs, ordered (AA, component), 1/mm.
    cost : float
        0.5 * sum(residuals**2).
    iterations : int
    converged : bool
    aa_index : ndarray of int
        0-based indices of the AAs in the fit (inserted, no lost peak, weight > 0), in arclength
        order; :attr:`aa_used` gives their 1-based numbers.
    aa_s_mm : ndarray, shape (m,)
        Their arclengths.
    measured : ndarray, shape (m, 2)
        The curvatures fitted, 1/mm.
    theta0_rad : float
    message : str
    intrinsic_curvature : ndarray, shape (N+1, 3), optional
        omega_0(s), 1/mm.
    tip_radius95_mm : float
        Radius of the sphere about the reported tip that holds the true tip with 95 % probability,
        counting calibration error, interrogator noise and model-form error (mm); NaN when the
        method computes none.
    """

    method: str
    depth_mm: float
    s_mm: np.ndarray
    positions_mm: np.ndarray
    frames: np.ndarray
    curvature: np.ndarray
    w_init: np.ndarray
    kappa_c: np.ndarray
    eta: np.ndarray
    residuals: np.ndarray
    cost: float
    iterations: int
    converged: bool
    aa_index: np.ndarray
    aa_s_mm: np.ndarray
    measured: np.ndarray
    theta0_rad: float = 0.0
    message: str = ""
    intrinsic_curvature: np.ndarray | None = field(default=None, repr=False)
    _fit: tuple | None = field(default=None, repr=False)  # what uncertainty() needs to linearise
    tip_radius95_mm: float = math.nan

    @property
    def tip_mm(self) -> np.ndarray:
        """Tip position [x, y, z] in mm."""
        return self.positions_mm[-1]

    @property
    def aa_used(self) -> np.ndarray:
        """1-based numbers of the AAs in the fit (as the needle file numbers them), arclength order."""
        return self.aa_index + 1

    def noise_uncertainty(self, sigma_per_mm: float | None = None) -> "ShapeUncertainty":
        """How much curvature noise alone moves eta and the shape (linearised, Gauss-Newton).

        This is *not* the error of the shape: calibration error and model-form error (tissue that
        does not follow eq. 2) are usually far larger (issue 10: ~1 um here against ~0.1 mm of
        calibration error alone). The error bar that counts them is :attr:`tip_radius95_mm`, which
        the default method (``needleshape.methods.DEFAULT_METHOD``) computes.

        Parameters
        ----------
        sigma_per_mm : float, optional
            Standard deviation of a measured curvature component at an AA of weight 1 (1/mm); the
            weights are taken as relative inverse variances. Default: estimated from the residuals,
            sqrt(2 cost / (2 m - n_free)), which needs more curvature components than free
            parameters (else give it: e.g. 1 pm of interrogator noise through the calibration).

        Returns
        -------
        ShapeUncertainty
            Covariance of eta, and of every point of the shape by linear propagation (central
            differences of the rod solution in eta).

        Notes
        -----
        A linearisation around the fit: it is honest for small noise and says nothing of model
        error (tissue that does not follow the intrinsic curvature of eq. 2).
        """
        if self._fit is None:
            raise EstimationError(f"the {self.method} method fits nothing: no uncertainty to propagate")
        return _uncertainty(self, sigma_per_mm)

    def uncertainty(self, sigma_per_mm: float | None = None) -> "ShapeUncertainty":
        """The former name of :meth:`noise_uncertainty` (curvature noise only; not the shape's error)."""
        return self.noise_uncertainty(sigma_per_mm)

    def params(self) -> dict:
        """JSON-ready summary (the CLI's ``--params-json``)."""
        return {
            "method": self.method,
            "depth_mm": self.depth_mm,
            "theta0_deg": math.degrees(self.theta0_rad),
            "kappa_c_per_mm": self.kappa_c.tolist(),
            "w_init_per_mm": self.w_init.tolist(),
            "cost": self.cost,
            "iterations": self.iterations,
            "converged": self.converged,
            "aa_used": [int(i) for i in self.aa_used],
            "tip_mm": self.tip_mm.tolist(),
            "tip_radius95_mm": self.tip_radius95_mm if math.isfinite(self.tip_radius95_mm) else None,
            "message": self.message,
        }


@dataclass(frozen=True, eq=False)
class ShapeUncertainty:
    """The scatter of one fit under curvature noise only (see :meth:`ShapeResult.noise_uncertainty`).

    Calibration and model-form error are not in it: see ``ShapeResult.tip_radius95_mm``.

    Attributes
    ----------
    sigma_per_mm : float
        Curvature noise of a unit-weight AA used (1/mm).
    sigma_estimated : bool
        True when it was estimated from the residuals.
    eta_covariance : ndarray, shape (3 + n_params, 3 + n_params)
        Covariance of eta; rows and columns of fixed parameters are 0.
    positions_covariance : ndarray, shape (N+1, 3, 3)
        Covariance of each point of the shape (mm^2).
    """

    sigma_per_mm: float
    sigma_estimated: bool
    eta_covariance: np.ndarray
    positions_covariance: np.ndarray

    @property
    def eta_std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.eta_covariance))

    @property
    def positions_std_mm(self) -> np.ndarray:
        """Standard deviation of x, y, z of each point, shape (N+1, 3)."""
        return np.sqrt(np.einsum("kii->ki", self.positions_covariance))

    @property
    def tip_std_mm(self) -> np.ndarray:
        """Standard deviation of the tip's x, y, z (mm)."""
        return self.positions_std_mm[-1]


def _uncertainty(res: "ShapeResult", sigma_per_mm: float | None) -> ShapeUncertainty:
    setup, step, theta, phi_sens, sqrtw, prior = res._fit
    grid, sg = setup.grid, setup.shape_grid
    free = setup.free
    x = res.eta
    m2 = 2 * step.size
    r = np.empty(m2)
    jac = np.empty((m2, x.size))
    residual_jacobian(x, grid.phi, grid.h, grid.n_steps, setup.stiffness, step, theta, phi_sens,
                      np.ascontiguousarray(res.measured), sqrtw, r, jac)
    jf = jac[:, free]
    info = jf.T @ jf + prior**2 * np.eye(free.size)
    estimated = sigma_per_mm is None
    if estimated:
        dof = m2 - free.size
        if dof <= 0:
            raise EstimationError(
                f"{m2} curvature components for {free.size} free parameters: the noise cannot be estimated "
                "from the residuals; give sigma_per_mm")
        sigma_per_mm = math.sqrt(2.0 * res.cost / dof)
    elif not (math.isfinite(sigma_per_mm) and sigma_per_mm >= 0):
        raise EstimationError(f"sigma_per_mm must be a non-negative number, got {sigma_per_mm}")
    cov_free = sigma_per_mm**2 * np.linalg.pinv(info)
    cov = np.zeros((x.size, x.size))
    cov[np.ix_(free, free)] = cov_free
    # d positions / d eta by central differences of the (smooth, nearly linear) rod solution
    dpos = np.empty((free.size, sg.n_steps + 1, 3))
    for i, c in enumerate(free):
        hstep = 1e-6 * max(abs(x[c]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[c] += hstep
        xm[c] -= hstep
        pp = rod.solve_kernel(xp[:3].copy(), xp[3:].copy(), sg.phi, sg.h, sg.n_steps, setup.stiffness, setup.r0)[3]
        pm = rod.solve_kernel(xm[:3].copy(), xm[3:].copy(), sg.phi, sg.h, sg.n_steps, setup.stiffness, setup.r0)[3]
        dpos[i] = (pp - pm) / (2 * hstep)
    pcov = np.einsum("ika,ij,jkb->kab", dpos, cov_free, dpos)
    return ShapeUncertainty(float(sigma_per_mm), estimated, cov, pcov)


# ---------------------------------------------------------------------- kernels
# inline="always" on residual_jacobian and _lm: numba links a compiled callee into each caller and
# re-optimizes it there, so every wrapper level re-optimizes the rod's kernel once more; inlined,
# the first run compiles ~10% faster (same code, bitwise-same results, same hot-path speed)
@njit(cache=True, inline="always")
def residual_jacobian(eta, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, meas, sqrtw, r, jac):
    """Weighted residuals (2m,) and their exact Jacobian (2m, 3+P) into ``r`` and ``jac``.

    The rod gives omega_{1,2} at the sensors and d omega / d eta
    (:func:`needleshape.rod.curvature_and_jacobian`); the fit weights them, residual of AA j
    component c at row 2 j + c. Sensors must be sorted by ``sens_step``.
    """
    rod.curvature_and_jacobian(eta, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, r, jac)
    n = eta.size
    for q in range(r.size):
        w = sqrtw[q // 2]
        r[q] = w * (r[q] - meas[q // 2, q % 2])
        for c in range(n):
            jac[q, c] = w * jac[q, c]


@njit(cache=True, inline="always")
def _lm(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, meas, sqrtw,
        max_iter, xtol, ftol, use_cache, pred_cache, jac_cache):
    """Bounded Levenberg-Marquardt; returns x, r, cost, iterations, status (1 converged, 0 not),
    and the weighted model prediction and Jacobian at x (:func:`_lm_into` into new arrays)."""
    n = x0.size
    m2 = 2 * sens_step.size
    x = np.empty(n)
    r = np.empty(m2)
    jac = np.empty((m2, n))
    pred = np.empty(m2)
    cost, it, status = _lm_into(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta, phi_sens,
                                meas, sqrtw, max_iter, xtol, ftol, use_cache, pred_cache, jac_cache, x, r, jac, pred)
    return x, r, cost, it, status, pred, jac


@njit(cache=True, inline="always")
def _solve_small(a, g, out):
    """out = solve(a, -g) for the fit's small (n <= ~10) damped normal equations, overwriting a.

    LU with partial pivoting, as LAPACK's getrf/getrs, written out: a LAPACK call from compiled
    code costs ~0.6 us of copies and checks per solve, three solves per warm-started sample. The
    results agree with LAPACK's to rounding (OpenBLAS sums in another order, with fused
    multiply-adds), ~1e-16 relative in eta (tests/test_estimate.py pins the fit against the
    LAPACK path). A zero pivot (the damping keeps the matrix regular; not seen in practice) gives
    a NaN step, which the fit rejects: it ends unconverged instead of raising.
    """
    n = g.size
    for i in range(n):
        out[i] = -g[i]
    for c in range(n):
        p = c
        best = abs(a[c, c])
        for i in range(c + 1, n):
            v = abs(a[i, c])
            if v > best:
                best = v
                p = i
        if p != c:
            for j in range(n):
                t = a[c, j]
                a[c, j] = a[p, j]
                a[p, j] = t
            t = out[c]
            out[c] = out[p]
            out[p] = t
        piv = a[c, c]
        if piv == 0.0:
            for i in range(n):
                out[i] = math.nan
            return
        for i in range(c + 1, n):
            f = a[i, c] / piv
            for j in range(c + 1, n):
                a[i, j] -= f * a[c, j]
            out[i] -= f * out[c]
    for i in range(n - 1, -1, -1):
        acc = out[i]
        for j in range(i + 1, n):
            acc -= a[i, j] * out[j]
        out[i] = acc / a[i, i]


@njit(cache=True, inline="always")
def _lm_into(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, meas, sqrtw,
             max_iter, xtol, ftol, use_cache, pred_cache, jac_cache, x, r, jac, pred):
    """Bounded Levenberg-Marquardt into ``x`` (3+P,), ``r`` (2m,), ``jac`` (2m, 3+P) and ``pred`` (2m,):
    the solution, its weighted residuals, their Jacobian and the weighted model prediction.
    Returns cost, iterations, status (1 converged, 0 not).

    The model's prediction and Jacobian do not depend on the measurements, so a stream that
    starts from the previous sample's x passes them in (``use_cache``) and skips a whole
    evaluation: exactly, not as an approximation. ``pred_cache`` and ``jac_cache`` may be the
    arrays ``pred`` and ``jac`` themselves (read before written).
    """
    n = x0.size
    m2 = 2 * sens_step.size
    nf = free.size
    xc = np.minimum(np.maximum(x0, lo), hi)
    for i in range(n):
        x[i] = xc[i]
    xp = xc  # prior centre (x moves, xc does not)
    if use_cache:
        for q in range(m2):
            r[q] = pred_cache[q] - sqrtw[q // 2] * meas[q // 2, q % 2]
            for c in range(n):
                jac[q, c] = jac_cache[q, c]
    else:
        residual_jacobian(x, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, meas, sqrtw, r, jac)
    cost = 0.5 * np.dot(r, r)
    lam = 1e-6  # near-linear problem: start close to Gauss-Newton, back off on failure
    rn = np.empty(m2)
    jn = np.empty((m2, n))
    xn = np.empty(n)
    a = np.empty((nf, nf))
    am = np.empty((nf, nf))
    g = np.empty(nf)
    step = np.empty(nf)
    it = 0
    status = 0
    while it < max_iter:
        it += 1
        for i in range(nf):
            g[i] = 0.0
        for i in range(nf):
            ci = free[i]
            for q in range(m2):
                g[i] += jac[q, ci] * r[q]
            for j in range(nf):
                cj = free[j]
                acc = 0.0
                for q in range(m2):
                    acc += jac[q, ci] * jac[q, cj]
                a[i, j] = acc
            a[i, i] += prior_w * prior_w
            g[i] += prior_w * prior_w * (x[ci] - xp[ci])
        accepted = False
        while lam < 1e12:
            for i in range(nf):
                for j in range(nf):
                    am[i, j] = a[i, j]
            for i in range(nf):
                am[i, i] += lam * a[i, i] + 1e-30
            _solve_small(am, g, step)
            sn2 = 0.0
            xs2 = 0.0
            for i in range(nf):
                sn2 += step[i] ** 2
                xs2 += x[free[i]] ** 2
            if math.sqrt(sn2) <= xtol * math.sqrt(xs2) + XATOL:
                # the next step would not move x: converged (evaluating it would only see round-off)
                status = 1
                accepted = True
                break
            for i in range(n):
                xn[i] = x[i]
            for i in range(nf):
                ci = free[i]
                v = x[ci] + step[i]
                xn[ci] = min(max(v, lo[ci]), hi[ci])
            residual_jacobian(xn, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, meas, sqrtw, rn, jn)
            costn = 0.5 * np.dot(rn, rn)
            pr = 0.0
            pr0 = 0.0
            for i in range(nf):
                ci = free[i]
                pr += (xn[ci] - xp[ci]) ** 2
                pr0 += (x[ci] - xp[ci]) ** 2
            costn_tot = costn + 0.5 * prior_w * prior_w * pr
            cost_tot = cost + 0.5 * prior_w * prior_w * pr0
            if costn_tot <= cost_tot:
                dx = 0.0
                xs = 0.0
                for i in range(n):
                    dx += (xn[i] - x[i]) ** 2
                    xs += x[i] ** 2
                decrease = cost_tot - costn_tot
                # element loops, not slice assignments: those pull numba's shape-mismatch error
                # machinery into the compiled code (seconds of compilation)
                for i in range(n):
                    x[i] = xn[i]
                for q in range(m2):
                    r[q] = rn[q]
                    for c in range(n):
                        jac[q, c] = jn[q, c]
                cost = costn
                lam = max(lam / 10.0, 1e-12)
                accepted = True
                if math.sqrt(dx) <= xtol * math.sqrt(xs) + XATOL or decrease <= ftol * cost_tot or costn <= 1e-36:
                    status = 1
                break
            lam *= 10.0
        if not accepted:
            status = 0  # no descent found even with a tiny step
            break
        if status == 1:
            break
    for q in range(m2):
        pred[q] = r[q] + sqrtw[q // 2] * meas[q // 2, q % 2]
    return cost, it, status


@njit(cache=True)
def _fit_and_shape(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, kappa, order,
                   sqrtw, max_iter, xtol, ftol, use_cache, pred_cache, jac_cache, shape_phi, shape_h, shape_n, r0):
    """The whole hot path in one compiled call: gather the AAs' curvatures, fit, solve the rod
    (:func:`_fit_and_shape_into` into new arrays).

    Returns status -1 (and nothing else of use) when a gathered curvature is not finite: the caller
    then leaves that AA out and calls again.
    """
    m = order.size
    n = x0.size
    n1 = shape_n + 1
    x = np.empty(n)
    r = np.empty(2 * m)
    pred = np.empty(2 * m)
    jac = np.empty((2 * m, n))
    w = np.empty((n1, 3))
    w0n = np.empty((n1, 3))
    frames = np.empty((n1, 3, 3))
    pos = np.empty((n1, 3))
    meas = np.empty((m, 2))
    cost, it, status = _fit_and_shape_into(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta,
                                           phi_sens, kappa, order, sqrtw, max_iter, xtol, ftol, use_cache,
                                           pred_cache, jac_cache, shape_phi, shape_h, shape_n, r0,
                                           x, r, pred, jac, w, w0n, frames, pos, meas)
    if status == -1:
        e1 = np.empty(0)
        e2 = np.empty((0, 0))
        return (x0, e1, 0.0, 0, -1, e1, e2, e2, e2, np.empty((0, 3, 3)), e2, meas)
    return x, r, cost, it, status, pred, jac, w, w0n, frames, pos, meas


@njit(cache=True)
def _fit_and_shape_into(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta, phi_sens, kappa,
                        order, sqrtw, max_iter, xtol, ftol, use_cache, pred_cache, jac_cache, shape_phi, shape_h,
                        shape_n, r0, x, r, pred, jac, w, w0n, frames, pos, meas):
    """:func:`_fit_and_shape` into given arrays (shapes as its results); returns cost, iterations,
    status (-1: a gathered curvature is not finite, nothing computed).

    A stream passes the previous fit's ``pred``, ``jac`` as ``pred_cache``, ``jac_cache`` and may
    pass the same arrays as ``pred``, ``jac``: no new arrays per sample for the warm start.
    """
    m = order.size
    for i in range(m):
        for c in range(2):
            v = kappa[order[i], c]
            if not math.isfinite(v):
                return 0.0, 0, -1
            meas[i, c] = v
    cost, it, status = _lm_into(x0, free, lo, hi, prior_w, phi, h, n_steps, b, sens_step, sens_theta, phi_sens,
                                meas, sqrtw, max_iter, xtol, ftol, use_cache, pred_cache, jac_cache, x, r, jac, pred)
    rod.solve_into(x[:3].copy(), x[3:].copy(), shape_phi, shape_h, shape_n, b, r0, w, w0n, frames, pos)
    return cost, it, status


# ---------------------------------------------------------------------- problem set-up
@dataclass(frozen=True, eq=False)
class _Setup:
    """Everything of a fit that depends on the depth but not on the sample (cached by streams)."""

    depth_mm: float
    grid: rod.Grid  # the fit's grid
    shape_grid: rod.Grid  # the output's grid
    n_params: int
    order: np.ndarray  # inserted, usable AAs (weight > 0) sorted by arclength
    aa_s: np.ndarray
    step: np.ndarray
    theta: np.ndarray
    phi_sens: np.ndarray  # (n_params, m, 3)
    sqrtw: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    free: np.ndarray
    stiffness: np.ndarray
    r0: np.ndarray
    theta0_rad: float


def select_aas(needle, depth_mm: float, weights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The AAs a fit at ``depth_mm`` uses: inserted and of weight > 0, sorted by arclength.

    Returns
    -------
    index : ndarray of int
        0-based AA indices.
    s_mm : ndarray
        Their arclengths.
    weight : ndarray
        Their weights (the given ones, else the needle's, else 1).

    Raises
    ------
    DepthError
        Depth not > 0, beyond the needle, or no AA inserted.
    EstimationError
        Bad weights, or every inserted AA has weight 0.
    """
    if not (isinstance(depth_mm, (int, float, np.floating)) and math.isfinite(depth_mm) and depth_mm > 0):
        raise DepthError(f"insertion depth must be > 0 mm, got {depth_mm}")
    if depth_mm > needle.length_mm:
        raise DepthError(f"insertion depth {depth_mm} mm exceeds the needle length {needle.length_mm} mm")
    inserted = needle.inserted(depth_mm)
    if not inserted.any():
        raise DepthError(
            f"no active area is inside the tissue at depth {depth_mm} mm "
            f"(AAs at {needle.aa_from_tip_mm.tolist()} mm from the tip)")
    if weights is None:
        weights = needle.weights
    else:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != (needle.n_aa,) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
            raise EstimationError(f"weights must be {needle.n_aa} non-negative numbers, got {weights.tolist()}")
    w = np.ones(needle.n_aa) if weights is None else weights
    usable = inserted & (w > 0)
    if not usable.any():
        raise EstimationError(f"every inserted AA has weight 0 at depth {depth_mm} mm")
    idx = np.flatnonzero(usable)
    s = needle.aa_s_mm(depth_mm)[idx]
    order = np.argsort(s, kind="stable")
    return idx[order], s[order], w[idx[order]]


def _setup(needle, depth_mm: float, *, ds_mm: float, fit_ds_mm: float | None, intrinsic, weights, bounds,
           kappa_c, theta0_deg: float) -> _Setup:
    idx, s, w = select_aas(needle, depth_mm, weights)
    if not (math.isfinite(ds_mm) and ds_mm > 0):
        raise EstimationError(f"integration step must be > 0 mm, got {ds_mm}")
    intrinsic = rod.SingleLayer(depth_mm) if intrinsic is None else intrinsic
    fit_ds = ds_mm if fit_ds_mm is None else min(fit_ds_mm, depth_mm / 2)
    shape_grid = rod.make_grid(depth_mm, ds_mm, intrinsic)
    grid = shape_grid if fit_ds == ds_mm else rod.make_grid(depth_mm, fit_ds, intrinsic)
    step = np.minimum((s / grid.h).astype(np.int64), grid.n_steps - 1)
    theta = s / grid.h - step
    phi_sens = np.ascontiguousarray(np.asarray(intrinsic.basis(s), float))
    p = intrinsic.n_params
    if bounds is None:
        lo = np.r_[np.full(3, -W_BOUND), np.full(p, KC_BOUNDS[0])]
        hi = np.r_[np.full(3, W_BOUND), np.full(p, KC_BOUNDS[1])]
    else:
        try:
            lo, hi = (np.broadcast_to(np.asarray(v, float), (3 + p,)).copy() for v in bounds)
        except (ValueError, TypeError):
            raise EstimationError(f"bounds must be (lower, upper), each a number or {3 + p} numbers") from None
        if np.any(lo > hi):
            raise EstimationError("lower bounds exceed upper bounds")
    free = np.arange(3 + p)
    if kappa_c is not None:
        kc = np.atleast_1d(np.asarray(kappa_c, float))
        if kc.shape != (p,) or not np.all(np.isfinite(kc)):
            raise EstimationError(f"kappa_c must be {p} finite value(s), got {kc.tolist()}")
        lo[3:] = hi[3:] = kc
        free = np.arange(3)
    theta0_rad = math.radians(theta0_deg)
    return _Setup(float(depth_mm), grid, shape_grid, p, idx, s, step, theta, phi_sens, np.sqrt(w),
                  lo, hi, free, np.ascontiguousarray(needle.stiffness), rod.rot_x(theta0_rad), theta0_rad)


_NO_CACHE = (np.empty(0), np.empty((0, 0)))


def _fit_outputs(n: int, m2: int, n1: int) -> tuple:
    """New arrays for :func:`_fit_and_shape_into`: x, r, pred, jac, w, w0n, frames, pos, meas."""
    w, w0n, pos = np.empty((3, n1, 3))  # one allocation, three contiguous rows
    return (np.empty(n), np.empty(m2), np.empty(m2), np.empty((m2, n)), w, w0n, np.empty((n1, 3, 3)), pos,
            np.empty((m2 // 2, 2)))


_RESULT_FIELDS = tuple(f.name for f in fields(ShapeResult))


def _new_result(template: dict, **values) -> ShapeResult:
    """A ShapeResult of the fields in ``template`` (all of them, in order) updated by ``values``.

    The frozen dataclass's ``__init__`` spends ~6 us of a ~50 us lie-group update in one
    ``object.__setattr__`` per field; a stream builds a result per sample and most fields are the
    same for every sample of a depth. ShapeResult has no ``__post_init__`` to skip.
    """
    d = template.copy()
    d.update(values)
    res = object.__new__(ShapeResult)
    object.__setattr__(res, "__dict__", d)
    return res


def _solve(setup: _Setup, needle, curvatures, x0, solver: str, max_iter: int, xtol: float, ftol: float,
           cache: tuple | None = None) -> tuple[ShapeResult, tuple | None]:
    """One fit; ``cache`` = (x, pred, jac) of the previous fit on the same setup (streams)."""
    kappa = np.ascontiguousarray(curvatures, dtype=float)
    if kappa.shape != (needle.n_aa, 2):
        raise EstimationError(f"curvatures have shape {kappa.shape}, expected ({needle.n_aa}, 2) (AAs x [w1, w2])")
    if solver not in ("numba", "scipy"):
        raise EstimationError(f"unknown solver {solver!r} (numba or scipy)")
    aa, step, theta, phi_sens, sqrtw, aa_s = setup.order, setup.step, setup.theta, setup.phi_sens, setup.sqrtw, setup.aa_s
    note = ""
    cached = cache is not None and cache[0] is x0
    if cached:
        x = x0  # our own previous solution: already checked
    elif x0 is None:
        x = None  # from the measurements, below
    else:
        x = np.asarray(x0, dtype=float)
        if x.shape != (3 + setup.n_params,) or not np.isfinite(x).all():
            raise EstimationError(f"x0 must be {3 + setup.n_params} finite numbers")
    lo, hi, free = setup.lo, setup.hi, setup.free
    grid, sg = setup.grid, setup.shape_grid

    def run(x, aa, step, theta, phi_sens, sqrtw, prior, use):
        pc, jc = (cache[1], cache[2]) if use else _NO_CACHE
        m2, n = 2 * aa.size, x.size
        out = _fit_outputs(n, m2, sg.n_steps + 1)
        xo, r, pred, jac, w, w0n, frames, pos, meas = out
        cost, it, status = _fit_and_shape_into(x, free, lo, hi, prior, grid.phi, grid.h, grid.n_steps, setup.stiffness,
                                               step, theta, phi_sens, kappa, aa, sqrtw, max_iter, xtol, ftol, use, pc,
                                               jc, sg.phi, sg.h, sg.n_steps, setup.r0, *out)
        return xo, r, cost, it, status, pred, jac, w, w0n, frames, pos, meas

    prior = PRIOR_WEIGHT if 2 * aa.size < free.size else 0.0
    out = None
    if solver == "numba" and x is not None:
        # the common case, a warm start: straight to the compiled kernel, which checks the curvatures
        out = run(x, aa, step, theta, phi_sens, sqrtw, prior, cached)
        if out[4] == -1:
            out = None  # a lost peak: the general path below leaves that AA out
    if out is None:
        good = np.isfinite(kappa[aa]).all(axis=1)
        if not good.any():
            raise EstimationError(f"no usable active area at depth {setup.depth_mm} mm: every inserted AA has a lost peak")
        if not good.all():
            note = f"AA {', '.join(str(i + 1) for i in aa[~good])} left out (lost peak)"
            aa, step, theta, sqrtw, aa_s = aa[good], step[good], theta[good], sqrtw[good], aa_s[good]
            phi_sens = np.ascontiguousarray(phi_sens[:, good])
            prior = PRIOR_WEIGHT if 2 * aa.size < free.size else 0.0
        if x is None:
            mean = kappa[aa].mean(axis=0)
            x = np.full(3 + setup.n_params, abs(mean[0]) + 1e-4)
            x[:3] = mean[0], mean[1], 0.0
        if solver == "numba":
            out = run(x, aa, step, theta, phi_sens, sqrtw, prior, cached and not note)
    if prior != 0.0:
        note = "; ".join(filter(None, [note, f"only {aa.size} AA(s) for {free.size} parameters: weak prior towards the start"]))
    new_cache = None
    if out is not None:
        x, r, cost, it, status, pred, jac, w, w0n, frames, pos, meas = out
        ok = status == 1
        if aa is setup.order:  # the full set of AAs: the next sample may start from this fit
            new_cache = (x, pred, jac)
    else:
        meas = np.ascontiguousarray(kappa[aa])
        x, r, cost, it, ok = _scipy_solve(np.clip(x, lo, hi), free, lo, hi, prior, grid, setup.stiffness, step, theta,
                                          phi_sens, meas, sqrtw, max_iter, xtol, ftol)
        w, w0n, frames, pos = rod.solve_kernel(x[:3].copy(), x[3:].copy(), sg.phi, sg.h, sg.n_steps,
                                               setup.stiffness, setup.r0)
    msg = "converged" if ok else "did not converge"
    if note:
        msg += f"; {note}"
    result = ShapeResult("lie-group", setup.depth_mm, sg.s_mm, pos, frames, w, x[:3], x[3:], x, r,
                         float(cost), int(it), bool(ok), aa, aa_s, meas, setup.theta0_rad, msg, w0n,
                         (setup, step, theta, phi_sens, sqrtw, prior))
    return result, new_cache


def estimate_shape(needle, curvatures, depth_mm: float, *, theta0_deg: float = 0.0, ds_mm: float = 0.5,
                   fit_ds_mm: float | None = FIT_DS_MM, intrinsic: rod.Intrinsic | None = None, weights=None,
                   x0=None, kappa_c=None, bounds=None, solver: str = "numba", max_iter: int = 100,
                   xtol: float = XTOL, ftol: float = FTOL) -> ShapeResult:
    """Fit eta = [omega_init, kappa_c] to the measured curvatures (eq. 9) and return the shape.

    Parameters
    ----------
    needle : Needle
    curvatures : array_like, shape (n_aa, 2)
        Measured (omega_1, omega_2) per AA in 1/mm (NaN rows: lost peaks, left out).
    depth_mm : float
        Insertion depth L; AAs with distance from the tip >= L are outside the tissue and unused.
    theta0_deg : float
        Initial rotation angle, R(0) = Rot_x(theta0).
    ds_mm : float
        Integration step of the returned shape.
    fit_ds_mm : float or None
        Integration step inside the fit (None: ``ds_mm``). The fit only needs omega at the AAs,
        which fourth-order Runge-Kutta gets to ~1e-10 relative at 2 mm (the default; the tests
        compare it with 0.25 mm), four times faster than at 0.5 mm.
    intrinsic : Intrinsic, optional
        Intrinsic curvature basis; default the single layer of eq. (2).
    weights : array_like, shape (n_aa,), optional
        Per-AA weights of the squared residuals; default the needle's, else equal.
    x0 : array_like, shape (3 + n_params,), optional
        Starting eta (e.g. the previous sample's ``result.eta``: a warm start).
    kappa_c : array_like, optional
        Fix kappa_c at these values and fit omega_init only (the paper's layered-tissue procedure).
    bounds : (lower, upper), optional
        Bounds on eta; default |omega_init| <= 0.1 1/mm, 0 <= kappa_c <= 0.1 1/mm.
    solver : {"numba", "scipy"}
    max_iter, xtol, ftol : optimiser controls (relative step and cost decrease tolerances).

    Returns
    -------
    ShapeResult

    Raises
    ------
    DepthError
        Depth <= 0, beyond the needle, or no AA inserted.
    EstimationError
        Wrong shapes, no usable AA, bad bounds or solver.
    """
    setup = _setup(needle, depth_mm, ds_mm=ds_mm, fit_ds_mm=fit_ds_mm, intrinsic=intrinsic, weights=weights,
                   bounds=bounds, kappa_c=kappa_c, theta0_deg=theta0_deg)
    return _solve(setup, needle, curvatures, x0, solver, max_iter, xtol, ftol)[0]


def _scipy_solve(x, free, lo, hi, prior, grid, b, step, theta, phi_sens, meas, sqrtw, max_iter, xtol, ftol):
    from scipy.optimize import least_squares

    m2 = 2 * step.size
    full = x.copy()
    start = x[free].copy()
    var = free[lo[free] < hi[free]]

    def both(z):
        full[free] = z
        r = np.empty(m2)
        jac = np.empty((m2, full.size))
        residual_jacobian(full, grid.phi, grid.h, grid.n_steps, b, step, theta, phi_sens, meas, sqrtw, r, jac)
        jf = jac[:, free]
        if prior:
            r = np.r_[r, prior * (z - start)]
            jf = np.vstack([jf, prior * np.eye(free.size)])
        return r, jf

    if var.size != free.size:
        raise EstimationError("a free parameter has equal lower and upper bounds")
    res = least_squares(lambda z: both(z)[0], start, jac=lambda z: both(z)[1], bounds=(lo[free], hi[free]),
                        method="trf", xtol=xtol, ftol=ftol, gtol=1e-15, max_nfev=max_iter)
    full[free] = res.x
    r = both(res.x)[0][:m2]
    return full.copy(), r, 0.5 * float(r @ r), int(res.nfev), res.status > 0


class _WarmFit:
    """A stream's warm start on one setup, with the kernel's arguments gathered once.

    Holds the previous fit's x and the model's prediction and Jacobian there (updated in place by
    each fit: no new arrays for them per sample), and everything of the result that depends on
    the setup only. :meth:`update` is :func:`_solve` for the case it covers, bitwise the same.
    """

    __slots__ = ("setup", "x", "pred", "jac", "head", "mid", "tail", "fit", "messages", "template", "shape", "n1")

    def __init__(self, setup: _Setup, x: np.ndarray, pred: np.ndarray, jac: np.ndarray, n_aa: int) -> None:
        # pred and jac are the stream's own (from _solve): updated in place from here on
        self.setup, self.x, self.pred, self.jac = setup, x, pred, jac
        grid, sg, aa = setup.grid, setup.shape_grid, setup.order
        prior = PRIOR_WEIGHT if 2 * aa.size < setup.free.size else 0.0
        self.head = (setup.free, setup.lo, setup.hi, prior, grid.phi, grid.h, grid.n_steps, setup.stiffness,
                     setup.step, setup.theta, setup.phi_sens)
        self.mid = (aa, setup.sqrtw, 100, XTOL, FTOL, True)
        self.tail = (sg.phi, sg.h, sg.n_steps, setup.r0)
        self.fit = (setup, setup.step, setup.theta, setup.phi_sens, setup.sqrtw, prior)
        note = f"; only {aa.size} AA(s) for {setup.free.size} parameters: weak prior towards the start" if prior else ""
        self.messages = ("did not converge" + note, "converged" + note)
        self.template = dict.fromkeys(_RESULT_FIELDS)
        self.template.update(method="lie-group", depth_mm=setup.depth_mm, s_mm=sg.s_mm, aa_index=aa,
                             aa_s_mm=setup.aa_s, theta0_rad=setup.theta0_rad, _fit=self.fit,
                             tip_radius95_mm=math.nan)
        self.shape = (n_aa, 2)
        self.n1 = sg.n_steps + 1

    def update(self, curvatures) -> ShapeResult | None:
        """The next sample's fit, or None when :func:`_solve` must take it (a lost peak, a bad shape)."""
        kappa = np.ascontiguousarray(curvatures, dtype=float)
        if kappa.shape != self.shape:
            return None
        x0, pred, jac = self.x, self.pred, self.jac
        m2 = pred.size
        x, r = np.empty(x0.size), np.empty(m2)
        w, w0n, pos = np.empty((3, self.n1, 3))
        frames, meas = np.empty((self.n1, 3, 3)), np.empty((m2 // 2, 2))
        cost, it, status = _fit_and_shape_into(x0, *self.head, kappa, *self.mid, pred, jac, *self.tail,
                                               x, r, pred, jac, w, w0n, frames, pos, meas)
        if status == -1:
            return None  # nothing was written: the warm start still holds
        self.x = x
        # _new_result without its keyword dictionary (~1 us of a sample)
        d = self.template.copy()
        d["positions_mm"] = pos
        d["frames"] = frames
        d["curvature"] = w
        d["w_init"] = x[:3]
        d["kappa_c"] = x[3:]
        d["eta"] = x
        d["residuals"] = r
        d["cost"] = cost
        d["iterations"] = it
        d["converged"] = status == 1
        d["measured"] = meas
        d["message"] = self.messages[status]
        d["intrinsic_curvature"] = w0n
        res = object.__new__(ShapeResult)
        object.__setattr__(res, "__dict__", d)
        return res


class ShapeEstimator:
    """Shape per sample for a stream: caches what each depth needs and warm-starts each fit.

    Parameters
    ----------
    needle : Needle
    ds_mm, fit_ds_mm, theta0_deg, weights, kappa_c : as :func:`estimate_shape`.
    intrinsic_for_depth : callable, optional
        ``depth_mm -> Intrinsic``; default the single layer of eq. (2).
    """

    def __init__(self, needle, *, ds_mm: float = 0.5, fit_ds_mm: float | None = FIT_DS_MM, theta0_deg: float = 0.0,
                 intrinsic_for_depth: Callable[[float], rod.Intrinsic] | None = None,
                 kappa_c=None, weights=None, cache_size: int = 64) -> None:
        self.needle = needle
        self._kw = dict(ds_mm=ds_mm, fit_ds_mm=fit_ds_mm, weights=weights, bounds=None, kappa_c=kappa_c,
                        theta0_deg=theta0_deg)
        self.intrinsic_for_depth = intrinsic_for_depth or rod.SingleLayer
        self._setups: OrderedDict[float, _Setup] = OrderedDict()
        self._cache_size = cache_size
        self.previous: ShapeResult | None = None
        self._cache: tuple | None = None  # (x, prediction, Jacobian) of the last fit
        self._cache_setup: _Setup | None = None
        self._warm: _WarmFit | None = None  # the same, ready for the next sample of that setup
        self._last: tuple = (None, None)  # (depth_mm, setup) of the last sample

    def _setup_for(self, depth_mm: float) -> _Setup:
        last_depth, last = self._last
        if depth_mm.__class__ is float and depth_mm == last_depth:  # a stream's usual case: the most recent entry
            return last
        key = round(float(depth_mm), 6)
        hit = self._setups.get(key)
        if hit is None:
            hit = _setup(self.needle, depth_mm, intrinsic=self.intrinsic_for_depth(depth_mm), **self._kw)
            self._setups[key] = hit
            if len(self._setups) > self._cache_size:
                self._setups.popitem(last=False)
        else:
            self._setups.move_to_end(key)
        self._last = (depth_mm, hit)
        return hit

    def update(self, curvatures, depth_mm: float) -> ShapeResult:
        """Estimate the shape of one sample, starting from the previous sample's eta."""
        setup = self._setup_for(depth_mm)
        warm = self._warm
        if warm is not None and warm.setup is setup:
            result = warm.update(curvatures)
            if result is not None:
                self.previous = result
                return result
            self._cache = (warm.x, warm.pred, warm.jac)
        prev = self.previous
        x0 = prev.eta if prev is not None and prev.eta.size == 3 + setup.n_params else None
        cache = self._cache if self._cache is not None and self._cache_setup is setup else None
        result, self._cache = _solve(setup, self.needle, curvatures, x0, "numba", 100, XTOL, FTOL, cache)
        self._cache_setup = setup
        self.previous = result
        self._warm = None if self._cache is None else _WarmFit(setup, *self._cache, self.needle.n_aa)
        return result

    def reset(self) -> None:
        """Forget the warm start (e.g. after a reference capture)."""
        self.previous = None
        self._cache = None
        self._warm = None
