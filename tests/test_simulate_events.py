"""Truth model E (a Kirchhoff rod held on a cut path that localized tissue events turned): closed forms and
limits, convergence in the path step, invariants, the events' statistics and reproducibility, bad input."""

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
K = 0.02  # N/mm^2: model C's hard springs, E's foundation in the harness's hard tissue


def _bevel(phi):
    return np.array([math.cos(phi), -math.sin(phi), 0.0])


# ------------------------------------------------------------------------------------------ the cut path
def test_one_event_turns_the_path_by_its_angle_about_its_axis():
    theta0, psi, angle = 0.03, 2.2, math.radians(3.0)
    ins = sm.Insertion(theta0_rad=theta0)
    ev = sm.TissueEvent(30.0, angle, psi, 2.0)
    path = sm.event_cut_path(80.0, [0.0], None, ins, events=[ev], ds_mm=0.01)
    g = rot_x(theta0)
    t_end = path.tangents[-1]
    # a straight path along the guide up to the event, then straight again, turned by the angle ...
    assert math.acos(np.clip(t_end @ g[:, 2], -1, 1)) == pytest.approx(angle, rel=1e-6)
    before = path.s_mm <= 30.0
    np.testing.assert_allclose(path.positions_mm[before], np.outer(path.s_mm[before], g[:, 2]), atol=1e-12)
    # ... towards w x e3 = (sin psi, -cos psi, 0) of the guide frame (conventions: psi = 0 bends towards -y)
    lateral = g.T @ t_end
    assert lateral[:2] / np.hypot(*lateral[:2]) == pytest.approx([math.sin(psi), -math.cos(psi)], abs=1e-9)
    # the turn's curvature is a bump of integral angle inside [depth, depth + length] only
    s = np.linspace(0.0, 80.0, 160001)
    mag = np.linalg.norm(ev.curvature(s), axis=1)
    assert np.sum(0.5 * (mag[1:] + mag[:-1]) * np.diff(s)) == pytest.approx(angle, rel=1e-8)  # trapezoid rule
    assert np.all(mag[(s < 30.0) | (s > 32.0)] == 0.0) and mag.max() == pytest.approx(2 * angle / 2.0, rel=1e-6)


def test_event_free_path_is_model_bs_path():
    # no events: the bevel's path, as model B cuts it without relaxation (one layer: the arc)
    tissue = sm.TISSUES["soft-hard"]
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.1, load_scale=np.array([0.9, 1.2]))
    rot = Rotations.from_degrees([(40.0, 180.0)])
    path = sm.event_cut_path(90.0, [0.002, 0.004], tissue, ins, rotations=rot, ds_mm=0.1)
    b = sm.solve_path(90.0, [0.002, 0.004], tissue, ins, rotations=rot, relaxation=0.0)
    pts = np.column_stack([np.interp(path.s_mm, b.s_mm, b.positions_mm[:, i]) for i in range(3)])
    # B switches layer where the tip is and turns exactly at the rotation; E blends over transition_mm
    assert np.abs(path.positions_mm - pts).max() < 2e-3 * np.abs(pts[:, :2]).max()
    one = sm.event_cut_path(90.0, [0.002], None, sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.1), ds_mm=0.5)
    arc, _ = sm._arc(rot_x(0.02), 0.002 * _bevel(0.1), one.s_mm)
    np.testing.assert_allclose(one.positions_mm, arc, atol=1e-12)  # constant curvature: exact at any step


@pytest.mark.parametrize("events", [(sm.TissueEvent(20.3, math.radians(10.0), 0.7, 30.0),), ()])
def test_cut_path_converges_at_second_order(events):
    # two layers (blended over 0.5 mm) and a long event turning about another axis than the bevel
    tissue = sm.TISSUES["soft-hard"]
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.05, load_scale=np.ones(2))

    def tip(ds):
        return sm.event_cut_path(90.0, [0.002, 0.006], tissue, ins, events=events, ds_mm=ds).positions_mm[-1]

    ref = tip(0.00625)
    err = np.array([np.linalg.norm(tip(ds) - ref) for ds in (0.4, 0.2, 0.1, 0.05)])
    order = np.log2(err[:-1] / err[1:])
    assert np.all((order > 1.85) & (order < 2.2)), order
    assert err[2] < 1e-5  # the default step (0.1 mm) is good to 1e-5 mm at the tip


# ------------------------------------------------------------------------------------------ the rod
def test_event_free_rod_lies_exactly_on_its_arc():
    # one layer, no events: the arc of the bevel's curvature is in equilibrium (closed form)
    theta0, phi, kappa = 0.025, -0.07, 0.0018
    ins = sm.Insertion(theta0_rad=theta0, bevel_angle_rad=phi, load_scale=np.array([1.1]))
    sim = sm.solve_event_rod(STIFF, 90.0, [K], [kappa / 1.1], None, ins)
    pos, frames = sm._arc(rot_x(theta0), kappa * _bevel(phi), sim.s_mm)
    assert np.abs(sim.positions_mm - pos).max() < 1e-6
    assert np.abs(sim.frames - frames).max() < 1e-7
    np.testing.assert_allclose(sim.curvature, np.tile(kappa * _bevel(phi), (sim.s_mm.size, 1)), atol=1e-9)
    assert np.abs(sim.force_n).max() < 1e-8  # the foundation does not load it


def test_small_events_reduce_to_the_virtual_springs_beam():
    # no bevel curvature and events of 0.05 deg: the small-deflection limit is model C's beam
    # EI w'''' + k (w - w_rest) = 0 (sm.spring_beam, no tip force) with the cut path as its rest line
    events = (sm.TissueEvent(25.0, math.radians(0.05), 0.4, 2.0), sm.TissueEvent(61.0, math.radians(0.04), 2.9, 1.5))
    sim = sm.solve_event_rod(STIFF, 90.0, [K], [0.0], events=events, tol=1e-8)
    h = 0.125
    s = np.arange(0.0, 90.0 + 0.5 * h, h)
    rest, _ = sim.cut_path.at(s)
    w, curv, _ = sm.spring_beam(EI, h, np.full(s.size, K), rest[:2].T, [0.0, 0.0])
    scale = np.abs(w).max()
    assert scale > 0.02  # the events move the shaft (mm)
    rod = np.column_stack([np.interp(s, sim.s_mm, sim.positions_mm[:, i]) for i in range(2)])
    assert np.abs(rod - w).max() < 2e-3 * scale
    # the body curvature is the beam's w'' (w1 = -w_y'', w2 = w_x'')
    kb = np.column_stack([-curv[:, 1], curv[:, 0]])
    kr = np.column_stack([np.interp(s, sim.s_mm, sim.curvature[:, i]) for i in range(2)])
    assert np.abs(kr - kb).max() < 1e-2 * np.abs(kb).max()


def test_rod_converges_at_second_order_in_the_path_step():
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.05)
    ev = (sm.TissueEvent(20.3, math.radians(4.0), 0.7, 12.0),)

    def tip(ds):
        return sm.solve_event_rod(STIFF, 60.0, [K], [0.002], None, ins, events=ev, path_ds_mm=ds, tol=1e-8).tip_mm

    ref = tip(0.025)
    err = np.array([np.linalg.norm(tip(ds) - ref) for ds in (0.4, 0.2, 0.1)])
    order = np.log2(err[:-1] / err[1:])
    assert np.all((order > 1.7) & (order < 2.5)), (err, order)


@pytest.fixture(scope="module")
def s_shape_with_events():
    tissue = sm.TISSUES["soft-hard"]
    ins = sm.Insertion(theta0_rad=0.03, bevel_angle_rad=0.08, load_scale=np.array([1.0, 1.3]))
    rot = Rotations.from_degrees([(55.0, 180.0)])
    events = (sm.TissueEvent(18.0, math.radians(2.0), 1.0, 2.0), sm.TissueEvent(70.0, math.radians(3.0), 4.0, 1.5))
    return sm.solve_event_rod(STIFF, 100.0, [0.01, 0.02], [0.0017, 0.0015], tissue, ins, events=events,
                              rotations=rot), ins, rot


def test_rod_invariants(s_shape_with_events):
    sim, ins, rot = s_shape_with_events
    r = sim.frames
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-10)
    # inextensible: the centreline's chords are the arclength steps (to the chord's curvature correction)
    chords = np.linalg.norm(np.diff(sim.positions_mm, axis=0), axis=1)
    np.testing.assert_allclose(chords, np.diff(sim.s_mm), rtol=1e-5)
    # clamped in the guide, the needle turned by the rotations made
    np.testing.assert_allclose(r[0], rot_x(0.03) @ sm._rot_z(math.pi), atol=1e-9)
    np.testing.assert_allclose(sim.positions_mm[0], 0.0, atol=1e-12)
    # the bevel's moment at the tip: curvature of the hard layer's bevel, in the bevel's direction
    np.testing.assert_allclose(sim.curvature[-1], 0.0015 * 1.3 * _bevel(0.08), atol=1e-7)
    # an S: the curvature about x changes sign along the needle
    assert sim.curvature[:, 0].min() < 0 < sim.curvature[:, 0].max()
    # and the rod stays near the path it cut (within a tenth of its deflection), not on it: it cannot turn
    # at the events or at the rotation as sharply as the path
    pts, _ = sim.cut_path.at(sim.s_mm)
    off = np.linalg.norm(sim.positions_mm - pts.T, axis=1)
    assert 0.05 < off.max() < 0.1 * np.hypot(*sim.tip_mm[:2])


def test_an_event_gives_a_localized_curvature_feature():
    ins = sm.Insertion(theta0_rad=0.02, bevel_angle_rad=0.0)
    base = sm.solve_event_rod(STIFF, 120.0, [K], [0.0015], None, ins)
    ev = sm.TissueEvent(70.0, math.radians(2.0), 0.0, 2.0)
    sim = sm.solve_event_rod(STIFF, 120.0, [K], [0.0015], None, ins, events=[ev])
    dk = np.linalg.norm(sim.curvature - base.curvature, axis=1)
    near = np.abs(sim.s_mm - 71.0) < 15.0
    assert dk[near].max() > 2e-4  # a feature of the order of the bevel's curvature ...
    # ... that decays away from the event over the elastic length (4 EI / k)^(1/4) = 34 mm: exp(-50 / 34) = 0.23
    assert dk[sim.s_mm < 20.0].max() < 0.3 * dk[near].max()
    # the rod smooths the turn over its elastic length: far below the cut path's own peak curvature
    assert dk.max() < 0.2 * (2 * ev.angle_rad / ev.length_mm)
    # the tip, beyond the event, follows the turned path: deflected by about angle x (L - depth)
    shift = np.linalg.norm(sim.tip_mm - base.tip_mm)
    assert shift == pytest.approx(ev.angle_rad * (120.0 - 71.0), rel=0.25)


# ------------------------------------------------------------------------------------------ the events
def test_random_events_are_a_reproducible_poisson_process():
    a = sm.random_events(np.random.default_rng(7), 90.0)
    b = sm.random_events(np.random.default_rng(7), 90.0)
    assert a == b
    rng = np.random.default_rng(1)
    draws = [sm.random_events(rng, 90.0, rate_per_mm=1 / 30, angle_deg=(0.5, 3.0), length_mm=(1.0, 3.0))
             for _ in range(2000)]
    counts = np.array([len(d) for d in draws])
    assert counts.mean() == pytest.approx(3.0, abs=5 * math.sqrt(3.0 / 2000))
    assert counts.var() == pytest.approx(3.0, rel=0.15)  # Poisson: variance = mean
    every = [e for d in draws for e in d]
    assert all(0 <= e.depth_mm < 90 and 1.0 <= e.length_mm <= 3.0 for e in every)
    ang = np.degrees([e.angle_rad for e in every])
    assert 0.5 <= ang.min() and ang.max() <= 3.0 and np.mean(ang) == pytest.approx(1.75, abs=0.05)
    assert all(list(d) == sorted(d, key=lambda e: e.depth_mm) for d in draws)
    assert sm.random_events(rng, 90.0, rate_per_mm=0.0) == ()


def test_bad_input_is_a_clear_error():
    for bad in (dict(depth_mm=-1.0), dict(angle_rad=2.0), dict(angle_rad=-0.1), dict(length_mm=0.0),
                dict(depth_mm=math.nan), dict(direction_rad=math.inf), dict(length_mm="2")):
        kw = dict(depth_mm=10.0, angle_rad=0.02, direction_rad=0.0, length_mm=2.0) | bad
        with pytest.raises(NeedleShapeError, match="tissue event"):
            sm.TissueEvent(**kw)
    rng = np.random.default_rng(0)
    for kw in (dict(depth_mm=0.0), dict(depth_mm=math.inf), dict(rate_per_mm=-1.0), dict(angle_deg=(3.0, 1.0)),
               dict(angle_deg=(1.0, 95.0)), dict(length_mm=(0.0, 1.0)), dict(length_mm=(1.0, math.inf)),
               dict(rate_per_mm=1e3), dict(angle_deg=(math.nan, 1.0))):
        with pytest.raises(NeedleShapeError, match="tissue events"):
            sm.random_events(rng, **(dict(depth_mm=90.0) | kw))
    tissue = sm.TISSUES["soft-hard"]
    good = dict(stiffness=STIFF, depth_mm=60.0, foundation_n_per_mm2=[K, K], curvature_per_mm=[0.002, 0.002],
                tissue=tissue)
    for kw, msg in ((dict(depth_mm=0.0), "depth"), (dict(depth_mm=math.nan), "depth"),
                    (dict(stiffness=[EI, -1.0, EI]), "stiffness"), (dict(stiffness=[EI, EI]), "stiffness"),
                    (dict(foundation_n_per_mm2=[K]), "2 finite, non-negative foundation"),
                    (dict(foundation_n_per_mm2=[K, -K]), "foundation"),
                    (dict(curvature_per_mm=[0.002, math.nan]), "path curvature"),
                    (dict(insertion=sm.Insertion(load_scale=np.ones(3))), "load scale"),
                    (dict(events=[(10.0, 0.01, 0.0, 2.0)]), "TissueEvent"),
                    (dict(path_ds_mm=0.0), "path step"), (dict(path_ds_mm=1e-6), "path steps")):
        with pytest.raises(NeedleShapeError, match=msg):
            sm.solve_event_rod(**(good | kw))
