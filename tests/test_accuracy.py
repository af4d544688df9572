"""The accuracy harness: families on the ten truth models, model B against closed forms, the table."""

import math
import shutil
import types
from pathlib import Path

import numpy as np
import pytest

from needleshape import accuracy as acc
from needleshape import simulate as sm
from needleshape.errors import NeedleShapeError
from needleshape.needle import example_needle
from needleshape.rod import rot_x
from needleshape.tissue import Rotations

STIFF = example_needle().stiffness


@pytest.fixture(scope="module")
def one_of_each():
    return {(f, t): acc.draw_cases(f, t, n=1, seed=3, cache_dir=False)[0] for f in acc.FAMILIES for t in acc.TRUTH_MODELS}


def test_every_family_draws_on_every_truth_model(one_of_each):
    # D, E, F, G, H, I, then J appended last: the others keep their streams
    assert list(acc.TRUTH_MODELS) == ["A", "B", "C", "D", "E", "F", "G", "H", "I", "J"]
    assert set(acc.families()) == set(acc.FAMILIES)
    for (f, t), c in one_of_each.items():
        fam = acc.FAMILIES[f]
        assert c.family == f and c.truth_model == t
        assert fam.depth_mm[0] <= c.depth_mm <= fam.depth_mm[1]
        assert c.curvatures.shape == (c.needle.n_aa, 2) and np.all(np.isfinite(c.curvatures))
        assert c.wavelengths_nm.shape == (c.needle.n_channels, c.needle.n_aa)
        assert c.needle.inserted(c.depth_mm).any()
        # the estimator's needle is miscalibrated, so its readings differ from the true grating curvatures
        ins = c.needle.inserted(c.depth_mm)
        assert not np.allclose(c.curvatures[ins], c.truth.aa_curvature[ins], rtol=1e-3, atol=0)
        assert np.allclose(c.truth.positions_mm[-1], c.truth.tip_mm)
        assert c.truth.s_mm[-1] == pytest.approx(c.depth_mm)
        assert (c.rotations is not None) == fam.rotation
        assert (c.tissue is not None) == fam.two_layers
    assert one_of_each[("four-aa", "A")].needle.n_aa == 4
    assert one_of_each[("paper-90", "B")].needle.n_aa == 3
    for t in acc.TRUTH_MODELS:
        assert one_of_each[("large-deflection", t)].truth.tip_deflection_mm > 10.0
        assert one_of_each[("noise-5pm", t)].noise_pm == 5.0
        assert one_of_each[("paper-90", t)].noise_pm == 1.0
        # every truth model bends the tip away from the curvature-free line
        s = one_of_each[("s-shape", t)]
        w1 = s.truth.curvature[:, 0]
        assert w1.min() < 0 < w1.max()  # an S: the curvature changes sign along the needle


def test_each_truth_model_has_its_own_random_stream_and_a_and_b_kept_theirs():
    # A's and B's cases are drawn from the streams they had before model C existed, [seed, family, 0 | 1,
    # index], C's from the one it had before D, D's from the one it had before E, E's from the one it had before F, F's from the one it had before G: the calibration drawn first from a case's stream is
    # that stream's, and the streams differ
    fam_id = list(acc.FAMILIES).index("paper-90")
    physical = acc._physical_needle("paper")
    drawn = {t: acc.draw_case("paper-90", t, index=1, seed=4) for t in acc.TRUTH_MODELS}
    for number, t in enumerate("ABCDEFGHIJ"):
        expected = sm.miscalibrate(physical, np.random.default_rng([4, fam_id, number, 1]), acc.CALIBRATION)
        assert np.array_equal(drawn[t].needle.calibration, expected.calibration)
    assert not np.array_equal(drawn["C"].needle.calibration, drawn["A"].needle.calibration)
    assert not np.array_equal(drawn["C"].needle.calibration, drawn["B"].needle.calibration)
    assert not np.array_equal(drawn["D"].needle.calibration, drawn["C"].needle.calibration)
    assert not np.array_equal(drawn["E"].needle.calibration, drawn["D"].needle.calibration)
    assert not np.array_equal(drawn["F"].needle.calibration, drawn["E"].needle.calibration)
    assert not np.array_equal(drawn["G"].needle.calibration, drawn["F"].needle.calibration)
    assert not np.array_equal(drawn["H"].needle.calibration, drawn["G"].needle.calibration)
    assert not np.array_equal(drawn["I"].needle.calibration, drawn["H"].needle.calibration)
    assert not np.array_equal(drawn["J"].needle.calibration, drawn["I"].needle.calibration)
    # drawing C-J in between changes nothing of A (no shared state)
    again = acc.draw_case("paper-90", "A", index=1, seed=4)
    assert np.array_equal(again.curvatures, drawn["A"].curvatures)
    assert np.array_equal(again.truth.positions_mm, drawn["A"].truth.positions_mm)


def test_model_c_is_calibrated_to_a_and_differs_from_a_and_b_in_kind():
    soft = sm.TISSUES["soft"].layers[0]
    k = acc.SPRING_FOUNDATION_N_PER_MM2["soft"]
    kappa = sm.path_curvature(soft, STIFF)
    a = sm.solve_rod(STIFF, 90.0, sm.TISSUES["soft"])
    b = sm.solve_path(90.0, [kappa])
    c = sm.solve_springs(STIFF, 90.0, [k], [sm.spring_force(STIFF, k, sm.arc_deflection(kappa, 90.0))])
    # the same tip deflection at 90 mm (the calibration) ...
    assert c.tip_mm[1] == pytest.approx(a.tip_mm[1], rel=1e-6) and b.tip_mm[1] == pytest.approx(a.tip_mm[1], rel=1e-6)
    # ... by another curvature profile: A's load is concentrated at the base, B's is constant, C's springs
    # hold the base near its cut path and the tip force bends the rest
    s = np.linspace(0.0, 90.0, 91)
    wa, wb, wc = (m.curvature_at(s)[:, 0] for m in (a, b, c))
    assert np.abs(wc - wa).max() > 0.3 * wa.max() and np.abs(wc - wb).max() > 0.3 * wb.max()
    assert wc[-1] == pytest.approx(0.0, abs=1e-12) and wb[-1] > 0.5 * wb.max()  # free tip (as A), not B's cut curvature
    assert wc[0] < 0.8 * wa[0]
    # history: C at 60 mm then on to 90 mm is not A (no memory) scaled; the shaft cut by 30 mm stays put
    c60 = sm.solve_springs(STIFF, 60.0, [k], [sm.spring_force(STIFF, k, sm.arc_deflection(kappa, 90.0))])
    a60 = sm.solve_rod(STIFF, 60.0, sm.TISSUES["soft"])
    moved_c = np.abs(np.interp(30.0, c.s_mm, c.positions_mm[:, 1]) - np.interp(30.0, c60.s_mm, c60.positions_mm[:, 1]))
    moved_a = np.abs(np.interp(30.0, a.s_mm, a.positions_mm[:, 1]) - np.interp(30.0, a60.s_mm, a60.positions_mm[:, 1]))
    assert moved_c < 0.5 * moved_a


def test_model_d_is_calibrated_to_a_and_its_tissue_varies(monkeypatch):
    # the bevel force of D's layer deflects a homogeneous 90 mm insertion as far as model A's rod in it
    soft = sm.TISSUES["soft"].layers[0]
    k = sm.winkler_modulus(acc.INCREMENTAL_TISSUE_MODULUS_N_PER_MM2["soft"], 0.9, STIFF[0])
    force = sm.spring_force(STIFF, k, sm.arc_deflection(sm.path_curvature(soft, STIFF), 90.0))
    d = sm.solve_incremental_rod(STIFF, 90.0, [k], [force], step_mm=acc.INCREMENTAL_STEP_MM, tol=acc.INCREMENTAL_TOL)
    a = sm.solve_rod(STIFF, 90.0, sm.TISSUES["soft"])
    assert d.tip_mm[1] == pytest.approx(a.tip_mm[1], rel=2e-4)
    # ... by another curvature profile (A's load concentrates at the base; D's springs hold it)
    s = np.linspace(0.0, 90.0, 91)
    wa, wd = (m.curvature_at(s)[:, 0] for m in (a, d))
    assert np.abs(wd - wa).max() > 0.2 * wa.max() and wd[0] < 0.8 * wa[0]
    # every case's tissue varies along z (a field drawn from its stream, never told to the estimator)
    real = acc.draw_case("paper-90", "D", 0, seed=8)
    monkeypatch.setattr(sm.TissueField, "random", classmethod(lambda cls, rng, **kw: cls.uniform()))
    flat = acc.draw_case("paper-90", "D", 0, seed=8)
    assert flat.depth_mm == real.depth_mm and flat.theta0_deg == real.theta0_deg
    assert np.abs(flat.truth.positions_mm - real.truth.positions_mm).max() > 0.05


def test_model_e_is_model_bs_path_plus_the_events_of_its_stream(monkeypatch):
    # without events, E's paper-90 case is the arc of its layer's path curvature (B's, calibrated to A's deflection
    # at 90 mm): the rod lies on it; the events, drawn from the case's own stream, turn it
    real = acc.draw_case("paper-90", "E", 2, seed=8)
    assert np.array_equal(real.truth.positions_mm, acc.draw_case("paper-90", "E", 2, seed=8).truth.positions_mm)
    monkeypatch.setattr(sm, "random_events", lambda rng, depth, **kw: ())
    flat = acc.draw_case("paper-90", "E", 2, seed=8)
    assert flat.depth_mm == real.depth_mm and flat.theta0_deg == real.theta0_deg
    kappa = np.hypot(flat.truth.curvature[:, 0], flat.truth.curvature[:, 1])
    paths = [sm.path_curvature(sm.TISSUES[n].layers[0], STIFF) * flat.truth.load_scale[0] for n in ("soft", "hard")]
    assert min(abs(kappa.mean() - k) for k in paths) < 1e-6 * kappa.mean() and np.ptp(kappa) < 1e-6 * kappa.mean()
    assert np.abs(flat.truth.positions_mm - real.truth.positions_mm).max() > 0.05
    monkeypatch.undo()
    # the events a case meets are a Poisson process of EVENT_RATE_PER_MM: most 90 mm cases meet some
    drawn = [acc._solve_events(acc.FAMILIES["paper-90"], STIFF, 90.0, sm.TISSUES["soft"], sm.Insertion(),
                               None, np.random.default_rng(i)).events for i in range(8)]
    assert sum(len(d) > 0 for d in drawn) >= 6


@pytest.mark.parametrize("family", ["paper-90", "path-following"])
def test_model_f_is_model_a_with_the_entry_and_the_push_of_its_stream(family, monkeypatch):
    # F's case is reproducible; with a clamped entry and no push it is model A's rod (A's tissue, or A's channel
    # and bevel moment) for the case's own insertion; the entry and push drawn from its stream move the tip
    real, flat, (entry, axial) = _drawn_with_and_without(monkeypatch, family, "F", "CompliantEntry", "AxialLoad")
    ranges = (acc.PUSH_ENTRY_ROTATIONAL_NMM_PER_RAD, acc.PUSH_ENTRY_LATERAL_N_PER_MM, acc.PUSH_FRICTION_N_PER_MM,
              acc.PUSH_CUTTING_FORCE_N)
    assert all(lo <= x <= hi for x, (lo, hi) in zip(entry + axial, ranges, strict=True))
    assert np.linalg.norm(real.truth.tip_mm - flat.truth.tip_mm) > 0.05


def _drawn_with_and_without(monkeypatch, family: str, truth: str, *options: str):
    """Case 3 of seed 8 of a truth model that adds options to model A: the case (drawn twice, the same), the case
    drawn with each named option class of the simulator replaced by its default, which must be model A's rod for
    the case's own insertion (the options drawn last: depth and theta0 the same), and the arguments the draw gave
    those classes, in order."""
    real = acc.draw_case(family, truth, 3, seed=8)
    assert np.array_equal(real.truth.positions_mm, acc.draw_case(family, truth, 3, seed=8).truth.positions_mm)
    drawn = []
    for name in options:
        def default(*a, cls=getattr(sm, name)):
            drawn.append(a)
            return cls()

        monkeypatch.setattr(sm, name, default)
    flat = acc.draw_case(family, truth, 3, seed=8)
    monkeypatch.undo()
    assert flat.depth_mm == real.depth_mm and flat.theta0_deg == real.theta0_deg
    assert _gap_to_model_a(family, flat) < 1e-9
    return real, flat, drawn


def _gap_to_model_a(family: str, case) -> float:
    """How far (mm) the tip of a case of F or G drawn without its own mechanisms is from model A's rod for the case's
    own insertion (A's tissue, or A's channel and bevel moment; the smallest over the family's tissues, one of which
    the case drew)."""
    ins = sm.Insertion(theta0_rad=math.radians(case.theta0_deg), bevel_angle_rad=math.radians(case.truth.bevel_angle_deg),
                       load_scale=case.truth.load_scale)
    fam = acc.FAMILIES[family]
    gaps = []
    for name in fam.tissues:
        if fam.path_following:
            tissue, kappa, _ = acc._channel(sm.TISSUES[name], ins, None, case.depth_mm)
            w = kappa * np.array([math.cos(ins.bevel_angle_rad), -math.sin(ins.bevel_angle_rad), 0.0])
            a = sm.solve_rod(STIFF, case.depth_mm, tissue, ins, rest_path=sm.RestPath.arc(rot_x(ins.theta0_rad), w,
                             case.depth_mm), tip_moment_body_nmm=STIFF[0] * w)
        else:
            a = sm.solve_rod(STIFF, case.depth_mm, sm.TISSUES[name], ins)
        gaps.append(np.abs(a.tip_mm - case.truth.tip_mm).max())
    return min(gaps)


@pytest.mark.parametrize("family", ["paper-90", "path-following"])
def test_model_g_is_model_a_with_the_tissue_of_its_stream(family, monkeypatch):
    # G's case is reproducible; with a linear elastic foundation it is model A's rod (A's tissue, or A's channel and
    # bevel moment) for the case's own insertion; the stiffening and relaxation drawn from its stream move the tip
    real, flat, (law,) = _drawn_with_and_without(monkeypatch, family, "G", "ViscoelasticFoundation")
    ranges = (acc.VISCO_STIFFENING_MM, acc.VISCO_RELAXED_FRACTION, acc.VISCO_RELAXATION_LENGTH_MM)
    assert all(lo <= x <= hi for x, (lo, hi) in zip(law, ranges, strict=True))
    # they move the tip and change the curvature profile (this case's stiffening and relaxation partly cancel at the
    # tip: 0.02 mm, 1.2-1.4 % of the largest curvature)
    assert np.linalg.norm(real.truth.tip_mm - flat.truth.tip_mm) > 0.01
    change = np.abs(real.truth.curvature - flat.truth.curvature).max() / np.abs(flat.truth.curvature).max()
    assert change > 0.005


@pytest.mark.parametrize("family", ["paper-90", "path-following", "s-shape"])
def test_model_h_is_model_a_with_the_torsion_of_its_stream(family, monkeypatch):
    # H's case is reproducible; without torsion it is model A's rod (A's tissue, or A's channel and bevel moment, and
    # the S-shape's rotation) for the case's own insertion; the friction, bevel torque and relaxation drawn from its
    # stream (the free length the needle's length less the depth) twist it
    fam = acc.FAMILIES[family]
    real = acc.draw_case(family, "H", 3, seed=8)
    drawn = []

    def none(*a, cls=sm.TorsionalFriction):
        drawn.append(a)
        return cls()

    monkeypatch.setattr(sm, "TorsionalFriction", none)
    flat = acc.draw_case(family, "H", 3, seed=8)
    monkeypatch.undo()
    (args,) = drawn
    tau, torque, ell, free = args
    d = acc._physical_needle("paper").diameter_mm
    assert acc.TWIST_SHEAR_N_PER_MM2[0] <= tau / (math.pi * d**2 / 2) <= acc.TWIST_SHEAR_N_PER_MM2[1]
    assert abs(torque) <= 0.5 * 0.5 * d * acc.PUSH_CUTTING_FORCE_N[1]
    assert acc.TWIST_RELAXATION_LENGTH_MM[0] <= ell <= acc.TWIST_RELAXATION_LENGTH_MM[1]
    assert free == pytest.approx(acc._physical_needle("paper").length_mm - real.depth_mm)
    assert flat.depth_mm == real.depth_mm and flat.theta0_deg == real.theta0_deg
    if fam.rotation:
        ins = sm.Insertion(theta0_rad=math.radians(flat.theta0_deg),
                           bevel_angle_rad=math.radians(flat.truth.bevel_angle_deg), load_scale=flat.truth.load_scale)
        tissue, kappa, cut_to = acc._channel(sm.TISSUES["soft"], ins, flat.rotations, flat.depth_mm)
        w = kappa * np.array([math.cos(ins.bevel_angle_rad), -math.sin(ins.bevel_angle_rad), 0.0])
        a = sm.solve_rod(STIFF, flat.depth_mm, tissue, ins, rotations=flat.rotations,
                         rest_path=sm.RestPath.arc(rot_x(ins.theta0_rad), w, cut_to), tip_moment_body_nmm=STIFF[0] * w)
        assert np.abs(a.tip_mm - flat.truth.tip_mm).max() < 1e-9
        # the wind-up of the rotation turns the bevel and the fibres: this case's tip moves by 0.11 mm
        assert np.linalg.norm(real.truth.tip_mm - flat.truth.tip_mm) > 0.05
    else:
        assert _gap_to_model_a(family, flat) < 1e-9
        # the bevel's torque alone twists the shaft by a fraction of a degree: a small but real change (0.002 mm here,
        # 0.04 mm on the path-following case's 20 mm deflection)
        assert np.linalg.norm(real.truth.tip_mm - flat.truth.tip_mm) > 1e-3
    assert not np.array_equal(real.curvatures, flat.curvatures)


@pytest.mark.parametrize("family", ["paper-90", "large-deflection", "path-following"])
def test_model_i_is_model_a_with_the_fibres_of_its_stream(family, monkeypatch):
    # I's case is reproducible; with isotropic, unguiding fibres it is model A's rod (A's tissue, or A's channel and
    # bevel moment) for the case's own insertion; the fibres drawn from its stream (inclination, azimuth, anisotropy,
    # guidance) bend the unturned needle out of the bevel's plane
    real, flat, (args,) = _drawn_with_and_without(monkeypatch, family, "I", "FibrousTissue")
    gamma, psi, ratio, guidance = args
    assert acc.FIBRE_INCLINATION_DEG[0] <= math.degrees(gamma) <= acc.FIBRE_INCLINATION_DEG[1]
    assert 0.0 <= psi < 2.0 * math.pi
    assert acc.FIBRE_ALONG_RATIO[0] <= ratio <= acc.FIBRE_ALONG_RATIO[1]
    assert acc.FIBRE_GUIDANCE[0] <= guidance <= acc.FIBRE_GUIDANCE[1]
    # the bevel's plane is yz (the bevel angle turns A's a few degrees out of it): the fibres move the tip out of it by
    # a good part of a millimetre at least, and the gratings read w2
    assert abs(real.truth.tip_mm[0] - flat.truth.tip_mm[0]) > 0.3
    assert np.abs(real.truth.aa_curvature[:, 1] - flat.truth.aa_curvature[:, 1]).max() > 1e-4
    assert not np.array_equal(real.curvatures, flat.curvatures)


def test_cases_are_deterministic_and_extend(tmp_path):
    a = acc.draw_cases("paper-90", "B", n=2, seed=5, cache_dir=False)
    b = acc.draw_cases("paper-90", "B", n=3, seed=5, cache_dir=False)
    for x, y in zip(a, b):
        assert np.array_equal(x.curvatures, y.curvatures) and np.array_equal(x.truth.tip_mm, y.truth.tip_mm)
    c = acc.draw_cases("paper-90", "B", n=1, seed=6, cache_dir=False)
    assert not np.array_equal(a[0].curvatures, c[0].curvatures)


def test_cache_round_trip(tmp_path, monkeypatch):
    drawn = acc.draw_cases("s-shape", "B", n=2, seed=1, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2

    def boom(*a, **k):
        raise AssertionError("drew again instead of loading the cache")

    monkeypatch.setattr(acc, "draw_case", boom)
    loaded = acc.draw_cases("s-shape", "B", n=2, seed=1, cache_dir=tmp_path)
    for x, y in zip(drawn, loaded):
        assert np.array_equal(x.curvatures, y.curvatures)
        assert np.array_equal(x.truth.positions_mm, y.truth.positions_mm)
        assert np.array_equal(x.needle.calibration, y.needle.calibration)
        assert np.array_equal(x.rotations.angles_rad, y.rotations.angles_rad)
        assert x.theta0_deg == y.theta0_deg
        r1, r2 = acc.lie_group(x), acc.lie_group(y)
        assert np.allclose(r1.tip_mm, r2.tip_mm)
    # other options are other files
    monkeypatch.undo()
    acc.draw_cases("s-shape", "B", n=1, seed=1, cache_dir=tmp_path, noise_pm=0.0)
    assert len(list(tmp_path.glob("*.npz"))) == 3


def test_the_cache_key_covers_every_module_of_the_simulator_package(tmp_path, monkeypatch):
    # a copy of the package stands in for it: a change to any of its modules (not only __init__) changes the key
    pkg = Path(sm.__file__).parent
    copy = tmp_path / "simulate"
    shutil.copytree(pkg, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(sm, "__file__", str(copy / "__init__.py"))
    key = acc._source_hash.__wrapped__  # the key itself, not its per-process cache
    base = key()
    modules = sorted(p.name for p in copy.glob("*.py"))
    assert "__init__.py" in modules and "kirchhoff_rod.py" in modules and len(modules) >= 10
    for name in modules:
        f = copy / name
        text = f.read_bytes()
        f.write_bytes(text + b"\n# changed\n")
        assert key() != base, name
        f.write_bytes(text)
    assert key() == base
    (copy / "new_model.py").write_text("x = 1\n")  # a new module counts too
    assert key() != base


# ------------------------------------------------------------------------------------------ model B
def test_model_b_constant_curvature_is_a_circular_arc():
    k, L, th = 0.004, 100.0, math.radians(2.0)
    p = sm.solve_path(L, [k], insertion=sm.Insertion(theta0_rad=th))
    local = np.array([0.0, -(1 - math.cos(k * L)) / k, math.sin(k * L) / k])  # bends towards -y (conventions)
    assert np.allclose(p.tip_mm, rot_x(th) @ local, atol=1e-9)
    assert np.allclose(p.curvature[:, 0], k) and np.allclose(p.curvature[:, 1:], 0)
    assert np.allclose(np.einsum("kji,kjl->kil", p.frames, p.frames), np.eye(3), atol=1e-10)


def test_model_b_rotation_flips_the_curvature_and_keeps_the_history():
    k, L, d = 0.003, 90.0, 40.0
    rot = Rotations.from_degrees([(d, 180.0)])
    p = sm.solve_path(L, [k], rotations=rot)
    before, after = p.s_mm < d - 0.1, p.s_mm > d + 0.1
    # in the FBGs' (turned) frame the part cut before the turn has the opposite sign
    assert np.allclose(p.curvature[before, 0], -k) and np.allclose(p.curvature[after, 0], k)
    # history: the shaft up to d is the path cut at depth d, and the part after bends back: closed form
    shallow = sm.solve_path(d, [k])
    i = np.searchsorted(p.s_mm, d)
    assert np.allclose(p.positions_mm[i], shallow.tip_mm, atol=1e-6)
    y_d, z_d = -(1 - math.cos(k * d)) / k, math.sin(k * d) / k
    a, rest = k * d, L - d  # the second arc starts at angle a below +z and curves back up
    tip_y = y_d - (math.cos(a - k * rest) - math.cos(a)) / k
    tip_z = z_d + (math.sin(a) - math.sin(a - k * rest)) / k
    assert p.tip_mm[1] == pytest.approx(tip_y, abs=1e-6) and p.tip_mm[2] == pytest.approx(tip_z, abs=1e-6)


def test_model_b_relaxation_and_layers():
    L = 80.0
    relaxed = sm.solve_path(L, [0.002], relaxation=0.1, relaxation_length_mm=20.0)
    assert relaxed.curvature[-1, 0] == pytest.approx(0.002)  # the fresh cut at the tip: not relaxed
    assert relaxed.curvature[0, 0] == pytest.approx(0.002 * (1 - 0.1 * (1 - math.exp(-L / 20.0))))
    assert np.allclose(relaxed.cut_curvature[:, 0], 0.002)
    tissue = sm.Tissue("t", (sm.TissueLayer("a", 30.0, 0, 0, 0), sm.TissueLayer("b", math.inf, 0, 0, 0)))
    two = sm.solve_path(L, [0.001, 0.003], tissue)
    boundary = two.s_mm[np.argmax(two.positions_mm[:, 2] > 30.0)]
    assert two.curvature_at([boundary - 0.5])[0, 0] == pytest.approx(0.001)
    assert two.curvature_at([boundary + 0.5])[0, 0] == pytest.approx(0.003)
    with pytest.raises(NeedleShapeError):
        sm.solve_path(L, [0.001], tissue)  # one curvature for two layers


def test_path_curvature_matches_model_a_deflection():
    soft = sm.TISSUES["soft"].layers[0]
    k = sm.path_curvature(soft, STIFF)
    rod = sm.solve_rod(STIFF, 90.0, sm.TISSUES["soft"])
    assert sm.solve_path(90.0, [k]).tip_mm[1] == pytest.approx(rod.tip_mm[1], rel=1e-6)
    assert sm.path_curvature(soft, 4 * STIFF) < k  # a stiffer needle cuts a straighter path


# ------------------------------------------------------------------------------------------ model A extensions
def test_model_a_on_its_channel_with_the_bevel_moment_is_the_arc():
    k, L = 0.002, 90.0
    rest = sm.RestPath.arc(np.eye(3), np.array([k, 0, 0]), L)
    channel = sm.Tissue("c", (sm.TissueLayer("c", math.inf, 0.0, 0.02, 0.0, 0.0, 0.0),))
    r = sm.solve_rod(STIFF, L, channel, rest_path=rest, tip_moment_body_nmm=(STIFF[0] * k, 0, 0))
    assert np.allclose(r.curvature[:, 0], k, rtol=1e-5)
    assert r.tip_mm[1] == pytest.approx(-(1 - math.cos(k * L)) / k, abs=1e-4)


def test_model_a_rotation_turns_the_load():
    L = 90.0
    plain = sm.solve_rod(STIFF, L, sm.TISSUES["soft"])
    turned = sm.solve_rod(STIFF, L, sm.TISSUES["soft"], rotations=Rotations.from_degrees([(0.0, 180.0)]))
    # a turn before the insertion turns the bevel: the needle bends the other way, the FBGs (turned
    # with it) read the same curvature (the event's 0.5 mm blend at s = 0 costs a little)
    assert np.allclose(turned.positions_mm[:, 1], -plain.positions_mm[:, 1], atol=2e-3)
    assert np.allclose(turned.positions_mm[:, 2], plain.positions_mm[:, 2], atol=1e-4)
    assert np.allclose(turned.curvature[:, 0], plain.curvature[:, 0], atol=1e-5 * plain.curvature[0, 0] + 1e-6)


# ------------------------------------------------------------------------------------------ harness
def test_harness_recovers_an_exact_method():
    # constant curvature is exact on a model-B arc without noise, calibration error or relaxation
    cases = acc.draw_cases("path-following", "B", n=2, seed=0, cache_dir=False, noise_pm=0.0,
                           calibration_error=False, relaxation=0.0)
    ev = acc.evaluate({"cc": acc.constant_curvature, "interp": acc.interpolation}, cases)
    assert np.all(ev.tip_error_mm[0] < 1e-4)
    assert np.all(ev.rmse_mm[0] < 1e-4)
    assert np.all(ev.tip_error_mm[1] > 10 * ev.tip_error_mm[0])  # interpolation forces 0 at the tip: not exact
    s = ev.summary("cc")
    assert s.n == 2 and s.n_failed == 0 and math.isnan(s.coverage)


def _fake(radius, shift):
    def method(case):
        pos = case.truth.positions_mm.copy()
        pos[-1] = pos[-1] + np.array([shift, 0.0, 0.0])
        return types.SimpleNamespace(s_mm=case.truth.s_mm, positions_mm=pos, tip_radius95_mm=radius)
    return method


def test_evaluate_coverage_failures_and_table():
    cases = acc.draw_cases("paper-90", "B", n=2, seed=0, cache_dir=False) + \
        acc.draw_cases("depth-sweep", "A", n=2, seed=0, cache_dir=False)

    def broken(case):
        raise NeedleShapeError("nope")

    ev = acc.evaluate({"inside": _fake(1.0, 0.5), "outside": _fake(0.1, 0.5), "broken": broken,
                       "lie-group": acc.lie_group}, cases)
    assert np.allclose(ev.tip_error_mm[0], 0.5)
    assert ev.summary("inside").coverage == 1.0 and ev.summary("outside").coverage == 0.0
    assert ev.summary("inside").radius_over_error == pytest.approx(2.0)
    assert ev.summary("broken").n_failed == 4 and len(ev.failures) == 4
    assert ev.summary("inside", "paper-90", "B").n == 2
    table = acc.accuracy_table(ev, default="inside")
    assert "| paper-90 | B | 2 |" in table and "| depth-sweep | A | 2 |" in table
    assert "inside / best other" in table and "inside coverage" in table and "100 %" in table
    assert acc.accuracy_table(ev, default="lie-group").splitlines()[0].startswith("| family | truth | n | lie-group [mm]")
    assert "(2 failed)" in table
    with pytest.raises(NeedleShapeError):
        acc.accuracy_table(ev, default="nonexistent")


def test_runner_writes_between_markers(tmp_path):
    doc = tmp_path / "accuracy.md"
    doc.write_text("# title\n\nprose\n\n<!-- accuracy-table:start -->\nstale table\n<!-- accuracy-table:end -->\n\nmore prose\n")
    # A and B only: the held-out truths (F-J) see no shape method outside their one evaluation
    args = ["-o", str(doc), "--n", "1", "--families", "paper-90", "--truth", "A", "B", "--cache", str(tmp_path / "c"),
            "--quiet", "--methods", "interpolation", "constant-curvature"]
    assert acc.main(args) == 0
    text = doc.read_text()
    assert text.startswith("# title\n\nprose\n") and text.endswith("more prose\n") and "stale table" not in text
    assert "| paper-90 | A | 1 |" in text and "| paper-90 | B | 1 |" in text
    first = text
    assert acc.main(args) == 0  # deterministic and cached
    assert _table(doc.read_text()) == _table(first)
    bare = tmp_path / "bare.md"
    bare.write_text("no markers\n")
    # refused before any case is drawn or any method run (the draw would fail the test)
    before = sorted((tmp_path / "c").iterdir())
    assert acc.main(["-o", str(bare), "--n", "1", "--families", "paper-90", "--quiet", "--cache", str(tmp_path / "c")]) == 2
    assert bare.read_text() == "no markers\n"
    assert sorted((tmp_path / "c").iterdir()) == before
    assert acc.main(["--methods", "nope", "--quiet", "--n", "1"]) == 2


def test_the_table_and_the_runner_take_ten_truth_models(tmp_path, monkeypatch):
    cases = [c for t in acc.TRUTH_MODELS for f in ("paper-90", "depth-sweep")
             for c in acc.draw_cases(f, t, n=1, seed=0, cache_dir=False)]
    ev = acc.evaluate({"exact": _fake(1.0, 0.0), "off": _fake(1.0, 0.5)}, cases)
    rows = [ln for ln in acc.accuracy_table(ev, default="exact").splitlines() if ln.startswith("| ")][2:]
    # each truth with its mean, then each family over every truth (its error bar's coverage pooled)
    assert [r.split(" | ")[1] for r in rows] == [t for t in "ABCDEFGHIJ" for _ in range(3)] + ["**every truth**"] * 2
    assert [r.split(" | ")[0] for r in rows if "mean over families" in r] == ["| **mean over families**"] * 10
    assert [r.split(" | ")[0] for r in rows[-2:]] == ["| paper-90", "| depth-sweep"]
    assert rows[-1].split(" | ")[2] == "10"  # one case of each truth
    assert ev.summary("off", truth="C").mean_tip_error_mm == pytest.approx(0.5)
    # the CLI draws model C alone
    out = tmp_path / "c.md"
    assert acc.main(["-o", str(out), "--n", "1", "--families", "paper-90", "s-shape", "--truth", "C", "--quiet",
                     "--cache", str(tmp_path / "c"), "--methods", "interpolation", "constant-curvature"]) == 0
    table = _table(out.read_text())
    assert "| paper-90 | C | 1 |" in table[2] and "| s-shape | C | 1 |" in table[3]
    assert not any(" | A | " in r or " | B | " in r for r in table)
    assert "--seed 0 --truth C --families " in out.read_text()
    assert len(list((tmp_path / "c").glob("*-C-*.npz"))) == 2
    # and model D alone
    out = tmp_path / "d.md"
    assert acc.main(["-o", str(out), "--n", "1", "--families", "paper-90", "--truth", "D", "--quiet",
                     "--cache", str(tmp_path / "c"), "--methods", "interpolation"]) == 0
    assert "| paper-90 | D | 1 |" in _table(out.read_text())[2]
    assert len(list((tmp_path / "c").glob("*-D-*.npz"))) == 1
    # and model E alone
    out = tmp_path / "e.md"
    assert acc.main(["-o", str(out), "--n", "1", "--families", "two-layers", "--truth", "E", "--quiet",
                     "--cache", str(tmp_path / "c"), "--methods", "interpolation"]) == 0
    assert "| two-layers | E | 1 |" in _table(out.read_text())[2]
    assert len(list((tmp_path / "c").glob("*-E-*.npz"))) == 1
    # the held-out models alone: no estimator runs on them here, only the truth itself as a "method"; F, G and H in
    # a rotation family (H winds up there), I in path-following (its channel is 3D), J in a rotation family (its swing)
    monkeypatch.setattr(acc, "available_methods", lambda options=None, by_truth=None: ({"truth": _fake(1.0, 0.0)}, None))
    for truth, family in (("F", "s-shape"), ("G", "s-shape"), ("H", "s-shape"), ("I", "path-following"),
                          ("J", "s-shape")):
        out = tmp_path / f"{truth.lower()}.md"
        assert acc.main(["-o", str(out), "--n", "1", "--families", family, "--truth", truth, "--quiet",
                         "--cache", str(tmp_path / "c")]) == 0
        assert f"| {family} | {truth} | 1 | **0.000** |" in _table(out.read_text())[2]
        assert len(list((tmp_path / "c").glob(f"*-{truth}-*.npz"))) == 1


def _table(text):
    return [ln for ln in text.splitlines() if ln.startswith("|")]


def test_bad_requests_and_a_broken_cache_file(tmp_path):
    with pytest.raises(NeedleShapeError, match="unknown family"):
        acc.draw_cases("nope", "A", n=1, cache_dir=False)
    with pytest.raises(NeedleShapeError, match="truth model"):
        acc.draw_cases("paper-90", "K", n=1, cache_dir=False)
    with pytest.raises(NeedleShapeError, match="at least one"):
        acc.draw_cases("paper-90", "A", n=0, cache_dir=False)
    first = acc.draw_cases("paper-90", "B", n=1, seed=2, cache_dir=tmp_path)[0]
    (path,) = tmp_path.glob("*.npz")
    good = path.read_bytes()
    for bad in (b"not an npz", good[: len(good) // 2]):  # a foreign or truncated file: drawn again, not trusted
        path.write_bytes(bad)
        again = acc.draw_cases("paper-90", "B", n=1, seed=2, cache_dir=tmp_path)[0]
        assert np.array_equal(first.curvatures, again.curvatures)
    assert np.load(path)["curvatures"].shape == (3, 2)  # and rewritten


def test_calibration_kinds_change_only_the_needle_file(tmp_path):
    # the aligned holder and the exact calibration keep the truth, the readings' wavelengths and the
    # random stream; only the estimator's needle file (and so its decoded curvatures) changes
    jig = acc.draw_case("paper-90", "A", 3, seed=5)
    aligned = acc.draw_case("paper-90", "A", 3, seed=5, calibration_error="jig-aligned")
    exact = acc.draw_case("paper-90", "A", 3, seed=5, calibration_error="exact")
    assert acc.draw_case("paper-90", "A", 3, seed=5, calibration_error="jig").needle.to_dict() == jig.needle.to_dict()
    for other in (aligned, exact):
        np.testing.assert_array_equal(other.wavelengths_nm, jig.wavelengths_nm)
        np.testing.assert_array_equal(other.truth.positions_mm, jig.truth.positions_mm)
        assert not np.allclose(other.needle.calibration, jig.needle.calibration)
    np.testing.assert_allclose(exact.curvatures, exact.truth.aa_curvature, atol=5e-5)  # noise only
    # a separate cache entry per kind
    a = acc.draw_cases("paper-90", "A", 1, seed=5, cache_dir=tmp_path, calibration_error="jig-aligned")
    b = acc.draw_cases("paper-90", "A", 1, seed=5, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 2 and not np.allclose(a[0].curvatures, b[0].curvatures)
    with pytest.raises(NeedleShapeError, match="calibration must be one of"):
        acc.draw_case("paper-90", "A", 0, calibration_error="beam")


def test_the_user_may_tell_the_methods_the_guides_stiffness(tmp_path, capsys):
    # what a user would state about the set-up goes to the methods that take it, the same for every case
    case = acc.draw_case("paper-90", "F", 0, seed=3)
    rigid, _ = acc.available_methods()
    told, _ = acc.available_methods({"entry_stiffness_nmm_per_rad": 2000.0})
    a, b = rigid["bayesian"](case), told["bayesian"](case)
    assert np.linalg.norm(a.tip_mm - b.tip_mm) > 0.01 and b.tip_radius95_mm > a.tip_radius95_mm
    assert np.array_equal(rigid["interpolation"](case).positions_mm, told["interpolation"](case).positions_mm)
    out = tmp_path / "t.md"
    assert acc.main(["-o", str(out), "--n", "1", "--families", "paper-90", "--truth", "F", "--quiet",
                     "--methods", "bayesian", "interpolation", "--entry-stiffness", "2000", "--cache", str(tmp_path / "c")]) == 0
    text = out.read_text()
    assert "--entry-stiffness 2000" in text and "rotational stiffness, 2000 N mm/rad" in text
    for bad in ("0", "-5", "nan", "inf"):
        assert acc.main(["--n", "1", "--quiet", "--entry-stiffness", bad, "--cache", str(tmp_path / "c")]) == 2
        assert "--entry-stiffness must be" in capsys.readouterr().err
    for bad in (["--entry-stiffness-sd", "5"], ["--entry-stiffness", "10", "--entry-stiffness-sd", "-1"],
                ["--entry-from-images", "2"], ["--entry-from-images", "5", "--entry-stiffness", "10"]):
        assert acc.main(["--n", "1", "--quiet", *bad, "--cache", str(tmp_path / "c")]) == 2
        assert capsys.readouterr().err.count("\n") == 1


def test_theta0_as_a_calibration_gives_it_and_the_default_told_its_sd(tmp_path, capsys):
    # --theta0-error: every method gets the same theta0, off by a N(0, sd) draw per case that depends on the case
    # alone; the default is told the sd, and its 95 % sphere then holds where, untold, it misses
    cases = [acc.draw_case(f, t, i, seed=5) for f in ("paper-90", "depth-sweep") for t in ("A", "E") for i in range(4)]
    guessed = acc.theta0_guessed(cases, 0.5, seed=5)
    off = np.array([g.theta0_deg - c.theta0_deg for g, c in zip(guessed, cases)])
    assert np.all(off != 0) and 0.2 < off.std() < 1.0
    assert [g.theta0_deg for g in acc.theta0_guessed(cases[3:], 0.5, seed=5)] == [g.theta0_deg for g in guessed[3:]]
    assert all(np.array_equal(g.curvatures, c.curvatures) for g, c in zip(guessed, cases))
    told, _ = acc.available_methods({"theta0_sd_deg": 0.5})
    known, _ = acc.available_methods()
    inside = {"told": [], "known": []}
    for g in guessed:
        for name, ms in (("told", told), ("known", known)):
            r = ms["bayesian"](g)
            inside[name].append(np.linalg.norm(r.tip_mm - g.truth.tip_mm) <= r.tip_radius95_mm)
        assert np.array_equal(told["interpolation"](g).positions_mm, known["interpolation"](g).positions_mm)
    assert np.mean(inside["told"]) >= 13 / 16 and np.mean(inside["known"]) <= 11 / 16  # 14 and 9 of 16
    out = tmp_path / "t.md"
    assert acc.main(["-o", str(out), "--n", "1", "--families", "paper-90", "--truth", "A", "--quiet", "--methods",
                     "bayesian", "interpolation", "--theta0-error", "0.5", "--cache", str(tmp_path / "c")]) == 0
    text = out.read_text()
    assert "--theta0-error 0.5" in text and "theta0 off by a N(0, 0.5 deg) draw per case" in text
    for bad in ("0", "-1", "nan", "6"):
        assert acc.main(["--n", "1", "--quiet", "--theta0-error", bad, "--cache", str(tmp_path / "c")]) == 2
        err = capsys.readouterr().err
        assert "theta0 error must be in" in err and err.count("\n") == 1


def test_a_lost_peak_is_one_aa_inside_the_tissue_read_as_nan(tmp_path):
    # --lose-peak: of each case with two or more AAs inside, one of them at random reads NaN (wavelengths and
    # curvature); a case with one AA inside keeps it; the draw depends on the case alone
    cases = [acc.draw_case("depth-sweep", "A", i, seed=5) for i in range(12)]
    lost = acc.peak_lost(cases, seed=5)
    assert [c.label for c in lost] == [c.label for c in cases]
    for c, d in zip(cases, lost):
        inside = c.needle.inserted(c.depth_mm)
        nan_rows = np.isnan(d.curvatures).all(axis=1)
        assert np.isnan(d.curvatures).any(axis=1).tolist() == nan_rows.tolist()
        if inside.sum() < 2:
            assert not nan_rows.any() and np.array_equal(d.curvatures, c.curvatures)
            continue
        assert nan_rows.sum() == 1 and inside[nan_rows].all()
        assert np.isnan(d.wavelengths_nm[:, nan_rows]).all() and np.isfinite(d.wavelengths_nm[:, ~nan_rows]).all()
        np.testing.assert_array_equal(d.curvatures[~nan_rows], c.curvatures[~nan_rows])
        assert np.isfinite(c.curvatures).all()  # the case given is not changed
    assert sum(np.isnan(d.curvatures).any() for d in lost) >= 8
    again = acc.peak_lost(cases[4:], seed=5)
    assert all(np.array_equal(a.curvatures, b.curvatures, equal_nan=True) for a, b in zip(again, lost[4:]))
    # every method reads the rest; the default says which AA it left out
    methods, _ = acc.available_methods()
    d = next(d for d in lost if np.isnan(d.curvatures).any())
    for name, m in methods.items():
        assert np.isfinite(np.asarray(m(d).positions_mm)).all(), name
    assert "left out (lost peak)" in methods["bayesian"](d).message
    out = tmp_path / "t.md"
    assert acc.main(["-o", str(out), "--n", "2", "--families", "paper-90", "--truth", "A", "--quiet", "--lose-peak",
                     "--cache", str(tmp_path / "c")]) == 0
    text = out.read_text()
    assert "--lose-peak" in text and "one peak lost per case" in text


def test_the_theta0_error_is_checked_by_one_function():
    assert acc.check_theta0_error(0.5) == 0.5 and acc.check_theta0_error(np.float32(2)) == 2.0
    assert acc.check_theta0_error(acc.MAX_THETA0_ERROR_DEG) == acc.MAX_THETA0_ERROR_DEG
    for bad in (0, -0.1, math.nan, math.inf, acc.MAX_THETA0_ERROR_DEG * 1.01, True, "0.5", None):
        with pytest.raises(NeedleShapeError, match="theta0 error must be in"):
            acc.check_theta0_error(bad)
        with pytest.raises(NeedleShapeError, match="theta0 error must be in"):
            acc.theta0_guessed([], bad)


def test_each_truths_guide_may_be_calibrated_from_its_own_images(tmp_path):
    # a user with a camera measures the guide (calibrate entry) on imaged insertions of the same set-up; the harness
    # does it per truth model on another seed's cases and tells the default what was found, only when significant
    fit = acc.calibrated_entry(acc.draw_cases("paper-90", "F", 6, 1000, cache_dir=tmp_path / "c"))
    assert fit.n_trials == 6 and fit.rms_after_mm < fit.rms_before_mm
    out = tmp_path / "t.md"
    assert acc.main(["-o", str(out), "--n", "1", "--families", "paper-90", "--truth", "A", "F", "--quiet",
                     "--methods", "bayesian", "interpolation", "--entry-from-images", "6", "--cache", str(tmp_path / "c")]) == 0
    text = out.read_text()
    assert "--entry-from-images 6" in text and "calibrated from 6 imaged insertions" in text
    assert "A: no significant give" in text and "F: " in text


def test_each_kinds_error_bar_may_be_calibrated_from_its_own_images(tmp_path):
    # `calibrate error-bar` per family and truth model on another seed's cases (--bar-from-images), or once per truth
    # model on one family and used for all (--bar-family): the shapes stay, the bars take the scale found
    out, plain = tmp_path / "t.md", tmp_path / "p.md"
    base = ["--n", "2", "--families", "paper-90", "large-deflection", "--truth", "G", "--quiet", "--methods", "bayesian",
            "interpolation", "--cache", str(tmp_path / "c")]
    assert acc.main(["-o", str(plain), *base]) == 0
    assert acc.main(["-o", str(out), *base, "--bar-from-images", "3"]) == 0
    text = out.read_text()
    assert "--bar-from-images 3" in text and "scaled from 3 imaged insertions of its own" in text

    def rows(path):
        lines = [r for r in path.read_text().splitlines() if r.startswith("| large-deflection | G ")]
        return [c.strip() for c in lines[0].strip("|").split("|")]

    assert rows(out)[3] == rows(plain)[3]  # the default's mean tip error: the shapes did not change
    assert float(rows(out)[-1]) > float(rows(plain)[-1])  # G's large deflections want a wider bar
    once = tmp_path / "o.md"
    assert acc.main(["-o", str(once), *base, "--bar-from-images", "3", "--bar-family", "paper-90"]) == 0
    assert "--bar-family paper-90" in once.read_text() and "imaged paper-90 insertions" in once.read_text()
    for bad in (["--bar-from-images", "2"], ["--bar-family", "paper-90"]):
        assert acc.main(["--n", "1", "--quiet", *bad, "--cache", str(tmp_path / "c")]) == 2
