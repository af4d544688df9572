"""Truth model F (model A's rod held by a compliant entry and compressed by the insertion's axial forces): limits
that reduce to model A, closed forms, the order of those limits, invariants, reproducibility, bad input."""

import math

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
CLAMPED = sm.CompliantEntry()  # inf, inf
NO_PUSH = sm.AxialLoad()  # 0, 0


def _tip_force_only(force_n: float) -> sm.Tissue:
    """A tissue whose only load is the bevel's force at the tip (normal to the needle, towards -y)."""
    return sm.Tissue("tip-force", (sm.TissueLayer("tip-force", math.inf, 0.0, 0.0, force_n, 0.0, 0.0),),
                     load_variability=0.0, bevel_angle_std_deg=0.0)


def _deflection(sim) -> float:
    return float(-sim.tip_mm[1])


# ------------------------------------------------------------------------------------------ limits
def test_a_clamped_entry_without_axial_load_is_model_a():
    tissue = sm.TISSUES["soft-hard"]
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.1, load_scale=np.array([0.9, 1.2]))
    rot = Rotations.from_degrees([(50.0, 180.0)])
    a = sm.solve_rod(STIFF, 90.0, tissue, ins, rotations=rot)
    f = sm.solve_pushed_rod(STIFF, 90.0, tissue, ins, entry=CLAMPED, axial=NO_PUSH, rotations=rot)
    np.testing.assert_array_equal(f.positions_mm, a.positions_mm)  # the same equations, the same solve
    np.testing.assert_array_equal(f.curvature, a.curvature)
    assert np.abs(f.base_tilt_rad).max() < 1e-15 and np.abs(f.base_shift_mm).max() < 1e-15


def test_a_stiffening_entry_converges_to_the_clamp_at_first_order():
    # the tip's distance from the clamped rod's falls as 1 / k (the base's tilt and shift are linear in 1 / k)
    tissue, ins = sm.TISSUES["hard"], sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.05)
    axial = sm.AxialLoad(2e-3, 0.2)
    clamped = sm.solve_pushed_rod(STIFF, 90.0, tissue, ins, entry=CLAMPED, axial=axial)
    ks = np.array([1e4, 1e5, 1e6])
    err = [np.linalg.norm(sm.solve_pushed_rod(STIFF, 90.0, tissue, ins, entry=sm.CompliantEntry(k, k / 100.0),
                                              axial=axial).tip_mm - clamped.tip_mm) for k in ks]
    order = np.log10(np.array(err[:-1]) / np.array(err[1:]))
    assert np.all(np.abs(order - 1.0) < 0.02), order
    assert 0.05 < err[0] < 0.5  # k_theta = 1e4 N mm/rad moves the tip by a tenth of a mm


def test_without_lateral_load_the_push_only_compresses_a_straight_needle():
    # friction and cutting along a straight needle: it stays on the guide's axis (a compliant entry neither tilts
    # nor shifts: no moment, no lateral force) and its compression is F_c + mu (L - s) exactly; no push, none
    ins = sm.Insertion(theta0_rad=0.03)
    entry = sm.CompliantEntry(800.0, 4.0)
    f = sm.solve_pushed_rod(STIFF, 120.0, None, ins, entry=entry, axial=sm.AxialLoad(4e-3, 0.3))
    np.testing.assert_allclose(f.positions_mm, np.outer(f.s_mm, rot_x(0.03)[:, 2]), rtol=0, atol=1e-10)
    np.testing.assert_allclose(f.compression_n, 0.3 + 4e-3 * (120.0 - f.s_mm), rtol=0, atol=1e-9)
    assert np.abs(f.curvature).max() < 1e-12
    none = sm.solve_pushed_rod(STIFF, 120.0, None, ins, entry=entry, axial=NO_PUSH)
    assert np.abs(none.compression_n).max() < 1e-12


# ------------------------------------------------------------------------------------------ closed forms
def test_an_end_moment_bends_the_rod_into_an_arc_from_the_tilted_entry():
    # a pure end moment M: the moment is M everywhere, so the entry tilts by M / k_theta and the rod is the arc of
    # curvature M / EI leaving the insertion point at Rot_x(theta0) exp([M / k_theta]x) (any deflection)
    theta0, k_theta = 0.02, 700.0
    m_body = np.array([30.0, -12.0, 0.0])  # N mm: about 0.3 rad of tilt, a 0.005 1/mm arc
    sim = sm.solve_rod(STIFF, 100.0, None, sm.Insertion(theta0_rad=theta0), tip_moment_body_nmm=m_body,
                       entry=sm.CompliantEntry(k_theta, 2.0))
    tilt = m_body / k_theta
    start = rot_x(theta0) @ sm._arc(np.eye(3), tilt, np.array([1.0]))[1][0]  # exp([tilt]x)
    pos, frames = sm._arc(start, m_body / STIFF, sim.s_mm)
    np.testing.assert_allclose(sim.positions_mm, pos, rtol=0, atol=5e-6)  # collocation to 1e-6 over 100 mm
    np.testing.assert_allclose(sim.frames, frames, rtol=0, atol=2e-7)
    np.testing.assert_allclose(sim.curvature, np.tile(m_body / STIFF, (sim.s_mm.size, 1)), rtol=0, atol=1e-9)


def test_small_deflection_of_a_cantilever_on_a_compliant_entry():
    # a tip force F on a beam whose base is held by springs: w(L) = F L^3 / (3 EI) + F L^2 / k_theta + F / k_delta,
    # the base tilted by F L / k_theta; the exact rod's deflection is odd in F, so the relative gap is second order
    length, k_theta, k_delta = 90.0, 1500.0, 8.0

    def solve(force):
        return sm.solve_pushed_rod(STIFF, length, _tip_force_only(force), None,
                                   entry=sm.CompliantEntry(k_theta, k_delta), axial=NO_PUSH)

    def linear(force):
        return force * (length**3 / (3 * EI) + length**2 / k_theta + 1.0 / k_delta)

    forces = np.array([0.08, 0.04, 0.02])
    sims = [solve(x) for x in forces]
    gaps = np.array([abs(_deflection(s) - linear(x)) / linear(x) for s, x in zip(sims, forces)])
    order = np.log2(gaps[:-1] / gaps[1:])
    assert np.all(np.abs(order - 2.0) < 0.05), order
    assert gaps[-1] < 2e-3
    assert sims[-1].base_tilt_rad[0] == pytest.approx(0.02 * length / k_theta, rel=3e-3)
    assert -sims[-1].base_shift_mm[1] == pytest.approx(0.02 / k_delta, rel=3e-3)


def test_the_cutting_force_is_a_follower_load():
    # clamped beam-column: a small lateral tip force V and a compressive force P along the tip's axis (a follower):
    # w(L) = V (sin kL - kL cos kL) / (P k), k = sqrt(P / EI), 12 % below the beam's V L^3 / (3 EI); a dead load
    # along -z would give V (tan kL - kL) / (P k), twice the beam's
    length, v, p = 90.0, 1e-3, 1.0
    sim = sm.solve_pushed_rod(STIFF, length, _tip_force_only(v), None, entry=CLAMPED, axial=sm.AxialLoad(0.0, p))
    k = math.sqrt(p / EI)
    x = k * length
    follower = v * (math.sin(x) - x * math.cos(x)) / (p * k)
    assert _deflection(sim) == pytest.approx(follower, rel=2e-4)
    assert follower < 0.9 * v * length**3 / (3 * EI) and v * (math.tan(x) - x) / (p * k) > 2 * follower


def test_friction_compresses_a_bent_shaft_as_its_integral():
    # the compression at the base is the tip's cutting force plus the friction integrated along the shaft, and the
    # internal force balances every load (n' = -f): on the bent shaft of model A's soft tissue
    ins = sm.Insertion(theta0_rad=0.02)
    f = sm.solve_pushed_rod(STIFF, 90.0, sm.TISSUES["soft"], ins, entry=sm.CompliantEntry(1200.0, 10.0),
                            axial=sm.AxialLoad(3e-3, 0.2))
    a = sm.solve_pushed_rod(STIFF, 90.0, sm.TISSUES["soft"], ins, entry=sm.CompliantEntry(1200.0, 10.0),
                            axial=NO_PUSH)
    # the lateral loads' own axial part is small (~0.01 N); the push adds mu L + F_c to within the bend's cosines
    assert f.compression_n[0] - a.compression_n[0] == pytest.approx(3e-3 * 90.0 + 0.2, rel=2e-3)
    assert f.compression_n[-1] == pytest.approx(0.2, rel=1e-6)


# ------------------------------------------------------------------------------------------ the channel
def test_without_a_push_the_path_following_shaft_lies_on_the_arc_cut_from_the_tilted_entry():
    theta0, phi, kappa, k_theta = 0.02, 0.08, 0.002, 900.0
    entry = sm.CompliantEntry(k_theta, 5.0)
    tissue = sm.Tissue("channel", (sm.TissueLayer("channel", math.inf, 2.3e-3, 0.02, 0.0),))
    ins = sm.Insertion(theta0_rad=theta0, bevel_angle_rad=phi)
    # the channel holds the shaft: its distributed load is model A's, so take it out to see the arc alone
    held = sm.Tissue("channel", (sm.TissueLayer("channel", math.inf, 0.0, 0.02, 0.0),))
    f = sm.solve_pushed_rod(STIFF, 100.0, held, ins, entry=entry, axial=NO_PUSH, channel_curvature_per_mm=kappa)
    w = kappa * np.array([math.cos(phi), -math.sin(phi), 0.0])
    tilt = STIFF * w / k_theta
    start = rot_x(theta0) @ sm._arc(np.eye(3), tilt, np.array([1.0]))[1][0]  # exp([tilt]x)
    pts, _ = sm._arc(start, w, f.s_mm)
    np.testing.assert_allclose(f.positions_mm, pts, rtol=0, atol=2e-7)
    path, _ = sm.entry_arc(STIFF, w, 100.0, entry, theta0).at(f.s_mm)
    np.testing.assert_allclose(path.T, pts, rtol=0, atol=3e-6)  # entry_arc: that arc (points 0.1 mm apart, chords between)
    np.testing.assert_allclose(f.curvature, np.tile(w, (f.s_mm.size, 1)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(f.base_tilt_rad, tilt, rtol=1e-6, atol=1e-12)
    # the arc from the nominal guide is not it: the entry's tilt moves the tip by about tilt x L
    nominal = sm.RestPath.arc(rot_x(theta0), w, 100.0).at(np.array([100.0]))[0][:, 0]
    assert np.linalg.norm(f.tip_mm - nominal) == pytest.approx(np.linalg.norm(f.base_tilt_rad) * 100.0, rel=0.02)
    # pushed, it leaves the channel a little (the push's moment about the bent shaft), held by the foundation
    pushed = sm.solve_pushed_rod(STIFF, 100.0, tissue, ins, entry=entry, axial=sm.AxialLoad(3e-3, 0.25),
                                 channel_curvature_per_mm=kappa)
    off = np.linalg.norm(pushed.positions_mm - pts, axis=1)
    assert 1e-3 < off.max() < 0.5


# ------------------------------------------------------------------------------------------ invariants
@pytest.mark.parametrize("rotations", [None, Rotations.from_degrees([(45.0, 180.0)])])
def test_frames_chords_and_the_entry_conditions(rotations):
    tissue = sm.TISSUES["soft-hard"]
    ins = sm.Insertion(theta0_rad=0.025, bevel_angle_rad=-0.06, load_scale=np.array([1.1, 0.9]))
    entry, axial = sm.CompliantEntry(1100.0, 6.0), sm.AxialLoad(2.5e-3, 0.15)
    f = sm.solve_pushed_rod(STIFF, 110.0, tissue, ins, entry=entry, axial=axial, rotations=rotations,
                            channel_curvature_per_mm=0.002 if rotations is not None else None,
                            channel_length_mm=45.0 if rotations is not None else None)
    assert_rod_invariants(f)  # frames in SO(3), chords = arclength steps, tangents the frames' third axis
    # the entry: r(0) = G (n_x, n_y, 0) / k_delta and G^T R(0) = exp([(m_x, m_y, 0) / k_theta]x), no roll
    alpha = 0.0 if rotations is None else math.pi
    g = rot_x(0.025) @ sm._rot_z(alpha)
    nb, mb = g.T @ f.force_n[0], g.T @ f.moment_nmm[0]
    np.testing.assert_allclose(f.base_shift_mm, g @ np.array([nb[0], nb[1], 0.0]) / 6.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(f.base_tilt_rad, np.array([mb[0], mb[1], 0.0]) / 1100.0, rtol=0, atol=1e-9)
    assert abs(f.base_tilt_rad[2]) < 1e-12
    if rotations is None:  # the entry gives the way the shaft bends: towards the bevel side (-y of the base frame)
        assert f.base_tilt_rad[0] > 0 and (g.T @ f.base_shift_mm)[1] < 0


def test_the_entry_adds_to_the_deflection_and_solves_are_reproducible():
    tissue, ins = sm.TISSUES["soft"], sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.03)
    axial = sm.AxialLoad(2e-3, 0.15)
    stiff = sm.solve_pushed_rod(STIFF, 90.0, tissue, ins, entry=CLAMPED, axial=axial)
    soft1 = sm.solve_pushed_rod(STIFF, 90.0, tissue, ins, entry=sm.CompliantEntry(1000.0, 5.0), axial=axial)
    soft2 = sm.solve_pushed_rod(STIFF, 90.0, tissue, ins, entry=sm.CompliantEntry(1000.0, 5.0), axial=axial)
    assert _deflection(soft1) > _deflection(stiff) + 0.3
    for name in ("positions_mm", "frames", "curvature", "compression_n", "base_tilt_rad"):
        np.testing.assert_array_equal(getattr(soft1, name), getattr(soft2, name))


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("make", [
    lambda: sm.CompliantEntry(0.0, 1.0), lambda: sm.CompliantEntry(-5.0, 1.0), lambda: sm.CompliantEntry(math.nan, 1.0),
    lambda: sm.CompliantEntry(1.0, "stiff"), lambda: sm.AxialLoad(-1e-3, 0.0), lambda: sm.AxialLoad(0.0, math.inf),
    lambda: sm.AxialLoad(math.nan, 0.0),
    lambda: sm.solve_pushed_rod(STIFF, 90.0, entry=None, axial=NO_PUSH),
    lambda: sm.solve_pushed_rod(STIFF, 90.0, entry=CLAMPED, axial=(0.0, 0.1)),
    lambda: sm.solve_pushed_rod([EI, EI, -1.0], 90.0, entry=CLAMPED, axial=NO_PUSH),
    lambda: sm.solve_pushed_rod(STIFF, -5.0, entry=CLAMPED, axial=NO_PUSH),
    lambda: sm.solve_pushed_rod(STIFF, 90.0, entry=CLAMPED, axial=NO_PUSH, channel_curvature_per_mm=math.nan),
    lambda: sm.solve_pushed_rod(STIFF, 90.0, entry=CLAMPED, axial=NO_PUSH, channel_curvature_per_mm=0.002,
                                channel_length_mm=0.0),
    lambda: sm.solve_rod(STIFF, 90.0, entry="clamped"),
    lambda: sm.solve_rod(STIFF, 90.0, axial=0.1),
])
def test_bad_input_raises_a_clear_error(make):
    with pytest.raises(NeedleShapeError):
        make()
