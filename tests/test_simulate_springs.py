"""Truth model C (virtual springs, incremental insertion): closed forms, convergence, invariants, history."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from needleshape import simulate as sm
from needleshape.errors import NeedleShapeError
from needleshape.needle import example_needle
from needleshape.rod import rot_x
from needleshape.tissue import Rotations

STIFF = example_needle().stiffness
EI = STIFF[0]


def _grid(length, n):
    return np.arange(n + 1) * (length / n)


def _winkler_exact(s, length, k, rest, force):
    """Clamped-free beam on a uniform Winkler foundation towards a constant rest value, tip force:
    w = rest + e^{bs}(c1 cos bs + c2 sin bs) + e^{-bs}(c3 cos bs + c4 sin bs), b = (k / 4 EI)^(1/4),
    the four constants from w(0) = 0, w'(0) = 0, w''(L) = 0, EI w'''(L) = -F."""
    b = (k / (4 * EI)) ** 0.25

    def basis(x, d):
        # d-th derivative of the four basis functions at x (complex form: e^{(+-1 + i) b x})
        out = []
        for sign in (1.0, -1.0):
            lam = b * (sign + 1j)
            val = lam**d * np.exp(lam * x)
            out += [val.real, val.imag]
        return np.array(out)

    a = np.array([basis(0.0, 0), basis(0.0, 1), basis(length, 2), basis(length, 3)])
    c = np.linalg.solve(a, np.array([-rest, 0.0, 0.0, -force / EI]))
    return rest + c @ np.array([basis(x, 0) for x in s]).T


# ------------------------------------------------------------------------------------------ closed forms
def test_cantilever_under_a_tip_force_second_order():
    length, force = 90.0, 0.05
    errors = []
    for n in (40, 80, 160):
        s = _grid(length, n)
        w, curv, slope = sm.spring_beam(EI, length / n, np.zeros(n + 1), np.zeros((n + 1, 2)), [0.0, force])
        exact = force * s**2 * (3 * length - s) / (6 * EI)
        errors.append(np.abs(w[:, 1] - exact).max())
        assert np.allclose(w[:, 0], 0.0)  # no force in x: no deflection
        # the moment is linear, F (L - s): central differences give it exactly
        assert np.allclose(curv[:, 1], force * (length - s) / EI, rtol=1e-9, atol=1e-12)
        assert slope[1] == pytest.approx(force * length**2 / (2 * EI), rel=1e-8)
        assert errors[-1] < 1e-3 * exact[-1]
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.05)  # second order in the grid step
    assert errors[1] / errors[2] == pytest.approx(4.0, rel=0.05)


def test_beam_on_springs_matches_the_winkler_closed_form_at_second_order():
    length, k, rest, force = 90.0, 0.02, 0.4, -0.2
    errors = []
    for n in (60, 120, 240):
        s = _grid(length, n)
        rest_xy = np.column_stack([np.full(n + 1, rest), np.zeros(n + 1)])
        w, _, _ = sm.spring_beam(EI, length / n, np.full(n + 1, k), rest_xy, [force, 0.0])
        errors.append(np.abs(w[:, 0] - _winkler_exact(s, length, k, rest, force)).max())
    assert errors[-1] < 1e-3
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.1)
    assert errors[1] / errors[2] == pytest.approx(4.0, rel=0.1)


def test_inserted_without_springs_is_the_cantilever():
    # with k = 0 the history has nothing to hold on to: the final shape is the cantilever's at depth L
    length, force, th = 80.0, 0.01, math.radians(1.0)
    sim = sm.solve_springs(STIFF, length, [0.0], [force], insertion=sm.Insertion(theta0_rad=th))
    s = sim.s_mm
    assert np.allclose(sim.curvature[:, 0], force * (length - s) / EI, rtol=1e-8, atol=1e-12)  # towards -y
    assert np.allclose(sim.curvature[:, 1:], 0.0, atol=1e-15)
    assert np.allclose(sim.deflection_mm[:, 1], -force * s**2 * (3 * length - s) / (6 * EI), atol=1e-4)
    # small deflection (tip slope 0.005): in the guide frame the exact centreline is the beam laterally,
    # and falls short of s axially by the second-order shortening int w'^2 / 2
    local = sim.positions_mm @ rot_x(th)
    assert np.abs(local[:, :2] - sim.deflection_mm).max() < 1e-5
    slope = force * s * (2 * length - s) / (2 * EI)
    shortening = np.concatenate([[0.0], np.cumsum(0.25 * (slope[1:] ** 2 + slope[:-1] ** 2) * np.diff(s))])
    assert shortening[-1] > 1e-4
    assert np.abs(local[:, 2] - (s - shortening)).max() < 1e-3 * shortening[-1]


# ------------------------------------------------------------------------------------------ invariants
@pytest.fixture(scope="module")
def layered():
    tissue = sm.Tissue("t", (sm.TissueLayer("a", 40.0, 0, 0, 0), sm.TissueLayer("b", math.inf, 0, 0, 0)))
    ins = sm.Insertion(theta0_rad=math.radians(1.5), bevel_angle_rad=math.radians(10.0), load_scale=np.array([1.2, 0.8]))
    rot = Rotations.from_degrees([(55.0, 90.0)])
    return sm.solve_springs(STIFF, 100.0, [0.01, 0.03], [0.2, 0.4], tissue, ins, rotations=rot), tissue, ins, rot


def test_frames_stay_in_so3_and_positions_integrate_the_curvature(layered):
    sim = layered[0]
    f = sim.frames
    assert np.allclose(np.einsum("kji,kjl->kil", f, f), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(f), 1.0)
    # an independent integrator of R' = R [w]x, r' = R e3 on the piecewise-linear curvature
    r0 = rot_x(math.radians(1.5)) @ sm._rot_z(math.radians(90.0))
    assert np.allclose(f[0], r0)

    def rhs(s, y):
        rr = y[3:].reshape(3, 3)
        w = sim.curvature_at(np.array([s]))[0]
        return np.concatenate([rr[:, 2], (rr @ sm._hat(w)).ravel()])

    ref = solve_ivp(rhs, (0.0, sim.depth_mm), np.concatenate([np.zeros(3), r0.ravel()]), t_eval=sim.s_mm,
                    rtol=1e-11, atol=1e-12, max_step=sim.s_mm[1])
    # each step holds the curvature at its mean (exact for that): O(h^2) from the linear curvature,
    # 1e-5 mm over 100 mm, far below any method's error
    assert np.abs(ref.y[:3].T - sim.positions_mm).max() < 5e-5
    assert np.abs(ref.y[3:].T.reshape(-1, 3, 3) - f).max() < 1e-6
    assert np.allclose(sim.curvature[:, 2], 0.0)  # no torsion
    assert sim.curvature[-1] == pytest.approx(np.zeros(3), abs=1e-12)  # free tip: no moment


def test_layers_switch_springs_and_force_at_the_boundary(layered):
    sim, tissue, ins, rot = layered
    z_rest = sim.rest_mm @ rot_x(ins.theta0_rad)[2, :2] + rot_x(ins.theta0_rad)[2, 2] * sim.s_mm
    assert np.all(sim.foundation_n_per_mm2[1:][z_rest[1:] < 40.0] == 0.01)
    assert np.all(sim.foundation_n_per_mm2[z_rest > 40.0] == 0.03)
    # a second layer equal to the first is one layer
    same = sm.solve_springs(STIFF, 100.0, [0.01, 0.01], [0.2, 0.2], tissue, ins, rotations=rot)
    one = sm.solve_springs(STIFF, 100.0, [0.01], [0.2], None, sm.Insertion(ins.theta0_rad, ins.bevel_angle_rad,
                                                                       np.array([ins.load_scale[0]])), rotations=rot)
    assert not np.allclose(same.positions_mm, one.positions_mm, atol=1e-3)  # load_scale differs per layer
    one_b = sm.solve_springs(STIFF, 100.0, [0.01, 0.01], [0.2, 0.2 * 1.2 / 0.8], tissue, ins, rotations=rot)
    assert np.allclose(one_b.positions_mm, one.positions_mm, atol=1e-12)


def test_zero_force_and_zero_slope_stay_straight():
    th = math.radians(2.0)
    sim = sm.solve_springs(STIFF, 70.0, [0.02], [0.0], insertion=sm.Insertion(theta0_rad=th))
    assert np.allclose(sim.deflection_mm, 0.0) and np.allclose(sim.rest_mm, 0.0) and np.allclose(sim.curvature, 0.0)
    assert np.allclose(sim.positions_mm, np.outer(sim.s_mm, rot_x(th)[:, 2]), atol=1e-12)


def test_stiff_springs_keep_the_shaft_on_its_cut_path_and_soft_ones_do_not():
    ell = (4 * EI / 2.0) ** 0.25  # the stiff springs' elastic length (11 mm): the free tip's boundary layer

    def drift(k, force):
        deep, shallow = (sm.solve_springs(STIFF, length, [k], [force]) for length in (90.0, 60.0))
        behind = deep.s_mm < 60.0 - 3 * ell
        scale = np.abs(deep.deflection_mm).max()
        off_path = np.abs(deep.deflection_mm[behind] - deep.rest_mm[behind]).max() / scale
        # history: the shaft at 90 mm still lies where it lay at 60 mm (on the part cut long before)
        moved = np.abs(deep.positions_mm[behind] - shallow.positions_mm[: behind.sum()]).max() / scale
        return off_path, moved

    off_path, moved = drift(2.0, 1.0)
    assert off_path < 5e-3 and moved < 5e-3
    off_path, moved = drift(1e-3, 0.05)  # weak springs: the tip force bends the whole shaft
    assert off_path > 0.02 and moved > 0.02


def test_a_rotation_flips_the_force():
    length, k, force = 100.0, 0.05, 0.5
    plain = sm.solve_springs(STIFF, length, [k], [force])
    # a half turn before the insertion: the bevel and the FBGs turn together, the shape mirrors in y
    turned = sm.solve_springs(STIFF, length, [k], [force], rotations=Rotations.from_degrees([(0.0, 180.0)]))
    assert np.allclose(turned.positions_mm * [1, -1, 1], plain.positions_mm, atol=1e-12)
    assert np.allclose(turned.curvature, plain.curvature, atol=1e-12)
    # a half turn at 50 mm: an S, the shaft cut before the turn stays bent the old way
    s_shape = sm.solve_springs(STIFF, length, [k], [force], rotations=Rotations.from_degrees([(50.0, 180.0)]))
    w1 = s_shape.curvature[:, 0]  # FBG frame turned by 180 deg: the part cut before reads negative
    assert w1[s_shape.s_mm < 10].max() < 0 < w1[(s_shape.s_mm > 60) & (s_shape.s_mm < 90)].min()
    half = sm.solve_springs(STIFF, 50.0, [k], [force])
    # the history before the turn is shared (the last step, which reaches 50 mm, already pushes the other way)
    before = half.s_mm <= 50.0 - 0.5
    assert np.allclose(s_shape.rest_mm[: half.s_mm.size][before], half.rest_mm[before], rtol=0, atol=1e-9)
    assert not np.allclose(s_shape.rest_mm[: half.s_mm.size], half.rest_mm, rtol=0, atol=1e-3)


def test_spring_force_calibration_and_grid_convergence():
    target = 4.0
    force = sm.spring_force(STIFF, 0.01, target)
    sim = sm.solve_springs(STIFF, 90.0, [0.01], [force])
    assert math.hypot(*sim.tip_mm[:2]) == pytest.approx(target, rel=1e-9)
    assert sm.spring_force(STIFF, 0.05, target) > force  # stiffer springs resist more
    assert sm.spring_force(STIFF, 0.01, 2 * target) == pytest.approx(2 * force, rel=0.01)  # nearly linear
    assert sm.spring_force(STIFF, 0.01, 0.0) == 0.0

def test_the_insertion_converges_at_second_order_in_the_grid_and_the_step():
    def tip(step, per):
        return sm.solve_springs(STIFF, 90.0, [0.01], [0.17], step_mm=step, nodes_per_step=per).tip_mm

    for tips in ([tip(5.0, m) for m in (2, 4, 8)],  # finer grid, same steps
                 [tip(st, int(round(st / 0.125))) for st in (2.0, 1.0, 0.5)]):  # shorter steps, same grid
        d1, d2 = np.linalg.norm(tips[0] - tips[1]), np.linalg.norm(tips[1] - tips[2])
        assert d2 > 0 and d1 / d2 == pytest.approx(4.0, rel=0.1)


def test_bad_input_is_refused():
    with pytest.raises(NeedleShapeError, match="depth"):
        sm.solve_springs(STIFF, 0.0, [0.01], [0.1])
    with pytest.raises(NeedleShapeError, match="spring stiffness"):
        sm.solve_springs(STIFF, 50.0, [0.01, 0.02], [0.1])
    with pytest.raises(NeedleShapeError, match="bevel force"):
        sm.solve_springs(STIFF, 50.0, [0.01], [math.nan])
    with pytest.raises(NeedleShapeError, match="step"):
        sm.solve_springs(STIFF, 50.0, [0.01], [0.1], step_mm=0.0)
    with pytest.raises(NeedleShapeError):
        sm.spring_force(STIFF, 0.01, -1.0)
