"""Baselines without mechanics, in the same :class:`~needleshape.estimate.ShapeResult` format.

- :func:`interpolation_shape`: the interpolation method of the paper's reference [10] (Seifabadi
  et al.): the curvature is interpolated linearly between the AA measurements, is zero at the tip
  (the free end of a beam carries no moment) and is extrapolated linearly from the two AAs nearest
  the insertion point back to s = 0; the curvature profile is then integrated to a shape.
- :func:`constant_curvature_shape`: the (weighted) mean curvature of the AAs as a circular arc.

Both integrate the same frame and position schemes as the model (``needleshape.rod``), with zero
torsion, so differences against the model come from the curvature profile alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import estimate, rod
from .errors import EstimationError


@dataclass(frozen=True)
class _Profile:
    """A prescribed curvature omega(s) = interp(s, knots, values) as a one-parameter 'intrinsic'."""

    knots: np.ndarray
    values: np.ndarray  # (n_knots, 3)
    n_params: int = 1

    def basis(self, s_mm: np.ndarray) -> np.ndarray:
        s = np.asarray(s_mm, float).reshape(-1)
        out = np.empty((1, s.size, 3))
        for j in range(3):
            out[0, :, j] = np.interp(s, self.knots, self.values[:, j])
        return out


def _inputs(needle, curvatures, depth_mm, weights):
    # the same checks and AA selection as the model, so every method rejects the same bad input
    order, aa_s, w = estimate.select_aas(needle, depth_mm, weights)
    kappa = np.asarray(curvatures, dtype=float)
    if kappa.shape != (needle.n_aa, 2):
        raise EstimationError(f"curvatures have shape {kappa.shape}, expected ({needle.n_aa}, 2) (AAs x [w1, w2])")
    meas = kappa[order]
    good = np.isfinite(meas).all(axis=1)
    if not good.any():
        raise EstimationError(f"no usable active area at depth {depth_mm} mm: every inserted AA has a lost peak")
    note = "" if good.all() else f"AA {', '.join(str(i + 1) for i in order[~good])} left out (lost peak)"
    return order[good], aa_s[good], meas[good], w[good], note


def _shape(method, needle, profile: _Profile, depth_mm, ds_mm, theta0_deg, aa, aa_s, meas, note) -> estimate.ShapeResult:
    grid = rod.make_grid(depth_mm, ds_mm, profile)
    theta0 = math.radians(theta0_deg)
    sol = rod.solve_on_grid(profile.basis(np.zeros(1))[0, 0], np.ones(1), grid, needle.stiffness, theta0)
    pred = profile.basis(aa_s)[0][:, :2]
    r = (pred - meas).reshape(-1)
    return estimate.ShapeResult(method, float(depth_mm), sol.s_mm, sol.positions_mm, sol.frames, sol.curvature,
                                np.full(3, np.nan), np.empty(0), np.empty(0), r, 0.5 * float(r @ r), 0, True,
                                aa, aa_s, meas, theta0, note or "no fit", sol.intrinsic_curvature)


def interpolation_shape(needle, curvatures, depth_mm: float, *, theta0_deg: float = 0.0, ds_mm: float = 0.5,
                        weights=None) -> estimate.ShapeResult:
    """Shape from curvatures interpolated between the AAs (ref. [10]); see the module docstring.

    Parameters and errors as :func:`needleshape.estimate.estimate_shape`; ``weights`` only select
    AAs (weight 0 leaves one out).
    """
    aa, s, meas, _, note = _inputs(needle, curvatures, depth_mm, weights)
    vals = np.zeros((s.size, 3))
    vals[:, :2] = meas
    knots = list(s)
    values = list(vals)
    if s[0] > 0:
        if s.size >= 2 and s[1] > s[0]:
            slope = (vals[1] - vals[0]) / (s[1] - s[0])
            start = vals[0] - slope * s[0]
        else:  # one AA: its curvature holds back to the insertion point
            start = vals[0]
        knots.insert(0, 0.0)
        values.insert(0, start)
    if s[-1] < depth_mm:
        knots.append(float(depth_mm))
        values.append(np.zeros(3))
    profile = _Profile(np.array(knots), np.array(values))
    return _shape("interpolation", needle, profile, depth_mm, ds_mm, theta0_deg, aa, s, meas, note)


def constant_curvature_shape(needle, curvatures, depth_mm: float, *, theta0_deg: float = 0.0, ds_mm: float = 0.5,
                             weights=None) -> estimate.ShapeResult:
    """Circular arc with the weighted mean (omega_1, omega_2) of the inserted AAs."""
    aa, s, meas, w, note = _inputs(needle, curvatures, depth_mm, weights)
    mean = np.zeros(3)
    mean[:2] = (w[:, None] * meas).sum(axis=0) / w.sum()
    profile = _Profile(np.array([0.0, float(depth_mm)]), np.array([mean, mean]))
    return _shape("constant-curvature", needle, profile, depth_mm, ds_mm, theta0_deg, aa, s, meas, note)


METHODS = {
    "lie-group": estimate.estimate_shape,
    "interpolation": interpolation_shape,
    "constant-curvature": constant_curvature_shape,
}
