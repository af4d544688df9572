"""The guide's give (needleshape.entry): the base's tilt, and the guide's stiffness fitted to imaged insertions."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from needleshape import bayesian as bz
from needleshape import entry
from needleshape import simulate as sm
from needleshape.cli import main
from needleshape.errors import InputFileError, NeedleShapeError
from needleshape.evaluate import Truth, write_truth
from needleshape.needle import example_needle


def test_tilt_is_a_rigid_turn_about_the_insertion_point():
    rng = np.random.default_rng(0)
    pos = np.cumsum(rng.normal(size=(20, 3)), axis=0)
    pos[0] = (1.0, -2.0, 0.5)
    frames = Rotation.random(20, random_state=1).as_matrix()
    v = np.array([0.01, -0.02, 0.005])
    p, f = entry.tilt_shape(pos, frames, v)
    turn = Rotation.from_rotvec(v).as_matrix()
    np.testing.assert_allclose(p, pos[0] + (pos - pos[0]) @ turn.T, atol=1e-12)
    np.testing.assert_allclose(f, turn @ frames, atol=1e-14)
    np.testing.assert_allclose(entry.tilt_rotation(np.zeros(3)), np.eye(3))
    big = np.array([0.0, 2.5, 0.0])  # Rodrigues holds at any angle
    np.testing.assert_allclose(entry.tilt_rotation(big), Rotation.from_rotvec(big).as_matrix(), atol=1e-14)
    # the base moment is R(0) (EI w1, EI w2, 0): the torsion carries none of it
    w = np.array([[2e-3, -1e-3, 5.0]])
    m = entry.base_moment(frames[:1], w, [10.0, 20.0, 7.0])
    np.testing.assert_allclose(m, frames[0] @ np.array([0.02, -0.02, 0.0]))


def _rigid_shapes(n, depths, kappas, theta0=0.0, out_of_plane=0.3):
    out = []
    for depth, kappa in zip(depths, kappas):
        y = np.tile([kappa, out_of_plane * kappa], (n.n_aa, 1))
        out.append(bz.bayesian_shape(n, y, depth, theta0_deg=theta0))
    return out


@pytest.mark.parametrize("in_plane", [True, False])
def test_the_fit_recovers_a_tilt_it_can_express_exactly(in_plane):
    # truth = the rigid-hold shapes turned by c m(0) and a theta0 offset: the fit returns c and the offset, the
    # jackknife's sd is round-off, and nothing is left over
    n = example_needle()
    shapes = _rigid_shapes(n, [60.0, 80.0, 95.0, 110.0, 120.0], [1e-3, -2e-3, 3e-3, 1.5e-3, -0.5e-3])
    c, offset = 1 / 2500.0, math.radians(0.4)
    truths = []
    for s in shapes:
        m = entry.base_moment(s.frames, s.curvature, n.stiffness)
        p, _ = entry.tilt_shape(s.positions_mm, s.frames, c * m + offset * np.array([1.0, 0.0, 0.0]))
        truths.append(Truth(p[::10, [2, 1]] if in_plane else p[::10]))
    fit = entry.fit_entry_stiffness(shapes, truths, n.stiffness, fit_theta0=True)
    assert fit.stiffness_nmm_per_rad == pytest.approx(2500.0, rel=1e-5)
    assert fit.theta0_offset_deg == pytest.approx(0.4, rel=1e-5)
    assert fit.compliance_jackknife_sd_rad_per_nmm < 1e-4 * c and fit.rms_after_mm < 1e-5 < 0.1 < fit.rms_before_mm
    # the sd adds the shapes' own error in the base's angle, which the trials share and the jackknife cannot see
    assert fit.compliance_sd_rad_per_nmm == pytest.approx(
        math.hypot(fit.compliance_jackknife_sd_rad_per_nmm, entry.MODEL_LENGTH_MM / n.stiffness[0]))
    assert fit.n_trials == 5 and fit.n_points == sum(len(t.points_mm) for t in truths) and not fit.rigid
    np.testing.assert_allclose(fit.tilt_deg, [math.degrees(c * np.linalg.norm(entry.base_moment(s.frames, s.curvature,
                                                                                               n.stiffness)))
                                              for s in shapes], rtol=1e-5)
    assert "entry stiffness 2500" in fit.summary() and "theta0 offset +0.400" in fit.summary()
    # the rigid truth: no give, said so
    rigid = entry.fit_entry_stiffness(shapes, [Truth(s.positions_mm[::10]) for s in shapes], n.stiffness)
    assert rigid.rigid and abs(rigid.compliance_rad_per_nmm) < 1e-12 and math.isinf(rigid.stiffness_nmm_per_rad)
    assert math.isnan(rigid.theta0_offset_deg) and "no give" in rigid.summary() and not rigid.significant
    assert fit.significant


def _simulated_trials(k, depths, seed=0, noise_mm=0.05):
    """Model A's rod in soft tissue held by a guide of rotational stiffness k, with image truth and readings."""
    from dataclasses import replace

    n = example_needle()
    n = replace(n, reference_wavelengths_nm=sm.default_reference_wavelengths(n))
    rng = np.random.default_rng(seed)
    out = []
    for depth in depths:
        ins = sm.sample_insertion(sm.TISSUES["soft"], rng)
        rod = sm.simulate_insertion(n, sm.TISSUES["soft"], depth, ins, entry=sm.CompliantEntry(k))
        kappa = sm.grating_curvatures(rod, n, grating_length_mm=5.0)
        w, t = sm.fbg_samples(n, kappa, rng, reference_nm=n.reference_wavelengths_nm, n_samples=50, noise_pm=1.0)
        out.append((rod, ins, w, t, sm.image_truth(rod, rng, noise_mm=noise_mm)))
    return n, out


def test_the_fit_finds_the_simulated_guides_stiffness_within_its_sd():
    # model A's rod held by an elastic guide (truth model F's entry, no push): the default method's rigid-hold
    # shapes against image truth give k back within 3 sd, and the tilted shapes are closer to the truth
    k = 3000.0
    depths = [60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0, 90.0]
    n, trials = _simulated_trials(k, depths)
    shapes, truths = [], []
    for (rod, ins, w, t, truth), depth in zip(trials, depths):
        shapes.append(bz.bayesian_shape(n, fbg_mean(n, w), depth, theta0_deg=math.degrees(ins.theta0_rad),
                                        noise_pm=1.0 / math.sqrt(len(w))))
        truths.append(Truth(truth))
    fit = entry.fit_entry_stiffness(shapes, truths, n.stiffness)
    assert abs(fit.compliance_rad_per_nmm - 1 / k) < 3 * fit.compliance_sd_rad_per_nmm
    assert fit.compliance_sd_rad_per_nmm < 0.35 / k  # a useful calibration from 8 insertions
    assert fit.rms_after_mm < 0.7 * fit.rms_before_mm
    # the fitted guide makes the default's tips closer to the truth's
    before = after = 0.0
    for (rod, ins, w, t, _), s, depth in zip(trials, shapes, depths):
        told = bz.bayesian_shape(n, fbg_mean(n, w), depth, theta0_deg=math.degrees(ins.theta0_rad),
                                 noise_pm=1.0 / math.sqrt(len(w)), entry_stiffness_nmm_per_rad=fit.stiffness_nmm_per_rad,
                                 entry_stiffness_sd_nmm_per_rad=fit.stiffness_sd_nmm_per_rad)
        before += np.linalg.norm(s.tip_mm - rod.tip_mm)
        after += np.linalg.norm(told.tip_mm - rod.tip_mm)
    assert after < 0.6 * before


def fbg_mean(n, w):
    from needleshape import fbg

    return fbg.CurvatureDecoder(n)(w.mean(axis=0))


def test_a_rigid_guide_shows_no_give():
    n, trials = _simulated_trials(math.inf, [60.0, 80.0, 100.0, 120.0, 90.0], seed=1)
    shapes = [bz.bayesian_shape(n, fbg_mean(n, w), rod.depth_mm, theta0_deg=math.degrees(ins.theta0_rad))
              for rod, ins, w, t, _ in trials]
    fit = entry.fit_entry_stiffness(shapes, [Truth(tr) for *_, tr in trials], n.stiffness)
    # no give within 3 sd
    assert abs(fit.compliance_rad_per_nmm) < 3 * fit.compliance_sd_rad_per_nmm + 1e-6


def test_the_fit_refuses_what_says_nothing_of_the_give():
    n = example_needle()
    shapes = _rigid_shapes(n, [60.0, 80.0, 100.0], [1e-3, 2e-3, 3e-3])
    truths = [Truth(s.positions_mm[::10]) for s in shapes]
    with pytest.raises(NeedleShapeError, match="at least 3"):
        entry.fit_entry_stiffness(shapes[:2], truths[:2], n.stiffness)
    with pytest.raises(NeedleShapeError, match="one truth per trial"):
        entry.fit_entry_stiffness(shapes, truths[:2], n.stiffness)
    with pytest.raises(NeedleShapeError, match="stiffness"):
        entry.fit_entry_stiffness(shapes, truths, [1.0, -1.0, 1.0])
    straight = _rigid_shapes(n, [60.0, 80.0, 100.0], [0.0, 0.0, 0.0])
    with pytest.raises(NeedleShapeError, match="straight shafts"):
        entry.fit_entry_stiffness(straight, [Truth(s.positions_mm[::10]) for s in straight], n.stiffness)
    # in-plane bending at one curvature: the give and a theta0 offset turn the shaft the same way
    same = _rigid_shapes(n, [90.0] * 3, [2e-3] * 3, out_of_plane=0.0)
    with pytest.raises(NeedleShapeError, match="singular"):
        entry.fit_entry_stiffness(same, [Truth(s.positions_mm[::10]) for s in same], n.stiffness, fit_theta0=True)
    bad = shapes[0]
    from dataclasses import replace

    nan = replace(bad, positions_mm=np.full_like(bad.positions_mm, np.nan))
    with pytest.raises(NeedleShapeError, match="trial 1: the shape is not finite"):
        entry.fit_entry_stiffness([nan, *shapes[1:]], truths, n.stiffness)


def _write_trials(tmp_path, k, depths, seed=0):
    n, trials = _simulated_trials(k, depths, seed=seed)
    from needleshape import fbg

    rows = ["fbg,truth,depth_mm,theta0_deg"]
    for i, ((rod, ins, w, t, truth), depth) in enumerate(zip(trials, depths)):
        fbg.write_interrogator_log(tmp_path / f"fbg_{i}.txt", w, time_s=t)
        write_truth(tmp_path / f"truth_{i}.csv", truth)
        rows.append(f"fbg_{i}.txt,truth_{i}.csv,{depth:g},{math.degrees(ins.theta0_rad):.9g}")
    manifest = tmp_path / "trials.csv"
    manifest.write_text("\n".join(rows) + "\n")
    needle = tmp_path / "needle.json"
    n.save(needle)
    return manifest, needle


def test_calibrate_entry_cli(tmp_path, capsys):
    manifest, needle = _write_trials(tmp_path, 3000.0, [60.0, 80.0, 100.0, 120.0, 90.0, 70.0])
    out = tmp_path / "entry.json"
    assert main(["calibrate", "entry", str(manifest), "--needle", str(needle), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    k, sd = doc["entry_stiffness_nmm_per_rad"], doc["entry_stiffness_sd_nmm_per_rad"]
    assert abs(1 / k - 1 / 3000.0) < 3 * doc["compliance_sd_rad_per_nmm"]
    assert f"--entry-stiffness {k:.4g} --entry-stiffness-sd {sd:.2g}" in text and doc["n_trials"] == 6
    assert "| line |" in text and len(doc["tilt_deg"]) == 6
    # nothing the user gave is overwritten: the JSON may not be an input
    before = manifest.read_bytes()
    assert main(["calibrate", "entry", str(manifest), "--needle", str(needle), "--json", str(manifest)]) == 2
    assert manifest.read_bytes() == before
    err = capsys.readouterr().err
    assert err.count("\n") == 1


@pytest.mark.parametrize("body, message", [
    ("", "empty"),
    ("fbg,truth\nf.txt,t.csv\n", "no depth_mm"),
    ("fbg,truth,depth_mm,depth_mm\n", "more than once"),
    ("fbg,truth,depth_mm\nmissing.txt,t.csv,90\n", "recording missing.txt not found"),
    ("fbg,truth,depth_mm\nf.txt,nope.csv,90\n", "truth nope.csv not found"),
    ("fbg,truth,depth_mm\nf.txt,t.csv,-3\n", "depth_mm must be in"),
    ("fbg,truth,depth_mm\nf.txt,t.csv,abc\n", "is not a number"),
    ("fbg,truth,depth_mm\nf.txt,t.csv,nan\n", "not a finite number"),
    ("fbg,truth,depth_mm,theta0_deg\nf.txt,t.csv,90,400\n", "theta0_deg must be in"),
    ("fbg,truth,depth_mm\nf.txt,t.csv,90,extra\n", "more values"),
    ("fbg,truth,depth_mm\n,t.csv,90\n", "no fbg file"),
    ("fbg,truth,depth_mm\n\n", "no trials"),
])
def test_a_bad_manifest_is_one_clear_line(tmp_path, capsys, body, message):
    (tmp_path / "f.txt").write_text("x")
    (tmp_path / "t.csv").write_text("z_mm,y_mm\n0,0\n1,0\n")
    manifest = tmp_path / "m.csv"
    manifest.write_text(body)
    with pytest.raises(InputFileError, match=message):
        entry.read_trials_manifest(manifest)
    for command in ("entry", "error-bar"):  # both read this manifest
        assert main(["calibrate", command, str(manifest), "--needle", str(tmp_path / "f.txt")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err


def test_a_bad_trial_names_its_manifest_line(tmp_path, capsys):
    manifest, needle = _write_trials(tmp_path, 3000.0, [60.0, 80.0, 100.0])
    (tmp_path / "fbg_1.txt").write_text("not an interrogator log\n")
    assert main(["calibrate", "entry", str(manifest), "--needle", str(needle)]) == 2
    err = capsys.readouterr().err
    assert "trials.csv line 3" in err and err.count("\n") == 1


@settings(max_examples=150, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("fbg,truthdepth_mm0123456789.-\n\"\r t.csvxnaie")), max_size=200))
def test_manifest_parser_fuzz(tmp_path_factory, text):
    # any text: a list of trials or one InputFileError, never another exception
    d = tmp_path_factory.mktemp("fuzz")
    (d / "t.csv").write_text("z_mm,y_mm\n0,0\n1,0\n")
    (d / "f.txt").write_text("x")
    p = d / "m.csv"
    p.write_text(text)
    try:
        trials = entry.read_trials_manifest(p)
    except InputFileError:
        return
    assert trials and all(t.depth_mm > 0 for t in trials)


def test_simulate_writes_a_guide_that_calibrate_entry_measures(tmp_path, capsys):
    # the two commands a user can try before imaging their own insertions: a simulated guide of 3000 N mm/rad is
    # found within its sd; the rigid hold's trials show no significant give
    for name, extra in (("gives", ["--guide-stiffness", "3000"]), ("rigid", [])):
        assert main(["simulate", "-o", str(tmp_path / name), "--trials", "8", "--samples", "20", *extra]) == 0
        meta = json.loads((tmp_path / name / "simulation.json").read_text())
        assert meta["guide_stiffness_nmm_per_rad"] == (3000.0 if extra else None)
        out = tmp_path / f"{name}.json"
        assert main(["calibrate", "entry", str(tmp_path / name / "entry_trials.csv"), "--needle",
                     str(tmp_path / name / "needle.json"), "--json", str(out)]) == 0
        doc = json.loads(out.read_text())
        if extra:
            assert doc["significant"] and abs(doc["compliance_rad_per_nmm"] - 1 / 3000) < 3 * doc["compliance_sd_rad_per_nmm"]
        else:
            assert not doc["significant"]
    assert "keep the rigid hold" in capsys.readouterr().out
