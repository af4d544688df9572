"""The forward FBG model: what the gratings read of a simulated needle, and a simulated calibration error.

The forward FBG model averages the true curvature over each grating's length, maps it to
wavelength shifts with the needle's physical strain map (the paper's C_i for the paper's needle),
adds a temperature drift common to the gratings of an AA and interrogator noise. :func:`miscalibrate`
simulates the jig or beam-theory calibration of the needle to give the needle file a realistic calibration
error.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .. import fbg
from ..errors import NeedleShapeError
from .kirchhoff_rod import RodSimulation
from .path_following import PathSimulation


def grating_curvatures(sim: RodSimulation | PathSimulation, needle, *, grating_length_mm: float = 5.0,
                       n_points: int = 9) -> np.ndarray:
    """Curvature each AA's gratings see: the true (w1, w2) averaged over the grating length.

    Parameters
    ----------
    sim : RodSimulation
    needle : Needle
        Gives the AA positions.
    grating_length_mm : float
        Length of a grating (mm); 0 samples the curvature at the AA centre.
    n_points : int
        Gauss-Legendre points of the average.

    Returns
    -------
    ndarray, shape (n_aa, 2)
        1/mm. AAs outside the tissue (s < 0) see the straight, clamped part: 0.
    """
    s_aa = needle.aa_s_mm(sim.depth_mm)
    if grating_length_mm <= 0:
        return sim.curvature_at(s_aa)[:, :2]
    x, wts = np.polynomial.legendre.leggauss(n_points)
    half = 0.5 * grating_length_mm
    pts = s_aa[:, None] + half * x[None, :]
    # a grating reaching past the tip only has fibre up to the tip
    pts = np.minimum(pts, sim.depth_mm)
    w = sim.curvature_at(pts)[..., :2]  # (n_aa, n_points, 2)
    return np.einsum("apk,p->ak", w, wts) / wts.sum()


def default_reference_wavelengths(needle) -> np.ndarray:
    """Plausible unstrained wavelengths when the needle file has none: (n_channels, n_aa) in nm.

    Gratings of one fibre are written a few nm apart in the C band, as in the lab's needles.
    """
    if needle.reference_wavelengths_nm is not None:
        return np.asarray(needle.reference_wavelengths_nm, float)
    c = np.arange(needle.n_channels)[:, None]
    a = np.arange(needle.n_aa)[None, :]
    return 1530.0 + 5.0 * a + 0.3 * c  # broadcasts to (n_channels, n_aa)


def _check_calibrated(needle) -> None:
    if not needle.calibrated:
        raise NeedleShapeError(f"{needle.source}: the needle has no calibration matrices, so its strain map "
                               "is unknown; calibrate it before simulating its gratings")


def fbg_samples(needle, curvature_per_mm: np.ndarray, rng: np.random.Generator, *,
                reference_nm: np.ndarray | None = None, n_samples: int = 200, rate_hz: float = 100.0,
                noise_pm: float = 1.0, temperature_offset_nm: float = 0.02,
                temperature_drift_nm_per_s: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Interrogator samples for a static curvature, through the needle's **true** strain map.

    ``needle`` here is the physical needle (its calibration is the exact inverse of its strain map);
    give the estimator a :func:`miscalibrate`-d copy.

    Parameters
    ----------
    needle : Needle
    curvature_per_mm : ndarray, shape (n_aa, 2)
        Curvature seen by each AA (:func:`grating_curvatures`), 1/mm.
    rng : numpy.random.Generator
    reference_nm : ndarray, shape (n_channels, n_aa), optional
        Unstrained wavelengths (default :func:`default_reference_wavelengths`).
    n_samples, rate_hz : int, float
        Length and rate of the recording.
    noise_pm : float
        Standard deviation of the interrogator's white noise per peak (pm); the sm130 resolves 1 pm.
    temperature_offset_nm : float
        Standard deviation of the temperature shift against the reference (nm; ~10 pm/K).
    temperature_drift_nm_per_s : float
        Standard deviation of a linear temperature drift during the recording (nm/s).

    Returns
    -------
    wavelengths_nm : ndarray, shape (n_samples, n_channels, n_aa)
    time_s : ndarray, shape (n_samples,)
        Seconds since midnight, starting at 12:00:00.
    """
    _check_calibrated(needle)
    ref = default_reference_wavelengths(needle) if reference_nm is None else np.asarray(reference_nm, float)
    t = np.arange(n_samples) / rate_hz
    # temperature acts on every grating of a cross-section alike (one AA); compensation removes it
    offset = rng.normal(0.0, temperature_offset_nm, size=needle.n_aa)
    drift = rng.normal(0.0, temperature_drift_nm_per_s, size=needle.n_aa)
    base = fbg.wavelengths_for_curvatures(needle, curvature_per_mm, ref)
    temp = offset[None, :] + t[:, None] * drift[None, :]  # (n_samples, n_aa)
    w = base[None] + temp[:, None, :]
    w = w + rng.normal(0.0, noise_pm * 1e-3, size=w.shape)
    return w, 12 * 3600.0 + t


def miscalibrate(needle, rng: np.random.Generator, method: str = "jig", *, repeats: int = 5,
                 noise_pm: float = 1.0, holder_deg: float = 1.5):
    """The needle with the calibration a simulated calibration experiment would give it.

    The physical strain map is the one ``needle``'s calibration inverts exactly. The experiment
    bends the needle by known curvatures in the yz and xz planes, reads the gratings through that
    map (averaged shifts with ``noise_pm`` noise), compensates temperature and fits each AA's
    matrix by least squares with :func:`needleshape.calibration.fit_calibration_matrices`, as the
    lab does. Its errors are those of the experiment:

    ``"jig"`` (grooves of constant curvature 0-2.94 1/m, Section III-A)
        a holder misalignment common to the session (1.5 deg std), a groove seating / neutral-axis
        scale error per AA (3 % std), and per placement 1 deg of orientation and 2 % of curvature
        scatter.
    ``"beam"`` (a cantilever of free length 120 mm with known tip deflections, ref. [10])
        nominal curvatures from Euler-Bernoulli theory (:func:`needleshape.calibration.beam_curvature`)
        while the effective clamp point (1 mm std) and each AA's position (0.5 mm std) are off, the
        deflection is read to 0.02 mm, and a 1 deg orientation bias. Gratings near the tip see
        little curvature in this set-up, so their matrices are the least accurate.

    Parameters
    ----------
    needle : Needle
    rng : numpy.random.Generator
    method : {"jig", "beam"}
    repeats : int
        Placements per curvature and plane.
    noise_pm : float
        Noise of the averaged shift per grating (pm).
    holder_deg : float
        Std of the jig's holder misalignment (deg; 0: a perfectly aligned holder). The random stream
        is the same whatever its value.

    Returns
    -------
    Needle
        A copy with the fitted calibration; the method is recorded in ``assumptions``.
    """
    from ..calibration import beam_curvature, fit_calibration_matrices

    if method not in ("jig", "beam"):
        raise NeedleShapeError(f"calibration method must be 'jig' or 'beam', got {method!r}")
    _check_calibrated(needle)
    ref = default_reference_wavelengths(needle)
    n_aa = needle.n_aa
    d_tip = needle.aa_from_tip_mm
    if method == "jig":
        levels = np.linspace(0.0, 2.9412, 12)  # groove curvatures, 1/m
        if not (math.isfinite(holder_deg) and holder_deg >= 0):
            raise NeedleShapeError(f"holder misalignment must be a finite number >= 0 deg, got {holder_deg!r}")
        bias = math.radians(rng.normal(0.0, holder_deg))
        scale = 1.0 + rng.normal(0.0, 0.03, size=n_aa)
    else:
        free_l = max(120.0, float(d_tip.max()) + 20.0)
        levels = np.linspace(0.0, 20.0, 7)  # tip deflections, mm
        bias = math.radians(rng.normal(0.0, 1.0))
        l_true = free_l + rng.normal(0.0, 1.0)
        d_true = d_tip + rng.normal(0.0, 0.5, size=n_aa)
    shifts, targets = [], []
    for plane in (0, 1):  # 0: bending about body x (yz plane, omega_1), 1: about body y (omega_2)
        axis = np.eye(2)[plane]
        for level in levels:
            for _ in range(repeats):
                if method == "jig":
                    ang = bias + math.radians(rng.normal(0.0, 1.0))
                    k_true = level * scale * (1.0 + rng.normal(0.0, 0.02, size=n_aa))
                    k_nom = np.full(n_aa, level)
                else:
                    ang = bias
                    k_nom = 1e3 * beam_curvature(level, free_l, free_l - d_tip)
                    k_true = 1e3 * beam_curvature(level + rng.normal(0.0, 0.02), l_true, l_true - d_true)
                c, s_ = math.cos(ang), math.sin(ang)
                direction = np.array([c, s_]) if plane == 0 else np.array([-s_, c])
                w = fbg.wavelengths_for_curvatures(needle, 1e-3 * k_true[:, None] * direction, ref)
                w = w + rng.normal(0.0, noise_pm * 1e-3, size=w.shape)
                shifts.append(fbg.compensate_temperature(w - ref, needle.central_core_channel))
                targets.append(k_nom[:, None] * axis)
    fit = fit_calibration_matrices(np.array(shifts), np.array(targets), n_channels=needle.n_channels,
                                   central_core_channel=needle.central_core_channel)
    note = f"calibration simulated by the {method} method (needleshape.simulate.miscalibrate)"
    out = needle.with_calibration(fit.calibration)
    return replace(out, assumptions=tuple(needle.assumptions) + (note,), serial=f"{needle.serial}-{method}")
