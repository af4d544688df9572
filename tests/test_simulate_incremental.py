"""Truth model D (a Kirchhoff rod inserted step by step into heterogeneous tissue that holds its cut path):
limits and closed forms, convergence in the step, invariants, history, the tissue field, bad input."""

import math

import numpy as np
import pytest

from needleshape import simulate as sm
from needleshape.errors import NeedleShapeError
from needleshape.needle import example_needle
from needleshape.rod import rot_x
from needleshape.tissue import Rotations

STIFF = example_needle().stiffness
EI = STIFF[0]
K_SOFT = sm.winkler_modulus(0.01, 0.9, EI)  # model D's springs in the harness's soft tissue


# ------------------------------------------------------------------------------------------ the tissue
def test_winkler_modulus_is_vesics_formula():
    e, d, nu = 0.01, 0.9, 0.49
    by_hand = 0.65 * (e * d**4 / EI) ** (1 / 12) * e / (1 - nu**2)
    assert sm.winkler_modulus(e, d, EI, poisson_ratio=nu) == pytest.approx(by_hand, rel=1e-14)
    assert 0.0026 < by_hand < 0.0028  # about a third of E for the paper's needle
    # k grows as E^(13/12) and falls as EI^(-1/12)
    assert sm.winkler_modulus(2 * e, d, EI) / sm.winkler_modulus(e, d, EI) == pytest.approx(2 ** (13 / 12))
    assert sm.winkler_modulus(e, d, 2 * EI) / sm.winkler_modulus(e, d, EI) == pytest.approx(2 ** (-1 / 12))
    assert sm.winkler_modulus(0.0, d, EI) == 0.0


def test_random_field_has_the_stated_statistics_and_is_reproducible():
    rng = np.random.default_rng(0)
    ell, cv = 15.0, 0.3
    fields = [sm.TissueField.random(rng, relative_std=cv, correlation_mm=ell) for _ in range(300)]
    f = np.array([x.factor for x in fields])
    z = fields[0].z_mm
    assert np.all(f > 0)
    assert f.mean() == pytest.approx(1.0, abs=0.03)
    assert f.std() == pytest.approx(cv, rel=0.08)
    g = np.log(f)
    i = np.searchsorted(z, 50.0)
    j = np.searchsorted(z, 50.0 + ell)
    # the log-field's correlation at one correlation length is exp(-1/2)
    assert np.corrcoef(g[:, i], g[:, j])[0, 1] == pytest.approx(math.exp(-0.5), abs=0.1)
    assert abs(np.corrcoef(g[:, i], g[:, np.searchsorted(z, 50.0 + 4 * ell)])[0, 1]) < 0.15
    # smooth: no jumps between grid points
    assert np.abs(np.diff(g, axis=1)).max() < 0.1
    # one seed, one field; another seed, another
    a, b = (sm.TissueField.random(np.random.default_rng(s)) for s in (7, 7))
    assert np.array_equal(a.factor, b.factor)
    assert not np.allclose(a.factor, sm.TissueField.random(np.random.default_rng(8)).factor)
    assert np.all(sm.TissueField.random(np.random.default_rng(1), relative_std=0.0).factor == 1.0)


def test_a_constant_field_is_the_same_as_scaled_tissue():
    # the field multiplies the springs and the bevel force: a field of 1.7 everywhere is the tissue 1.7x
    const = sm.TissueField(np.array([-10.0, 200.0]), np.full(2, 1.7))
    a = sm.solve_incremental_rod(STIFF, 40.0, [K_SOFT], [0.3], field=const, step_mm=5.0)
    b = sm.solve_incremental_rod(STIFF, 40.0, [1.7 * K_SOFT], [1.7 * 0.3], step_mm=5.0)
    assert np.allclose(a.positions_mm, b.positions_mm, atol=1e-9)
    # a non-uniform field changes the shape (stiffer tissue near the tip's path: less deflection)
    rng = np.random.default_rng(3)
    c = sm.solve_incremental_rod(STIFF, 40.0, [K_SOFT], [0.3], field=sm.TissueField.random(rng, relative_std=0.4),
                                 step_mm=5.0)
    assert np.abs(c.positions_mm - sm.solve_incremental_rod(STIFF, 40.0, [K_SOFT], [0.3], step_mm=5.0).positions_mm).max() > 1e-3


# ------------------------------------------------------------------------------------------ limits and closed forms
def test_no_bevel_load_is_straight_whatever_the_tissue():
    th = math.radians(2.0)
    field = sm.TissueField.random(np.random.default_rng(4), relative_std=0.4)
    sim = sm.solve_incremental_rod(STIFF, 50.0, [K_SOFT], [0.0], insertion=sm.Insertion(theta0_rad=th), field=field,
                                   step_mm=5.0)
    axis = rot_x(th)[:, 2]
    assert np.allclose(sim.positions_mm, np.outer(sim.s_mm, axis), atol=1e-9)
    assert np.allclose(sim.curvature, 0.0, atol=1e-12)
    assert np.allclose(sim.cut_path_mm, np.outer(sim.cut_depth_mm, axis), atol=1e-9)


def test_the_small_deflection_limit_is_model_c():
    # homogeneous tissue: D's exact rod on its cut path is C's beam on springs anchored on the tip's path
    # but for geometry, a difference cubic in the force (C extrapolated to a zero step: it is second order)
    length = 60.0
    gaps = []
    for force in (0.2, 0.4):  # tip deflections 2 and 4 mm
        d = sm.solve_incremental_rod(STIFF, length, [K_SOFT], [force], step_mm=4.0, tol=1e-9)
        c1, c2 = (sm.solve_springs(STIFF, length, [K_SOFT], [force], step_mm=st) for st in (0.5, 0.25))
        c_tip = c2.tip_mm + (c2.tip_mm - c1.tip_mm) / 3.0
        gaps.append(np.linalg.norm(d.tip_mm - c_tip))
        assert gaps[-1] < 5e-4 * abs(c_tip[1])
        s = np.linspace(0.0, length, 61)
        assert np.abs(d.curvature_at(s) - c2.curvature_at(s)).max() < 2e-3 * np.abs(c2.curvature).max()
    assert gaps[1] / gaps[0] == pytest.approx(8.0, rel=0.25)  # measured 9.0


def test_the_bevel_moment_alone_cuts_and_holds_the_arc():
    # a moment M at the tip of a rod held on the path it cut: the path is the arc of curvature M / EI
    # and the shaft lies on it (the rest of the tissue is unloaded), whatever the springs
    kappa, length = 0.003, 80.0
    for k in (K_SOFT, 0.05):
        sim = sm.solve_incremental_rod(STIFF, length, [k], [0.0], bevel_moment_nmm=[EI * kappa], step_mm=5.0)
        assert np.allclose(sim.curvature[:, 0], kappa, rtol=2e-5)
        assert np.allclose(sim.curvature[:, 1:], 0.0, atol=1e-9)
        exact = np.array([0.0, -(1 - math.cos(kappa * length)) / kappa, math.sin(kappa * length) / kappa])
        assert np.allclose(sim.tip_mm, exact, atol=1e-4)
        d = sim.cut_depth_mm
        on_arc = np.column_stack([np.zeros_like(d), -(1 - np.cos(kappa * d)) / kappa, np.sin(kappa * d) / kappa])
        assert np.allclose(sim.cut_path_mm, on_arc, atol=1e-4)


def test_the_insertion_converges_in_the_step_at_high_order():
    tips = [sm.solve_incremental_rod(STIFF, 40.0, [K_SOFT], [0.4], step_mm=st, tol=1e-8).tip_mm for st in (10.0, 5.0, 2.5)]
    d1, d2 = np.linalg.norm(tips[0] - tips[1]), np.linalg.norm(tips[1] - tips[2])
    order = math.log2(d1 / d2)
    assert d2 > 0 and order > 3.0  # observed 4.2: the cut path's predictor is a parabola (third order)
    assert d2 < 1e-3


# ------------------------------------------------------------------------------------------ invariants and history
@pytest.fixture(scope="module")
def layered():
    tissue = sm.Tissue("t", (sm.TissueLayer("a", 35.0, 0, 0, 0), sm.TissueLayer("b", math.inf, 0, 0, 0)))
    ins = sm.Insertion(theta0_rad=math.radians(1.5), bevel_angle_rad=math.radians(10.0), load_scale=np.array([1.2, 0.8]))
    field = sm.TissueField.random(np.random.default_rng(5), relative_std=0.3, correlation_mm=15.0)
    sim = sm.solve_incremental_rod(STIFF, 70.0, [0.005, 0.01], [0.3, 0.5], tissue, ins, field=field, step_mm=5.0)
    return sim, tissue, ins, field


def test_frames_stay_in_so3_and_the_rod_is_inextensible(layered):
    sim, _, ins, _ = layered
    f = sim.frames
    assert np.allclose(np.einsum("kji,kjl->kil", f, f), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(f), 1.0)
    assert np.allclose(f[0], rot_x(ins.theta0_rad), atol=1e-9)
    # arclength: the centreline's length is the depth, and its tangent is the frame's third column
    seg = np.linalg.norm(np.diff(sim.positions_mm, axis=0), axis=1)
    assert seg.sum() == pytest.approx(sim.depth_mm, rel=1e-6)
    tangent = np.gradient(sim.positions_mm, sim.s_mm, axis=0)[1:-1]  # central differences: O(h^2 kappa)
    assert np.abs(tangent - f[1:-1, :, 2]).max() < 1e-5
    assert sim.curvature[-1] == pytest.approx(np.zeros(3), abs=1e-6)  # free tip without a bevel moment
    assert np.allclose(sim.cut_path_mm[-1], sim.tip_mm) and np.allclose(sim.cut_path_mm[0], 0.0)
    assert sim.steps == 14 and sim.cut_depth_mm[-1] == sim.depth_mm


def test_equal_layers_are_one_layer_and_the_load_scale_scales_the_bevel(layered):
    _, tissue, ins, field = layered
    one = sm.Insertion(ins.theta0_rad, ins.bevel_angle_rad, np.array([1.2]))
    a = sm.solve_incremental_rod(STIFF, 50.0, [0.005, 0.005], [0.3, 0.3 * 1.2 / 0.8], tissue, ins, field=field, step_mm=5.0)
    b = sm.solve_incremental_rod(STIFF, 50.0, [0.005], [0.3], None, one, field=field, step_mm=5.0)
    assert np.allclose(a.positions_mm, b.positions_mm, atol=1e-8)


def test_the_tissue_remembers_the_cut_path():
    # deeper insertion does not move the part of the shaft cut long ago, in stiff tissue; the springs
    # are anchored on the cut path, not on the guide's axis (model A) and the shaft is not the path (model B)
    k, force = 0.05, 0.6
    shallow = sm.solve_incremental_rod(STIFF, 50.0, [k], [force], step_mm=5.0)
    deep = sm.solve_incremental_rod(STIFF, 80.0, [k], [force], step_mm=5.0)
    behind = shallow.s_mm < 20.0
    scale = np.abs(deep.positions_mm[:, 1]).max()
    assert np.abs(deep.positions_mm[: behind.sum()] - shallow.positions_mm[behind]).max() < 0.01 * scale
    # the first 50 mm of the cut path are the same (history), the shaft near the tip is off its path
    assert np.allclose(deep.cut_path_mm[: shallow.cut_path_mm.shape[0]], shallow.cut_path_mm, atol=1e-6)
    i = np.searchsorted(deep.cut_depth_mm, 70.0)
    near_tip = np.interp(deep.cut_depth_mm[i], deep.s_mm, deep.positions_mm[:, 1])
    assert abs(near_tip - deep.cut_path_mm[i, 1]) > 1e-3


def test_rotations_turn_the_bevel_and_a_half_turn_makes_an_s():
    length, k, force = 60.0, 0.02, 0.4
    plain = sm.solve_incremental_rod(STIFF, length, [k], [force], step_mm=5.0)
    # a half turn before the insertion: the bevel and the FBGs turn together, the shape mirrors in y
    turned = sm.solve_incremental_rod(STIFF, length, [k], [force], step_mm=5.0,
                                      rotations=Rotations.from_degrees([(0.0, 180.0)]))
    assert np.allclose(turned.positions_mm * [1, -1, 1], plain.positions_mm, atol=1e-8)
    assert np.allclose(turned.curvature, plain.curvature, atol=1e-10)
    # a half turn at 45 mm in stiffer tissue: the tip swings, the tissue cut before keeps its anchors; an S
    k, length, at_mm = 0.05, 80.0, 45.0
    s_shape = sm.solve_incremental_rod(STIFF, length, [k], [force], step_mm=5.0,
                                       rotations=Rotations.from_degrees([(at_mm, 180.0)]))
    at = np.flatnonzero(s_shape.cut_depth_mm == at_mm)
    assert at.size == 2  # the cut path before and after the swing
    assert s_shape.cut_path_mm[at[1], 1] > s_shape.cut_path_mm[at[0], 1] + 0.05  # it swings towards +y
    half = sm.solve_incremental_rod(STIFF, at_mm, [k], [force], step_mm=5.0)
    assert np.allclose(s_shape.cut_path_mm[: at[0] + 1], half.cut_path_mm, atol=1e-9)
    w1 = s_shape.curvature[:, 0]  # the FBGs' frame turned by 180 deg: the part cut before reads negative
    assert w1[s_shape.s_mm < 10].max() < 0 < w1[(s_shape.s_mm > 50) & (s_shape.s_mm < 70)].min()
    assert np.allclose(s_shape.frames[0], rot_x(0.0) @ sm._rot_z(math.pi), atol=1e-9)


# ------------------------------------------------------------------------------------------ bad input
def test_bad_input_is_refused():
    with pytest.raises(NeedleShapeError, match="depth"):
        sm.solve_incremental_rod(STIFF, 0.0, [0.01], [0.1])
    with pytest.raises(NeedleShapeError, match="depth"):
        sm.solve_incremental_rod(STIFF, math.inf, [0.01], [0.1])
    with pytest.raises(NeedleShapeError, match="spring stiffness"):
        sm.solve_incremental_rod(STIFF, 50.0, [0.01, 0.02], [0.1])
    with pytest.raises(NeedleShapeError, match="bevel force"):
        sm.solve_incremental_rod(STIFF, 50.0, [0.01], [-0.1])
    with pytest.raises(NeedleShapeError, match="bevel moment"):
        sm.solve_incremental_rod(STIFF, 50.0, [0.01], [0.1], bevel_moment_nmm=[math.nan])
    with pytest.raises(NeedleShapeError, match="step"):
        sm.solve_incremental_rod(STIFF, 50.0, [0.01], [0.1], step_mm=0.0)
    with pytest.raises(NeedleShapeError, match="stiffness"):
        sm.solve_incremental_rod([EI, -EI, EI], 50.0, [0.01], [0.1])
    with pytest.raises(NeedleShapeError, match="load scales"):
        sm.solve_incremental_rod(STIFF, 50.0, [0.01], [0.1], insertion=sm.Insertion(load_scale=np.array([math.nan])))
    with pytest.raises(NeedleShapeError, match="TissueField"):
        sm.solve_incremental_rod(STIFF, 50.0, [0.01], [0.1], field=lambda z: 1.0)
    with pytest.raises(NeedleShapeError, match="increasing"):
        sm.TissueField(np.array([1.0, 0.0]), np.ones(2))
    with pytest.raises(NeedleShapeError, match="> 0"):
        sm.TissueField(np.array([0.0, 1.0]), np.array([1.0, 0.0]))
    with pytest.raises(NeedleShapeError, match="one factor per depth"):
        sm.TissueField(np.array([0.0, 1.0, 2.0]), np.ones(2))
    with pytest.raises(NeedleShapeError, match="correlation"):
        sm.TissueField.random(np.random.default_rng(0), correlation_mm=0.0)
    with pytest.raises(NeedleShapeError, match="larger step"):
        sm.TissueField.random(np.random.default_rng(0), dz_mm=1e-6)
    with pytest.raises(NeedleShapeError, match="winkler"):
        sm.winkler_modulus(0.01, 0.9, EI, poisson_ratio=0.5)
    with pytest.raises(NeedleShapeError, match="winkler"):
        sm.winkler_modulus(math.nan, 0.9, EI)
