"""The Kirchhoff-rod simulator against beam theory, and the forward FBG model."""

import json
import math

import numpy as np
import pytest

from needleshape import fbg, simulate as sm
from needleshape.errors import InputFileError, NeedleShapeError
from needleshape.needle import example_needle

NEEDLE = example_needle()
EI = NEEDLE.stiffness[0]
L = 90.0


def one_layer(q=0.0, k=0.0, f=0.0):
    return sm.Tissue("t", (sm.TissueLayer("a", math.inf, q, k, f, 0.0, 0.0),))


def test_uniform_load_matches_euler_bernoulli():
    q = 1e-4  # small: linear theory holds
    r = sm.solve_rod(NEEDLE.stiffness, L, one_layer(q=q))
    assert r.tip_mm[1] == pytest.approx(-q * L**4 / (8 * EI), rel=1e-4)
    # M(s) = q (L - s)^2 / 2: the paper's eq. (2) analogy
    expected = q * (L - r.s_mm) ** 2 / (2 * EI)
    assert np.max(np.abs(r.curvature[:, 0] - expected)) < 1e-4 * expected[0]
    assert np.allclose(r.positions_mm[:, 0], 0.0, atol=1e-12)


def test_tip_force_matches_euler_bernoulli():
    f = 1e-3
    r = sm.solve_rod(NEEDLE.stiffness, L, one_layer(f=f))
    assert r.tip_mm[1] == pytest.approx(-f * L**3 / (3 * EI), rel=1e-4)
    assert r.curvature[0, 0] == pytest.approx(f * L / EI, rel=1e-4)


def test_elastic_foundation_matches_hetenyi_semi_infinite_beam():
    # a long beam (lambda L = 6) on a Winkler foundation, end load P: y = 2 P lambda / k
    lam = 6.0 / L
    k = 4 * EI * lam**4
    p = 0.01
    r = sm.solve_rod(NEEDLE.stiffness, L, one_layer(k=k, f=p))
    assert r.tip_mm[1] == pytest.approx(-2 * p * lam / k, rel=1e-3)


def test_end_moment_gives_exact_circle_at_large_deflection():
    kappa = 0.02  # bends the 90 mm rod by 1.8 rad: far from linear theory
    r = sm.solve_rod(NEEDLE.stiffness, L, None, tip_moment_body_nmm=(kappa * EI, 0, 0))
    assert np.allclose(r.curvature[:, 0], kappa, rtol=1e-5)
    s = r.s_mm
    assert np.allclose(r.positions_mm[:, 1], -(1 - np.cos(kappa * s)) / kappa, atol=1e-4)
    assert np.allclose(r.positions_mm[:, 2], np.sin(kappa * s) / kappa, atol=1e-4)
    # frames stay rotations
    assert np.allclose(np.einsum("kji,kjl->kil", r.frames, r.frames), np.eye(3), atol=1e-10)


def test_theta0_rotates_the_clamp():
    m = (0.005 * EI, 0, 0)
    base = sm.solve_rod(NEEDLE.stiffness, L, None, tip_moment_body_nmm=m)
    th = math.radians(2.0)
    rot = sm.solve_rod(NEEDLE.stiffness, L, None, sm.Insertion(theta0_rad=th), tip_moment_body_nmm=m)
    c, s = math.cos(th), math.sin(th)
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert np.allclose(rot.positions_mm, base.positions_mm @ rx.T, atol=1e-6)
    assert rot.tip_mm[1] < base.tip_mm[1]  # positive theta0 tilts towards -y, as the bevel bends
    # in one layer of tissue too: the foundation holds the needle to the guide's axis, not to z
    soft = sm.TISSUES["soft"]
    base = sm.solve_rod(NEEDLE.stiffness, L, soft)
    rot = sm.solve_rod(NEEDLE.stiffness, L, soft, sm.Insertion(theta0_rad=th))
    assert np.allclose(rot.positions_mm, base.positions_mm @ rx.T, atol=1e-5)
    assert np.allclose(rot.curvature, base.curvature, atol=1e-9)


def test_presets_resemble_the_paper_and_hard_bends_more():
    soft = sm.simulate_insertion(NEEDLE, sm.TISSUES["soft"], L)
    hard = sm.simulate_insertion(NEEDLE, sm.TISSUES["hard"], L)
    layered = sm.simulate_insertion(NEEDLE, sm.TISSUES["soft-hard"], L, sm.Insertion(load_scale=np.ones(2)))
    assert 1e-3 < soft.curvature[0, 0] < hard.curvature[0, 0] < 4e-3
    assert -8.0 < hard.tip_mm[1] < soft.tip_mm[1] < -2.0
    assert soft.tip_mm[1] > layered.tip_mm[1] > hard.tip_mm[1]
    assert sm.TISSUES["soft-hard"].layer_index(44.0) == 0 and sm.TISSUES["soft-hard"].layer_index(46.0) == 1


def test_bevel_angle_bends_out_of_plane_with_torsion_free_loads():
    ins = sm.Insertion(bevel_angle_rad=math.radians(5.0))
    r = sm.simulate_insertion(NEEDLE, sm.TISSUES["soft"], L, ins)
    ratio = r.tip_mm[0] / r.tip_mm[1]
    assert ratio == pytest.approx(math.tan(math.radians(5.0)), rel=0.05)


def test_grating_average_of_linear_curvature_is_the_centre_value():
    f = 1e-3
    r = sm.solve_rod(NEEDLE.stiffness, L, one_layer(f=f))
    k = sm.grating_curvatures(r, NEEDLE, grating_length_mm=5.0)
    s_aa = NEEDLE.aa_s_mm(L)
    assert np.allclose(k[:, 0], f * (L - s_aa) / EI, rtol=1e-3)
    # a grating outside the tissue is straight
    short = sm.solve_rod(NEEDLE.stiffness, 50.0, one_layer(f=f))
    k50 = sm.grating_curvatures(short, NEEDLE)
    assert k50[0, 0] == 0.0 and k50[1, 0] > 0


def test_forward_fbg_model_round_trips_through_the_log(tmp_path):
    rng = np.random.default_rng(1)
    r = sm.simulate_insertion(NEEDLE, sm.TISSUES["hard"], L)
    kappa = sm.grating_curvatures(r, NEEDLE)
    w, t = sm.fbg_samples(NEEDLE, kappa, rng, n_samples=100)
    assert w.shape == (100, 3, 3)
    path = tmp_path / "fbg.txt"
    fbg.write_interrogator_log(path, w, time_s=t)
    rec = fbg.read_recording(path, 3, 3)
    measured = fbg.curvatures(NEEDLE, rec.mean(), sm.default_reference_wavelengths(NEEDLE))
    # temperature drift is common-mode; 1 pm noise averaged over 100 samples is ~1e-6 1/mm
    assert np.allclose(measured, kappa, atol=2e-5)
    # the raw wavelengths do carry the temperature drift
    assert np.std(w[:, 0, 0] - w[:, 1, 0]) < np.std(w[:, 0, 0])


@pytest.mark.parametrize("method", ["jig", "beam"])
def test_miscalibration_is_realistic(method):
    rng = np.random.default_rng(3)
    bad = sm.miscalibrate(NEEDLE, rng, method)
    ref = sm.default_reference_wavelengths(NEEDLE)
    kappa = np.array([[2e-3, 0.0], [1e-3, 1e-3], [0.0, 2e-3]])
    w = fbg.wavelengths_for_curvatures(NEEDLE, kappa, ref)
    got = fbg.curvatures(bad, w, ref)
    rel = np.linalg.norm(got - kappa, axis=1) / np.linalg.norm(kappa, axis=1)
    assert np.all(rel < 0.2) and np.any(rel > 0.002)
    assert any(method in a for a in bad.assumptions)
    with pytest.raises(NeedleShapeError):
        sm.miscalibrate(NEEDLE, rng, "groove")


def test_truth_sampling():
    r = sm.simulate_insertion(NEEDLE, sm.TISSUES["soft"], L)
    img = sm.image_truth(r, spacing_mm=1.0)
    assert img[0, 0] == 0.0 and img[-1, 0] == pytest.approx(r.tip_mm[2])
    assert img[-1, 1] == pytest.approx(r.tip_mm[1])
    noisy = sm.image_truth(r, np.random.default_rng(0), noise_mm=0.05)
    assert 0.03 < np.std(noisy[:, 1] - img[:, 1]) < 0.07
    p = sm.truth_3d(r, spacing_mm=2.0)
    assert np.allclose(p[-1], r.tip_mm) and np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), 2.0, atol=1e-3)


def test_image_truth_of_a_needle_turning_back():
    kappa = 0.03  # 2.7 rad over 90 mm: z is not monotonic
    r = sm.solve_rod(NEEDLE.stiffness, L, None, tip_moment_body_nmm=(kappa * EI, 0, 0))
    img = sm.image_truth(r, spacing_mm=1.0)
    assert len(img) == 91 and np.allclose(img[-1], r.tip_mm[[2, 1]])
    assert np.allclose(np.linalg.norm(np.diff(img, axis=0), axis=1), 1.0, atol=1e-3)


def test_tissue_files(tmp_path):
    t = sm.TISSUES["soft-hard"]
    path = tmp_path / "t.json"
    path.write_text(json.dumps(t.to_dict()))
    assert sm.load_physical_tissue(path) == t
    assert sm.load_physical_tissue("soft") is sm.TISSUES["soft"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"layers": [{"name": "x", "distributed_load_n_per_mm": -1,
                                           "foundation_n_per_mm2": 0, "bevel_force_n": 0}]}))
    with pytest.raises(InputFileError, match="bad.json"):
        sm.load_physical_tissue(bad)
    with pytest.raises(InputFileError, match="no such physical tissue file"):
        sm.load_physical_tissue(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{")
    with pytest.raises(InputFileError, match="junk.json"):
        sm.load_physical_tissue(tmp_path / "junk.json")


def test_bad_depth():
    with pytest.raises(NeedleShapeError):
        sm.solve_rod(NEEDLE.stiffness, -1.0)
    with pytest.raises(NeedleShapeError):
        sm.simulate_insertion(NEEDLE, sm.TISSUES["soft"], 500.0)


def test_uncalibrated_needle_cannot_be_simulated():
    from dataclasses import replace

    bare = replace(NEEDLE, calibration=np.zeros_like(NEEDLE.calibration), calibrated=False)
    with pytest.raises(NeedleShapeError, match="no calibration"):
        sm.simulate_trials(bare, sm.TISSUES["soft"], 90.0, 1, np.random.default_rng(0))
    with pytest.raises(NeedleShapeError, match="no calibration"):
        sm.miscalibrate(bare, np.random.default_rng(0))
