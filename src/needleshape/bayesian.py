"""The default shape method: a Bayesian model of the curvature profile, with an error bar.

Why
    The paper's Lie-group model assumes one curvature profile (eq. 2 plus a constant from eq. 6),
    the interpolation method another (linear between the AAs, zero at the tip), the circular arc a
    third. Each is right for one kind of insertion and wrong for others (docs/accuracy.md): a
    clamped rod under a tissue load has zero curvature at its free tip, a shaft that follows the
    path its bevel cut keeps the bevel's curvature there, a needle turned during the insertion
    carries curvature of the other sign where it was cut before the turn. Here the profile is
    unknown, with a prior that spans all of these, and the AA readings condition it.

Model
    In the body frame at depth L, with t = 1 - s/L and the shaft split into segments at tissue
    layer boundaries and rotation depths, the bending curvature is

        omega(s) = sum_i (c_i e1 + c_i' e2) 1[s in segment i]               (constants per segment)
                 + (c_F e1 + c_F' e2) t                                    (a force at the tip)
                 + (c_T e1 + c_T' e2) min(1, (L - s) / l_T)                (a free tip on a held shaft)
                 + sum_i (g_i e1 + g_i' e2) phi_i(s)                        (a load per segment)
                 + sum_k (a_k e1 + a_k' e2) cos(k pi s / L)                 (a smooth residual)

    with no torsion. phi_i(s) = [(b_i - s)_+^2 - (a_i - s)_+^2] / L^2 is the moment of a uniform
    load on the segment [a_i, b_i] of a clamped beam (one segment gives eq. 2's t^2); l_T is the
    regime's ``Prior.free_tip_length_mm`` (one such term per length). The segment constants carry three kinds of arc through their
    prior correlations: one arc along the whole shaft in the FBGs' frame (all c_i equal), the path
    the bevel cut (c_i turned by the bevel's direction while the tip cut segment i, beta_i as
    :class:`needleshape.tissue.LayeredIntrinsic`: it flips at a 180 deg rotation) and a curvature
    of each layer's own (independent c_i). The residual (a Matern-like spectral series) stands for
    what the terms miss, so the posterior counts model-form error. Every coefficient has a
    zero-mean Gaussian prior (:class:`Prior`); out of the bevel's plane the sd is ``perpendicular``
    times the in-plane one.

    The prior is a mixture of regimes, each a physical picture of the shaft, weighed per sample by
    prior weight x evidence^(1/T) (:func:`default_prior`: :data:`DEFAULT_PRIOR` at :data:`EVIDENCE_TEMPERATURE`,
    and for a needle of four or more AAs the same regimes at other odds): a clamped shaft
    under a tissue load (eq. 2), on an arc or not, or, while at most two AAs are read, under a tip force as
    well (``Prior.max_aas_read``), a shaft on its arc, a shaft on the path its bevel cut
    across rotations, a free tip on a shaft the tissue holds (over three lengths: firm to soft tissue),
    a path whose curvature changes at each layer boundary, and flexible profiles for what none of them
    explains. Their scales are relative to the largest curvature read
    (``Prior.relative``), so the regimes are compared by the shape of the readings, not their size.

    A reading is the curvature averaged over its grating (``grating_length_mm``; the needle is
    straight in the guide, s < 0), plus interrogator noise (``noise_pm`` per peak, through the
    needle's calibration matrices) and calibration error (:class:`CalibrationError`: a per-AA
    scale and orientation error, an orientation error common to the needle's holder, an absolute
    floor). The calibration part scales with the curvature, so its covariance is taken at the
    reading. AA weights divide an AA's noise variance (weight 0 leaves it out).

    Everything is linear-Gaussian within a regime, so each regime's posterior is closed form: a
    2m x 2m solve per sample (m AAs). The mixture's mean profile is integrated by the rod's own
    schemes (:func:`needleshape.rod.solve_kernel`: frames by the Magnus integrator, positions by
    the corrected trapezoid); the mixture's covariance (within and between regimes) goes to the
    tip through the shape's Jacobian (:func:`needleshape.rod.tip_jacobian`) and gives
    ``tip_radius95_mm`` (:func:`needleshape.confidence.sphere_radius`). When the needle was
    turned, the regimes that do not follow rotations add the base cut before the turn that no AA
    reads: it may bend either way (``Prior.error_bar_turned_base``). How large each regime's
    model-form residual is in the error bar, the readings say: the bar averages over the regime's
    own amplitude and larger ones (:data:`ERROR_BAR_AMPLITUDES`) by their evidence, so readings
    that strain the regime's picture (a tissue event near an AA) widen the bar where no AA reads.
    theta0 (the guide's misalignment) is taken as given; how well it is known (``theta0_sd_deg``, e.g. the
    spread of theta0 fitted to imaged calibration insertions) adds the rigid turn about the insertion
    frame's x axis it allows.

The hyperparameters (:data:`DEFAULT_PRIOR`, :data:`EVIDENCE_TEMPERATURE`, :data:`ERROR_BAR_MODEL_SCALE`,
:data:`ERROR_BAR_SPREAD`, :data:`ERROR_BAR_AMPLITUDES`) were set on the accuracy harness's training cases
(seed 100 of truth models A-E; the regimes' weights and the temperature on seeds 100 and 1 of A-I; the
4-AA odds and the error bar's scale on seeds 100 and 1 of A-J); the tables of docs/accuracy.md are other
cases (seed 0), and say which truth model was held out when.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache

import numpy as np
from numba import njit

from . import rod
from .confidence import radius95_kernel_args, radius_kernel
from .entry import base_moment, tilt_shape
from .errors import EstimationError
from .estimate import ShapeResult, _new_result, select_aas
from .needle import CalibrationError

__all__ = ["Prior", "CalibrationError", "DEFAULT_PRIOR", "DEFAULT_PRIOR_4AA", "DEFAULT_PRIOR_LOST",
           "DEFAULT_CALIBRATION_ERROR", "GRATING_LENGTH_MM", "NOISE_PM", "THETA0_SD_MAX_DEG", "default_prior",
           "bayesian_shape", "BayesianEstimator", "check_theta0_sd", "check_error_bar_scale",
           "TipCovariance", "tip_covariance", "ERROR_BAR_SCALE_MAX"]

#: ``ShapeResult.message`` of a shape with nothing to report (a closed form always "converges").
MESSAGE = "closed form"
#: Length of a grating (mm) when the needle file does not say.
GRATING_LENGTH_MM = 5.0
#: Interrogator noise per peak (pm) when the caller does not say (an sm130 resolves 1 pm).
NOISE_PM = 1.0
_GAUSS = np.polynomial.legendre.leggauss(5)
#: Length (mm) over which a free tip's curvature falls to zero on a shaft the tissue holds on its
#: path: about (4 EI / k)^(1/4), 27-50 mm for the paper's needle in 10-50 kPa tissue.
FREE_TIP_LENGTH_MM = 30.0
#: Smallest curvature scale (1/mm) of a relative prior (a straight needle reads ~0; 0.01 1/m).
RELATIVE_FLOOR_PER_MM = 1e-5


@dataclass(frozen=True)
class Prior:
    """Prior standard deviations of the curvature profile's coefficients (1/mm).

    Attributes
    ----------
    arc_per_mm : float
        The arc: one constant curvature along the whole shaft in the FBGs' frame at depth L (an
        elastic shaft that smooths a turn).
    cut_arc_per_mm : float
        The cut path's arc: one constant curvature along the bevel's direction when each segment was
        cut (it turns with every rotation: a shaft that lies on the path its bevel cut).
    segment_arc_per_mm : float
        Each segment's own constant (independent per segment: a path whose curvature changes at a
        layer boundary).
    free_tip_per_mm : float
        The tip term max(0, 1 - (L - s) / l_T) (l_T: ``free_tip_length_mm``), independent of
        the arcs.
    free_tip : bool
        The tip is free on a shaft the tissue holds on its path: the tip term is minus the arcs'
        curvature at the tip, so the curvature falls linearly to zero over the last l_T (a beam on
        an elastic foundation under a force at its free end).
    free_tip_length_mm : float or None
        l_T of this regime (None: :data:`FREE_TIP_LENGTH_MM`). It grows with the shaft's elastic
        length (4 EI / k)^(1/4), so with how soft the tissue is, which the readings do not state:
        regimes of several lengths let the evidence choose.
    force_per_mm : float
        The tip-force term, coefficient of (1 - s/L).
    load_per_mm : float
        Each segment's load term (coefficient of (1 - s/L)^2 for one segment).
    perpendicular : float
        Ratio of the sd of the out-of-plane (about body y at the tip) terms to the in-plane ones.
    residual_per_mm : float
        RMS amplitude of the smooth residual (an absolute floor, 1/mm).
    residual_relative : float
        ... plus this fraction of the largest curvature read (model-form error grows with the load);
        the two add in quadrature.
    residual_length_mm : float
        Its correlation length.
    n_residual : int
        Cosine terms of the residual per bending component.
    weight : float
        Prior probability of the regime in a mixture (relative to the others).
    needs_rotations : bool
        The regime is used only when the needle was rotated (without rotations it is another
        regime's duplicate, whose prior weight it would double).
    error_bar_residual_per_mm : float or None
        The residual's amplitude in the error bar (None: ``residual_per_mm``). The shape wants a
        stiff regime (a small residual extrapolates least); the error bar wants the regime's
        model-form error, which is larger where the regime is only an approximation.
    needs_layers : bool
        The regime is used only when a tissue layer boundary lies along the inserted shaft.
    max_aas_read : int or None
        The regime is used only when at most this many AAs are read (inside the tissue, peaks not
        lost); None: always. Two readings leave a tip force and a distributed load apart only in the
        ratio of two numbers, and a broad picture there extrapolates better than the narrow loaded
        one; from three on, the narrow picture does (docs/accuracy.md, "What was tuned on what").
    error_bar_turned_base : float
        For a regime that does not follow the rotations: the error bar's std of the curvature of
        the turned, uninstrumented base (the shaft cut before the last rotation, short of the
        deepest AA inserted), relative to the largest reading, constant over that stretch about
        either bending axis. The regime says nothing about which way that stretch bends.
    error_bar_physical : float
        Multiplies the std of the regime's physical terms in the error bar (1: as in the shape). A
        catch-all regime has a broad prior so that its mean is not biased, which overstates how
        uncertain the shaft is.
    relative : bool
        The ``*_per_mm`` figures are multiples of the largest curvature read (at least
        :data:`RELATIVE_FLOOR_PER_MM`), not 1/mm: the prior takes the readings' scale, so that the
        regimes are weighed by the shape of the readings rather than by their size (a stiff needle
        reads a tenth of a thin one's curvature; with absolute scales the narrowest regime would win
        on every small reading).
    """

    name: str = "general"
    arc_per_mm: float = 0.004
    cut_arc_per_mm: float = 0.0
    segment_arc_per_mm: float = 0.0
    free_tip_per_mm: float = 0.0
    free_tip: bool = False
    free_tip_length_mm: float | None = None
    force_per_mm: float = 0.006
    load_per_mm: float = 0.006
    perpendicular: float = 1.0
    residual_per_mm: float = 2e-4
    residual_relative: float = 0.0
    residual_length_mm: float = 15.0
    n_residual: int = 8
    weight: float = 1.0
    needs_rotations: bool = False
    needs_layers: bool = False
    max_aas_read: int | None = None
    relative: bool = False
    error_bar_residual_per_mm: float | None = None
    error_bar_turned_base: float = 0.0
    error_bar_physical: float = 1.0

    @property
    def tip_length_mm(self) -> float:
        """l_T of this regime's free-tip term (mm)."""
        return FREE_TIP_LENGTH_MM if self.free_tip_length_mm is None else float(self.free_tip_length_mm)

    def __post_init__(self) -> None:
        if self.error_bar_residual_per_mm is not None:
            v = self.error_bar_residual_per_mm
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise EstimationError(f"prior: error_bar_residual_per_mm must be a finite number >= 0 or None, got {v!r}")
        for k in ("arc_per_mm", "cut_arc_per_mm", "segment_arc_per_mm", "free_tip_per_mm", "weight", "force_per_mm", "load_per_mm", "perpendicular", "residual_per_mm", "residual_relative",
                  "residual_length_mm", "error_bar_turned_base", "error_bar_physical"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise EstimationError(f"prior: {k} must be a finite number >= 0, got {v!r}")
        if self.free_tip_length_mm is not None:
            v = self.free_tip_length_mm
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise EstimationError(f"prior: free_tip_length_mm must be a finite number > 0 or None, got {v!r}")
        if not self.weight > 0:
            raise EstimationError(f"prior: weight must be > 0, got {self.weight!r}")
        v = self.max_aas_read
        if v is not None and not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise EstimationError(f"prior: max_aas_read must be an integer >= 1 or None, got {v!r}")
        if not (isinstance(self.n_residual, int) and 0 <= self.n_residual <= 64):
            raise EstimationError(f"prior: n_residual must be an integer in [0, 64], got {self.n_residual!r}")


_SHAPE = dict(perpendicular=0.25, residual_per_mm=0.059, residual_length_mm=7.0, relative=True)
#: The default prior: a mixture of regimes, each a physical picture of the shaft, weighed per sample
#: by prior weight x tempered evidence (:data:`EVIDENCE_TEMPERATURE`). Scales are relative to the largest
#: curvature read. The pictures:
#:
#: - loaded: a shaft clamped in the guide and loaded by the tissue, eq. 2's (1 - s/L)^2 per segment;
#: - loaded arc: the same on an arc of its own size (a loaded shaft in a channel);
#: - loaded, tip force: the same with a tip force (1 - s/L) as free as the load, only with at most two AAs
#:   read (a virtual-springs needle early in its insertion bends as a cantilever under the bevel's force);
#: - arc: the shaft on one arc (constant in the FBGs' frame, a curvature of each layer's own);
#: - exact arc: one arc and hardly anything else (constant curvature, as the shaft on its cut path is), but
#:   each layer's own (the arc's segment terms: a layer the AAs do not reach may bend otherwise);
#: - cut path: on the path its bevel cut, turned with every rotation (only when the needle was turned);
#: - cut path, free tip: both (idem);
#: - free tip: the tissue holds the shaft on its arc and the tip is free (falls to 0 over the last
#:   FREE_TIP_LENGTH_MM);
#: - free tip, 45 mm and free tip, soft tissue (60 mm): the same fall over a longer elastic length
#:   (softer springs), and an exact free tip of 60 mm (hardly any residual);
#: - layered path: on a path whose curvature changes at each layer boundary (only with layers);
#: - free and free, small residual: flexible profiles for what none of the others explains.
#:
#: The regimes' scales, residuals and error-bar terms were set on the accuracy harness's training cases
#: (seed 100) of truth models A-E; the weights and the temperature on its training cases (seeds 100 and 1)
#: of truth models A-J but the 4-AA family (:data:`DEFAULT_PRIOR_4AA`), as prior odds on the tempered evidence
#: (docs/accuracy.md, "What was tuned on what"); "loaded, tip force" came later (session 9, item 14 there):
#: its odds alone, fitted on the cases of at most two AAs read, the others and T left as they were.
#: A weight is not how common a picture is: a broad regime pays a large Occam factor in its evidence,
#: which tempering sharpens, and its weight pays it back where the broad picture extrapolates best.
#: ``error_bar_residual_per_mm`` is each regime's model-form error in the error bar.
#: ``error_bar_turned_base`` of the regimes that do not follow rotations (set on C's training s-shapes,
#: where the shaft before the turn bent the other way and no AA read it).
TURNED_BASE = 0.5
_LOADED = dict(arc_per_mm=0.12, force_per_mm=0.066, load_per_mm=1.8, error_bar_residual_per_mm=0.04,
               error_bar_turned_base=TURNED_BASE, **_SHAPE)
_ARC = dict(arc_per_mm=0.56, segment_arc_per_mm=0.078, force_per_mm=0.007, load_per_mm=0.18,
            error_bar_residual_per_mm=0.0072, error_bar_turned_base=TURNED_BASE, **_SHAPE)
_FREE_TIP = dict(arc_per_mm=0.375, free_tip=True, free_tip_per_mm=0.019, force_per_mm=0.133, load_per_mm=0.18,
                 error_bar_residual_per_mm=0.12, error_bar_turned_base=TURNED_BASE, **_SHAPE)
_FREE = dict(arc_per_mm=1.5, force_per_mm=1.5, load_per_mm=1.5, perpendicular=0.25, residual_per_mm=0.53,
             residual_length_mm=53.0, relative=True, error_bar_residual_per_mm=0.0, error_bar_physical=0.3)
DEFAULT_PRIOR: tuple[Prior, ...] = (
    Prior("loaded", weight=1.0, **_LOADED),
    Prior("loaded arc", weight=0.148, **{**_LOADED, "arc_per_mm": 0.56}),
    Prior("loaded, tip force", weight=4.3, max_aas_read=2, **{**_LOADED, "force_per_mm": 1.8}),
    Prior("arc", weight=0.175, **_ARC),
    Prior("exact arc", weight=0.11, **{**_ARC, "force_per_mm": 0.002, "load_per_mm": 0.02, "residual_per_mm": 0.02}),
    Prior("cut path", arc_per_mm=0.0, cut_arc_per_mm=0.56, segment_arc_per_mm=0.078, force_per_mm=0.03,
          load_per_mm=0.18, weight=0.0896, needs_rotations=True, error_bar_residual_per_mm=0.0, **_SHAPE),
    Prior("cut path, free tip", arc_per_mm=0.0, cut_arc_per_mm=0.375, free_tip=True, free_tip_per_mm=0.019,
          force_per_mm=0.133, load_per_mm=0.18, weight=2.13e-3, needs_rotations=True, error_bar_residual_per_mm=0.18,
          **_SHAPE),
    Prior("free tip", weight=2.12e-3, **_FREE_TIP),
    Prior("free tip, 45 mm", weight=1.47e-4, free_tip_length_mm=45.0, **_FREE_TIP),
    Prior("free tip, soft tissue", weight=4.57e-5, free_tip_length_mm=60.0, **_FREE_TIP),
    Prior("exact free tip, soft tissue", weight=1.1e-5, free_tip_length_mm=60.0,
          **{**_FREE_TIP, "load_per_mm": 0.02, "residual_per_mm": 0.02}),
    Prior("layered path", arc_per_mm=0.56, segment_arc_per_mm=0.3, force_per_mm=0.007, load_per_mm=0.18,
          weight=1.52e-3, needs_layers=True, error_bar_residual_per_mm=0.05, error_bar_turned_base=TURNED_BASE, **_SHAPE),
    Prior("free", weight=6.65, **_FREE),
    Prior("free, small residual", weight=0.257, **{**_FREE, "residual_per_mm": 0.25}),
)
#: Temperature T of the regimes' evidence: a regime's weight is its prior weight times its evidence to the
#: power 1/T (a tempered, "power" likelihood). T < 1 sharpens the choice between regimes: the readings
#: tell them apart less than the stated calibration error and residuals make them look (those are set for
#: the error bar, so they are on the broad side). Set with the weights (docs/accuracy.md); 1: plain Bayes.
EVIDENCE_TEMPERATURE = 0.513
#: The default regimes' odds for a needle of four or more AAs (the lab's 3CH-4AA-0004: AAs 10-100 mm from the
#: tip). The odds pay back what the readings cannot tell apart, so they depend on where the AAs read the
#: shaft: three AAs in 11-70 mm leave a loaded shaft and a free tip explaining the same readings, and the
#: 3-AA odds favour the loaded one by 10^4; four AAs over 90 mm of shaft tell them apart (the evidence
#: differs by ~4.5 nats either way on the harness's rod truths and its held-tip truths), so the odds are
#: milder and the evidence plain (T = 1). Set on the training cases (seeds 100 and 1) of the 4-AA family of
#: truths A-J; each truth left out in turn kept its 4-AA row within 1.08x of the best older method
#: (docs/accuracy.md). Regimes the family never uses (rotations, layers) keep the 3-AA odds, and so does "loaded,
#: tip force" (added later: on the 4-AA cases with at most two AAs read it helped at every odds tried, 0.1-30).
_WEIGHTS_4AA = {"loaded": 1.0, "loaded arc": 1.07, "arc": 0.251, "exact arc": 4.57, "free tip": 0.0253,
                "free tip, 45 mm": 1.38e-3, "free tip, soft tissue": 0.159, "exact free tip, soft tissue": 3.94e-6,
                "free": 348.0, "free, small residual": 96.2}
DEFAULT_PRIOR_4AA: tuple[Prior, ...] = tuple(replace(p, weight=_WEIGHTS_4AA.get(p.name, p.weight))
                                             for p in DEFAULT_PRIOR)
#: T of :data:`DEFAULT_PRIOR_4AA` (1: plain Bayes).
EVIDENCE_TEMPERATURE_4AA = 1.0
#: The regimes' odds for a needle of three AAs when an AA inside the tissue is not read (a lost peak, or weight
#: 0). The odds pay back what the readings cannot tell apart, and two readings leave other things untold than
#: three: which picture extrapolates over the stretch the lost AA read. With the 3-AA odds a lost peak put the
#: default at 0.67-1.65x the best older method per truth (docs/accuracy.md, item 15); these odds, with their
#: own T, were set by ``tools/tune_odds.py`` on the training seeds' cases with a peak lost (``cache
#: --lose-peak``), as the 3-AA ones on all the cases.
_WEIGHTS_LOST = {"loaded": 1.0, "loaded arc": 0.00355, "loaded, tip force": 0.0979, "arc": 0.0881, "exact arc": 4.23,
                 "cut path": 1.02e-05, "cut path, free tip": 0.000108, "free tip": 0.762, "free tip, 45 mm": 0.0711,
                 "free tip, soft tissue": 0.00187, "exact free tip, soft tissue": 0.000421, "layered path": 0.0219,
                 "free": 0.0058, "free, small residual": 0.83}
DEFAULT_PRIOR_LOST: tuple[Prior, ...] = tuple(replace(p, weight=_WEIGHTS_LOST[p.name]) for p in DEFAULT_PRIOR)
#: T of :data:`DEFAULT_PRIOR_LOST`.
EVIDENCE_TEMPERATURE_LOST = 0.734


def default_prior(needle, peak_lost: bool = False) -> tuple[tuple[Prior, ...], float]:
    """The default mixture for ``needle`` and its evidence temperature T.

    :data:`DEFAULT_PRIOR` at :data:`EVIDENCE_TEMPERATURE`, or for a needle of four or more AAs
    :data:`DEFAULT_PRIOR_4AA` at :data:`EVIDENCE_TEMPERATURE_4AA` (the odds depend on where the AAs read the
    shaft: see there); for three AAs with ``peak_lost`` (an AA inside the tissue not read: a lost peak or
    weight 0) :data:`DEFAULT_PRIOR_LOST` at :data:`EVIDENCE_TEMPERATURE_LOST`. A prior given explicitly to
    :func:`bayesian_shape` is weighed at :data:`EVIDENCE_TEMPERATURE`.
    """
    if needle.n_aa >= 4:
        return DEFAULT_PRIOR_4AA, EVIDENCE_TEMPERATURE_4AA
    if peak_lost:
        return DEFAULT_PRIOR_LOST, EVIDENCE_TEMPERATURE_LOST
    return DEFAULT_PRIOR, EVIDENCE_TEMPERATURE


def _resolved(needle, prior, temperature, depth_mm: float, idx: np.ndarray) -> tuple[tuple, float]:
    """``prior`` and T as given, or (None) the default for these readings: whether an AA inside is not read."""
    if prior is not None:
        return prior, temperature
    return default_prior(needle, peak_lost=idx.size < int(np.count_nonzero(needle.inserted(depth_mm))))


#: The measurement model's calibration error when neither the caller nor the needle file states one:
#: the stated figures of a groove jig like the paper's (:class:`needleshape.needle.CalibrationError`).
DEFAULT_CALIBRATION_ERROR = CalibrationError()
#: Correlation length (mm) of the error bar's residual: model-form error is smooth over the shaft,
#: and largest where no AA is (the base of a deep insertion).
ERROR_BAR_RESIDUAL_LENGTH_MM = 30.0
#: Multiplies the spread between the regimes' tips in the error bar (1: the mixture's own covariance).
ERROR_BAR_SPREAD = 1.7
#: Multiplies the model-form part of the tip's std (the regimes' residuals, their spread, the turned
#: base); the readings' own error (noise and the stated calibration error) is taken as stated. Set on the
#: training seeds (100 and 1) of truths A-J for a pooled coverage of 95-98 % with the radius under 4x the
#: error: 1.65 held 98.5-99.6 % on six of the ten truths (a 95 % sphere that held 99 % is too wide) and
#: 4.3x on E; a larger scale hardly moves the truths that miss (G's large deflections, F's giving guide).
ERROR_BAR_MODEL_SCALE = 1.3
#: Amplitudes (relative to the largest reading) the error bar's residual may take instead of a regime's
#: own ``error_bar_residual_per_mm``, when the readings favour them: per regime, the bar averages its
#: covariance over the own amplitude and these, weighed by the readings' evidence under the error bar's
#: model (equal prior odds). Readings that one regime's picture explains (an arc read by three AAs that
#: agree) keep its own amplitude; readings it explains only with strain (a tissue event near an AA)
#: widen the bar where no AA reads the shaft. Empty: the regimes' own amplitudes only.
ERROR_BAR_AMPLITUDES: tuple[float, ...] = (0.03, 0.1, 0.3)
#: The largest ``error_bar_scale`` taken: a bar 100x the harness-tuned one says the model does not describe the tissue.
ERROR_BAR_SCALE_MAX = 100.0
#: The largest ``theta0_sd_deg`` taken (deg): beyond it the first-order turn of the error bar is no bound.
THETA0_SD_MAX_DEG = 20.0


# ------------------------------------------------------------------------------------------ basis
@dataclass(frozen=True, eq=False)
class _Basis:
    """The profile's basis functions (an :class:`needleshape.rod.Intrinsic`), and their prior covariance.

    Function p bends about body axis p % 2 only (x for even p, y for odd): pairs (e1, e2) of each term.
    """

    depth_mm: float
    edges: np.ndarray  # segment edges 0 = e_0 < ... < e_n = L
    rotations: object  # tissue.Rotations or None
    n_residual: int
    tip_lengths: tuple = (FREE_TIP_LENGTH_MM,)  # l_T of each free-tip term (mm)

    @property
    def n_segments(self) -> int:
        return self.edges.size - 1

    @property
    def n_params(self) -> int:
        return 2 * (2 * self.n_segments + 1 + len(self.tip_lengths) + self.n_residual)

    def _beta(self, s: np.ndarray) -> np.ndarray:
        r = self.rotations
        if r is None or len(r) == 0:
            return np.zeros_like(s)
        return r.angle_at(s) - r.angle_at(self.depth_mm)

    def segment_betas(self) -> np.ndarray:
        """The bevel's direction (rad, in the FBGs' frame at depth L) while the tip cut each segment."""
        mid = 0.5 * (self.edges[:-1] + self.edges[1:])
        return self._beta(mid)

    def basis(self, s_mm: np.ndarray) -> np.ndarray:
        s = np.asarray(s_mm, dtype=float).reshape(-1)
        L = self.depth_mm
        out = np.zeros((self.n_params, s.size, 3))
        # each segment's constant (the arcs are combinations of these, through the prior's correlations)
        seg = np.searchsorted(self.edges[1:-1], s, side="right")
        p = 0
        for i in range(self.n_segments):
            ind = (seg == i).astype(float)
            out[p, :, 0] = ind
            out[p + 1, :, 1] = ind
            p += 2
        t = 1.0 - s / L
        out[p, :, 0] = t
        out[p + 1, :, 1] = t
        p += 2
        for length in self.tip_lengths:
            ramp = np.maximum(0.0, 1.0 - np.maximum(L - s, 0.0) / length)
            out[p, :, 0] = ramp
            out[p + 1, :, 1] = ramp
            p += 2
        for a, b in zip(self.edges[:-1], self.edges[1:]):
            phi = (np.maximum(b - s, 0.0) ** 2 - np.maximum(a - s, 0.0) ** 2) / L**2
            out[p, :, 0] = phi
            out[p + 1, :, 1] = phi
            p += 2
        for k in range(1, self.n_residual + 1):
            g = np.cos(k * math.pi * s / L)
            out[p, :, 0] = g
            out[p + 1, :, 1] = g
            p += 2
        return out

    def prior_covariance(self, prior: Prior) -> tuple[np.ndarray, np.ndarray]:
        """The physical terms' covariance, and the residual's for a unit RMS amplitude."""
        n, n_seg = self.n_params, self.n_segments
        cov = np.zeros((n, n))
        q = prior.perpendicular**2
        plane = np.diag([1.0, q])  # in the bevel's plane (about e1) and out of it
        turn = [np.array([[math.cos(b), -math.sin(b)], [math.sin(b), math.cos(b)]]) for b in self.segment_betas()]
        for i in range(n_seg):
            for j in range(n_seg):
                # the arc (same vector everywhere) and the cut path's arc (turned with the bevel)
                c = prior.arc_per_mm**2 * plane + prior.cut_arc_per_mm**2 * (turn[i] @ plane @ turn[j].T)
                if i == j:
                    c = c + prior.segment_arc_per_mm**2 * (turn[i] @ plane @ turn[i].T)
                cov[2 * i:2 * i + 2, 2 * j:2 * j + 2] = c
        p = 2 * n_seg
        cov[p, p], cov[p + 1, p + 1] = prior.force_per_mm**2, q * prior.force_per_mm**2
        p += 2
        tips = p
        p = tips + 2 * self.tip_lengths.index(prior.tip_length_mm)  # this regime's own free-tip term
        cov[p, p], cov[p + 1, p + 1] = prior.free_tip_per_mm**2, q * prior.free_tip_per_mm**2
        if prior.free_tip:
            # the tip term is minus the last segment's constant: the arc falls to 0 at the free tip
            last = 2 * (n_seg - 1)
            cov[p:p + 2, :2 * n_seg] -= cov[last:last + 2, :2 * n_seg]
            cov[:2 * n_seg, p:p + 2] -= cov[:2 * n_seg, last:last + 2]
            cov[p:p + 2, p:p + 2] += cov[last:last + 2, last:last + 2]
        p = tips + 2 * len(self.tip_lengths)
        for i in range(n_seg):
            # a segment's load lies along the bevel's direction while the tip cut that segment
            cov[p:p + 2, p:p + 2] = prior.load_per_mm**2 * (turn[i] @ plane @ turn[i].T)
            p += 2
        res = np.zeros((n, n))
        if self.n_residual:
            k = np.arange(1, self.n_residual + 1)
            spec = (1.0 + (k * math.pi * prior.residual_length_mm / self.depth_mm) ** 2) ** -2
            # unit variance averaged over s (cos^2 averages to 1/2)
            idx = np.arange(p, n)
            res[idx, idx] = np.repeat(2.0 * spec / spec.sum(), 2)
        return cov, res


# ------------------------------------------------------------------------------------------ set-up
@dataclass(frozen=True, eq=False)
class _Setup:
    """Everything of one depth and AA set that does not depend on the sample.

    Mixture components are stacked on the first axis (K); each prior covariance is a physical part
    plus the residual's part for a unit amplitude, scaled per sample.
    """

    depth_mm: float
    aa: np.ndarray  # 0-based AA indices, arclength order
    aa_s: np.ndarray
    inv_w: np.ndarray  # 1 / weight per AA
    basis: _Basis
    grid: rod.Grid
    a: np.ndarray  # (2m, P): grating averages of the basis
    c_phys: np.ndarray  # (K, P, P)
    c_res: np.ndarray  # (K, P, P)
    pa_phys: np.ndarray  # (K, P, 2m): Sigma0 A^T
    pa_res: np.ndarray
    apa_phys: np.ndarray  # (K, 2m, 2m): A Sigma0 A^T
    apa_res: np.ndarray
    c_res_bar: np.ndarray  # (K, P, P): the error bar's residual (length ERROR_BAR_RESIDUAL_LENGTH_MM)
    pa_res_bar: np.ndarray
    apa_res_bar: np.ndarray
    res_floor2: np.ndarray  # (K,): residual_per_mm^2
    res_bar2: np.ndarray  # (K,): error_bar_residual_per_mm^2 (the error bar's residual)
    res_rel2: np.ndarray  # (K,): residual_relative^2
    log_w: np.ndarray  # (K,): log prior weight of each component
    rel: np.ndarray  # (K,): 1.0 where the component's prior is relative to the readings
    noise_cov: np.ndarray  # (m, 2, 2): interrogator noise, 1/mm^2
    axes: np.ndarray  # (P,) int: the body axis each basis function bends about (p % 2)
    phi_ax: np.ndarray  # (P, 4, N+1): the grid's basis values about each function's own axis
    phi_nodes: np.ndarray  # (P, N+1, 3): the basis at the grid's nodes (contiguous)
    stiffness: np.ndarray
    r0: np.ndarray
    theta0_rad: float
    turned_base_mm: float  # the turned, uninstrumented base is [0, turned_base_mm] (0: none)
    blind: np.ndarray  # (K,): error_bar_turned_base^2 per regime
    bar_phys: np.ndarray  # (K,): error_bar_physical^2 per regime
    inv_t: float  # 1 / T, the evidence's temperature
    fixed: dict = field(default_factory=dict)  # the ShapeResult fields every sample of this set-up shares


def _segment_edges(depth_mm: float, tissue, rotations, theta0_deg: float) -> np.ndarray:
    cuts = []
    if tissue is not None and tissue.n_layers > 1:
        cuts += list(tissue.boundary_arclengths(depth_mm, theta0_deg=theta0_deg, rotations=rotations))
    if rotations is not None and len(rotations):
        cuts += [float(d) for d in rotations.depths_mm]
    cuts = sorted(c for c in set(cuts) if 1e-6 < c < depth_mm - 1e-6)
    return np.array([0.0, *cuts, float(depth_mm)])


def _noise_maps(needle) -> np.ndarray:
    """Per AA the linear map from one grating's wavelength (nm) to curvature (1/mm), shape (n_aa, 2, n_channels)."""
    from .fbg import compensation_matrix

    p = compensation_matrix(needle.n_channels, needle.central_core_channel)
    return 1e-3 * np.einsum("aij,jk->aik", needle.calibration, p)


def _make_setup(needle, depth_mm: float, aa: np.ndarray, aa_s: np.ndarray, w: np.ndarray, *, ds_mm: float,
                theta0_deg: float, tissue, rotations, prior: tuple, noise_pm: float,
                grating_length_mm: float, temperature: float) -> _Setup:
    if not (math.isfinite(ds_mm) and ds_mm > 0):
        raise EstimationError(f"integration step must be > 0 mm, got {ds_mm}")
    edges = _segment_edges(depth_mm, tissue, rotations, theta0_deg)
    prior = _regimes_used(prior, depth_mm, tissue, rotations, theta0_deg, aa.size)
    if not prior:
        raise EstimationError("prior: every regime needs rotations or layers or fewer AAs read, and the insertion "
                              "has none of them")
    basis = _Basis(float(depth_mm), edges, rotations, max(p.n_residual for p in prior),
                   tuple(sorted({p.tip_length_mm for p in prior})))
    grid = rod.make_grid(depth_mm, ds_mm, basis)
    cov0 = tuple(basis.prior_covariance(p) for p in prior)
    # readings: the profile averaged over each grating (straight in the guide, s < 0; no fibre past the tip)
    x, wts = _GAUSS
    half = 0.5 * grating_length_mm
    pts = np.minimum(aa_s[:, None] + half * x[None, :], depth_mm) if half > 0 else aa_s[:, None]
    wq = wts / wts.sum() if half > 0 else np.ones(1)
    vals = basis.basis(pts.reshape(-1)).reshape(basis.n_params, aa_s.size, -1, 3)
    vals = np.where((pts >= 0)[None, :, :, None], vals, 0.0)
    avg = np.einsum("pmqc,q->mcp", vals[..., :2], wq)  # (m, 2, P)
    a = avg.reshape(2 * aa_s.size, basis.n_params)
    maps = _noise_maps(needle)[aa]
    noise = (noise_pm * 1e-3) ** 2 * np.einsum("aij,akj->aik", maps, maps)
    c_phys = np.array([c for c, _ in cov0])
    c_res = np.array([r for _, r in cov0])
    pa_phys, pa_res = c_phys @ a.T, c_res @ a.T
    c_res_bar = np.array([basis.prior_covariance(replace(p, residual_length_mm=ERROR_BAR_RESIDUAL_LENGTH_MM))[1]
                          for p in prior])
    pa_res_bar = c_res_bar @ a.T
    return _Setup(float(depth_mm), aa, aa_s, 1.0 / w, basis, grid, np.ascontiguousarray(a), c_phys, c_res,
                  pa_phys, pa_res, a @ pa_phys, a @ pa_res, c_res_bar, pa_res_bar, a @ pa_res_bar,
                  np.array([p.residual_per_mm**2 for p in prior]),
                  np.array([(p.residual_per_mm if p.error_bar_residual_per_mm is None else p.error_bar_residual_per_mm) ** 2
                            for p in prior]),
                  np.array([p.residual_relative**2 for p in prior]), np.log([p.weight for p in prior]),
                  np.array([1.0 if p.relative else 0.0 for p in prior]),
                  np.ascontiguousarray(noise),
                  np.arange(basis.n_params, dtype=np.int64) % 2,
                  np.ascontiguousarray(grid.phi[np.arange(basis.n_params), :, :, np.arange(basis.n_params) % 2]),
                  np.ascontiguousarray(grid.phi[:, 1]),
                  np.ascontiguousarray(needle.stiffness, dtype=float), rod.rot_x(math.radians(theta0_deg)),
                  math.radians(theta0_deg), _turned_base(rotations, aa_s, half),
                  np.array([p.error_bar_turned_base**2 for p in prior]),
                  np.array([p.error_bar_physical**2 for p in prior]), 1.0 / float(temperature))


def _regimes_used(prior: tuple, depth_mm: float, tissue, rotations, theta0_deg: float, n_read: int) -> tuple:
    """The regimes of ``prior`` this insertion uses: those that need rotations or layers only when it has them,
    those of few AAs only when ``n_read`` is as few."""
    rotated = rotations is not None and len(rotations) > 0
    layered = _segment_edges(depth_mm, tissue, None, theta0_deg).size > 2
    return tuple(p for p in prior if (rotated or not p.needs_rotations) and (layered or not p.needs_layers)
                 and (p.max_aas_read is None or n_read <= p.max_aas_read))


def _regime_log_evidence(needle, curvatures, depth_mm: float, *, theta0_deg: float = 0.0, tissue=None,
                         rotations=None, noise_pm: float = NOISE_PM, prior=DEFAULT_PRIOR) -> tuple[list[str], np.ndarray]:
    """Names and log evidence (T = 1, up to a common constant) of the regimes of ``prior`` the readings use.

    For tuning the odds offline (tools/tune_odds.py): the default's tip is the mean of the regimes' own tips
    weighed by odds x evidence^(1/T).
    """
    idx, s, w, y, _ = _readings(needle, curvatures, depth_mm, None)
    setup = _make_setup(needle, depth_mm, idx, s, w, ds_mm=0.5, theta0_deg=theta0_deg, tissue=tissue,
                        rotations=rotations, prior=prior, noise_pm=noise_pm, grating_length_mm=GRATING_LENGTH_MM,
                        temperature=1.0)
    post = _posterior(y, setup.noise_cov, setup.inv_w, _calibration_vector(_calibration_error(needle, None)),
                      setup.apa_phys, setup.apa_res, setup.pa_phys, setup.pa_res, setup.res_floor2, setup.res_rel2,
                      np.zeros_like(setup.log_w), setup.rel, 1.0)
    names = [p.name for p in _regimes_used(prior, depth_mm, tissue, rotations, theta0_deg, idx.size)]
    return names, np.log(np.maximum(post[2], 1e-300))


def _turned_base(rotations, aa_s: np.ndarray, half_grating_mm: float) -> float:
    """Arclength up to which the shaft was cut before the last rotation and no AA reads it (mm)."""
    if rotations is None or not len(rotations):
        return 0.0
    return max(0.0, min(float(np.max(rotations.depths_mm)), float(np.min(aa_s)) - half_grating_mm))


# ------------------------------------------------------------------------------------------ kernel
@njit(cache=True)
def _cholesky(s):
    """Lower Cholesky factor of a small symmetric positive-definite matrix (raises on a non-positive pivot)."""
    n = s.shape[0]
    out = np.zeros((n, n))
    for j in range(n):
        d = s[j, j]
        for c in range(j):
            d -= out[j, c] * out[j, c]
        if not d > 0.0:
            raise np.linalg.LinAlgError("matrix is not positive definite")
        out[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            v = s[i, j]
            for c in range(j):
                v -= out[i, c] * out[j, c]
            out[i, j] = v / out[j, j]
    return out


@njit(cache=True)
def _chol_solve_lower(chol, b):
    # forward substitution L x = b for b (n, k), column by column in loops: row-slice arithmetic
    # pulls numba's shape-mismatch error formatting into the compile
    n = chol.shape[0]
    k = b.shape[1]
    x = b.copy()
    for i in range(n):
        d = chol[i, i]
        for c in range(k):
            acc = x[i, c]
            for j in range(i):
                acc -= chol[i, j] * x[j, c]
            x[i, c] = acc / d
    return x


@njit(cache=True)
def _chol_solve_upper(chol, b):
    # back substitution L^T x = b for b (n, k), in loops
    n = chol.shape[0]
    k = b.shape[1]
    x = b.copy()
    for i in range(n - 1, -1, -1):
        d = chol[i, i]
        for c in range(k):
            acc = x[i, c]
            for j in range(i + 1, n):
                acc -= chol[j, i] * x[j, c]
            x[i, c] = acc / d
    return x


@njit(cache=True)
def _weights(log_w):
    """Normalized weights exp(log_w) / sum exp(log_w), shifted by the largest for range."""
    n = log_w.size
    top = log_w[0]  # a loop: log_w.max() costs ~1.3 s of compilation
    for k in range(1, n):
        if log_w[k] > top:
            top = log_w[k]
    w = np.empty(n)
    total = 0.0
    for k in range(n):
        w[k] = math.exp(log_w[k] - top)
        total += w[k]
    for k in range(n):
        w[k] /= total
    return w


# inline: one caller (_posterior, which hands it on); a kernel of its own costs ~0.5 s more to compile
@njit(cache=True, inline="always")
def _measurement_cov(y, noise, inv_w, cal):
    """Noise + calibration covariance of the 2m readings (AA-major), at the readings y (m, 2).

    cal = [scale^2, angle^2, common angle^2 (rad^2), floor^2 (1/mm^2)]; a small rotation of a
    reading y is J y = [-y2, y1].
    """
    m = y.shape[0]
    cov = np.zeros((2 * m, 2 * m))
    for j in range(m):
        ja0, ja1 = -y[j, 1], y[j, 0]
        for l in range(m):
            jb0, jb1 = -y[l, 1], y[l, 0]
            cov[2 * j, 2 * l] += cal[2] * ja0 * jb0
            cov[2 * j, 2 * l + 1] += cal[2] * ja0 * jb1
            cov[2 * j + 1, 2 * l] += cal[2] * ja1 * jb0
            cov[2 * j + 1, 2 * l + 1] += cal[2] * ja1 * jb1
        jy = (ja0, ja1)
        for a in range(2):
            for b in range(2):
                v = noise[j, a, b] + cal[0] * y[j, a] * y[j, b] + cal[1] * jy[a] * jy[b]
                if a == b:
                    v += cal[3]
                cov[2 * j + a, 2 * j + b] += v * inv_w[j]
    return cov


@njit(cache=True)
def _posterior(y, noise, inv_w, cal, apa_phys, apa_res, pa_phys, pa_res, res_floor2, res_rel2, log_w, rel, inv_t):
    """Per mixture component: posterior mean (K, P), Cholesky factors (K, 2m, 2m), weights (K,), the
    residual's variance (K,) and the physical terms' variance scale (K,); and the readings' covariance
    (2m, 2m) of :func:`_measurement_cov`.

    Plain loops throughout: matrices of 2m <= 8 rows, and numba compiles loops several times faster
    than its slice-assignment and matmul variants (the first run's compile).
    """
    k_n, p_n, m2 = pa_phys.shape
    ymax = 0.0
    yv = np.empty((m2, 1))  # a column: the triangular solves take (n, k)
    for j in range(y.shape[0]):
        for c in range(2):
            yv[2 * j + c, 0] = y[j, c]
            v = abs(y[j, c])
            if v > ymax:  # max(ymax, v), as the builtin does it: its compilation costs ~0.1 s
                ymax = v
    meas = _measurement_cov(y, noise, inv_w, cal)
    means = np.zeros((k_n, p_n))
    chols = np.empty((k_n, m2, m2))  # every entry is written below; a 3-d np.zeros: three more numba compiles
    logev = np.zeros(k_n)
    var = np.zeros(k_n)
    phys = np.empty(k_n)
    yref2 = (RELATIVE_FLOOR_PER_MM if RELATIVE_FLOOR_PER_MM > ymax else ymax) ** 2
    s = np.empty((m2, m2))
    for k in range(k_n):
        phys[k] = yref2 if rel[k] != 0.0 else 1.0
        pk = phys[k]
        vk = res_floor2[k] * pk + res_rel2[k] * ymax * ymax
        var[k] = vk
        for a in range(m2):
            for c in range(m2):
                s[a, c] = pk * apa_phys[k, a, c] + vk * apa_res[k, a, c] + meas[a, c]
        chol = _cholesky(s)
        z = _chol_solve_lower(chol, yv)
        alpha = _chol_solve_upper(chol, z)
        for p in range(p_n):
            acc = 0.0
            for a in range(m2):
                acc += (pk * pa_phys[k, p, a] + vk * pa_res[k, p, a]) * alpha[a, 0]
            means[k, p] = acc
        zz = 0.0
        ld = 0.0
        for a in range(m2):
            zz += z[a, 0] * z[a, 0]
            ld += math.log(chol[a, a])
            for c in range(m2):
                chols[k, a, c] = chol[a, c]
        logev[k] = log_w[k] + inv_t * (-0.5 * zz - ld)  # the evidence tempered (1 / T)
    return means, chols, _weights(logev), var, phys, meas


@njit(cache=True)
def _shape_kernel(y, noise, inv_w, cal, apa_phys, apa_res, pa_phys, pa_res, c_phys, c_res, res_floor2, res_rel2,
                  log_w, rel, apa_res_bar, pa_res_bar, c_res_bar, res_bar2, spread2, phi_ax, phi_nodes, h, n_steps, b,
                  r0, axes, blind, turned_base_mm, model2, bar_phys, amplitudes, entry_mean, entry_compliance, inv_t):
    """Posterior mean profile -> rod -> shape, and the tip covariance of the mixture.

    The regimes' weights and means are the shape's; within each regime the covariance is that of
    the error bar's model (residual amplitude ``res_bar2`` in place of ``res_floor2``), averaged over
    that amplitude and ``amplitudes`` (relative to the largest reading) by the readings' evidence. Regimes of
    weight under 1e-6 are left out of the covariance (their share is below the round-off of the
    95 % radius's other terms). ``entry_mean`` and ``entry_compliance`` are the guide's compliance 1/k and its sd
    (0 for a rigid hold): the shape (untilted here; :func:`_shape` turns it) and the bar count the tilt.
    """
    means, chols, wts, var, phys, meas = _posterior(y, noise, inv_w, cal, apa_phys, apa_res, pa_phys, pa_res,
                                                    res_floor2, res_rel2, log_w, rel, inv_t)
    k_n, p_n = means.shape
    mean = np.zeros(p_n)
    for k in range(k_n):
        for p in range(p_n):
            mean[p] += wts[k] * means[k, p]
    # the profile on the grid: one basis function for the rod (u = omega - omega_0 stays 0)
    n1 = n_steps + 1
    prof = np.zeros(4 * n1 * 3).reshape((1, 4, n1, 3))  # np.zeros of a 4-tuple: three more numba compiles
    for p in range(p_n):
        c = mean[p]
        ax = p & 1  # basis function p bends about body axis p % 2 only (_Basis)
        if c == 0.0:
            continue
        for q in range(4):
            for i in range(n1):
                prof[0, q, i, ax] += c * phi_ax[p, q, i]
    w_init = prof[0, 1, 0].copy()
    # rod.solve_into on our own buffers, not rod.solve_kernel: one compiled layer less for the first run
    w = np.empty((n1, 3))
    frames = np.empty((n1, 3, 3))
    pos = np.empty((n1, 3))
    kc = np.empty(1)
    kc[0] = 1.0
    rod.solve_into(w_init, kc, prof, h, n_steps, b, r0, w, np.empty((n1, 3)), frames, pos)
    jac = rod.tip_jacobian_axes(h, frames, pos, phi_nodes, axes)
    if entry_mean > 0.0:
        # the guide's give turns the shaft by c R(0) B w(0) (c = 1/k, _shape): the tip moves with the profile's
        # value at the base too, so w(0)'s uncertainty (a deep insertion's unread base) reaches the bar through it
        lx, ly, lz = pos[-1, 0] - pos[0, 0], pos[-1, 1] - pos[0, 1], pos[-1, 2] - pos[0, 2]
        for p in range(p_n):
            ax = p & 1
            v = entry_mean * b[ax] * phi_ax[p, 1, 0]
            if v == 0.0:
                continue
            ex, ey, ez = frames[0, 0, ax], frames[0, 1, ax], frames[0, 2, ax]
            jac[0, p] += v * (ey * lz - ez * ly)
            jac[1, p] += v * (ez * lx - ex * lz)
            jac[2, p] += v * (ex * ly - ey * lx)
    # tip covariance sum_k w_k sum_j p_kj [J Sigma_kj J^T + spread d_k d_k^T], Sigma_kj from the error bar's
    # model with residual amplitude j (p_kj: the readings' evidence for it), for the regimes that carry weight
    ymax = 0.0
    for j in range(y.shape[0]):
        for c in range(2):
            v = abs(y[j, c])
            if v > ymax:
                ymax = v
    m2 = meas.shape[0]
    yv = np.empty((m2, 1))
    for j in range(y.shape[0]):
        for c in range(2):
            yv[2 * j + c, 0] = y[j, c]
    yref = RELATIVE_FLOOR_PER_MM if RELATIVE_FLOOR_PER_MM > ymax else ymax
    n_v = amplitudes.size + 1
    cov = np.zeros((3, 3))
    s = np.empty((m2, m2))
    jpa_p = np.empty((m2, 3))  # (J Sigma0_phys A^T)^T and the residual's (J R A^T)^T
    jpa_r = np.empty((m2, 3))
    jpa = np.empty((m2, 3))
    jc_p = np.empty((3, p_n))  # J Sigma0_phys and J R
    jc_r = np.empty((3, p_n))
    jcj_p = np.zeros((3, 3))  # J Sigma0_phys J^T and J R J^T
    jcj_r = np.zeros((3, 3))
    vs = np.empty(n_v)
    logev = np.empty(n_v)
    covs = np.empty((n_v, 3, 3))
    for k in range(k_n):
        if wts[k] < 1e-6:
            continue
        pk = phys[k] * bar_phys[k]
        for r in range(3):
            for a in range(m2):
                acc_p = 0.0
                acc_r = 0.0
                for p in range(p_n):
                    acc_p += jac[r, p] * pa_phys[k, p, a]
                    acc_r += jac[r, p] * pa_res_bar[k, p, a]
                jpa_p[a, r] = pk * acc_p
                jpa_r[a, r] = acc_r
            for q in range(p_n):
                acc_p = 0.0
                acc_r = 0.0
                for p in range(p_n):
                    acc_p += jac[r, p] * c_phys[k, p, q]
                    acc_r += jac[r, p] * c_res_bar[k, p, q]
                jc_p[r, q] = acc_p
                jc_r[r, q] = acc_r
        for r in range(3):
            for t in range(3):
                acc_p = 0.0
                acc_r = 0.0
                for q in range(p_n):
                    acc_p += jc_p[r, q] * jac[t, q]
                    acc_r += jc_r[r, q] * jac[t, q]
                jcj_p[r, t] = pk * acc_p
                jcj_r[r, t] = acc_r
        d = np.zeros(3)
        for r in range(3):
            for p in range(p_n):
                d[r] += jac[r, p] * (means[k, p] - mean[p])
        # the residual's amplitude in the error bar: the regime's own, or a larger one that the readings
        # favour (their evidence under the error bar's model, equal prior odds): a regime whose readings
        # disagree with its own picture is less sure of the shaft where no AA reads it
        own = res_bar2[k] * phys[k] + res_rel2[k] * ymax * ymax
        vs[0] = own
        for j in range(amplitudes.size):
            v = (amplitudes[j] * yref) ** 2
            vs[j + 1] = v if v > own else own
        for j in range(n_v):
            vb = vs[j]
            for a in range(m2):
                for c in range(m2):
                    s[a, c] = pk * apa_phys[k, a, c] + vb * apa_res_bar[k, a, c] + meas[a, c]
                for r in range(3):
                    jpa[a, r] = jpa_p[a, r] + vb * jpa_r[a, r]
            chol = _cholesky(s)
            zy = _chol_solve_lower(chol, yv)
            ev = 0.0
            for a in range(m2):
                ev -= 0.5 * zy[a, 0] * zy[a, 0] + math.log(chol[a, a])
            logev[j] = ev
            half = _chol_solve_lower(chol, jpa)
            z = _chol_solve_upper(chol, half)  # S^-1 A Sigma0 J^T: the tip's gain on the readings
            for r in range(3):
                for t in range(3):
                    v = jcj_p[r, t] + vb * jcj_r[r, t]
                    for a in range(m2):
                        v -= half[a, r] * half[a, t]
                    # of which the readings' own error (noise, calibration) G M G^T; the rest, (I - G A) Sigma0
                    # (I - G A)^T, and the spread are the model-form part, which the error bar scales
                    vm = 0.0
                    for a in range(m2):
                        acc = 0.0
                        for c in range(m2):
                            acc += meas[a, c] * z[c, t]
                        vm += z[a, r] * acc
                    covs[j, r, t] = vm + model2 * (v - vm + spread2 * d[r] * d[t])
        pv = _weights(logev)
        for j in range(n_v):
            pj = wts[k] * pv[j]
            for r in range(3):
                for t in range(3):
                    cov[r, t] += pj * covs[j, r, t]
    # the turned, uninstrumented base, for the regimes that do not follow the rotations: a constant
    # curvature over [0, turned_base_mm] about either bending axis turns the rest of the shaft about r(s)
    n_base = int(turned_base_mm / h)
    if pos.shape[0] - 1 < n_base:
        n_base = pos.shape[0] - 1
    bw = 0.0
    for k in range(k_n):
        bw += wts[k] * blind[k]
    if n_base > 0 and bw > 0.0:
        scale = model2 * bw * ymax * ymax
        for a in range(2):
            g = np.zeros(3)
            for i in range(n_base + 1):
                # the base's own curvature turns the shaft through the guide's give too (weight c EI, not h)
                wt = h if i < n_base else entry_mean * b[a]
                if wt == 0.0:
                    continue
                j = i if i < n_base else 0
                lx = pos[-1, 0] - pos[j, 0]
                ly = pos[-1, 1] - pos[j, 1]
                lz = pos[-1, 2] - pos[j, 2]
                ex, ey, ez = frames[j, 0, a], frames[j, 1, a], frames[j, 2, a]
                g[0] += wt * (ey * lz - ez * ly)
                g[1] += wt * (ez * lx - ex * lz)
                g[2] += wt * (ex * ly - ey * lx)
            for r in range(3):
                for t in range(3):
                    cov[r, t] += scale * g[r] * g[t]
    # the entry's give: a guide of rotational stiffness k lets the base tilt by its moment over k,
    # (EI_1 w_1(0), EI_2 w_2(0)) / k about the base's bending axes, which no curvature reading sees (a rigid
    # turn of the whole shaft; _shape turns the shape by it); entry_compliance is the sd of 1/k: the tilt's
    # uncertainty, counted as stated, one sd either way, not scaled
    if entry_compliance > 0.0:
        tilt = np.zeros(3)
        for r in range(3):
            tilt[r] = entry_compliance * (frames[0, r, 0] * b[0] * w[0, 0] + frames[0, r, 1] * b[1] * w[0, 1])
        lx = pos[-1, 0] - pos[0, 0]
        ly = pos[-1, 1] - pos[0, 1]
        lz = pos[-1, 2] - pos[0, 2]
        g = (tilt[1] * lz - tilt[2] * ly, tilt[2] * lx - tilt[0] * lz, tilt[0] * ly - tilt[1] * lx)
        for r in range(3):
            for t in range(3):
                cov[r, t] += g[r] * g[t]
    return mean, w, frames, pos, cov


@lru_cache(maxsize=64)
def _calibration_vector(cal: CalibrationError) -> np.ndarray:
    """[scale^2, angle^2, common angle^2 (rad^2), floor^2 (1/mm^2)] of the kernels."""
    v = np.array([cal.scale**2, math.radians(cal.angle_deg) ** 2, math.radians(cal.common_angle_deg) ** 2,
                  cal.floor_per_mm**2])
    v.flags.writeable = False
    return v


_RESULT_FIELDS = tuple(f.name for f in fields(ShapeResult))


@lru_cache(maxsize=1)
def _radius_args() -> tuple:
    return radius95_kernel_args()


@lru_cache(maxsize=8)
def _amplitudes(values: tuple) -> np.ndarray:
    v = np.array(values, dtype=float).reshape(-1)
    if not (np.isfinite(v).all() and (v >= 0).all()):
        raise EstimationError(f"ERROR_BAR_AMPLITUDES must be finite numbers >= 0, got {values!r}")
    v.flags.writeable = False
    return v


def _theta0_covariance(pos: np.ndarray, setup: _Setup, rotations, sd_rad: float) -> np.ndarray:
    """The tip's covariance (mm^2, the kernel's frame) from an uncertain theta0 of sd ``sd_rad``.

    R(0) = Rot_x(theta0) multiplies the whole solution from the left, so in the insertion frame the shape is
    Rot_x(theta0) q with q free of theta0, and the tip moves by e_x x r_tip per radian (exact to first order;
    a guide's give tilts the shape by a fraction of a degree more, second order). The kernel's frame is the
    insertion frame turned back by G = Rot_x(theta0) Rot_z(a) Rot_x(theta0)^T (a: the rotations' angle at the
    tip, :func:`needleshape.tissue.insertion_frame_rotation`), where that axis is G^T e_x = Rot_x(theta0)
    (cos a, -sin a, 0).
    """
    a = 0.0 if rotations is None or len(rotations) == 0 else float(rotations.angle_at(setup.depth_mm))
    axis = rod.rot_x(setup.theta0_rad) @ np.array([math.cos(a), -math.sin(a), 0.0])
    g = np.cross(axis, pos[-1] - pos[0])
    return sd_rad**2 * np.outer(g, g)


def _kernel(setup: _Setup, y: np.ndarray, cal: CalibrationError, entry: tuple[float, float], model_scale: float):
    """The kernel's mean, profile, frames, positions (untilted, the kernel's frame) and tip covariance, with the
    model-form part of the covariance scaled by ``model_scale``."""
    g = setup.grid
    k_entry, k_sd = entry
    # the bar counts the tilt's uncertainty: the compliance 1/k has sd k_sd / k^2 (first order; k_sd = k: the tilt)
    compliance_sd = k_sd / k_entry**2 if math.isfinite(k_entry) else 0.0
    try:
        return _shape_kernel(y, setup.noise_cov, setup.inv_w, _calibration_vector(cal), setup.apa_phys, setup.apa_res,
                             setup.pa_phys, setup.pa_res, setup.c_phys, setup.c_res,
                             setup.res_floor2, setup.res_rel2, setup.log_w, setup.rel,
                             setup.apa_res_bar, setup.pa_res_bar, setup.c_res_bar, setup.res_bar2,
                             ERROR_BAR_SPREAD**2, setup.phi_ax, setup.phi_nodes,
                             g.h, g.n_steps, setup.stiffness, setup.r0, setup.axes,
                             setup.blind, setup.turned_base_mm, model_scale**2,
                             setup.bar_phys, _amplitudes(tuple(ERROR_BAR_AMPLITUDES)),
                             1.0 / k_entry, compliance_sd, setup.inv_t)
    except np.linalg.LinAlgError as exc:  # only with no noise, no calibration floor and a degenerate prior
        raise EstimationError("the readings' covariance is singular: give the interrogator noise or a calibration "
                              "floor > 0") from exc


def _shape(setup: _Setup, needle, y: np.ndarray, cal: CalibrationError, note: str, rotations,
           entry: tuple[float, float], theta0_sd_rad: float = 0.0, bar_scale: float = 1.0,
           kernel_out: tuple | None = None) -> ShapeResult:
    """The ShapeResult of one sample; ``kernel_out``: :func:`_kernel`'s output at this ``bar_scale``, if already
    computed."""
    g = setup.grid
    k_entry = entry[0]
    if kernel_out is None:
        kernel_out = _kernel(setup, y, cal, entry, ERROR_BAR_MODEL_SCALE * bar_scale)
    mean, w, frames, pos, cov = kernel_out
    if theta0_sd_rad > 0.0:
        cov = cov + _theta0_covariance(pos, setup, rotations, theta0_sd_rad)
    radius = float(radius_kernel(cov, *_radius_args()))  # of a rigid turn's covariance R cov R^T too
    if math.isfinite(k_entry):  # the guide gives: the whole shaft turns about the insertion point by m(0) / k
        pos, frames = tilt_shape(pos, frames, base_moment(frames, w, setup.stiffness) / k_entry)
    r = setup.a @ mean - y.reshape(-1)
    msg = MESSAGE + (f"; {note}" if note else "")
    if not setup.fixed:
        setup.fixed.update(method="bayesian", depth_mm=setup.depth_mm, s_mm=g.s_mm, kappa_c=np.empty(0), iterations=0,
                           converged=True, aa_index=setup.aa, aa_s_mm=setup.aa_s, theta0_rad=setup.theta0_rad, _fit=None)
    # a result without the frozen dataclass's per-field __init__ (estimate._new_result): ~6 us a sample
    res = _new_result(dict.fromkeys(_RESULT_FIELDS), **setup.fixed, positions_mm=pos, frames=frames, curvature=w,
                      w_init=w[0].copy(), eta=mean, residuals=r, cost=0.5 * float(r @ r), measured=y, message=msg,
                      intrinsic_curvature=w, tip_radius95_mm=radius)
    if rotations is not None and len(rotations):
        from .tissue import to_insertion_frame

        res = to_insertion_frame(res, rotations, setup.r0)  # about the nominal base, not the tilted one
    return res


def _calibration_error(needle, calibration_error) -> CalibrationError:
    """The caller's figures, else the needle file's, else the stated jig default."""
    if calibration_error is not None:
        return calibration_error
    own = getattr(needle, "calibration_error", None)
    return own if own is not None else DEFAULT_CALIBRATION_ERROR


def check_theta0_sd(value) -> float:
    """``theta0_sd_deg`` as a float (deg), or an EstimationError saying why not: the one check of it (the method,
    the live pipeline and its recordings, replay)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and 0 <= value <= THETA0_SD_MAX_DEG):
        raise EstimationError(f"theta0_sd_deg must be a number in [0, {THETA0_SD_MAX_DEG:g}] (deg), got {value!r}")
    return float(value)


def check_error_bar_scale(value) -> float:
    """``error_bar_scale`` as a float, or :class:`EstimationError`: a finite number in (0, ERROR_BAR_SCALE_MAX]."""
    number = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
    if not (number and 0 < value <= ERROR_BAR_SCALE_MAX):
        raise EstimationError(f"error_bar_scale must be a number in (0, {ERROR_BAR_SCALE_MAX:g}], got {value!r}")
    return float(value)


def _check_options(needle, noise_pm, grating_length_mm, prior, calibration_error, entry_stiffness_nmm_per_rad,
                   entry_stiffness_sd_nmm_per_rad, theta0_sd_deg):
    if not (isinstance(noise_pm, (int, float)) and math.isfinite(noise_pm) and noise_pm >= 0):
        raise EstimationError(f"noise_pm must be a finite number >= 0, got {noise_pm!r}")
    if not (isinstance(grating_length_mm, (int, float)) and math.isfinite(grating_length_mm) and grating_length_mm >= 0):
        raise EstimationError(f"grating_length_mm must be a finite number >= 0, got {grating_length_mm!r}")
    temperature = None  # None: the default's, chosen per sample by _resolved
    if prior is not None:
        prior = (prior,) if isinstance(prior, Prior) else tuple(prior) if isinstance(prior, (tuple, list)) else None
        temperature = EVIDENCE_TEMPERATURE
        if not prior or not all(isinstance(p, Prior) for p in prior):
            raise EstimationError("prior must be a bayesian.Prior or a non-empty sequence of them (a mixture), or None")
    k = entry_stiffness_nmm_per_rad
    if isinstance(k, bool) or not isinstance(k, (int, float)) or not k > 0 or math.isnan(k):
        raise EstimationError(f"entry_stiffness_nmm_per_rad must be a number > 0 (inf: a rigid hold), got {k!r}")
    sd = entry_stiffness_sd_nmm_per_rad
    if sd is not None:
        if isinstance(sd, bool) or not isinstance(sd, (int, float)) or not (math.isfinite(sd) and sd >= 0):
            raise EstimationError(f"entry_stiffness_sd_nmm_per_rad must be a finite number >= 0 or None, got {sd!r}")
        if not math.isfinite(k):
            raise EstimationError("entry_stiffness_sd_nmm_per_rad is the sd of a stated entry_stiffness_nmm_per_rad; "
                                  "a rigid hold (inf) has none")
    if calibration_error is not None and not isinstance(calibration_error, CalibrationError):
        raise EstimationError("calibration_error must be a needleshape.needle.CalibrationError or None, got "
                              f"{type(calibration_error).__name__}")
    return prior, temperature, (float(k), float(k) if sd is None else float(sd)), math.radians(check_theta0_sd(theta0_sd_deg))


def _readings(needle, curvatures, depth_mm, weights, selected=None):
    idx, s, w = select_aas(needle, depth_mm, weights) if selected is None else selected
    kappa = np.asarray(curvatures, dtype=float)
    if kappa.shape != (needle.n_aa, 2):
        raise EstimationError(f"curvatures have shape {kappa.shape}, expected ({needle.n_aa}, 2) (AAs x [w1, w2])")
    y = kappa[idx]
    if y.size and np.isfinite(y).all():  # the usual sample: nothing lost
        amax = float(np.abs(y).max(initial=0.0))
        if amax > 1.0:
            raise EstimationError(f"curvatures of {amax:.3g} 1/mm (a radius under 1 mm): not a needle's")
        return idx, s, w, np.ascontiguousarray(y), ""
    good = np.isfinite(y).all(axis=1)
    if not good.any():
        raise EstimationError(f"no usable active area at depth {depth_mm} mm: every inserted AA has a lost peak")
    note = "" if good.all() else f"AA {', '.join(str(i + 1) for i in idx[~good])} left out (lost peak)"
    if np.abs(y[good]).max(initial=0.0) > 1.0:
        raise EstimationError(f"curvatures of {np.abs(y[good]).max():.3g} 1/mm (a radius under 1 mm): not a needle's")
    return idx[good], s[good], w[good], np.ascontiguousarray(y[good]), note


def bayesian_shape(needle, curvatures, depth_mm: float, *, theta0_deg: float = 0.0, ds_mm: float = 0.5,
                   weights=None, tissue=None, rotations=None, noise_pm: float = NOISE_PM,
                   grating_length_mm: float = GRATING_LENGTH_MM, prior=None,
                   calibration_error: CalibrationError | None = None,
                   entry_stiffness_nmm_per_rad: float = math.inf,
                   entry_stiffness_sd_nmm_per_rad: float | None = None, theta0_sd_deg: float = 0.0,
                   error_bar_scale: float = 1.0) -> ShapeResult:
    """Shape and error bar from the posterior of the curvature profile (module docstring).

    Parameters
    ----------
    needle : Needle
    curvatures : array_like, shape (n_aa, 2)
        Measured (omega_1, omega_2) per AA in 1/mm (NaN rows: lost peaks, left out).
    depth_mm : float
        Insertion depth L.
    theta0_deg : float
        Initial rotation, R(0) = Rot_x(theta0).
    ds_mm : float
        Integration step of the shape.
    weights : array_like, shape (n_aa,), optional
        Relative inverse noise variances of the AAs (default the needle's, else equal; 0 leaves out).
    tissue : needleshape.tissue.Tissue, optional
        Its layer boundaries split the load into one term per layer.
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations: they turn the bevel's direction and split the load; the shape is
        returned in the insertion frame (as :func:`needleshape.tissue.to_insertion_frame`).
    noise_pm : float
        Interrogator noise per peak (pm) of the reading (an average of n samples: noise / sqrt(n)).
    grating_length_mm : float
        Length over which each AA averages the curvature (0: a point).
    prior : Prior or sequence of Prior, optional
        The regimes (one, or a mixture weighed at :data:`EVIDENCE_TEMPERATURE`); default the needle's
        :func:`default_prior`.
    calibration_error : needleshape.needle.CalibrationError, optional
        How wrong the needle's calibration may be; default the needle file's ``calibration_error``
        (written by ``needleshape calibrate``), else :data:`DEFAULT_CALIBRATION_ERROR`.
    entry_stiffness_nmm_per_rad : float
        Rotational stiffness k (N mm/rad) with which the guide holds the needle at the entry point,
        about the bending axes (default inf: a rigid hold, the paper's clamp). A hold that gives lets
        the base tilt by its moment over k, R(0) (EI w(0)) / k (:mod:`needleshape.entry`), a rigid turn
        of the whole shaft that no curvature reading sees: the shape takes it, and the error bar its
        uncertainty. ``needleshape calibrate entry`` (:func:`needleshape.entry.fit_entry_stiffness`)
        finds k from imaged insertions.
    entry_stiffness_sd_nmm_per_rad : float, optional
        Standard deviation of k (N mm/rad), e.g. the calibration's. The error bar counts the tilt's
        sd, sd / k times the tilt (first order in 1/k). Default: k itself, a stiffness known only in
        its size (the tilt's sd is the tilt).
    theta0_sd_deg : float
        Standard deviation of ``theta0_deg`` (deg, at most :data:`THETA0_SD_MAX_DEG`): how well the guide's
        misalignment is known, e.g. the spread of theta0 fitted to imaged calibration insertions
        (``needleshape fit-theta0``, :func:`needleshape.tissue.theta0_prediction_sd`). The error bar counts
        the rigid turn about the insertion frame's x axis that it allows (about L x sd at the tip); the shape
        is unchanged. Default 0: theta0 known exactly, as in the paper's protocol (theta0 fitted to the trial's
        own image) and the accuracy harness.
    error_bar_scale : float
        Multiplies the model-form part of the error bar (the regimes' residuals, their spread, the turned
        base; not the readings' own noise and calibration error, theta0's sd or the guide's give), in
        (0, :data:`ERROR_BAR_SCALE_MAX`]. Default 1: as set on the accuracy harness's training truths.
        ``needleshape calibrate error-bar`` (:func:`needleshape.errorbar.fit_error_bar_scale`) fits it to
        imaged insertions of one's own tissue, where the harness's truths may be wrong either way. The
        shape is unchanged.

    Returns
    -------
    ShapeResult
        ``method`` "bayesian"; ``eta`` the posterior mean coefficients; ``tip_radius95_mm`` the
        95 % sphere of the tip.

    Raises
    ------
    DepthError
        Depth <= 0, beyond the needle, or no AA inserted.
    EstimationError
        Wrong shapes, no usable AA, bad options.
    """
    bar_scale = check_error_bar_scale(error_bar_scale)
    setup, y, cal, note, entry, theta0_sd = _prepare(
        needle, curvatures, depth_mm, theta0_deg=theta0_deg, ds_mm=ds_mm, weights=weights, tissue=tissue,
        rotations=rotations, noise_pm=noise_pm, grating_length_mm=grating_length_mm, prior=prior,
        calibration_error=calibration_error, entry_stiffness_nmm_per_rad=entry_stiffness_nmm_per_rad,
        entry_stiffness_sd_nmm_per_rad=entry_stiffness_sd_nmm_per_rad, theta0_sd_deg=theta0_sd_deg)
    return _shape(setup, needle, y, cal, note, rotations, entry, theta0_sd, bar_scale)


def _prepare(needle, curvatures, depth_mm: float, *, theta0_deg, ds_mm, weights, tissue, rotations, noise_pm,
             grating_length_mm, prior, calibration_error, entry_stiffness_nmm_per_rad, entry_stiffness_sd_nmm_per_rad,
             theta0_sd_deg):
    """One sample's checked options, set-up and readings: (setup, y, calibration error, note, entry, theta0 sd)."""
    prior, temperature, entry, theta0_sd = _check_options(needle, noise_pm, grating_length_mm, prior, calibration_error,
                                                          entry_stiffness_nmm_per_rad, entry_stiffness_sd_nmm_per_rad,
                                                          theta0_sd_deg)
    idx, s, w, y, note = _readings(needle, curvatures, depth_mm, weights)
    prior, temperature = _resolved(needle, prior, temperature, depth_mm, idx)
    setup = _make_setup(needle, depth_mm, idx, s, w, ds_mm=ds_mm, theta0_deg=theta0_deg, tissue=tissue,
                        rotations=rotations, prior=prior, noise_pm=noise_pm, grating_length_mm=grating_length_mm,
                        temperature=temperature)
    return setup, y, _calibration_error(needle, calibration_error), note, entry, theta0_sd


@dataclass(frozen=True)
class TipCovariance:
    """The default's tip and the two parts of its error bar, in the insertion frame.

    Attributes
    ----------
    tip_mm : ndarray, shape (3,)
        The shape's tip (as :func:`bayesian_shape`'s).
    readings_mm2 : ndarray, shape (3, 3)
        The part ``error_bar_scale`` leaves as stated (mm^2): interrogator noise, the stated calibration error,
        theta0's sd, the guide's give.
    model_form_mm2 : ndarray, shape (3, 3)
        The model-form part at ``error_bar_scale`` 1 (mm^2); the tip's covariance at scale c is
        ``readings_mm2 + c**2 * model_form_mm2``.
    """

    tip_mm: np.ndarray
    readings_mm2: np.ndarray
    model_form_mm2: np.ndarray

    def covariance(self, error_bar_scale: float = 1.0) -> np.ndarray:
        """The tip's covariance (mm^2) at ``error_bar_scale``, shape (3, 3)."""
        return self.readings_mm2 + check_error_bar_scale(error_bar_scale) ** 2 * self.model_form_mm2

    def radius95(self, error_bar_scale: float = 1.0) -> float:
        """``tip_radius95_mm`` at ``error_bar_scale`` (mm)."""
        return float(radius_kernel(self.covariance(error_bar_scale), *_radius_args()))


def tip_covariance(needle, curvatures, depth_mm: float, *, theta0_deg: float = 0.0, ds_mm: float = 0.5,
                   weights=None, tissue=None, rotations=None, noise_pm: float = NOISE_PM,
                   grating_length_mm: float = GRATING_LENGTH_MM, prior=None,
                   calibration_error: CalibrationError | None = None,
                   entry_stiffness_nmm_per_rad: float = math.inf,
                   entry_stiffness_sd_nmm_per_rad: float | None = None, theta0_sd_deg: float = 0.0) -> TipCovariance:
    """The tip of :func:`bayesian_shape` and its error bar split into the readings' and the model-form part.

    For fitting ``error_bar_scale`` to imaged insertions (:mod:`needleshape.errorbar`). The parameters are
    :func:`bayesian_shape`'s but ``error_bar_scale``: the parts are at scale 1, and
    :meth:`TipCovariance.covariance` scales them.

    Returns
    -------
    TipCovariance
    """
    setup, y, cal, note, entry, theta0_sd = _prepare(
        needle, curvatures, depth_mm, theta0_deg=theta0_deg, ds_mm=ds_mm, weights=weights, tissue=tissue,
        rotations=rotations, noise_pm=noise_pm, grating_length_mm=grating_length_mm, prior=prior,
        calibration_error=calibration_error, entry_stiffness_nmm_per_rad=entry_stiffness_nmm_per_rad,
        entry_stiffness_sd_nmm_per_rad=entry_stiffness_sd_nmm_per_rad, theta0_sd_deg=theta0_sd_deg)
    full = _kernel(setup, y, cal, entry, ERROR_BAR_MODEL_SCALE)
    shape = _shape(setup, needle, y, cal, note, rotations, entry, theta0_sd, kernel_out=full)
    *_, pos, c_read = _kernel(setup, y, cal, entry, 0.0)
    c_model = full[4] - c_read  # the covariance is linear in scale^2
    if theta0_sd > 0.0:
        c_read = c_read + _theta0_covariance(pos, setup, rotations, theta0_sd)
    from .tissue import insertion_frame_rotation

    g = insertion_frame_rotation(setup.theta0_rad, rotations, setup.depth_mm)  # kernel frame -> insertion frame
    c_read, c_model = g @ c_read @ g.T, g @ c_model @ g.T
    return TipCovariance(np.array(shape.tip_mm, dtype=float), 0.5 * (c_read + c_read.T), 0.5 * (c_model + c_model.T))


class BayesianEstimator:
    """The stream of :func:`bayesian_shape`: each depth's (and AA set's) set-up is prepared once.

    Parameters are the keyword options of :func:`bayesian_shape`, plus ``cache_size`` (set-ups kept).
    """

    def __init__(self, needle, *, theta0_deg: float = 0.0, ds_mm: float = 0.5, weights=None, tissue=None,
                 rotations=None, noise_pm: float = NOISE_PM, grating_length_mm: float = GRATING_LENGTH_MM,
                 prior=None, calibration_error: CalibrationError | None = None,
                 entry_stiffness_nmm_per_rad: float = math.inf, entry_stiffness_sd_nmm_per_rad: float | None = None,
                 theta0_sd_deg: float = 0.0, error_bar_scale: float = 1.0, cache_size: int = 64) -> None:
        prior, temperature, self._entry, self._theta0_sd = _check_options(
            needle, noise_pm, grating_length_mm, prior, calibration_error, entry_stiffness_nmm_per_rad,
            entry_stiffness_sd_nmm_per_rad, theta0_sd_deg)
        self._bar_scale = check_error_bar_scale(error_bar_scale)
        self.needle = needle
        self.rotations = rotations
        self.calibration_error = _calibration_error(needle, calibration_error)
        self._weights = weights
        self._kw = dict(ds_mm=ds_mm, theta0_deg=theta0_deg, tissue=tissue, rotations=rotations, prior=prior,
                        noise_pm=noise_pm, grating_length_mm=grating_length_mm, temperature=temperature)
        self._setups: OrderedDict[tuple, _Setup] = OrderedDict()
        self._selected: dict = {}  # depth -> select_aas(...)
        self._cache_size = int(cache_size)

    def update(self, curvatures, depth_mm: float) -> ShapeResult:
        """The shape of one sample."""
        depth_key = round(float(depth_mm), 6) if isinstance(depth_mm, (int, float, np.floating)) else None
        selected = self._selected.get(depth_key)
        if selected is None:
            selected = select_aas(self.needle, depth_mm, self._weights)
            if len(self._selected) > self._cache_size:
                self._selected.clear()
            self._selected[depth_key] = selected
        idx, s, w, y, note = _readings(self.needle, curvatures, depth_mm, self._weights, selected)
        key = (depth_key, idx.tobytes())
        setup = self._setups.get(key)
        if setup is None:
            prior, temperature = _resolved(self.needle, self._kw["prior"], self._kw["temperature"], depth_mm, idx)
            setup = _make_setup(self.needle, depth_mm, idx, s, w, **{**self._kw, "prior": prior,
                                                                     "temperature": temperature})
            self._setups[key] = setup
            if len(self._setups) > self._cache_size:
                self._setups.popitem(last=False)
        else:
            self._setups.move_to_end(key)
        return _shape(setup, self.needle, y, self.calibration_error, note, self.rotations, self._entry,
                      self._theta0_sd, self._bar_scale)

    def reset(self) -> None:
        """Nothing carries over between samples (the posterior is closed form); kept for the stream protocol."""
