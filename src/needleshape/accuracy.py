"""Accuracy on held-out simulated insertions: families of insertions, ten truth models, a table.

Every accuracy claim of needleshape is checked here on ten truth models that differ in kind
(``docs/accuracy.md``):

``"A"``, the Kirchhoff rod (:func:`needleshape.simulate.solve_rod`)
    a clamped, free-ended elastic rod loaded by the tissue (distributed load, Winkler foundation,
    bevel force); quasi-static, no memory of the path the tip cut.
``"B"``, path following (:func:`needleshape.simulate.solve_path`)
    kinematic: the bevel tip cuts a path whose curvature is set by the bevel and the local tissue,
    and the inserted shaft lies on the path cut so far (history dependent), relaxed a little.
``"C"``, virtual springs (:func:`needleshape.simulate.solve_springs`)
    a small-deflection beam in a bed of springs that pull each point towards where the tip was when
    it cut it, inserted step by step under a bevel force at the tip (history dependent, elastic,
    free tip); held out while the default method was tuned on A and B, then tuned on too.
``"D"``, incremental rod in heterogeneous tissue (:func:`needleshape.simulate.solve_incremental_rod`)
    a geometrically exact Kirchhoff rod inserted step by step, held by springs anchored on the path its
    tip cut, loaded by the bevel at the tip, in tissue whose stiffness and bevel load vary randomly along
    the depth (a smooth random field per case that no estimator is told); written after the default
    method was tuned, and held out from its tuning.
``"E"``, a rod on a cut path with tissue events (:func:`needleshape.simulate.solve_event_rod`)
    membranes, fascia and stiff inclusions at random depths turn the cutting tip by a few degrees over a
    millimetre or two, so the path it cut has localized turns; the Kirchhoff rod is held on that path by
    the tissue's foundation, the bevel's moment at the tip, and its curvature has localized features of
    either sign around each event; held out while the default method was tuned on A-D (one evaluation), then
    tuned on with A-D.
``"F"``, a pushed rod on a compliant entry (:func:`needleshape.simulate.solve_pushed_rod`)
    model A's rod and tissue, but the guide holds the base elastically (rotational and lateral springs, so the
    base tilts and shifts the way the shaft bends and its angle is not the nominal theta0 the estimator is told)
    and the insertion's friction along the shaft and cutting force at the tip compress it (follower loads, with
    their moment about the bent shaft); the springs and forces are drawn per case and never told; held out while
    the default method was tuned on A-E (one evaluation).
``"G"``, a rod in strain-stiffening, relaxing tissue (:func:`needleshape.simulate.solve_viscoelastic_rod`)
    model A's rod and tissue, but the foundation is Fung's quasi-linear viscoelastic tissue: its force grows faster
    than linearly with the shaft's displacement, and the tissue cut early has relaxed, so the springs are stiff near
    the tip and soft behind it (history dependence in homogeneous tissue); the stiffening onset, relaxed fraction
    and relaxation length are drawn per case and never told; held out while the default method was tuned on A-F
    (one evaluation).
``"H"``, a rod twisted by torsional friction (:func:`needleshape.simulate.solve_twisted_rod`)
    model A's rod and tissue, but the shaft twists: the tissue's friction torque resists a rotation of the hub, so the
    tip lags the commanded roll and the wound-up twist stays along the shaft (relaxing as the needle slides on), and the
    bevel's torque twists it a little in every family; the fibres' frame turns along s, so each AA reads its curvature
    in a rotated frame, and the bevel cut its tissue at a roll other than the commanded one; the friction, the bevel's
    torque and the relaxation are drawn per case and never told; held out while the default method was tuned on A-G
    (one evaluation).
``"I"``, a rod in fibrous tissue (:func:`needleshape.simulate.solve_fibrous_rod`)
    model A's rod and tissue, but the tissue is fibrous, its fibres crossing the insertion axis at an inclination and
    an azimuth of their own: the foundation is softer along the fibres' projection on the cross-section than across it
    and the fibres steer the tissue's load and the bevel's force towards them, so a needle that is never turned bends
    out of the bevel's plane (genuinely 3D shapes, both bending components read); the fibres' direction, the
    anisotropy and the guidance are drawn per case and never told; held out while the default method was tuned on A-H
    (one evaluation).
``"J"``, a discrete elastica in the slit it cut (:func:`needleshape.simulate.solve_slit_rod`)
    neither model A's rod nor its foundation: a discrete elastica of its own (nodes, unit-tangent bending energy, the
    needle's own axial stiffness, Newton on the energy) inserted step by step into the slit its tip cuts, whose wall
    pushes only where the shaft presses into it beyond a clearance (one-sided contact: parts of the shaft float free),
    loaded by the bevel's follower force (and, path-following, moment) at the tip; the clearance is drawn per case and
    never told; written while the default method was tuned on A-I and held out (one evaluation, after the method is
    frozen).

A :class:`Case` carries what an estimator may use (the needle file with its calibration error,
the decoded curvatures, the depth, theta0, rotations and tissue model where the family has them,
the raw wavelengths) and, apart in :attr:`Case.truth`, what it must not (the true centreline).

    cases = draw_cases("paper-90", "A", n=20, seed=0)
    ev = evaluate({"lie-group": lie_group, "interpolation": interpolation}, cases)
    print(accuracy_table(ev))

Drawn cases are cached on disk (one ``.npz`` per case) under ``cache_dir`` or
``$NEEDLESHAPE_ACCURACY_CACHE``: the rod solves are the slow part. ``python -m needleshape.accuracy``
writes the table into ``docs/accuracy.md``.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import math
import os
import sys
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from . import fbg
from . import simulate as sm
from . import tissue as tm
from .errors import NeedleShapeError
from .needle import Needle, example_needle
from .rod import rot_x

__all__ = [
    "Family", "FAMILIES", "TRUTH_MODELS", "families", "CaseTruth", "Case", "draw_cases", "draw_case",
    "lie_group", "interpolation", "constant_curvature", "CURRENT_METHODS", "available_methods", "MethodSummary",
    "Evaluation", "evaluate", "accuracy_table", "calibrated_entry", "calibrated_error_bar", "theta0_guessed",
    "check_theta0_error", "peak_lost", "main",
]

#: Truth models: name -> one line.
TRUTH_MODELS = {
    "A": "Kirchhoff rod in tissue (clamped, free tip, loads; no memory of the path)",
    "B": "path following (the shaft lies on the path the bevel cut; history dependent, small relaxation)",
    "C": "virtual springs (a beam inserted step by step into springs anchored on the path its tip cut; bevel force)",
    "D": "incremental Kirchhoff rod in heterogeneous tissue (large deflection, springs on the cut path, bevel force "
         "or moment, tissue varying randomly along the depth)",
    "E": "rod on a cut path with tissue events (membranes, fascia, inclusions turn the tip at random depths; "
         "the tissue holds the rod on that path, the bevel's moment at the tip)",
    "F": "pushed rod on a compliant entry (model A's rod and tissue; the guide's springs let the base tilt and shift, "
         "friction along the shaft and the cutting force at the tip compress it)",
    "G": "rod in strain-stiffening, relaxing tissue (model A's rod and loads; the foundation's force grows with the "
         "cube of the displacement and the tissue cut early has relaxed: stiff at the tip, soft behind)",
    "H": "rod twisted by torsional friction (model A's rod and loads; the tissue's friction torque winds the shaft up "
         "when the hub turns it and the bevel's torque twists it, so the fibres' frame and the bevel's roll are not "
         "the commanded ones)",
    "I": "rod in fibrous tissue (model A's rod and loads; fibres at their own inclination and azimuth make the "
         "foundation anisotropic and steer the loads towards them, so the unturned needle bends out of the bevel's "
         "plane: 3D shapes)",
    "J": "discrete elastica in the slit it cut (its own rod and solver, not model A's; inserted step by step, the "
         "slit's wall pushes only where the shaft presses into it beyond a clearance, so parts of the shaft float "
         "free; the bevel's follower force, and moment when path-following, at the tip)",
}
#: Environment variable naming the cache folder of drawn cases.
CACHE_ENV = "NEEDLESHAPE_ACCURACY_CACHE"
#: Bump when the drawing changes in a way the source hash below would miss.
_DRAW_VERSION = 2  # 2: the exact calibration draws the jig too (same truth and readings)

# Simulation settings of every family unless it says otherwise (issue 10's measured table).
GRATING_LENGTH_MM = 5.0
NOISE_PM = 1.0
CALIBRATION = "jig"  # 3 % per-AA scale error, 1.5 deg holder misalignment (simulate.miscalibrate)
#: What the estimator's needle file may be: "jig" (simulate.miscalibrate's jig, the default), "jig-aligned"
#: (the same with a perfectly aligned holder: the issue's "3 % calibration error") or "exact".
CALIBRATIONS = ("jig", "jig-aligned", "exact")


def _calibration_kind(calibration_error) -> str:
    if calibration_error is True or calibration_error == "jig":
        return "jig"
    if calibration_error is False or calibration_error == "exact":
        return "exact"
    if calibration_error == "jig-aligned":
        return "jig-aligned"
    raise NeedleShapeError(f"calibration must be one of {', '.join(CALIBRATIONS)} (or True / False), got {calibration_error!r}")
#: Nominal path curvature (1/mm) of the bevel in the path-following and S-shape families (radius 500 mm).
BEVEL_CURVATURE_PER_MM = 0.002
#: Foundation (N/mm^2) of the tissue channel that holds the shaft on its path in model A's
#: path-following and S-shape families: a phantom of ~20 kPa; the shaft follows the channel beyond
#: (4 EI / k)^(1/4) ~ 34 mm for the paper's needle.
CHANNEL_FOUNDATION_N_PER_MM2 = 0.02
#: Model B's elastic relaxation: rho and ell of simulate.solve_path.
RELAXATION = 0.1
RELAXATION_LENGTH_MM = 20.0
#: Model C's spring stiffness (N/mm^2) per simulator layer: phantoms of ~10 and ~20 kPa (a Winkler
#: modulus of the order of the Young's modulus); the shaft's elastic length (4 EI / k)^(1/4) is 40
#: and 34 mm for the paper's needle, so the springs hold most of a 90 mm shaft near its cut path.
SPRING_FOUNDATION_N_PER_MM2 = {"soft": 0.01, "hard": 0.02}
#: Model C's springs in the path-following and S-shape families: a stiffer bed (elastic length 27 mm)
#: so that the shaft follows the path it cut, behind the free tip's boundary layer.
SPRING_CHANNEL_N_PER_MM2 = 0.05
#: Model C's insertion step (mm); two beam nodes per step.
SPRING_STEP_MM = 0.5
#: Model D's tissue: Young's modulus (N/mm^2) per simulator layer, the ~10 and ~20 kPa phantoms of model C; D's
#: springs are the Winkler modulus of the needle in it after Vesic (simulate.winkler_modulus), about E / 3.
INCREMENTAL_TISSUE_MODULUS_N_PER_MM2 = {"soft": 0.01, "hard": 0.02}
#: Model D's tissue in the path-following and S-shape families (N/mm^2): 60 kPa, whose Vesic springs (0.019 N/mm^2
#: for the paper's needle) are model A's channel there (CHANNEL_FOUNDATION_N_PER_MM2).
INCREMENTAL_CHANNEL_MODULUS_N_PER_MM2 = 0.06
#: Model D's tissue variation along z (simulate.TissueField.random): each case draws its relative standard
#: deviation and its correlation length uniformly from these ranges.
INCREMENTAL_FIELD_STD = (0.2, 0.4)
INCREMENTAL_FIELD_CORRELATION_MM = (10.0, 30.0)
#: Model D's insertion step (mm; at 120 mm the tip moves by 2e-5 mm from 4 to 3 mm steps, 2e-4 mm from 6) and
#: the collocation tolerance of its rod (1e-5: 3e-6 mm from 1e-6 on an S-shape, at two thirds of the cost).
INCREMENTAL_STEP_MM = 4.0
INCREMENTAL_TOL = 1e-5
#: Model E's tissue events (simulate.random_events): a Poisson process of this rate (1/mm) along the depth, each
#: turning the tip by an angle (deg) and over a length (mm) drawn uniformly from these ranges. E's foundation is
#: model C's springs (SPRING_FOUNDATION_N_PER_MM2, SPRING_CHANNEL_N_PER_MM2 when path-following).
EVENT_RATE_PER_MM = 1.0 / 30.0
EVENT_ANGLE_DEG = (0.5, 3.0)
EVENT_LENGTH_MM = (1.0, 3.0)
#: Model F's entry (simulate.CompliantEntry): rotational (N mm/rad) and lateral (N/mm) stiffness of the guide's hold,
#: each drawn log-uniformly from its range per case. EI / k_theta is 0.6-6 mm for the paper's needle: the hold gives
#: as a few mm of free needle between a guide and the skin would; the base tilts by 0.1-1 deg at 90 mm.
PUSH_ENTRY_ROTATIONAL_NMM_PER_RAD = (1.0e3, 1.0e4)
PUSH_ENTRY_LATERAL_N_PER_MM = (5.0, 50.0)
#: Model F's axial loads (simulate.AxialLoad), uniform per case: friction along the inserted shaft (N/mm) and the
#: cutting force at the tip (N), together 0.2-0.9 N at 90 mm, as needles of this size meet in soft phantoms.
PUSH_FRICTION_N_PER_MM = (1.0e-3, 5.0e-3)
PUSH_CUTTING_FORCE_N = (0.1, 0.4)
#: Model G's tissue (simulate.ViscoelasticFoundation), drawn per case: the displacement d0 (mm, log-uniform) at which
#: the strain-stiffening foundation pulls twice as hard as the linear one (strains of 10-30 % over the tens of mm the
#: tissue's deformation spans), the relaxed fraction r of the modulus (uniform; liver, agar and gelatin relax to
#: 0.3-0.8 of it) and the relaxation length ell = insertion speed x relaxation time (mm, log-uniform: 2-20 s at 5 mm/s).
VISCO_STIFFENING_MM = (5.0, 20.0)
VISCO_RELAXED_FRACTION = (0.3, 0.8)
VISCO_RELAXATION_LENGTH_MM = (10.0, 100.0)
#: Model H's torsion (simulate.TorsionalFriction), drawn per case: the friction shear stress (N/mm^2, log-uniform) of the
#: tissue on a shaft turning in it, 10-150 kPa, whose torque per unit length pi d^2 / 2 times it winds the paper's
#: needle (0.9 mm, GJ 4990 N mm^2) up by 1-19 deg at a mid-depth rotation, and a 0.5 mm nitinol wire by the tens of
#: degrees over 100 mm Reed et al. (2009) report; the bevel's torque, the cutting force (N, uniform, F's range) at
#: an offset of up to half the radius either side of the axis (uniform fraction); the relaxation length over which the
#: sliding shaft's tissue lets go of the wound-up torque (mm, log-uniform; not measured that we know of, so wide).
TWIST_SHEAR_N_PER_MM2 = (0.01, 0.15)
TWIST_BEVEL_OFFSET = (-0.5, 0.5)
TWIST_RELAXATION_LENGTH_MM = (20.0, 500.0)
#: Model I's fibres (simulate.FibrousTissue), drawn per case: their inclination to the guide's axis (deg, uniform; a
#: needle crosses a muscle's fascicles obliquely, neither along nor across them) and their azimuth about it (uniform
#: over the circle, whatever the bevel's); the foundation's stiffness along the fibres' projection over that across
#: them (log-uniform; the shaft slides along the fibres, shearing the matrix between them, more easily than it pushes
#: them aside; relaxed skeletal muscle's longitudinal shear modulus is about 3 times its transverse one, 5.8 and 1.9 kPa,
#: and its tensile anisotropy chi_E 4.7, by rotational 3D shear-wave elastography, PMC8754054, so a ratio of 1/4 to 1
#: spans a muscle's anisotropy and isotropy); the fibres' guidance of the loads over the bevel's (uniform; the bevel
#: parts fibres rather than cutting them, Drummond & Scott 1980, but we know of no measurement of its size, so up to
#: the bevel's own).
FIBRE_INCLINATION_DEG = (20.0, 70.0)
FIBRE_ALONG_RATIO = (0.25, 1.0)
FIBRE_GUIDANCE = (0.25, 1.0)
#: Model J's tissue (simulate.solve_slit_rod): Young's modulus (N/mm^2) per simulator layer, D's ~10 and ~20 kPa phantoms
#: (60 kPa in the path-following and S-shape families, D's channel), whose Vesic modulus (simulate.winkler_modulus) is
#: the slit wall's spring; the slit's clearance (mm), uniform per case: how far the shaft moves off the path it cut
#: before it touches the wall (2-33 % of the paper's needle's diameter; we know of no measurement, so an
#: order-of-magnitude range); the clearance at which the bevel force of each layer is calibrated (to model A's
#: deflection at 90 mm, simulate.slit_force: the middle of the range, so that the cases' deflections centre on A's; a
#: wider slit deflects more); the insertion step and the node spacing (mm).
SLIT_TISSUE_MODULUS_N_PER_MM2 = {"soft": 0.01, "hard": 0.02}
SLIT_CHANNEL_MODULUS_N_PER_MM2 = 0.06
SLIT_CLEARANCE_MM = (0.02, 0.3)
SLIT_CALIBRATION_CLEARANCE_MM = 0.16
SLIT_STEP_MM = 3.0
SLIT_DS_MM = 0.5
#: Nominal kappa_c (1/mm) at 90 mm that the estimator's tissue model gets in the two-layer family
#: (the paper's Table II); the lie-group adapter fits kappa_c, so they only start it.
_NOMINAL_KAPPA_C = {"soft": 0.0017, "hard": 0.0027}
_TRUTH_SPACING_MM = 0.5


@dataclass(frozen=True)
class Family:
    """One kind of insertion.

    Attributes
    ----------
    name, description : str
    needle : {"paper", "4aa"}
        The paper's 3-AA needle (the bundled example) or the 3CH-4AA-0004 layout.
    tissues : tuple of str
        Built-in simulator tissues; each case draws one.
    depth_mm : (float, float)
        Uniform range of the insertion depth.
    load_scale : float
        Multiplies the tissue loads (A, F, G, H, I), the path curvature (B, E) and the bevel force (C) or the bevel
        force and moment (D, J); not F's axial loads or entry, nor H's torsion, nor J's springs or clearance.
    noise_pm : float
        Interrogator noise per peak (pm).
    path_following : bool
        The shaft follows the channel its bevel cut: in A a bevel moment at the tip and a foundation
        towards the cut arc; in B the bevel's own curvature (:data:`BEVEL_CURVATURE_PER_MM`); in C stiff
        springs (:data:`SPRING_CHANNEL_N_PER_MM2`) and the bevel force that cuts that curvature; in D the
        bevel's moment ``EI kappa_b`` at the tip (no force) in the tissue's own springs, so that the path it
        cuts has the curvature ``kappa_b`` times the tissue's variation where the tip cut it; in E the cut path
        of curvature ``kappa_b`` (with its events) in C's stiff springs, and the bevel's moment at the tip; in F
        A's channel and bevel moment, the channel cut from the entry the bevel's moment tilts; in G A's channel
        and bevel moment in the stiffening, relaxing tissue; in H A's channel and bevel moment, in the tip's twisted
        frame; in I A's channel (in the bevel's plane) and bevel moment, the fibres pushing the shaft off it; in J the
        slit cut in the channel's stiffer tissue (:data:`SLIT_CHANNEL_MODULUS_N_PER_MM2`), the bevel's moment
        ``EI kappa_b`` and the layer's bevel force at the tip.
    rotation : bool
        A 180 deg needle rotation at 35-65 % of the depth (S-shape); the estimator is told it.
    two_layers : bool
        Two layers of random order and boundary depth; the estimator is told the layers.
    """

    name: str
    description: str
    needle: str = "paper"
    tissues: tuple[str, ...] = ("soft", "hard")
    depth_mm: tuple[float, float] = (90.0, 90.0)
    load_scale: float = 1.0
    noise_pm: float = NOISE_PM
    path_following: bool = False
    rotation: bool = False
    two_layers: bool = False


#: The families of issue 10, in table order.
FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("paper-90", "the paper's setting: its 3-AA needle in soft or hard tissue, L = 90 mm"),
    Family("soft-hard", "the paper's soft-hard phantom (boundary at z = 45 mm), L = 90 mm, one-layer fit",
           tissues=("soft-hard",)),
    Family("depth-sweep", "soft or hard, L = 15-150 mm: 1-3 of the paper's AAs inside", depth_mm=(15.0, 150.0)),
    Family("large-deflection", "3x load (A, F, G, H, I) / 3x curvature (B, E) / 3x bevel force (C, D) in hard tissue, L = 100-120 mm: tip deflection > 10 mm",
           tissues=("hard",), depth_mm=(100.0, 120.0), load_scale=3.0),
    Family("noise-5pm", "the paper's setting with 5 pm interrogator noise", noise_pm=5.0),
    Family("four-aa", "the 3CH-4AA-0004 layout (AAs 100, 65, 30, 10 mm from the tip), L = 60-150 mm: 2-4 AAs inside",
           needle="4aa", depth_mm=(60.0, 150.0)),
    Family("path-following", "the shaft lies on the arc its bevel cut (radius ~500 mm), curvature at the tip, "
           "L = 60-120 mm", tissues=("soft",), depth_mm=(60.0, 120.0), path_following=True),
    Family("s-shape", "a 180 deg needle rotation at 35-65 % of L = 80-120 mm (told to the estimator)",
           tissues=("soft",), depth_mm=(80.0, 120.0), path_following=True, rotation=True),
    Family("two-layers", "soft over hard or hard over soft, boundary at z = 25-55 mm, L = 70-120 mm "
           "(layers told to the estimator)", depth_mm=(70.0, 120.0), two_layers=True),
)}


def families() -> dict[str, str]:
    """Family name -> one-line description, in table order."""
    return {name: f.description for name, f in FAMILIES.items()}


# ------------------------------------------------------------------------------------------ cases
@dataclass(frozen=True, eq=False)
class CaseTruth:
    """What the simulation knows and an estimator must not see.

    Attributes
    ----------
    tip_mm : ndarray, shape (3,)
        True tip, insertion frame.
    s_mm : ndarray, shape (M,)
        Arclength of the true centreline samples (0.5 mm apart, to the tip).
    positions_mm : ndarray, shape (M, 3)
        True centreline.
    curvature : ndarray, shape (M, 3)
        True body curvature at ``s_mm`` (1/mm), in the FBGs' frame at depth L.
    aa_curvature : ndarray, shape (n_aa, 2)
        Grating-averaged true curvature at each AA (what an exact, noiseless sensor reads), 1/mm.
    bevel_angle_deg : float
    load_scale : ndarray
        Per-layer load (A, F, G, H, I), curvature (B, E), bevel force (C) or bevel force and moment (D) scale of the
        trial.
    """

    tip_mm: np.ndarray
    s_mm: np.ndarray
    positions_mm: np.ndarray
    curvature: np.ndarray
    aa_curvature: np.ndarray
    bevel_angle_deg: float
    load_scale: np.ndarray

    @property
    def tip_deflection_mm(self) -> float:
        """Lateral distance of the true tip from the z axis (mm)."""
        return float(np.hypot(self.tip_mm[0], self.tip_mm[1]))


@dataclass(frozen=True, eq=False)
class Case:
    """One held-out insertion: the estimator's inputs, and the truth apart.

    Attributes
    ----------
    family, truth_model : str
    index : int
        0-based case number within (family, truth model, seed).
    seed : int
    needle : Needle
        The estimator's needle file: the simulated jig calibration (3 % error), reference wavelengths.
    depth_mm : float
    curvatures : ndarray, shape (n_aa, 2)
        Decoded with ``needle`` from ``wavelengths_nm`` (1/mm); AAs outside the tissue read ~0.
    wavelengths_nm : ndarray, shape (n_channels, n_aa)
        One interrogator sample.
    theta0_deg : float
        The guide's true misalignment (a property of the set-up, given so the table isolates the
        curvature model's error).
    rotations : needleshape.tissue.Rotations or None
    tissue : needleshape.tissue.Tissue or None
        The estimator's tissue model (layers), where the family gives one.
    noise_pm : float
        Interrogator noise of the case (pm per peak), as an interrogator's data sheet states it.
    truth : CaseTruth
        Not for estimators.
    """

    family: str
    truth_model: str
    index: int
    seed: int
    needle: Needle
    depth_mm: float
    curvatures: np.ndarray
    wavelengths_nm: np.ndarray
    theta0_deg: float
    rotations: tm.Rotations | None
    tissue: tm.Tissue | None
    noise_pm: float
    truth: CaseTruth

    @property
    def label(self) -> str:
        return f"{self.family}/{self.truth_model}/{self.index}"

    @property
    def reference_nm(self) -> np.ndarray:
        """The unstrained wavelengths (those of the needle file), shape (n_channels, n_aa)."""
        return self.needle.reference_wavelengths_nm


def _needle_4aa() -> Needle:
    """The 3CH-4AA-0004 needle (a copy of the lab's file, shared/data/needles, in the package data)."""
    path = resources.files("needleshape") / "data" / "needles" / "needle_params_3CH-4AA-0004.json"
    return Needle.from_file(Path(str(path)))


_BASE_NEEDLES: dict[str, Needle] = {}


def _physical_needle(kind: str) -> Needle:
    if kind not in _BASE_NEEDLES:
        base = example_needle() if kind == "paper" else _needle_4aa()
        _BASE_NEEDLES[kind] = replace(base, reference_wavelengths_nm=sm.default_reference_wavelengths(base))
    return _BASE_NEEDLES[kind]


def _check(family: str, truth: str) -> Family:
    if family not in FAMILIES:
        raise NeedleShapeError(f"unknown family {family!r} (one of {', '.join(FAMILIES)})")
    if truth not in TRUTH_MODELS:
        raise NeedleShapeError(f"unknown truth model {truth!r} (one of {', '.join(TRUTH_MODELS)})")
    return FAMILIES[family]


def _sim_tissue(fam: Family, rng: np.random.Generator) -> tuple[sm.Tissue, tm.Tissue | None]:
    """The simulator's tissue of one case, and the estimator's model of it (two-layer family only)."""
    if fam.two_layers:
        first, second = rng.permutation(["soft", "hard"])
        z_star = float(rng.uniform(25.0, 55.0))
        a, b = sm.TISSUES[first].layers[0], sm.TISSUES[second].layers[0]
        sim_t = sm.Tissue(f"{first}-{second}", (replace(a, thickness_mm=z_star), b), bevel_angle_std_deg=4.0)
        model = tm.Tissue((tm.Layer(first, _NOMINAL_KAPPA_C[first], z_star), tm.Layer(second, _NOMINAL_KAPPA_C[second])),
                          name=sim_t.name, description="issue-10 accuracy case: layers told, kappa_c nominal (Table II)")
        return sim_t, model
    name = fam.tissues[int(rng.integers(len(fam.tissues)))]
    return sm.TISSUES[name], None


@lru_cache(maxsize=1)
def _source_hash() -> str:
    """Changes whenever the simulator or the family definitions change (the cache key)."""
    h = hashlib.sha256()
    for part in sorted(Path(sm.__file__).parent.glob("*.py")):  # every module of the simulator package
        h.update(part.name.encode())
        h.update(part.read_bytes())
    h.update(repr(sorted(FAMILIES.items())).encode())
    h.update(repr((_DRAW_VERSION, GRATING_LENGTH_MM, CALIBRATION, BEVEL_CURVATURE_PER_MM, CHANNEL_FOUNDATION_N_PER_MM2,
                   RELAXATION, RELAXATION_LENGTH_MM, _NOMINAL_KAPPA_C, _TRUTH_SPACING_MM)).encode())
    h.update(repr((sorted(SPRING_FOUNDATION_N_PER_MM2.items()), SPRING_CHANNEL_N_PER_MM2, SPRING_STEP_MM)).encode())
    h.update(repr((sorted(INCREMENTAL_TISSUE_MODULUS_N_PER_MM2.items()), INCREMENTAL_CHANNEL_MODULUS_N_PER_MM2,
                   INCREMENTAL_FIELD_STD, INCREMENTAL_FIELD_CORRELATION_MM, INCREMENTAL_STEP_MM, INCREMENTAL_TOL)).encode())
    h.update(repr((EVENT_RATE_PER_MM, EVENT_ANGLE_DEG, EVENT_LENGTH_MM)).encode())
    h.update(repr((PUSH_ENTRY_ROTATIONAL_NMM_PER_RAD, PUSH_ENTRY_LATERAL_N_PER_MM, PUSH_FRICTION_N_PER_MM,
                   PUSH_CUTTING_FORCE_N)).encode())
    h.update(repr((VISCO_STIFFENING_MM, VISCO_RELAXED_FRACTION, VISCO_RELAXATION_LENGTH_MM)).encode())
    h.update(repr((TWIST_SHEAR_N_PER_MM2, TWIST_BEVEL_OFFSET, TWIST_RELAXATION_LENGTH_MM)).encode())
    h.update(repr((FIBRE_INCLINATION_DEG, FIBRE_ALONG_RATIO, FIBRE_GUIDANCE)).encode())
    h.update(repr((sorted(SLIT_TISSUE_MODULUS_N_PER_MM2.items()), SLIT_CHANNEL_MODULUS_N_PER_MM2, SLIT_CLEARANCE_MM,
                   SLIT_CALIBRATION_CLEARANCE_MM, SLIT_STEP_MM, SLIT_DS_MM)).encode())
    return h.hexdigest()[:12]


def draw_case(family: str, truth: str = "A", index: int = 0, seed: int = 0, *, noise_pm: float | None = None,
              calibration_error: bool | str = True, relaxation: float | None = None) -> Case:
    """Draw one case (no cache); see :func:`draw_cases`."""
    fam = _check(family, truth)
    fam_id = list(FAMILIES).index(family)
    # the truth model's number: A 0, B 1 (as before C existed, so their cases stay as they were), C 2, D 3, E 4, F 5,
    # G 6, H 7, I 8, J 9
    rng = np.random.default_rng([seed, fam_id, list(TRUTH_MODELS).index(truth), index])
    physical = _physical_needle(fam.needle)
    ref = physical.reference_wavelengths_nm
    kind = _calibration_kind(calibration_error)
    # drawn whatever the kind, so that the truth and the readings do not depend on it
    jig = sm.miscalibrate(physical, rng, CALIBRATION, holder_deg=0.0 if kind == "jig-aligned" else 1.5)
    est_needle = physical if kind == "exact" else jig
    sim_t, model_t = _sim_tissue(fam, rng)
    depth = float(rng.uniform(*fam.depth_mm)) if fam.depth_mm[1] > fam.depth_mm[0] else float(fam.depth_mm[0])
    ins = sm.sample_insertion(sim_t, rng)
    ins = replace(ins, load_scale=np.asarray(ins.load_scale, float) * fam.load_scale)
    rotations = None
    if fam.rotation:
        rotations = tm.Rotations.from_degrees([(float(rng.uniform(0.35, 0.65)) * depth, 180.0)])
    stiffness = physical.stiffness
    phi = ins.bevel_angle_rad
    bevel_dir = np.array([math.cos(phi), -math.sin(phi), 0.0])  # body curvature direction of the bevel (conventions)
    if truth == "A":
        if fam.path_following:
            tissue_a, kappa, cut_to = _channel(sim_t, ins, rotations, depth)
            rest = sm.RestPath.arc(rot_x(ins.theta0_rad), kappa * bevel_dir, cut_to)
            sim = sm.solve_rod(stiffness, depth, tissue_a, ins, rotations=rotations, rest_path=rest,
                               tip_moment_body_nmm=stiffness[0] * kappa * bevel_dir)
        else:
            sim = sm.solve_rod(stiffness, depth, sim_t, ins, rotations=rotations)
    elif truth == "C":
        sim = _solve_springs(fam, stiffness, depth, sim_t, ins, rotations)
    elif truth == "D":
        sim = _solve_incremental(fam, physical, depth, sim_t, ins, rotations, rng)
    elif truth == "E":
        sim = _solve_events(fam, stiffness, depth, sim_t, ins, rotations, rng)
    elif truth == "F":
        sim = _solve_pushed(fam, stiffness, depth, sim_t, ins, rotations, rng)
    elif truth == "G":
        sim = _solve_viscoelastic(fam, stiffness, depth, sim_t, ins, rotations, rng)
    elif truth == "H":
        sim = _solve_twisted(fam, physical, depth, sim_t, ins, rotations, rng)
    elif truth == "I":
        sim = _solve_fibrous(fam, stiffness, depth, sim_t, ins, rotations, rng)
    elif truth == "J":
        sim = _solve_slit(fam, physical, depth, sim_t, ins, rotations, rng)
    else:
        if fam.path_following:
            curv = [BEVEL_CURVATURE_PER_MM] * len(sim_t.layers)
        else:
            curv = [sm.path_curvature(layer, stiffness) for layer in sim_t.layers]
        sim = sm.solve_path(depth, curv, sim_t, ins, rotations=rotations,
                            relaxation=RELAXATION if relaxation is None else relaxation,
                            relaxation_length_mm=RELAXATION_LENGTH_MM)
    kappa_true = sm.grating_curvatures(sim, physical, grating_length_mm=GRATING_LENGTH_MM)
    noise = fam.noise_pm if noise_pm is None else float(noise_pm)
    w, _ = sm.fbg_samples(physical, kappa_true, rng, reference_nm=ref, n_samples=1, noise_pm=noise)
    sample = w[0]
    measured = fbg.curvatures(est_needle, sample, ref)
    pts = sm.truth_3d(sim, spacing_mm=_TRUTH_SPACING_MM)
    s = np.arange(len(pts)) * _TRUTH_SPACING_MM
    s[-1] = depth
    truth_ = CaseTruth(np.array(sim.tip_mm, float), s, pts, sim.curvature_at(s), kappa_true,
                       math.degrees(phi), np.asarray(ins.load_scale, float))
    return Case(family, truth, int(index), int(seed), est_needle, depth, measured, sample,
                math.degrees(ins.theta0_rad), rotations, model_t, noise, truth_)


def _channel(sim_t: sm.Tissue, ins: sm.Insertion, rotations: tm.Rotations | None,
             depth: float) -> tuple[sm.Tissue, float, float]:
    """Model A's (and F's, G's, H's, I's) path-following channel: the tissue with the channel's foundation, the bevel's
    curvature (1/mm) and the length of the arc it cut (to the rotation, if any), which holds the shaft; the bevel's moment
    keeps the tip curved."""
    tissue = sm.Tissue(sim_t.name, tuple(replace(x, foundation_n_per_mm2=CHANNEL_FOUNDATION_N_PER_MM2)
                                         for x in sim_t.layers), bevel_angle_std_deg=sim_t.bevel_angle_std_deg)
    kappa = BEVEL_CURVATURE_PER_MM * float(np.mean(ins.load_scale))
    cut_to = float(rotations.depths_mm[0]) if rotations is not None else depth
    return tissue, kappa, cut_to


def _in_a_tissue(solve: Callable, fam: Family, stiffness: np.ndarray, depth: float, sim_t: sm.Tissue,
                 ins: sm.Insertion, rotations: tm.Rotations | None, **mechanism):
    """One of model A's rod plus one mechanism (F-I: ``solve`` and its ``mechanism`` keywords) in model A's tissue,
    or, path-following, in A's channel with the bevel's moment (:func:`_channel`)."""
    if fam.path_following:
        tissue, kappa, cut_to = _channel(sim_t, ins, rotations, depth)
        return solve(stiffness, depth, tissue, ins, rotations=rotations, channel_curvature_per_mm=kappa,
                     channel_length_mm=cut_to, **mechanism)
    return solve(stiffness, depth, sim_t, ins, rotations=rotations, **mechanism)


def _solve_springs(fam: Family, stiffness: np.ndarray, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                   rotations: tm.Rotations | None) -> sm.SpringSimulation:
    """Model C for one case: per-layer springs, and the bevel force that deflects a 90 mm insertion as much
    as model A does in the layer (or, path-following, as the bevel's arc); rotations turn the force."""
    if fam.path_following:
        k = [SPRING_CHANNEL_N_PER_MM2] * len(sim_t.layers)
        target = [sm.arc_deflection(BEVEL_CURVATURE_PER_MM, 90.0)] * len(sim_t.layers)
    else:
        k = [SPRING_FOUNDATION_N_PER_MM2[layer.name] for layer in sim_t.layers]
        # path_curvature's arc deflects its tip at 90 mm exactly as far as model A's rod in the layer
        target = [sm.arc_deflection(sm.path_curvature(layer, stiffness), 90.0) for layer in sim_t.layers]
    force = [sm.spring_force(stiffness, ki, ti, step_mm=SPRING_STEP_MM) for ki, ti in zip(k, target)]
    return sm.solve_springs(stiffness, depth, k, force, sim_t, ins, rotations=rotations, step_mm=SPRING_STEP_MM)


def _solve_incremental(fam: Family, physical: Needle, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                       rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.IncrementalRodSimulation:
    """Model D for one case: per-layer Vesic springs, a random tissue variation along z (drawn from ``rng``),
    and the bevel force that deflects a homogeneous 90 mm insertion as much as model A does in the layer
    or, path-following, the bevel's moment ``EI kappa_b``; rotations turn them."""
    stiffness = physical.stiffness
    ei = float(stiffness[0])
    diameter = physical.diameter_mm if physical.diameter_mm is not None else 1.0
    field = sm.TissueField.random(rng, relative_std=float(rng.uniform(*INCREMENTAL_FIELD_STD)),
                                  correlation_mm=float(rng.uniform(*INCREMENTAL_FIELD_CORRELATION_MM)))
    if fam.path_following:
        k = [sm.winkler_modulus(INCREMENTAL_CHANNEL_MODULUS_N_PER_MM2, diameter, ei)] * len(sim_t.layers)
        force = [0.0] * len(k)
        moment = [ei * BEVEL_CURVATURE_PER_MM] * len(k)
    else:
        k = [sm.winkler_modulus(INCREMENTAL_TISSUE_MODULUS_N_PER_MM2[layer.name], diameter, ei) for layer in sim_t.layers]
        # the small-deflection limit of D in homogeneous tissue is C's beam with D's springs (tested), so C's
        # calibration gives D's force: path_curvature's arc deflects as far as A's rod at 90 mm
        target = [sm.arc_deflection(sm.path_curvature(layer, stiffness), 90.0) for layer in sim_t.layers]
        force = [sm.spring_force(stiffness, ki, ti, step_mm=SPRING_STEP_MM) for ki, ti in zip(k, target)]
        moment = None
    return sm.solve_incremental_rod(stiffness, depth, k, force, sim_t, ins, field=field, bevel_moment_nmm=moment,
                                    rotations=rotations, step_mm=INCREMENTAL_STEP_MM, tol=INCREMENTAL_TOL)


def _solve_events(fam: Family, stiffness: np.ndarray, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                  rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.EventRodSimulation:
    """Model E for one case: tissue events drawn from ``rng``, model C's springs per layer as the foundation, and the
    bevel's path curvature of model B (the layer's ``path_curvature``, whose arc deflects a 90 mm insertion as far as
    model A's rod; path-following, :data:`BEVEL_CURVATURE_PER_MM` in C's stiffer channel); rotations turn it."""
    events = sm.random_events(rng, depth, rate_per_mm=EVENT_RATE_PER_MM, angle_deg=EVENT_ANGLE_DEG,
                              length_mm=EVENT_LENGTH_MM)
    if fam.path_following:
        k = [SPRING_CHANNEL_N_PER_MM2] * len(sim_t.layers)
        curv = [BEVEL_CURVATURE_PER_MM] * len(sim_t.layers)
    else:
        k = [SPRING_FOUNDATION_N_PER_MM2[layer.name] for layer in sim_t.layers]
        curv = [sm.path_curvature(layer, stiffness) for layer in sim_t.layers]
    return sm.solve_event_rod(stiffness, depth, k, curv, sim_t, ins, events=events, rotations=rotations)


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _solve_pushed(fam: Family, stiffness: np.ndarray, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                  rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.PushedRodSimulation:
    """Model F for one case: model A's tissue (or, path-following, A's channel and bevel moment), with the guide's
    springs and the axial loads drawn from ``rng`` (:data:`PUSH_ENTRY_ROTATIONAL_NMM_PER_RAD`,
    :data:`PUSH_ENTRY_LATERAL_N_PER_MM`, :data:`PUSH_FRICTION_N_PER_MM`, :data:`PUSH_CUTTING_FORCE_N`); the estimator
    is told neither, and the nominal theta0."""
    entry = sm.CompliantEntry(_log_uniform(rng, *PUSH_ENTRY_ROTATIONAL_NMM_PER_RAD),
                              _log_uniform(rng, *PUSH_ENTRY_LATERAL_N_PER_MM))
    axial = sm.AxialLoad(float(rng.uniform(*PUSH_FRICTION_N_PER_MM)), float(rng.uniform(*PUSH_CUTTING_FORCE_N)))
    return _in_a_tissue(sm.solve_pushed_rod, fam, stiffness, depth, sim_t, ins, rotations, entry=entry, axial=axial)


def _solve_viscoelastic(fam: Family, stiffness: np.ndarray, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                        rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.ViscoelasticRodSimulation:
    """Model G for one case: model A's tissue (or, path-following, A's channel and bevel moment), its foundation
    strain-stiffening and relaxing with the tissue's age as drawn from ``rng`` (:data:`VISCO_STIFFENING_MM`,
    :data:`VISCO_RELAXED_FRACTION`, :data:`VISCO_RELAXATION_LENGTH_MM`); the estimator is told none of them."""
    foundation = sm.ViscoelasticFoundation(_log_uniform(rng, *VISCO_STIFFENING_MM),
                                           float(rng.uniform(*VISCO_RELAXED_FRACTION)),
                                           _log_uniform(rng, *VISCO_RELAXATION_LENGTH_MM))
    return _in_a_tissue(sm.solve_viscoelastic_rod, fam, stiffness, depth, sim_t, ins, rotations, foundation=foundation)


def _solve_twisted(fam: Family, physical: Needle, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                   rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.TwistedRodSimulation:
    """Model H for one case: model A's tissue (or, path-following, A's channel and bevel moment), twisted by the
    tissue's torsional friction and the bevel's torque as drawn from ``rng`` (:data:`TWIST_SHEAR_N_PER_MM2`,
    :data:`TWIST_BEVEL_OFFSET` of the cutting force :data:`PUSH_CUTTING_FORCE_N`, :data:`TWIST_RELAXATION_LENGTH_MM`);
    the hub holds the needle's end, so the free length is the needle's length less the depth. The estimator is told
    none of them (it is told the commanded rotations, as in every truth)."""
    stiffness = physical.stiffness
    diameter = physical.diameter_mm if physical.diameter_mm is not None else 1.0
    shear = _log_uniform(rng, *TWIST_SHEAR_N_PER_MM2)
    tip_torque = float(rng.uniform(*TWIST_BEVEL_OFFSET)) * 0.5 * diameter * float(rng.uniform(*PUSH_CUTTING_FORCE_N))
    friction = sm.TorsionalFriction(shear * math.pi * diameter**2 / 2.0, tip_torque,
                                    _log_uniform(rng, *TWIST_RELAXATION_LENGTH_MM),
                                    max(0.0, float(physical.length_mm) - depth))
    return _in_a_tissue(sm.solve_twisted_rod, fam, stiffness, depth, sim_t, ins, rotations, friction=friction)


def _solve_fibrous(fam: Family, stiffness: np.ndarray, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                   rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.FibrousRodSimulation:
    """Model I for one case: model A's tissue (or, path-following, A's channel and bevel moment), fibrous, its fibres'
    inclination, azimuth, anisotropy and guidance drawn from ``rng`` (:data:`FIBRE_INCLINATION_DEG`, an azimuth uniform
    over the circle, :data:`FIBRE_ALONG_RATIO` log-uniform, :data:`FIBRE_GUIDANCE`); the estimator is told none of
    them."""
    fibres = sm.FibrousTissue(math.radians(float(rng.uniform(*FIBRE_INCLINATION_DEG))),
                              float(rng.uniform(0.0, 2.0 * math.pi)), _log_uniform(rng, *FIBRE_ALONG_RATIO),
                              float(rng.uniform(*FIBRE_GUIDANCE)))
    return _in_a_tissue(sm.solve_fibrous_rod, fam, stiffness, depth, sim_t, ins, rotations, fibres=fibres)


def _solve_slit(fam: Family, physical: Needle, depth: float, sim_t: sm.Tissue, ins: sm.Insertion,
                rotations: tm.Rotations | None, rng: np.random.Generator) -> sm.SlitRodSimulation:
    """Model J for one case: the slit's clearance drawn from ``rng`` (:data:`SLIT_CLEARANCE_MM`), the wall's Vesic springs
    per layer (:data:`SLIT_TISSUE_MODULUS_N_PER_MM2`) and the bevel force that deflects a 90 mm insertion at the
    calibration clearance as far as model A's rod in the layer; path-following, the channel's springs
    (:data:`SLIT_CHANNEL_MODULUS_N_PER_MM2`), that force and the bevel's moment ``EI kappa_b``; rotations turn them. The
    estimator is told none of them."""
    stiffness = physical.stiffness
    ei = float(stiffness[0])
    diameter = physical.diameter_mm if physical.diameter_mm is not None else 1.0
    contact = sm.SlitContact(float(rng.uniform(*SLIT_CLEARANCE_MM)))
    k = [sm.winkler_modulus(SLIT_TISSUE_MODULUS_N_PER_MM2[layer.name], diameter, ei) for layer in sim_t.layers]
    target = [sm.arc_deflection(sm.path_curvature(layer, stiffness), 90.0) for layer in sim_t.layers]
    force = [sm.slit_force(stiffness, diameter, ki, SLIT_CALIBRATION_CLEARANCE_MM, ti, step_mm=SLIT_STEP_MM,
                           ds_mm=SLIT_DS_MM) for ki, ti in zip(k, target)]
    moment = None
    if fam.path_following:
        # the channel's springs, the bevel's moment that keeps the tip's curvature and, as model A's channel carries A's
        # tissue loads, the layer's bevel force (alone, the moment would bend the shaft onto the very arc its tip cuts,
        # floating in its slit: the exact arc)
        k = [sm.winkler_modulus(SLIT_CHANNEL_MODULUS_N_PER_MM2, diameter, ei)] * len(sim_t.layers)
        moment = [ei * BEVEL_CURVATURE_PER_MM] * len(k)
    return sm.solve_slit_rod(stiffness, depth, diameter, k, force, sim_t, ins, contact=contact,
                             bevel_moment_nmm=moment, rotations=rotations, step_mm=SLIT_STEP_MM, ds_mm=SLIT_DS_MM)


# ------------------------------------------------------------------------------------------ cache
def _cache_dir(cache_dir) -> Path | None:
    if cache_dir is False:
        return None
    if cache_dir is None:
        env = os.environ.get(CACHE_ENV)
        return Path(env) if env else None
    return Path(cache_dir)


def _case_file(folder: Path, family: str, truth: str, index: int, seed: int, opts: tuple) -> Path:
    tag = hashlib.sha256(repr((_source_hash(), opts)).encode()).hexdigest()[:10]
    return folder / f"{family}-{truth}-s{seed}-{index:04d}-{tag}.npz"


def _save(path: Path, case: Case) -> None:
    meta = {"family": case.family, "truth_model": case.truth_model, "index": case.index, "seed": case.seed,
            "depth_mm": case.depth_mm, "theta0_deg": case.theta0_deg, "noise_pm": case.noise_pm,
            "needle": case.needle.to_dict(), "bevel_angle_deg": case.truth.bevel_angle_deg,
            "tissue": None if case.tissue is None else case.tissue.to_dict(),
            "rotations": None if case.rotations is None else [case.rotations.depths_mm.tolist(),
                                                              case.rotations.angles_rad.tolist()]}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), curvatures=case.curvatures, wavelengths_nm=case.wavelengths_nm,
                 tip_mm=case.truth.tip_mm, s_mm=case.truth.s_mm, positions_mm=case.truth.positions_mm,
                 curvature=case.truth.curvature, aa_curvature=case.truth.aa_curvature,
                 load_scale=case.truth.load_scale)
    os.replace(tmp, path)


def _load(path: Path) -> Case:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        truth = CaseTruth(z["tip_mm"], z["s_mm"], z["positions_mm"], z["curvature"], z["aa_curvature"],
                          float(meta["bevel_angle_deg"]), z["load_scale"])
        rot = meta["rotations"]
        return Case(meta["family"], meta["truth_model"], int(meta["index"]), int(meta["seed"]),
                    Needle.from_dict(meta["needle"], source=f"<accuracy case {meta['family']}>"), float(meta["depth_mm"]),
                    z["curvatures"], z["wavelengths_nm"], float(meta["theta0_deg"]),
                    None if rot is None else tm.Rotations(np.array(rot[0]), np.array(rot[1])),
                    None if meta["tissue"] is None else tm.Tissue.from_dict(meta["tissue"], source="<accuracy case>"),
                    float(meta["noise_pm"]), truth)


def draw_cases(family: str, truth: str = "A", n: int = 20, seed: int = 0, *, cache_dir: str | os.PathLike | None = None,
               noise_pm: float | None = None, calibration_error: bool | str = True,
               relaxation: float | None = None) -> list[Case]:
    """``n`` held-out insertions of one family from one truth model.

    Case i depends only on (family, truth, seed, i): a larger ``n`` extends a smaller one.

    Parameters
    ----------
    family : str
        A key of :data:`FAMILIES` (see :func:`families`).
    truth : {"A", "B", "C", "D", "E", "F", "G", "H", "I", "J"}
        The truth model (:data:`TRUTH_MODELS`).
    n : int
    seed : int
    cache_dir : path, optional
        Folder of cached cases (one ``.npz`` each, keyed by the source of every module of the simulator
        package and the options); default ``$NEEDLESHAPE_ACCURACY_CACHE``, else no cache. ``False``: never cache.
    noise_pm : float, optional
        Override the family's interrogator noise (pm); 0 for noiseless readings.
    calibration_error : bool or {"jig", "jig-aligned", "exact"}
        True / "jig": the simulated jig's calibration (3 % per AA, 1.5 deg holder misalignment);
        "jig-aligned": the same with an aligned holder; False / "exact": the physical needle's own.
        The truth and the readings are the same whichever is chosen.
    relaxation : float, optional
        Override model B's relaxation rho (0: the shaft lies exactly on its path).

    Returns
    -------
    list of Case
    """
    _check(family, truth)
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise NeedleShapeError(f"need at least one case, got n = {n!r}")
    folder = _cache_dir(cache_dir)
    kind = _calibration_kind(calibration_error)
    # the key of the default stays (.., True, ..): cached cases drawn before the option existed still count
    opts = (noise_pm, {"jig": True, "exact": False}.get(kind, kind), relaxation)
    out = []
    for i in range(int(n)):
        path = None if folder is None else _case_file(folder, family, truth, i, seed, opts)
        if path is not None and path.is_file():
            try:
                out.append(_load(path))
                continue
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, NeedleShapeError):
                pass  # a stale or broken cache file: draw again
        case = draw_case(family, truth, i, seed, noise_pm=noise_pm, calibration_error=calibration_error,
                         relaxation=relaxation)
        if path is not None:
            _save(path, case)
        out.append(case)
    return out


# ------------------------------------------------------------------------------------------ methods
def lie_group(case: Case):
    """The paper's Lie-group model; in tissue or with rotations through :func:`needleshape.tissue.estimate_in_tissue`
    (every reached layer's kappa_c fitted)."""
    from .estimate import estimate_shape

    if case.tissue is not None or case.rotations is not None:
        return tm.estimate_in_tissue(case.needle, case.curvatures, case.depth_mm, case.tissue, rotations=case.rotations,
                                     theta0_deg=case.theta0_deg, fit_kappa_c=case.tissue is not None)
    return estimate_shape(case.needle, case.curvatures, case.depth_mm, theta0_deg=case.theta0_deg)


def interpolation(case: Case):
    """The interpolation baseline (ref. [10]), put in the insertion frame when the needle was turned."""
    from .baselines import interpolation_shape

    res = interpolation_shape(case.needle, case.curvatures, case.depth_mm, theta0_deg=case.theta0_deg)
    return tm.to_insertion_frame(res, case.rotations)


def constant_curvature(case: Case):
    """The constant-curvature baseline, put in the insertion frame when the needle was turned."""
    from .baselines import constant_curvature_shape

    res = constant_curvature_shape(case.needle, case.curvatures, case.depth_mm, theta0_deg=case.theta0_deg)
    return tm.to_insertion_frame(res, case.rotations)


#: Adapters of the three methods needleshape had before issue 10.
CURRENT_METHODS: dict[str, Callable[[Case], object]] = {
    "lie-group": lie_group, "interpolation": interpolation, "constant-curvature": constant_curvature,
}


def _registry_adapter(name: str, fn: Callable, options: Mapping[str, object] | None = None,
                      by_truth: Mapping[str, Mapping[str, object]] | None = None) -> Callable[[Case], object]:
    """A registry method ``fn(needle, curvatures, depth_mm, *, theta0_deg, [tissue], [rotations], [noise_pm])``
    as a case callable; it gets tissue, rotations and noise_pm when its signature takes them, and each of
    ``options`` that it takes (what the user would tell it about the set-up, the same for every case), and of
    ``by_truth[case.truth_model]`` (what a calibration of that truth model's set-up found) and
    ``by_truth[(case.truth_model, case.family)]`` (of that truth model's kind of insertion)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    # a tissue model is extra knowledge a method may ignore (it then fits one layer); rotations are not:
    # a method that cannot take them would report the shape in the wrong frame
    takes = {k for k in ("tissue", "rotations", "noise_pm") if k in params}
    told = {k: v for k, v in (options or {}).items() if k in params}
    per_truth = {t: {k: v for k, v in o.items() if k in params} for t, o in (by_truth or {}).items()}

    def call(case: Case):
        if case.rotations is not None and "rotations" not in takes:
            raise NeedleShapeError(f"method {name!r} does not take rotations")
        kw = {k: getattr(case, k) for k in takes}
        return fn(case.needle, case.curvatures, case.depth_mm, theta0_deg=case.theta0_deg, **kw, **told,
                  **per_truth.get(case.truth_model, {}), **per_truth.get((case.truth_model, case.family), {}))

    call.__name__ = f"registry_{name}"
    return call


def available_methods(options: Mapping[str, object] | None = None,
                      by_truth: Mapping[str, Mapping[str, object]] | None = None,
                      ) -> tuple[dict[str, Callable[[Case], object]], str | None]:
    """Every method to evaluate, and the default's name.

    The three current methods (:data:`CURRENT_METHODS`), plus every other entry of
    ``needleshape.methods.METHODS`` once that registry exists, whose ``DEFAULT_METHOD`` is then the
    default (else None). ``options`` go to the registry's methods that take them (e.g.
    ``entry_stiffness_nmm_per_rad``), and ``by_truth[t]`` to them on truth model t's cases.
    """
    methods = dict(CURRENT_METHODS)
    default = None
    try:
        from . import methods as registry  # noqa: PLC0415
    except ImportError:
        return methods, None
    for name, fn in getattr(registry, "METHODS", {}).items():
        if name not in methods:
            methods[name] = getattr(fn, "accuracy_adapter", None) or _registry_adapter(name, fn, options, by_truth)
    default = getattr(registry, "DEFAULT_METHOD", None)
    return methods, default


# ------------------------------------------------------------------------------------------ evaluation
@dataclass(frozen=True)
class MethodSummary:
    """One method on a set of cases.

    Attributes
    ----------
    n : int
        Cases evaluated.
    n_failed : int
        Cases on which the method raised (left out of the statistics).
    mean_tip_error_mm, median_tip_error_mm, rmse_mm : float
        Over the cases that worked; RMSE is the root mean square centreline error at equal arclength.
    coverage : float
        Fraction of cases whose true tip lies inside ``tip_radius95_mm`` (NaN without an error bar).
    median_radius_mm : float
        Median ``tip_radius95_mm`` (NaN without an error bar).
    """

    n: int
    n_failed: int
    mean_tip_error_mm: float
    median_tip_error_mm: float
    rmse_mm: float
    coverage: float
    median_radius_mm: float

    @property
    def radius_over_error(self) -> float:
        """Median radius / median tip error (the issue's "at most 4x")."""
        return self.median_radius_mm / self.median_tip_error_mm if self.median_tip_error_mm > 0 else math.nan


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Every method on every case.

    Attributes
    ----------
    methods : tuple of str
    labels, families, truth_models : tuple of str
        Per case.
    tip_error_mm : ndarray, shape (n_methods, n_cases)
        Distance between the estimated and the true tip (NaN where the method failed).
    rmse_mm : ndarray, shape (n_methods, n_cases)
        RMS distance along the centreline at equal arclength.
    radius95_mm : ndarray, shape (n_methods, n_cases)
        The result's ``tip_radius95_mm`` (NaN when it has none).
    failures : tuple of str
        ``"method case: message"`` for every failure.
    seconds : ndarray, shape (n_methods,)
        Time spent in each method.
    """

    methods: tuple[str, ...]
    labels: tuple[str, ...]
    families: tuple[str, ...]
    truth_models: tuple[str, ...]
    tip_error_mm: np.ndarray
    rmse_mm: np.ndarray
    radius95_mm: np.ndarray
    failures: tuple[str, ...]
    seconds: np.ndarray

    @property
    def inside(self) -> np.ndarray:
        """True tip inside the error bar: 1.0 / 0.0, NaN where there is no error bar, shape (n_methods, n_cases)."""
        out = np.where(self.tip_error_mm <= self.radius95_mm, 1.0, 0.0)
        out[~np.isfinite(self.radius95_mm) | ~np.isfinite(self.tip_error_mm)] = np.nan
        return out

    def mask(self, family: str | None = None, truth: str | None = None) -> np.ndarray:
        return np.array([(family is None or f == family) and (truth is None or t == truth)
                         for f, t in zip(self.families, self.truth_models)], dtype=bool)

    def summary(self, method: str, family: str | None = None, truth: str | None = None) -> MethodSummary:
        """Statistics of ``method`` over the cases of ``family`` and ``truth`` (None: all)."""
        m = self.methods.index(method)
        sel = self.mask(family, truth)
        err = self.tip_error_mm[m, sel]
        ok = np.isfinite(err)
        rad = self.radius95_mm[m, sel][ok]
        has_bar = rad.size > 0 and bool(np.all(np.isfinite(rad)))
        inside = self.inside[m, sel][ok]
        e = err[ok]
        return MethodSummary(
            n=int(sel.sum()), n_failed=int((~ok).sum()),
            mean_tip_error_mm=float(e.mean()) if e.size else math.nan,
            median_tip_error_mm=float(np.median(e)) if e.size else math.nan,
            rmse_mm=float(np.sqrt(np.mean(self.rmse_mm[m, sel][ok] ** 2))) if e.size else math.nan,
            coverage=float(np.mean(inside)) if has_bar else math.nan,
            median_radius_mm=float(np.median(rad)) if has_bar else math.nan)


def _rmse(result, truth: CaseTruth) -> float:
    s = np.asarray(result.s_mm, float)
    p = np.asarray(result.positions_mm, float)
    est = np.column_stack([np.interp(truth.s_mm, s, p[:, i]) for i in range(3)])
    return float(np.sqrt(np.mean(np.sum((est - truth.positions_mm) ** 2, axis=1))))


def evaluate(methods: Mapping[str, Callable[[Case], object]], cases: Sequence[Case], *,
             progress=None) -> Evaluation:
    """Run every method on every case and compare with the truth.

    Parameters
    ----------
    methods : mapping of name -> callable
        ``method(case) -> ShapeResult`` (positions in the insertion frame); may raise
        :class:`~needleshape.errors.NeedleShapeError`, recorded as a failure.
    cases : sequence of Case
    progress : text stream, optional
        One line per 100 cases.

    Returns
    -------
    Evaluation
    """
    names = tuple(methods)
    n_m, n_c = len(names), len(cases)
    tip = np.full((n_m, n_c), np.nan)
    rmse = np.full((n_m, n_c), np.nan)
    rad = np.full((n_m, n_c), np.nan)
    secs = np.zeros(n_m)
    failures = []
    for j, case in enumerate(cases):
        for i, name in enumerate(names):
            t0 = time.perf_counter()
            try:
                res = methods[name](case)
            except NeedleShapeError as exc:
                failures.append(f"{name} {case.label}: {exc}")
                continue
            finally:
                secs[i] += time.perf_counter() - t0
            tip_est = np.asarray(res.positions_mm, float)[-1]
            if not np.all(np.isfinite(tip_est)):
                failures.append(f"{name} {case.label}: non-finite tip")
                continue
            tip[i, j] = float(np.linalg.norm(tip_est - case.truth.tip_mm))
            rmse[i, j] = _rmse(res, case.truth)
            rad[i, j] = float(getattr(res, "tip_radius95_mm", math.nan))
        if progress is not None and (j + 1) % 100 == 0:
            progress.write(f"  evaluated {j + 1}/{n_c} cases\n")
            progress.flush()
    return Evaluation(names, tuple(c.label for c in cases), tuple(c.family for c in cases),
                      tuple(c.truth_model for c in cases), tip, rmse, rad, tuple(failures), secs)


# ------------------------------------------------------------------------------------------ table
def _fmt(v: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def accuracy_table(evaluation: Evaluation, default: str | None = None) -> str:
    """Markdown: rows family x truth model, a mean-over-families row per truth model, and (with several truth
    models) a row per family over every truth model (coverage and radius / error pooled over their cases).

    Columns: each method's mean tip error (mm, the lowest in bold; ``default`` first), the ratio of ``default``'s mean
    to the best other method's, and for each method with an error bar its coverage (true tip inside
    ``tip_radius95_mm``) and median radius / median error. Failures are counted in brackets.
    """
    ev = evaluation
    names = ev.methods
    if default is not None and default not in names:
        raise NeedleShapeError(f"default method {default!r} was not evaluated (methods: {', '.join(names)})")
    if default is not None:  # the default's column first, the others in the order evaluated
        names = (default,) + tuple(m for m in names if m != default)
    barred = [m for m in names if math.isfinite(ev.summary(m).coverage)]
    head = ["family", "truth", "n"] + [f"{m} [mm]" for m in names]
    if default is not None:
        head.append(f"{default} / best other")
    for m in barred:
        head += [f"{m} coverage", f"{m} radius / error"]
    lines = ["| " + " | ".join(head) + " |", "| --- | --- | " + " | ".join("---:" for _ in head[2:]) + " |"]
    fams = [f for f in FAMILIES if f in set(ev.families)]
    truths = [t for t in TRUTH_MODELS if t in set(ev.truth_models)]

    def row(label_f, label_t, means, summaries):
        cells = [label_f, label_t, str(max(s.n for s in summaries.values()))]
        finite = [v for v in means.values() if math.isfinite(v)]
        best = min(finite) if finite else math.nan
        for m in names:
            s = summaries[m]
            txt = _fmt(means[m])
            if math.isfinite(means[m]) and means[m] == best:
                txt = f"**{txt}**"
            if s.n_failed:
                txt += f" ({s.n_failed} failed)"
            cells.append(txt)
        if default is not None:
            others = [means[m] for m in names if m != default and math.isfinite(means[m])]
            cells.append(_fmt(means[default] / min(others), 2) if others and math.isfinite(means[default]) else "-")
        for m in barred:
            s = summaries[m]
            cells += [_fmt(100 * s.coverage, 0) + " %" if math.isfinite(s.coverage) else "-", _fmt(s.radius_over_error, 1)]
        return "| " + " | ".join(cells) + " |"

    for t in truths:
        per_family = {}
        for f in fams:
            if not ev.mask(f, t).any():
                continue
            summ = {m: ev.summary(m, f, t) for m in names}
            per_family[f] = summ
            lines.append(row(f, t, {m: s.mean_tip_error_mm for m, s in summ.items()}, summ))
        if len(per_family) > 1:
            means = {m: float(np.mean([s[m].mean_tip_error_mm for s in per_family.values()])) for m in names}
            lines.append(row("**mean over families**", t, means, {m: ev.summary(m, None, t) for m in names}))
    if len(truths) > 1:  # each family over every truth model: its error bar's coverage and width, pooled
        for f in fams:
            per_truth = [t for t in truths if ev.mask(f, t).any()]
            if len(per_truth) > 1:
                means = {m: float(np.mean([ev.summary(m, f, t).mean_tip_error_mm for t in per_truth])) for m in names}
                lines.append(row(f, "**every truth**", means, {m: ev.summary(m, f, None) for m in names}))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ set-up calibration
#: Imaged insertions of a guide's calibration (:func:`calibrated_entry`): the paper's setting, a seed apart from the
#: table's, image-like truth every 2 mm with this noise (mm, as ``simulate.image_truth``).
ENTRY_CALIBRATION_FAMILY = "paper-90"
ENTRY_CALIBRATION_SEED_OFFSET = 1000
ENTRY_CALIBRATION_IMAGE_NOISE_MM = 0.05


#: Imaged insertions of an error bar's calibration (:func:`calibrated_error_bar`): of the evaluated kind of insertion
#: (family and truth model), a seed apart from the table's and from the guide's; the tip seen as a camera sees it.
BAR_CALIBRATION_SEED_OFFSET = 2000


#: The largest ``--theta0-error`` (deg): a guide known worse than this is not a set-up to measure shapes with.
MAX_THETA0_ERROR_DEG = 5.0


def check_theta0_error(sd_deg) -> float:
    """``sd_deg`` as a float if it is a theta0 error :func:`theta0_guessed` takes: in (0, MAX_THETA0_ERROR_DEG]
    deg; else :class:`NeedleShapeError`."""
    if isinstance(sd_deg, bool) or not (isinstance(sd_deg, (int, float, np.integer, np.floating))
                                        and math.isfinite(sd_deg) and 0 < sd_deg <= MAX_THETA0_ERROR_DEG):
        raise NeedleShapeError(f"the theta0 error must be in (0, {MAX_THETA0_ERROR_DEG:g}] deg, got {sd_deg!r}")
    return float(sd_deg)


def _case_stream(case: Case, seed: int, stream: int) -> np.random.Generator:
    """A random stream of ``case`` alone (seed, stream, family, truth model, index): a draw on it is the same
    whatever else is evaluated."""
    return np.random.default_rng([seed, stream, list(FAMILIES).index(case.family),
                                  list(TRUTH_MODELS).index(case.truth_model), case.index])


def theta0_guessed(cases: Sequence[Case], sd_deg: float, seed: int = 0) -> list[Case]:
    """The cases with theta0 as a calibration of the set-up would give it: off by a N(0, sd_deg) draw each.

    theta0 varies from insertion to insertion; a user takes the mean of calibration insertions, and each
    insertion's is off from it by about their spread (``needleshape fit-theta0``). Every method gets the same
    guessed theta0, the default is told its sd (``theta0_sd_deg``). The draw depends on (seed, family, truth
    model, index) only, so a case's guess is the same whatever else is evaluated.
    """
    sd_deg = check_theta0_error(sd_deg)
    return [replace(c, theta0_deg=c.theta0_deg + float(_case_stream(c, seed, 7907).normal(0.0, sd_deg)))
            for c in cases]


def peak_lost(cases: Sequence[Case], seed: int = 0) -> list[Case]:
    """The cases with one AA's peak lost, as an interrogator loses a peak (its reading NaN).

    Of each case with two or more AAs inside the tissue, one of those AAs at random (its wavelengths and
    curvature NaN); a case with one AA inside is left as it is (nothing would be left to read). The draw
    depends on (seed, family, truth model, index) only, as :func:`theta0_guessed`'s.
    """
    out = []
    for c in cases:
        inside = np.flatnonzero(c.needle.inserted(c.depth_mm))
        if inside.size < 2:
            out.append(c)
            continue
        aa = int(_case_stream(c, seed, 7919).choice(inside))
        kappa, wl = np.array(c.curvatures, dtype=float), np.array(c.wavelengths_nm, dtype=float)
        kappa[aa] = np.nan
        wl[:, aa] = np.nan
        out.append(replace(c, curvatures=kappa, wavelengths_nm=wl))
    return out


def calibrated_entry(cases: Sequence[Case], seed: int = 0):
    """The guide's stiffness as a user would measure it: :func:`needleshape.entry.fit_entry_stiffness` on the
    default method's rigid-hold shapes of ``cases`` against their truth seen as an image would see it
    (``(z, y)`` every 2 mm, Gaussian noise of :data:`ENTRY_CALIBRATION_IMAGE_NOISE_MM`).

    Returns
    -------
    needleshape.entry.EntryFit
    """
    from .bayesian import bayesian_shape
    from .entry import fit_entry_stiffness
    from .evaluate import Truth

    rng = np.random.default_rng(seed)
    shapes, truths = [], []
    for c in cases:
        shapes.append(bayesian_shape(c.needle, c.curvatures, c.depth_mm, theta0_deg=c.theta0_deg, tissue=c.tissue,
                                     rotations=c.rotations, noise_pm=c.noise_pm))
        pts = c.truth.positions_mm[::4]  # 0.5 mm apart: every 2 mm
        truths.append(Truth(pts[:, [2, 1]] + rng.normal(0.0, ENTRY_CALIBRATION_IMAGE_NOISE_MM, (len(pts), 2))))
    return fit_entry_stiffness(shapes, truths, cases[0].needle.stiffness)


def calibrated_error_bar(cases: Sequence[Case], seed: int = 0, options: Mapping[str, object] | None = None):
    """The error bar's scale as a user would measure it: :func:`needleshape.errorbar.fit_error_bar_scale` on the
    default's tips of ``cases`` against their true tips seen as an image of the (z, y) plane sees them (y and z, with
    Gaussian noise of :data:`ENTRY_CALIBRATION_IMAGE_NOISE_MM`; x unseen). ``options`` go to the default (e.g.
    ``theta0_sd_deg``), as to the cases it will be used on.

    Returns
    -------
    needleshape.errorbar.ErrorBarFit
    """
    from .bayesian import tip_covariance
    from .errorbar import fit_error_bar_scale

    rng = np.random.default_rng(seed)
    errors, covs = [], []
    for c in cases:
        tc = tip_covariance(c.needle, c.curvatures, c.depth_mm, theta0_deg=c.theta0_deg, tissue=c.tissue,
                            rotations=c.rotations, noise_pm=c.noise_pm, **dict(options or {}))
        seen = c.truth.tip_mm + np.r_[0.0, rng.normal(0.0, ENTRY_CALIBRATION_IMAGE_NOISE_MM, 2)]
        errors.append(tc.tip_mm - seen)
        covs.append(tc)
    observed = np.tile([False, True, True], (len(covs), 1))
    return fit_error_bar_scale(np.where(observed, errors, np.nan), covs, observed=observed,
                               truth_sd_mm=ENTRY_CALIBRATION_IMAGE_NOISE_MM)


# ------------------------------------------------------------------------------------------ runner
_START, _END = "<!-- accuracy-table:start -->", "<!-- accuracy-table:end -->"


def _entry_found(fit) -> str:
    if fit.significant:
        return f"{fit.stiffness_nmm_per_rad:.3g} +- {fit.stiffness_sd_nmm_per_rad:.2g} N mm/rad"
    return f"no significant give ({fit.compliance_rad_per_nmm / fit.compliance_sd_rad_per_nmm:+.1f} sd), a rigid hold"


def _report(ev: Evaluation, default: str | None, n: int, seed: int, seconds: float, draw_seconds: float,
            calibration: str = "jig", entry_stiffness: float | None = None, entry_sd: float | None = None,
            entry_fits: Mapping[str, object] | None = None, entry_images: int | None = None,
            theta0_error: float | None = None, lose_peak: bool = False, bar_fits: Mapping | None = None,
            bar_images: int | None = None, bar_family: str | None = None) -> str:
    truths = [t for t in TRUTH_MODELS if t in set(ev.truth_models)]
    only = "" if truths == list(TRUTH_MODELS) else " --truth " + " ".join(truths)
    families = list(dict.fromkeys(ev.families))
    if families != list(FAMILIES):
        only += " --families " + " ".join(families)
    if calibration != "jig":
        only += f" --calibration {calibration}"
    told = ""
    if entry_stiffness is not None:
        only += f" --entry-stiffness {entry_stiffness:g}"
        sd = "" if entry_sd is None else f" +- {entry_sd:g}"
        told = f" The methods that take it are told the guide's rotational stiffness, {entry_stiffness:g}{sd} N mm/rad."
        if entry_sd is not None:
            only += f" --entry-stiffness-sd {entry_sd:g}"
    if entry_fits:
        only += f" --entry-from-images {entry_images}"
        told = (f" Each truth model's guide was calibrated from {entry_images} imaged insertions of its own "
                f"({ENTRY_CALIBRATION_FAMILY}, seed {seed + ENTRY_CALIBRATION_SEED_OFFSET}; `calibrate entry`), and the "
                "methods that take it are told what it found: "
                + "; ".join(f"{t}: {_entry_found(f)}" for t, f in entry_fits.items()) + ".")
    if bar_fits:
        only += f" --bar-from-images {bar_images}" + (f" --bar-family {bar_family}" if bar_family else "")
        sc = np.array([f.scale for f in bar_fits.values()])
        what = (f"Each truth model's error bar, in every family, was scaled by what {bar_images} imaged {bar_family} "
                "insertions of its own found" if bar_family else
                "Each kind of insertion's error bar (family and truth model) was scaled from "
                f"{bar_images} imaged insertions of its own")
        told += (f" {what}, as `calibrate error-bar` scales it (seed {seed + BAR_CALIBRATION_SEED_OFFSET}; the tip's "
                 f"y and z as a camera sees them): scales {sc.min():.2g}-{sc.max():.2g}, median {np.median(sc):.2g}.")
    theta0_text = "true theta0"
    if theta0_error is not None:
        only += f" --theta0-error {theta0_error:g}"
        theta0_text = (f"theta0 off by a N(0, {theta0_error:g} deg) draw per case, the same for every method "
                       f"(the default told that sd: theta0_sd_deg)")
    lost_text = ""
    if lose_peak:
        only += " --lose-peak"
        lost_text = (", one peak lost per case (an AA inside the tissue at random, its reading NaN, when two or "
                     "more are inside)")
    cal_text = {"jig": f"{CALIBRATION} calibration error", "jig-aligned": "jig calibration error with an aligned holder",
                "exact": "exact calibration"}[calibration]
    lines = [_START, "",
             f"Mean tip error [mm] (3D distance to the true tip), {n} cases per family and truth model, seed {seed}, "
             f"{cal_text}, {NOISE_PM:g} pm noise unless the family says otherwise, "
             f"{GRATING_LENGTH_MM:g} mm gratings, one interrogator sample per case{lost_text}, {theta0_text}. Bold: "
             "the lowest "
             "in the row." + told
             + (f" \"{default} / best other\": the default's mean over the lowest mean of the other methods." if default else ""),
             "", accuracy_table(ev, default),
             f"Generated by `python -m needleshape.accuracy --n {n} --seed {seed}{only}` in {seconds:.0f} s "
             f"({draw_seconds:.0f} s drawing cases; cached cases are not redrawn). Seconds per method: "
             + ", ".join(f"{m} {s:.1f}" for m, s in zip(ev.methods, ev.seconds)) + "."]
    if ev.failures:
        lines += ["", f"{len(ev.failures)} failures:", ""] + [f"- {f}" for f in ev.failures[:20]]
        if len(ev.failures) > 20:
            lines.append(f"- ... and {len(ev.failures) - 20} more")
    lines += ["", _END]
    return "\n".join(lines) + "\n"


def _check_doc(path: Path) -> str | None:
    """The text of an existing output file (None if there is none), or a clear error unless it has the markers."""
    if not path.is_file():
        return None
    text = path.read_text(encoding="utf-8")
    if _START in text and _END in text:
        return text
    raise NeedleShapeError(f"{path}: exists without the {_START} ... {_END} markers; not overwriting it")


def _write_doc(path: Path, report: str) -> None:
    from ._io import atomic_write_text

    text = _check_doc(path)
    if text is not None:
        head, rest = text.split(_START, 1)
        tail = rest.split(_END, 1)[1]
        atomic_write_text(path, head + report.rstrip("\n") + tail)
        return
    atomic_write_text(path, "# Accuracy on held-out simulated insertions\n\n" + report)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m needleshape.accuracy -o docs/accuracy.md [--n N] [--seed S] [--methods ...]``."""
    p = argparse.ArgumentParser(prog="python -m needleshape.accuracy",
                                description="Evaluate shape methods on the issue-10 families and the truth models.")
    p.add_argument("-o", "--output", type=Path, help="markdown file: the table replaces the part between the "
                   f"{_START} markers (a new file gets a heading); without it the table is printed")
    p.add_argument("--n", type=int, default=30, help="cases per family and truth model (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+", help="methods to evaluate (default: every available method)")
    p.add_argument("--default", help="the method whose ratio to the best other is shown "
                   "(default: needleshape.methods.DEFAULT_METHOD if it exists)")
    p.add_argument("--families", nargs="+", choices=list(FAMILIES), default=list(FAMILIES))
    p.add_argument("--truth", nargs="+", choices=list(TRUTH_MODELS), default=list(TRUTH_MODELS))
    p.add_argument("--calibration", choices=CALIBRATIONS, default="jig",
                   help="the estimator's needle file: the simulated jig's calibration (default), the same with an "
                        "aligned holder, or the exact one")
    p.add_argument("--entry-stiffness", type=float, metavar="NMM_PER_RAD",
                   help="tell the methods that take it the guide's rotational stiffness (N mm/rad; default: a rigid hold)")
    p.add_argument("--entry-stiffness-sd", type=float, metavar="NMM_PER_RAD",
                   help="and its standard deviation (default: the stiffness itself)")
    p.add_argument("--entry-from-images", type=int, metavar="N",
                   help="calibrate each truth model's guide from N imaged insertions of its own (calibrated_entry) and "
                        "tell the methods that take it what was found (default: a rigid hold)")
    p.add_argument("--bar-from-images", type=int, metavar="N",
                   help="scale the default's error bar per family and truth model from N imaged insertions of its own "
                        "(calibrated_error_bar, as `calibrate error-bar`; default: the bar as tuned)")
    p.add_argument("--bar-family", choices=list(FAMILIES), metavar="FAMILY",
                   help="with --bar-from-images: image that family only, and scale each truth model's bar in every "
                        "family by what it found (a set-up calibrated once; default: each family its own)")
    p.add_argument("--theta0-error", type=float, metavar="DEG",
                   help="give every method theta0 off by a N(0, DEG) draw per case, as calibration insertions would, "
                        "and tell the methods that take it that sd (default: the true theta0)")
    p.add_argument("--lose-peak", action="store_true",
                   help="lose one peak per case (an AA inside the tissue at random, when two or more are inside), "
                        "as an interrogator does")
    p.add_argument("--cache", type=Path, help=f"cache folder of drawn cases (default ${CACHE_ENV}, else "
                   "~/.cache/needleshape/accuracy)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.n < 1:
            raise NeedleShapeError(f"--n must be >= 1, got {a.n}")
        if a.entry_stiffness is not None and not (math.isfinite(a.entry_stiffness) and a.entry_stiffness > 0):
            raise NeedleShapeError(f"--entry-stiffness must be a finite number > 0 (N mm/rad), got {a.entry_stiffness}")
        if a.entry_stiffness_sd is not None and not (a.entry_stiffness is not None and math.isfinite(a.entry_stiffness_sd)
                                                     and a.entry_stiffness_sd >= 0):
            raise NeedleShapeError("--entry-stiffness-sd must be a finite number >= 0, with --entry-stiffness")
        if a.entry_from_images is not None and (a.entry_from_images < 3 or a.entry_stiffness is not None):
            raise NeedleShapeError("--entry-from-images needs N >= 3 insertions, and no --entry-stiffness")
        if a.bar_from_images is not None and a.bar_from_images < 3:
            raise NeedleShapeError(f"--bar-from-images needs N >= 3 insertions, got {a.bar_from_images}")
        if a.bar_family is not None and a.bar_from_images is None:
            raise NeedleShapeError("--bar-family names the imaged family of --bar-from-images; give both")
        if a.theta0_error is not None:
            check_theta0_error(a.theta0_error)  # before any work
        if a.output is not None:
            _check_doc(a.output)  # refuse a file without the markers before minutes of drawing and evaluating
        options = {} if a.entry_stiffness is None else {"entry_stiffness_nmm_per_rad": a.entry_stiffness}
        if a.entry_stiffness_sd is not None:
            options["entry_stiffness_sd_nmm_per_rad"] = a.entry_stiffness_sd
        if a.theta0_error is not None:
            options["theta0_sd_deg"] = a.theta0_error
        cache = a.cache or Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "needleshape" / "accuracy")
        fits, by_truth = {}, {}
        if a.entry_from_images is not None:
            for t in a.truth:
                fits[t] = calibrated_entry(draw_cases(ENTRY_CALIBRATION_FAMILY, t, a.entry_from_images,
                                                      a.seed + ENTRY_CALIBRATION_SEED_OFFSET, cache_dir=cache,
                                                      calibration_error=a.calibration), seed=a.seed)
                if fits[t].significant:  # as `calibrate entry` advises: within 2 sd of none is a rigid hold
                    by_truth[t] = {"entry_stiffness_nmm_per_rad": fits[t].stiffness_nmm_per_rad,
                                   "entry_stiffness_sd_nmm_per_rad": fits[t].stiffness_sd_nmm_per_rad}
        bar_fits = {}
        if a.bar_from_images is not None:
            bar_seed = a.seed + BAR_CALIBRATION_SEED_OFFSET
            for f in [a.bar_family] if a.bar_family else a.families:
                for t in a.truth:
                    imaged = draw_cases(f, t, a.bar_from_images, bar_seed, cache_dir=cache,
                                        calibration_error=a.calibration)
                    if a.theta0_error is not None:
                        imaged = theta0_guessed(imaged, a.theta0_error, bar_seed)
                    if a.lose_peak:
                        imaged = peak_lost(imaged, bar_seed)
                    told = {**options, **by_truth.get(t, {})}
                    bar_fits[(t, f)] = calibrated_error_bar(imaged, seed=bar_seed, options=told)
                    for g in a.families if a.bar_family else [f]:  # one set-up's scale serves every family
                        by_truth[(t, g)] = {"error_bar_scale": bar_fits[(t, f)].scale}
        methods, default = available_methods(options, by_truth)
        if a.methods:
            unknown = [m for m in a.methods if m not in methods]
            if unknown:
                raise NeedleShapeError(f"unknown method(s) {', '.join(unknown)} (available: {', '.join(methods)})")
            methods = {m: methods[m] for m in a.methods}
        default = a.default or (default if default in methods else None)
        if default is not None and default not in methods:
            raise NeedleShapeError(f"--default {default!r} is not among the methods evaluated")
        log = None if a.quiet else sys.stderr
        t0 = time.perf_counter()
        cases = []
        for f in a.families:
            for t in a.truth:
                cases += draw_cases(f, t, a.n, a.seed, cache_dir=cache, calibration_error=a.calibration)
                if log:
                    log.write(f"drew {f}/{t} ({time.perf_counter() - t0:.0f} s)\n")
        t_draw = time.perf_counter() - t0
        if a.theta0_error is not None:
            cases = theta0_guessed(cases, a.theta0_error, a.seed)
        if a.lose_peak:
            cases = peak_lost(cases, a.seed)
        ev = evaluate(methods, cases, progress=log)
        report = _report(ev, default, a.n, a.seed, time.perf_counter() - t0, t_draw, a.calibration, a.entry_stiffness,
                         a.entry_stiffness_sd, fits, a.entry_from_images, a.theta0_error, a.lose_peak, bar_fits,
                         a.bar_from_images, a.bar_family)
        if a.output is None:
            sys.stdout.write(report)
        else:
            _write_doc(a.output, report)
            if log:
                log.write(f"wrote {a.output}\n")
    except NeedleShapeError as exc:
        sys.stderr.write(f"needleshape.accuracy: error: {exc}\n")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
