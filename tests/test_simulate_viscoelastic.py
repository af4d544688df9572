"""Truth model G (model A's rod in strain-stiffening tissue that relaxes after it is cut): limits that reduce to model
A, the orders of those limits, a converged small-deflection reference and its order in the grid, invariants,
reproducibility, bad input."""

import math
from dataclasses import replace

import numpy as np
import pytest

from needleshape import simulate as sm
from needleshape.errors import NeedleShapeError
from needleshape.needle import example_needle
from needleshape.rod import rot_x
from needleshape.tissue import Rotations

from _rod_checks import assert_rod_invariants

STIFF = example_needle().stiffness
EI = STIFF[0]
LINEAR = sm.ViscoelasticFoundation()  # d0 = inf, r = 1, ell = inf


def _tip_gap(a, b) -> float:
    return float(np.linalg.norm(a.tip_mm - b.tip_mm))


def _orders(gaps, ratio: float = 2.0) -> np.ndarray:
    gaps = np.asarray(gaps)
    return np.log(gaps[:-1] / gaps[1:]) / math.log(ratio)


# ------------------------------------------------------------------------------------------ the law
def test_the_law_doubles_the_force_at_d0_and_relaxes_from_the_tip():
    law = sm.ViscoelasticFoundation(4.0, 0.3, 20.0)
    np.testing.assert_allclose(law.stiffening(np.array([0.0, 4.0, 8.0])), [1.0, 2.0, 5.0], rtol=1e-15)
    # the tissue's age is the arclength behind the tip: fresh at the tip, relaxed to r far behind it
    s = np.array([100.0, 80.0, -1e4])
    np.testing.assert_allclose(law.relaxation(s, 100.0), [1.0, 0.3 + 0.7 / math.e, 0.3], rtol=1e-15)
    np.testing.assert_allclose(law.factor(s, np.full(3, 4.0), 100.0), 2.0 * law.relaxation(s, 100.0), rtol=1e-15)


# ------------------------------------------------------------------------------------------ limits
@pytest.mark.parametrize("channel", [False, True])
def test_a_linear_elastic_foundation_is_model_a(channel):
    # d0 = inf, r = 1: the same equations as model A's rod (with rotations; and A's path-following channel), the same
    # solve, byte for byte
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.1, load_scale=np.array([0.9, 1.2]))
    rot = Rotations.from_degrees([(50.0, 180.0)])
    tissue = sm.TISSUES["soft-hard"]
    if channel:
        w = 0.002 * np.array([math.cos(0.1), -math.sin(0.1), 0.0])
        a = sm.solve_rod(STIFF, 90.0, tissue, ins, rotations=rot, rest_path=sm.RestPath.arc(rot_x(0.02), w, 50.0),
                         tip_moment_body_nmm=EI * w)
        g = sm.solve_viscoelastic_rod(STIFF, 90.0, tissue, ins, foundation=LINEAR, rotations=rot,
                                      channel_curvature_per_mm=0.002, channel_length_mm=50.0)
    else:
        a = sm.solve_rod(STIFF, 90.0, tissue, ins, rotations=rot)
        g = sm.solve_viscoelastic_rod(STIFF, 90.0, tissue, ins, foundation=LINEAR, rotations=rot)
    np.testing.assert_array_equal(g.positions_mm, a.positions_mm)
    np.testing.assert_array_equal(g.curvature, a.curvature)
    np.testing.assert_array_equal(g.modulus_factor, np.ones_like(g.s_mm))


def test_the_stiffening_vanishes_at_second_order_in_one_over_d0():
    # f = -k (1 + |v|^2 / d0^2) v: the tip's gap to model A falls as 1 / d0^2 (doubling d0 quarters it)
    tissue, ins = sm.TISSUES["hard"], sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.05)
    a = sm.solve_rod(STIFF, 90.0, tissue, ins)
    d0 = np.array([40.0, 80.0, 160.0])
    gaps = [_tip_gap(sm.solve_viscoelastic_rod(STIFF, 90.0, tissue, ins, foundation=sm.ViscoelasticFoundation(d)), a)
            for d in d0]
    order = _orders(gaps)
    assert np.all(np.abs(order - 2.0) < 0.03), order
    assert 0.01 < gaps[0] < 0.3  # the shaft is displaced by up to 6 mm, so d0 = 40 mm is felt but small


def test_the_relaxation_vanishes_at_first_order():
    # g = r + (1 - r) exp(-(L - s) / ell): the gap to model A is first order in 1 - r and in 1 / ell
    tissue, ins = sm.TISSUES["soft"], sm.Insertion(theta0_rad=0.01)
    a = sm.solve_rod(STIFF, 100.0, tissue, ins)
    eps = np.array([0.1, 0.05, 0.025])
    by_r = [_tip_gap(sm.solve_viscoelastic_rod(STIFF, 100.0, tissue, ins,
                                               foundation=sm.ViscoelasticFoundation(math.inf, 1.0 - e, 30.0)), a)
            for e in eps]
    ells = np.array([400.0, 800.0, 1600.0])
    by_ell = [_tip_gap(sm.solve_viscoelastic_rod(STIFF, 100.0, tissue, ins,
                                                 foundation=sm.ViscoelasticFoundation(math.inf, 0.5, ell)), a)
              for ell in ells]
    assert np.all(np.abs(_orders(by_r) - 1.0) < 0.03), _orders(by_r)
    assert np.all(np.abs(_orders(by_ell) - 1.0) < 0.05), _orders(by_ell)
    # relaxed tissue holds less: the shaft deflects further than model A's
    relaxed = sm.solve_viscoelastic_rod(STIFF, 100.0, tissue, ins, foundation=sm.ViscoelasticFoundation(math.inf, 0.3, 10.0))
    assert -relaxed.tip_mm[1] > -a.tip_mm[1] + 0.2


def test_instant_relaxation_is_model_a_in_the_relaxed_tissue():
    # ell -> 0: all but a tip layer of length ell has relaxed to r k, so G tends to model A with r k, at first
    # order in ell
    r = 0.4
    tissue, ins = sm.TISSUES["hard"], sm.Insertion()
    relaxed = sm.Tissue("relaxed", tuple(replace(x, foundation_n_per_mm2=r * x.foundation_n_per_mm2)
                                         for x in tissue.layers))
    a_r = sm.solve_rod(STIFF, 90.0, relaxed, ins)
    ells = np.array([1.0, 0.5, 0.25])
    gaps = [_tip_gap(sm.solve_viscoelastic_rod(STIFF, 90.0, tissue, ins,
                                               foundation=sm.ViscoelasticFoundation(math.inf, r, ell)), a_r)
            for ell in ells]
    assert np.all(np.abs(_orders(gaps) - 1.0) < 0.05), _orders(gaps)
    assert gaps[-1] < 0.03 and _tip_gap(sm.solve_rod(STIFF, 90.0, tissue, ins), a_r) > 1.0  # A with k: 1.5 mm away


# ------------------------------------------------------------------------------------------ converged reference
def _nonlinear_beam(length: float, h: float, k: float, force: float, foundation: sm.ViscoelasticFoundation):
    """The small-deflection beam EI w'''' + k g(L - s) (1 + w^2 / d0^2) w = 0 under a tip force, by model C's finite
    differences (:func:`simulate.spring_beam`, second order in h) and a fixed point on the secant modulus."""
    s = np.arange(0.0, length + h / 2, h)
    w = np.zeros((s.size, 2))
    for _ in range(500):
        kk = k * foundation.factor(s, np.abs(w[:, 0]), length)
        new, _, _ = sm.spring_beam(EI, h, kk, np.zeros((s.size, 2)), (force, 0.0))
        if np.abs(new - w).max() < 1e-8 * np.abs(new).max():  # the banded solve's rounding at h = 0.25: ~2e-9
            return s, new[:, 0]
        w = new
    raise AssertionError("the fixed point did not converge")


def test_small_deflections_match_the_nonlinear_beam_at_second_order_in_the_grid():
    # at slopes of ~1e-3 the exact rod is the small-deflection beam to ~1e-6, so with d0 of the deflection's size
    # (the foundation twice as stiff at the tip) the rod must match the nonlinear beam, whose gap falls as h^2;
    # the linear beam is far from it
    length, k, force = 60.0, 0.01, 0.01
    foundation = sm.ViscoelasticFoundation(0.05, 0.5, 20.0)
    tissue = sm.Tissue("tip-force", (sm.TissueLayer("tip-force", math.inf, 0.0, k, force, 0.0, 0.0),),
                       load_variability=0.0, bevel_angle_std_deg=0.0)
    g = sm.solve_viscoelastic_rod(STIFF, length, tissue, None, foundation=foundation, tol=1e-8)
    rod_w = -g.tip_mm[1]  # the bevel side is -y
    assert 0.03 < rod_w < 0.1 and g.modulus_factor[-1] > 1.5
    gaps = []
    for h in (1.0, 0.5, 0.25):
        s, w = _nonlinear_beam(length, h, k, force, foundation)
        gaps.append(abs(w[-1] - rod_w))
    assert np.all(np.abs(_orders(gaps) - 2.0) < 0.1), (gaps, _orders(gaps))
    assert gaps[-1] < 2e-4 * rod_w
    np.testing.assert_allclose(-g.positions_mm[:, 1], w, rtol=0, atol=2e-4 * rod_w)  # the whole shaft (both 0.25 mm)
    linear, _, _ = sm.spring_beam(EI, 0.25, k * np.ones(s.size), np.zeros((s.size, 2)), (force, 0.0))
    assert abs(linear[-1, 0] - rod_w) > 100 * gaps[-1]


# ------------------------------------------------------------------------------------------ invariants
def test_the_foundation_balances_the_base_force():
    # statics: n(0) = F_tip + integral of the loads; with no distributed load the loads are the foundation's,
    # computed here from the shaft's displacement with the law itself (trapezoid on the 0.05 mm grid)
    k, force = 6e-4, 0.3
    tissue = sm.Tissue("t", (sm.TissueLayer("t", math.inf, 0.0, k, force, 0.0, 0.0),), load_variability=0.0,
                       bevel_angle_std_deg=0.0)
    foundation = sm.ViscoelasticFoundation(4.0, 0.4, 25.0)
    g = sm.solve_viscoelastic_rod(STIFF, 100.0, tissue, None, foundation=foundation, ds_mm=0.05)
    v = g.positions_mm.copy()
    v[:, 2] = 0.0  # the guide's axis is z (theta0 = 0)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), g.displacement_mm, rtol=0, atol=1e-12)
    load = -k * foundation.factor(g.s_mm, g.displacement_mm, 100.0)[:, None] * v
    tip = force * g.frames[-1] @ np.array([0.0, -1.0, 0.0])
    base = tip + np.trapezoid(load, g.s_mm, axis=0)
    np.testing.assert_allclose(g.force_n[0], base, rtol=0, atol=2e-5 * force)
    assert g.modulus_factor[-1] > 2.0 and g.modulus_factor[0] < 0.5  # stiff at the tip, relaxed at the base


@pytest.mark.parametrize("rotations", [None, Rotations.from_degrees([(45.0, 180.0)])])
def test_frames_chords_and_the_clamp(rotations):
    tissue = sm.TISSUES["soft-hard"]
    ins = sm.Insertion(theta0_rad=0.025, bevel_angle_rad=-0.06, load_scale=np.array([1.1, 0.9]))
    g = sm.solve_viscoelastic_rod(STIFF, 110.0, tissue, ins, foundation=sm.ViscoelasticFoundation(6.0, 0.5, 30.0),
                                  rotations=rotations, channel_curvature_per_mm=0.002 if rotations is not None else None,
                                  channel_length_mm=45.0 if rotations is not None else None)
    assert_rod_invariants(g)  # frames in SO(3), chords = arclength steps, tangents the frames' third axis
    r = g.frames
    alpha = 0.0 if rotations is None else math.pi
    np.testing.assert_allclose(r[0], rot_x(0.025) @ sm._rot_z(alpha), rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.positions_mm[0], 0.0, atol=1e-12)
    assert np.abs(g.curvature[-1]).max() < 1e-6 if rotations is None else True  # the free tip
    if rotations is not None:  # the S: the half turn flips the bevel's load
        assert g.curvature[:, 0].min() < 0 < g.curvature[:, 0].max()


def test_a_channel_arc_stays_an_exact_equilibrium():
    # on the bevel's arc under its moment alone the shaft is displaced nowhere, so no foundation law loads it
    phi, kappa = 0.08, 0.002
    held = sm.Tissue("channel", (sm.TissueLayer("channel", math.inf, 0.0, 0.02, 0.0),))
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=phi)
    g = sm.solve_viscoelastic_rod(STIFF, 100.0, held, ins, foundation=sm.ViscoelasticFoundation(0.5, 0.3, 10.0),
                                  channel_curvature_per_mm=kappa)
    w = kappa * np.array([math.cos(phi), -math.sin(phi), 0.0])
    pts, _ = sm._arc(rot_x(0.02), w, g.s_mm)
    np.testing.assert_allclose(g.positions_mm, pts, rtol=0, atol=1e-6)
    np.testing.assert_allclose(g.curvature, np.tile(w, (g.s_mm.size, 1)), rtol=0, atol=1e-9)
    assert g.displacement_mm.max() < 3e-6  # the channel's chords (0.1 mm) sag by kappa 0.1^2 / 8 = 2.5e-6 mm


def test_stiffening_straightens_the_shaft_more_the_more_it_is_loaded_and_solves_are_reproducible():
    # the profile's shape changes with the load: model A's tip deflection is linear in the load at small loads,
    # G's grows less than linearly once the shaft's displacement reaches d0
    tissue, foundation = sm.TISSUES["hard"], sm.ViscoelasticFoundation(5.0, 0.6, 40.0)

    def tips(model, scale):
        return -model(STIFF, 100.0, tissue, sm.Insertion(load_scale=np.array([scale])))[1]

    def run_g(*a):
        return sm.solve_viscoelastic_rod(*a, foundation=foundation).tip_mm

    def run_a(*a):
        return sm.solve_rod(*a).tip_mm

    assert tips(run_g, 2.0) / tips(run_g, 1.0) < 0.9 * tips(run_a, 2.0) / tips(run_a, 1.0)
    g1 = sm.solve_viscoelastic_rod(STIFF, 90.0, tissue, None, foundation=foundation)
    g2 = sm.solve_viscoelastic_rod(STIFF, 90.0, tissue, None, foundation=foundation)
    for name in ("positions_mm", "frames", "curvature", "modulus_factor"):
        np.testing.assert_array_equal(getattr(g1, name), getattr(g2, name))


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("make", [
    lambda: sm.ViscoelasticFoundation(0.0), lambda: sm.ViscoelasticFoundation(-1.0),
    lambda: sm.ViscoelasticFoundation(math.nan), lambda: sm.ViscoelasticFoundation("soft"),
    lambda: sm.ViscoelasticFoundation(5.0, 0.0), lambda: sm.ViscoelasticFoundation(5.0, 1.5),
    lambda: sm.ViscoelasticFoundation(5.0, math.nan), lambda: sm.ViscoelasticFoundation(5.0, 0.5, 0.0),
    lambda: sm.ViscoelasticFoundation(5.0, 0.5, -3.0),
    lambda: sm.solve_viscoelastic_rod(STIFF, 90.0, foundation=None),
    lambda: sm.solve_viscoelastic_rod(STIFF, 90.0, foundation=(5.0, 0.5, 20.0)),
    lambda: sm.solve_viscoelastic_rod([EI, EI, -1.0], 90.0, foundation=LINEAR),
    lambda: sm.solve_viscoelastic_rod(STIFF, -5.0, foundation=LINEAR),
    lambda: sm.solve_viscoelastic_rod(STIFF, 90.0, foundation=LINEAR, channel_curvature_per_mm=math.nan),
    lambda: sm.solve_viscoelastic_rod(STIFF, 90.0, foundation=LINEAR, channel_curvature_per_mm=0.002,
                                      channel_length_mm=0.0),
    lambda: sm.solve_rod(STIFF, 90.0, foundation="nonlinear"),
])
def test_bad_input_raises_a_clear_error(make):
    with pytest.raises(NeedleShapeError):
        make()
