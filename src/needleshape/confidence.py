"""Confidence spheres of a Gaussian position error: the radius that holds it with probability p.

For an error x ~ N(0, S) in R^3, |x|^2 = sum_i lambda_i z_i^2 with lambda_i the eigenvalues of S
and z_i independent standard normals: a generalized chi-square variable, whose quantile has no
closed form. :func:`sphere_radius` uses Pearson's three-moment approximation: |x|^2 is matched in
mean, variance and skewness by a + b chi^2_h with

    c_k = sum_i lambda_i^k,   b = c_3 / c_2,   h = c_2^3 / c_3^2,   a = c_1 - b h,

which is exact when one eigenvalue is non-zero (h = 1) and when all are equal (h = 3), and within
about 1 % of the exact 95 % quantile between (``tests/test_confidence.py`` checks it against Monte
Carlo over eigenvalue ratios). chi^2_h quantiles for h in [1, 3] come from a table, so a radius
costs a few microseconds.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

__all__ = ["sphere_radius", "chi2_quantile"]

_H = np.linspace(1.0, 3.0, 401)


@lru_cache(maxsize=8)
def _table(p: float) -> np.ndarray:
    return chi2.ppf(p, _H)


def chi2_quantile(p: float, dof: float) -> float:
    """Quantile ``p`` of chi-square with ``dof`` in [1, 3] degrees of freedom (tabulated, linear in dof)."""
    return float(np.interp(dof, _H, _table(float(p))))


def sphere_radius(covariance: np.ndarray, p: float = 0.95) -> float:
    """Radius r with P(|x| <= r) = p for x ~ N(0, covariance) in R^3 (or R^2, R^1).

    Parameters
    ----------
    covariance : ndarray, shape (d, d), d <= 3
        Symmetric positive semi-definite (mm^2 for mm).
    p : float
        Probability in (0, 1).

    Returns
    -------
    float
        The radius (0 for a zero covariance; NaN for a non-finite one).
    """
    s = np.asarray(covariance, dtype=float)
    if not np.all(np.isfinite(s)):
        return math.nan
    lam = np.clip(np.linalg.eigvalsh(0.5 * (s + s.T)), 0.0, None)
    c1 = float(lam.sum())
    if c1 <= 0.0:
        return 0.0
    lam = lam / c1  # scale-free moments
    c2 = float(lam @ lam)
    c3 = float(lam @ (lam * lam))
    b = c3 / c2
    h = min(max(c2**3 / c3**2, 1.0), 3.0)
    a = 1.0 - b * h
    q = a + b * (chi2_quantile(p, h) if 0.0 < p < 1.0 and h <= 3.0 else float(chi2.ppf(p, h)))
    return math.sqrt(max(q, 0.0) * c1)
