"""The error bar's model-form scale, from imaged insertions of one's own tissue.

The default method's error bar (``tip_radius95_mm``, :mod:`needleshape.bayesian`) has two parts: the
readings' own error (interrogator noise, the stated calibration error, theta0's sd, the guide's give), taken
as stated, and a model-form part (how far the tissue's curvature profile may be from the regimes' pictures
where no AA reads it), whose size was set on the accuracy harness's simulated tissues. A tissue like none of
them may need a wider or a narrower one (docs/accuracy.md: the harness's truth G, a strain-stiffening tissue
that relaxes, holds its bar in 6 % of its large deflections). The cure is the one a user of this field applies
to any error model: check it on insertions with an independent truth (a camera, as in the paper's evaluation)
and scale it to them.

:func:`fit_error_bar_scale` finds the scale c of the model-form part from the trials' tip errors e_i (shape
minus truth) on the k_i components the truth observes (a camera's image plane sees y and z, not x). The bar's
covariance at scale c is R_i + c^2 M_i (R_i: the readings' part, M_i: the model-form part at c = 1,
:class:`needleshape.bayesian.TipCovariance`); the fit takes the error's size, not its direction, as Gaussian
of that covariance's mean variance,

    |e_i|^2 ~ v_i(c) chi^2(k_i),     v_i(c) = tr(R_i + c^2 M_i) / k_i + t^2   (traces over the observed components;
                                                                           t: the truth's own error per coordinate),

(an image's truth is not exact: the paper's camera resolves 0.18 mm per pixel and its extraction is good to
~0.2 mm, as much as the shape's error in the paper's setting, and a fit that did not know it would widen the
bar by it) because the 95 % bar is a sphere: it holds when the error is small enough, whichever way it points (a
likelihood of the full covariance lets one trial whose error points where the model-form part is thin demand
a huge scale). The harness's scale is the prior: log c ~ N(0, :data:`PRIOR_SD` ^2), so ten trials that happen to
fall within the readings' own error do not shrink the model-form part to nothing, and trials far outside it
widen it (docs/accuracy.md, item 16: scaled from 20 imaged insertions of each kind of insertion of the
harness's ten truth models, the 95 % bar holds in 92-97 % of each family's other insertions and 94-99 % of each
truth's, instead of 87-97 % and 59-100 % as tuned). c maximises the posterior;
its standard deviation is the jackknife's (leave one trial out). The fit also reports the bar's coverage before
(c = 1) and after (in-sample, and leave-one-out: each trial against the scale fitted on the others, what a new
insertion may expect). Conventions: ``docs/conventions.md`` (insertion frame).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from .bayesian import ERROR_BAR_SCALE_MAX, TipCovariance
from .errors import EstimationError

__all__ = ["ErrorBarFit", "fit_error_bar_scale", "tip_errors", "MIN_TRIALS", "SCALE_MIN", "PRIOR_SD"]

#: Fewest trials :func:`fit_error_bar_scale` takes: the jackknife and a leave-one-out coverage need three.
MIN_TRIALS = 3
#: The smallest scale the fit returns: a model-form part 1 % of the harness's says the readings' part alone holds.
SCALE_MIN = 0.01
#: The largest tip error and error-bar size taken (mm): a needle is at most a few hundred mm long.
MAX_ERROR_MM = 1e4
#: Prior standard deviation of log c about 0 (the harness's scale): a factor 1.65 either way at one sd. Set on the
#: harness's training seeds (10 imaged insertions of seed 1 per truth and kind, scored on seed 100): 0.5 held
#: 82-98 % per truth, 1.0 85-96 % with more rows under 90 %; no prior (plain likelihood) let 25 of 90 kinds of
#: insertion fall under 90 %, many at the floor SCALE_MIN.
PRIOR_SD = 0.5


@dataclass(frozen=True)
class ErrorBarFit:
    """What :func:`fit_error_bar_scale` found.

    Attributes
    ----------
    scale : float
        The model-form part's scale c, the posterior's mode (``error_bar_scale`` of :func:`needleshape.bayesian.bayesian_shape`,
        ``--error-bar-scale`` of ``sense``, ``live`` and ``bag sense``).
    scale_sd : float
        Its jackknife standard deviation (leave one trial out).
    n_trials : int
    coverage_before : float
        Fraction of the trials whose tip error is within ``tip_radius95_mm`` at scale 1.
    coverage_after : float
        The same at ``scale`` (in-sample).
    coverage_loo : float
        The same with each trial's scale fitted on the other trials: what a new insertion may expect.
    radius_before_mm, radius_after_mm : ndarray, shape (n_trials,)
        ``tip_radius95_mm`` of each trial at scale 1 and at ``scale``.
    error_mm : ndarray, shape (n_trials,)
        Each trial's tip error on the observed components (mm).
    at_bound : bool
        The scale is at a bound of (SCALE_MIN, ERROR_BAR_SCALE_MAX): the trials' errors are not those of the
        bar's model at any scale (all within the readings' part, or far beyond any model-form error).
    """

    scale: float
    scale_sd: float
    n_trials: int
    coverage_before: float
    coverage_after: float
    coverage_loo: float
    radius_before_mm: np.ndarray
    radius_after_mm: np.ndarray
    error_mm: np.ndarray
    at_bound: bool

    def summary(self) -> str:
        """A few lines for a person."""
        med = lambda r: float(np.median(r) / max(np.median(self.error_mm), 1e-12))  # noqa: E731
        lines = [f"error-bar scale {self.scale:.3g} +- {self.scale_sd:.2g} (jackknife, {self.n_trials} imaged insertions)",
                 f"the 95 % bar held on {100 * self.coverage_before:.0f} % of them at scale 1 (median radius "
                 f"{med(self.radius_before_mm):.1f}x the median error), {100 * self.coverage_after:.0f} % at "
                 f"{self.scale:.3g} ({med(self.radius_after_mm):.1f}x); leave-one-out {100 * self.coverage_loo:.0f} %"]
        if self.at_bound:
            lines.append(f"the scale is at a bound of [{SCALE_MIN:g}, {ERROR_BAR_SCALE_MAX:g}]: the errors are not the "
                         "bar's model at any scale (look at the trials: a wrong theta0, depth or truth?)")
        return "\n".join(lines)


def _check(errors_mm, covariances, observed) -> tuple[np.ndarray, list[TipCovariance], np.ndarray]:
    e = np.asarray(errors_mm, dtype=float)
    n = len(covariances)
    if e.ndim != 2 or e.shape[1] != 3 or e.shape[0] != n:
        raise EstimationError(f"errors_mm must have shape (n_trials, 3) with one row per covariance ({n}), "
                              f"got {e.shape}")
    if n < MIN_TRIALS:
        raise EstimationError(f"fitting the error bar's scale needs at least {MIN_TRIALS} imaged insertions, got {n}")
    if not all(isinstance(c, TipCovariance) for c in covariances):
        raise EstimationError("covariances must be needleshape.bayesian.TipCovariance (bayesian.tip_covariance)")
    mask = np.ones((n, 3), dtype=bool) if observed is None else np.asarray(observed)
    if mask.shape != (n, 3) or mask.dtype != bool:
        raise EstimationError(f"observed must be a boolean array of shape ({n}, 3), got {mask.shape} {mask.dtype}")
    if not mask.any(axis=1).all():
        raise EstimationError("every trial must observe at least one component of its tip")
    if not np.isfinite(e[mask]).all():
        raise EstimationError("errors_mm has non-finite values on observed components")
    if np.abs(e[mask]).max(initial=0.0) > MAX_ERROR_MM:
        raise EstimationError(f"errors_mm of {np.abs(e[mask]).max():.3g} mm: not a needle's tip error (at most "
                              f"{MAX_ERROR_MM:g} mm)")
    for c in covariances:
        if not (np.isfinite(c.readings_mm2).all() and np.isfinite(c.model_form_mm2).all()):
            raise EstimationError("a trial's error bar is not finite")
        if max(np.abs(c.readings_mm2).max(), np.abs(c.model_form_mm2).max()) > MAX_ERROR_MM**2:
            raise EstimationError(f"a trial's error bar exceeds {MAX_ERROR_MM:g} mm: not a needle's")
    return e, list(covariances), mask


def _neg_log_posterior(log_c: float, parts) -> float:
    c2 = math.exp(2.0 * log_c)
    total = 0.5 * (log_c / PRIOR_SD) ** 2
    for e2, r, m, k in parts:
        v = (r + c2 * m) / k  # the observed components' mean variance (r holds the truth's own)
        if not v > 0:
            return math.inf
        total += 0.5 * (k * math.log(v) + e2 / v)
    return total


def _map(parts) -> float:
    lo, hi = math.log(SCALE_MIN), math.log(ERROR_BAR_SCALE_MAX)
    res = minimize_scalar(_neg_log_posterior, bounds=(lo, hi), args=(parts,), method="bounded",
                          options={"xatol": 1e-6})
    return float(math.exp(min(max(res.x, lo), hi)))


def fit_error_bar_scale(errors_mm, covariances: Sequence[TipCovariance], *, observed=None,
                        truth_sd_mm: float = 0.0) -> ErrorBarFit:
    """The scale of the error bar's model-form part that imaged insertions support (module docstring).

    Parameters
    ----------
    errors_mm : array_like, shape (n_trials, 3)
        Each trial's tip error, the default's tip minus the truth's, insertion frame (mm); unobserved components
        may be NaN.
    covariances : sequence of needleshape.bayesian.TipCovariance
        Each trial's error bar (:func:`needleshape.bayesian.tip_covariance`, with the options its shape had).
    observed : array_like of bool, shape (n_trials, 3), optional
        The components each truth observes (default all; a camera's image of the (z, y) plane: y and z). A bar is
        checked against the observed part of the error, which is at most the whole.
    truth_sd_mm : float
        The truth's own error, a standard deviation per coordinate of its tip (mm; e.g. an image's: the paper's
        camera 0.18 mm per pixel, its extraction ~0.2 mm). Default 0: an exact truth.

    Returns
    -------
    ErrorBarFit

    Raises
    ------
    EstimationError
        Fewer than :data:`MIN_TRIALS` trials, wrong shapes, non-finite values.
    """
    e, covs, mask = _check(errors_mm, covariances, observed)
    t = truth_sd_mm
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)) or not (math.isfinite(t) and 0 <= t <= 100):
        raise EstimationError(f"truth_sd_mm must be a number in [0, 100] mm, got {t!r}")
    parts = []
    for ei, ci, mi in zip(e, covs, mask):
        idx = np.flatnonzero(mi)
        own = float(np.trace(ci.readings_mm2[np.ix_(idx, idx)])) + idx.size * t * t  # the readings' and the truth's
        parts.append((float(ei[idx] @ ei[idx]), own, float(np.trace(ci.model_form_mm2[np.ix_(idx, idx)])), idx.size))
    n = len(parts)
    c = _map(parts)
    loo = np.array([_map(parts[:i] + parts[i + 1:]) for i in range(n)])
    # jackknife sd of the scale: sqrt((n - 1) / n sum (c_-i - mean)^2)
    sd = float(math.sqrt((n - 1) / n * float(np.sum((loo - loo.mean()) ** 2))))
    err = np.array([math.sqrt(p[0]) for p in parts])
    before = np.array([cv.radius95(1.0) for cv in covs])
    after = np.array([cv.radius95(c) for cv in covs])
    held_out = np.array([cv.radius95(ci) for cv, ci in zip(covs, loo)])  # each trial at the others' scale
    cov_loo = float(np.mean(err <= held_out))
    at_bound = bool(c <= SCALE_MIN * (1 + 1e-3) or c >= ERROR_BAR_SCALE_MAX * (1 - 1e-3))
    return ErrorBarFit(c, sd, n, float(np.mean(err <= before)), float(np.mean(err <= after)), cov_loo, before, after,
                       err, at_bound)


def tip_errors(tips_mm, truths) -> tuple[np.ndarray, np.ndarray]:
    """Each trial's tip error against its image truth, and the components the truth observes.

    Parameters
    ----------
    tips_mm : array_like, shape (n_trials, 3)
        The shapes' tips (insertion frame, mm).
    truths : sequence of needleshape.evaluate.Truth
        Ordered from the insertion point to the tip: the last point is the tip. In-plane truth ``(z, y)``
        observes y and z only.

    Returns
    -------
    errors_mm : ndarray, shape (n_trials, 3)
        Tip minus the truth's tip; NaN where the truth does not observe.
    observed : ndarray of bool, shape (n_trials, 3)
    """
    tips = np.asarray(tips_mm, dtype=float)
    if tips.ndim != 2 or tips.shape[1] != 3 or tips.shape[0] != len(truths):
        raise EstimationError(f"tips_mm must have shape ({len(truths)}, 3), got {tips.shape}")
    ends = np.array([t.xyz[-1] for t in truths], dtype=float)
    observed = np.isfinite(ends)
    return np.where(observed, tips - ends, np.nan), observed

