"""Calibration: jig and beam-theory fits, Table I validation, bad input, the ``calibrate`` CLI.

The real-data tests use the lab's jig calibration of needle 3CH-4AA-0002 in shared/data (found beside
the repository, or through $NEEDLESHAPE_SHARED); they are skipped, saying so, when it is absent.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from needleshape import calibration as cal
from needleshape import fbg
from needleshape.cli import main
from needleshape.errors import CalibrationError, InputFileError, NeedleShapeError
from needleshape.needle import Needle, example_needle, example_needle_path


def _shared_data() -> Path | None:
    candidates = [Path(__file__).resolve().parents[2] / "shared" / "data"]
    env = os.environ.get("NEEDLESHAPE_SHARED")
    if env:
        candidates += [Path(env) / "data", Path(env)]
    for c in candidates:
        if (c / "jig-calibration").is_dir():
            return c
    return None


SHARED = _shared_data()
JIG = SHARED / "jig-calibration" / "3CH-4AA-0002_2021-03-20" if SHARED else None
real = pytest.mark.skipif(JIG is None or not JIG.is_dir(),
                          reason="shared/data/jig-calibration/3CH-4AA-0002_2021-03-20 not found beside the repo "
                                 "nor under $NEEDLESHAPE_SHARED")

#: The refit uses one trial of ~10 with 20-30 samples per groove (the lab used all trials), so it may
#: be somewhat worse than the lab's matrices on some AA: allowed 10 % plus 0.01 1/m of mean vector error.
MARGIN_REL, MARGIN_ABS = 0.10, 0.01


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def lab():
    return Needle.from_file(JIG / "needle_params_3CH-4AA-0002.json")


@pytest.fixture(scope="module")
def manifest():
    return cal.read_manifest(JIG / "manifest.csv")


@pytest.fixture(scope="module")
def refit(manifest, lab):
    return cal.calibrate(manifest, lab)


# ====================================================================== real data
@real
def test_refit_validates_within_lab_margin(manifest, lab, refit):
    meas = cal.load_measurements(manifest, lab, ("validation",))
    new = cal.validate(manifest, refit.needle, label="refit", measurements=meas)
    old = cal.validate(manifest, lab, label="lab", measurements=meas)
    assert {g.bending for g in new.groups} == {"0 deg", "90 deg"}
    assert len(new.groups) == len(old.groups) == 4 * 6
    for aa in (1, 2, 3):
        e_new, e_old = new.mean_vector_error(aa), old.mean_vector_error(aa)
        assert np.isfinite(e_new) and e_new > 0
        assert e_new <= e_old * (1 + MARGIN_REL) + MARGIN_ABS, (aa, e_new, e_old)
    # and both calibrations actually measure something: errors well below the nominal curvatures
    big = [g for g in new.groups if g.nominal_1_per_m == 3.125 and g.aa <= 3]
    assert all(g.vector_error_mean < 0.15 * 3.125 for g in big)


@real
def test_refit_is_close_to_lab_matrices(lab, refit):
    assert refit.fit.n_rows_used.tolist() == [24] * 4
    for aa in (0, 1):  # the base AAs, where one trial suffices
        rel = np.linalg.norm(refit.needle.calibration[aa] - lab.calibration[aa]) / np.linalg.norm(lab.calibration[aa])
        assert rel < 0.05
    # common mode removed: every row orthogonal to (1, 1, 1), as the lab's
    assert np.allclose(refit.needle.calibration.sum(axis=2), 0, atol=1e-9)
    assert np.all(refit.fit.condition_number >= 1) and np.all(refit.fit.condition_number < 3)
    assert np.all((refit.fit.residual_rms_1_per_m > 0) & (refit.fit.residual_rms_1_per_m < 1))


@real
def test_angle_convention_matches_lab(manifest, lab):
    meas = cal.load_measurements(manifest, lab, ("calibration",))
    expected = {0.0: (0, -1), 90.0: (1, 0), 180.0: (0, 1), 270.0: (-1, 0)}
    for m in meas:
        if m.row.curvature_1_per_m != 4.0:
            continue
        kappa = np.einsum("aij,ja->ai", lab.calibration, m.shift_nm)  # 1/m, (n_aa, 2)
        u = np.array(expected[m.row.angle_deg], float)
        along = kappa @ u
        across = kappa @ np.array([-u[1], u[0]])
        assert np.all((along > 3.0) & (along < 5.5)), (m.row.angle_deg, kappa)
        assert np.all(np.abs(across) < 1.0)
    assert cal.infer_angle_convention(manifest, lab)[0] == cal.DEFAULT_ANGLE_CONVENTION
    older = Needle.from_file(JIG / "needle_params_3CH-4AA-0002_older-version.json")
    assert cal.infer_angle_convention(manifest, older)[0] == "+w2,+w1"  # its second row has the other sign


@real
def test_wrong_convention_flips_second_row(manifest, lab):
    flipped = cal.calibrate(manifest, lab, convention="+w2,+w1")
    right = cal.calibrate(manifest, lab)
    assert np.allclose(flipped.needle.calibration[:, 1], -right.needle.calibration[:, 1])
    assert np.allclose(flipped.needle.calibration[:, 0], right.needle.calibration[:, 0])


@real
def test_real_report_formats(manifest, refit):
    rep = cal.validate(manifest, refit.needle, label="refit")
    md = rep.to_markdown()
    assert len(re.findall(r"^\| AA\d \|", md, flags=re.M)) == len(rep.groups) and "Mean vector error per AA" in md
    rows = rep.to_csv().strip().splitlines()
    assert len(rows) == 1 + len(rep.groups) and rows[0].startswith("calibration,aa,")
    g = rep.groups[0]
    assert g.n_samples == 20 and g.n_recordings == 1 and np.isfinite(g.direction_error_std_deg)


# ====================================================================== synthetic jig data
def _truth(needle: Needle) -> np.ndarray:
    p = np.eye(3) - 1.0 / 3.0
    return needle.calibration @ p


def _write_jig(folder: Path, needle: Needle, rows, *, noise=0.0, seed=1, lost=None, n=10) -> Path:
    """rows: (role, angle, k); lost: {row index: (channel, aa, n_samples_lost)} (0-based)."""
    rng = np.random.default_rng(seed)
    ref = 1530.0 + 8.0 * np.arange(needle.n_aa)[None, :] + 0.3 * np.arange(needle.n_channels)[:, None]
    conv = cal.parse_angle_convention()
    lines = ["path,role,angle_deg,curvature_1_per_m,samples"]
    for i, (role, angle, k) in enumerate(rows):
        kappa = np.tile(k * conv.direction(angle), (needle.n_aa, 1)) * 1e-3
        w = fbg.wavelengths_for_curvatures(needle, kappa, ref, rng.normal(0, 0.01))
        w = w[None] + rng.normal(0, noise, (n, *w.shape))
        if lost and i in lost:
            c, a, count = lost[i]
            w[:count, c, a] = 0.0
        fbg.write_interrogator_log(folder / f"r{i:02d}.txt", w)
        lines.append(f"r{i:02d}.txt,{role},{angle:g},{k:g},{n}")
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")
    return folder / "manifest.csv"


def _plan(angles=(0, 90, 180, 270), ks=(1.0, 2.0, 3.0), validation=((0, 1.5), (90, 2.5))):
    rows = []
    for a in angles:
        rows.append(("reference", a, 0.0))
        rows += [("calibration", a, k) for k in ks]
    for a, k in validation:
        rows.append(("validation", a, k))
    return rows


def test_exact_recovery_without_noise(tmp_path):
    needle = example_needle()
    res = cal.calibrate(_write_jig(tmp_path, needle, _plan()), needle)
    assert np.allclose(res.needle.calibration, _truth(needle), atol=1e-8)
    assert np.all(res.fit.residual_rms_1_per_m < 1e-8)
    rep = cal.validate(tmp_path / "manifest.csv", res.needle)
    assert all(g.vector_error_mean < 1e-6 for g in rep.groups)


def test_row_weights_and_aa_weights(tmp_path):
    needle = example_needle()
    man = _write_jig(tmp_path, needle, _plan(), noise=0.002)
    base = cal.calibrate(man, needle)
    # a zero-weight row is ignored, whatever its data says
    text = man.read_text().splitlines()
    text[0] += ",weight"
    text = [text[0]] + [ln + (",0" if i == 2 else ",1") for i, ln in enumerate(text[1:], 1)]
    bad = fbg.read_recording(tmp_path / "r01.txt", 3, 3).wavelengths_nm + 0.5 * np.arange(3)[None, :, None]
    fbg.write_interrogator_log(tmp_path / "r01.txt", bad)
    man.write_text("\n".join(text) + "\n")
    weighted = cal.calibrate(man, needle)
    other = [i for i, m in enumerate(base.measurements) if m.row.line != 3]
    assert weighted.measurements[0].row.weight == 0.0
    unweighted = cal.calibrate(man, needle, use_row_weights=False)
    assert not np.allclose(unweighted.needle.calibration, base.needle.calibration, atol=1e-3)
    ref = cal.fit_calibration_matrices(np.stack([base.measurements[i].shift_nm for i in other]),
                                       np.stack([base.measurements[i].target_1_per_m for i in other]),
                                       n_channels=3)
    assert np.allclose(weighted.needle.calibration, ref.calibration)
    res = cal.calibrate(man, needle, aa_weights="residual")
    assert res.needle.weights.sum() == pytest.approx(1.0)
    assert np.argmax(res.needle.weights) == np.argmin(res.fit.residual_rms_1_per_m)
    res = cal.calibrate(man, needle, aa_weights=[0.5, 0.3, 0.2])
    assert res.needle.weights.tolist() == [0.5, 0.3, 0.2]
    with pytest.raises(CalibrationError, match="AA weights"):
        cal.calibrate(man, needle, aa_weights=[1.0, 2.0])


def test_angle_convention_parsing():
    conv = cal.parse_angle_convention("lab")
    assert np.allclose(conv.direction([0, 90, 180, 270]), [[0, -1], [1, 0], [0, 1], [-1, 0]], atol=1e-12)
    assert np.allclose(conv.direction(45), [np.sqrt(0.5), -np.sqrt(0.5)])
    for bad in ("foo", "+w1,+w1", "+w1,-w1", "+w1", "+w3,+w1"):
        with pytest.raises(CalibrationError, match="angle convention"):
            cal.parse_angle_convention(bad)


# ====================================================================== beam theory
def test_beam_curvature_formula():
    free, d = 100.0, 5.0
    assert cal.beam_curvature(d, free, 0.0) == pytest.approx(3 * d / free**2)
    assert cal.beam_curvature(d, free, free) == pytest.approx(0.0)
    assert cal.beam_curvature(d, free, 40.0) == pytest.approx(3 * d * 60.0 / free**3)
    assert np.isnan(cal.beam_curvature(d, free, -1.0)) and np.isnan(cal.beam_curvature(d, free, free + 1))
    assert cal.beam_curvature(-d, free, 40.0) < 0


def test_beam_example_recovers_truth():
    needle = example_needle()
    truth = Needle.from_file(cal.beam_example_path().parent / "true_needle.json")
    res = cal.calibrate(cal.beam_example_path(), needle)
    assert res.method == "beam" and len(res.measurements) == 12
    rel = np.linalg.norm(res.needle.calibration - truth.calibration, axis=(1, 2)) / np.linalg.norm(truth.calibration, axis=(1, 2))
    assert np.all(rel < 0.02), rel
    # the input's matrices differ from the truth (8 deg, x1.1), so validation must tell them apart
    new = cal.validate(cal.beam_example_path(), res.needle)
    old = cal.validate(cal.beam_example_path(), needle)
    for aa in (1, 2, 3):
        assert new.mean_vector_error(aa) < 0.03
        assert new.mean_vector_error(aa) < 0.5 * old.mean_vector_error(aa)
    assert {g.bending for g in new.groups} == {"xz -5 mm", "xz +8 mm", "yz -5 mm", "yz +8 mm"}


def test_beam_signs_follow_conventions():
    needle = example_needle()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        meas = cal.load_measurements(cal.read_manifest(cal.beam_example_path()), needle, ("calibration",))
    for m in meas:
        d, t = m.row.deflection_mm, m.target_1_per_m
        if m.row.plane == "xz":  # tip towards +x -> omega_2 > 0
            assert np.all(np.sign(t[:, 1]) == np.sign(d)) and np.all(t[:, 0] == 0)
        else:                    # tip towards +y -> omega_1 < 0
            assert np.all(np.sign(t[:, 0]) == -np.sign(d)) and np.all(t[:, 1] == 0)
        # the AA farthest from the tip is closest to the clamp: largest curvature
        assert np.argmax(np.abs(t).sum(axis=1)) == np.argmax(needle.aa_from_tip_mm)


def test_beam_example_is_reproducible(tmp_path):
    shipped = cal.beam_example_path().parent
    cal.make_beam_example(tmp_path)
    names = sorted(p.relative_to(shipped).as_posix() for p in shipped.rglob("*")
                   if p.is_file() and p.suffix in (".txt", ".csv", ".json"))
    assert names == sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    for name in names:
        assert _digest(shipped / name) == _digest(tmp_path / name), name
    assert sum((shipped / n).stat().st_size for n in names) < 200_000


def test_beam_aa_inside_clamp_is_left_out(tmp_path):
    needle = example_needle()  # AAs 70, 26, 11 mm from the tip
    shipped = cal.beam_example_path().parent
    shutil.copytree(shipped / "recordings", tmp_path / "recordings")
    lines = (shipped / "manifest.csv").read_text().splitlines()
    lines[2] = lines[2].replace(",100,", ",50,")  # manifest line 3: AA1 (70 mm from the tip) in the clamp
    (tmp_path / "manifest.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match=r"line 3 .*AA1 left out: it lies inside the clamp"):
        res = cal.calibrate(tmp_path / "manifest.csv", needle)
    assert res.fit.n_rows_used.tolist() == [11, 12, 12]
    assert any("line 3" in n and "AA1" in n for n in res.notes)
    assert np.isnan(res.fit.residuals_1_per_m[0, 0]).all() and np.isfinite(res.fit.residuals_1_per_m[0, 1]).all()


def test_beam_all_rows_inside_clamp_raise(tmp_path):
    needle = example_needle()
    shipped = cal.beam_example_path().parent
    shutil.copytree(shipped / "recordings", tmp_path / "recordings")
    (tmp_path / "manifest.csv").write_text((shipped / "manifest.csv").read_text().replace(",100,", ",50,"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CalibrationError, match="AA1: no usable calibration rows"):
            cal.calibrate(tmp_path / "manifest.csv", needle)


# ====================================================================== bad input
def test_missing_recording_names_the_line(tmp_path):
    man = _write_jig(tmp_path, example_needle(), _plan())
    (tmp_path / "r02.txt").unlink()
    with pytest.raises(InputFileError, match=r"manifest.csv line 4: recording r02.txt not found"):
        cal.read_manifest(man)


def test_angle_without_reference(tmp_path):
    rows = _plan() + [("calibration", 45, 2.0), ("calibration", 45, 3.0)]
    man = _write_jig(tmp_path, example_needle(), rows)
    with pytest.raises(CalibrationError, match=r"line\(s\) 20, 21: no reference recording for 45 deg"):
        cal.calibrate(man, example_needle())


def test_one_axis_angle_set(tmp_path):
    man = _write_jig(tmp_path, example_needle(), _plan(angles=(0, 180), validation=()))
    with pytest.raises(CalibrationError, match="about one axis only"):
        cal.calibrate(man, example_needle())


def test_lost_peaks_warn_and_leave_out(tmp_path):
    needle = example_needle()
    # row 1 (manifest line 3): channel 2 of AA3 lost in every sample; row 5 (line 7): in 4 of 10
    man = _write_jig(tmp_path, needle, _plan(), lost={1: (1, 2, 10), 5: (0, 0, 4)})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = cal.calibrate(man, needle)
    msgs = [str(w.message) for w in caught]
    assert any("line 3" in m and "AA3 left out: a peak is lost in every sample" in m for m in msgs), msgs
    assert any("line 7" in m and "AA1: peaks lost in 4 of 10 samples" in m for m in msgs), msgs
    assert res.fit.n_rows_used.tolist() == [12, 12, 11]
    assert np.allclose(res.needle.calibration, _truth(needle), atol=1e-6)  # no noise: still exact


def test_lost_reference_peak_leaves_its_rows_out(tmp_path):
    needle = example_needle()
    man = _write_jig(tmp_path, needle, _plan(), lost={4: (2, 1, 10)})  # the 90 deg reference, AA2
    with pytest.warns(UserWarning, match=r"AA2 left out: its peak is lost in every sample of the reference \(line 6\)"):
        res = cal.calibrate(man, needle)
    assert res.fit.n_rows_used.tolist() == [12, 9, 12]


def test_lost_peaks_that_leave_an_axis_undetermined(tmp_path):
    needle = example_needle()
    lost = {i: (0, 0, 10) for i in (4, 12)}  # both references across the 90/270 axis lose AA1
    man = _write_jig(tmp_path, needle, _plan(), lost=lost)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CalibrationError, match="AA1: .*one axis only"):
            cal.calibrate(man, needle)


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("calibration,90", "calib,90", 1), "line 7: role 'calib'"),
    (lambda s: s.replace(",90,1,", ",90,x,", 1), "line 7: curvature_1_per_m 'x' is not a number"),
    (lambda s: s.replace(",0,0,", ",0,0.5,", 1), "line 2: a reference must have curvature 0"),
    (lambda s: s.replace("angle_deg", "angle"), "not a calibration manifest"),
    (lambda s: s.splitlines()[0] + "\n", "manifest has no rows"),
])
def test_bad_manifest_values(tmp_path, edit, message):
    man = _write_jig(tmp_path, example_needle(), _plan())
    man.write_text(edit(man.read_text()))
    with pytest.raises(InputFileError, match=message):
        cal.read_manifest(man)


def test_samples_mismatch_warns(tmp_path):
    man = _write_jig(tmp_path, example_needle(), _plan())
    man.write_text(man.read_text().replace(",calibration,0,1,10", ",calibration,0,1,30"))
    with pytest.warns(UserWarning, match="line 3 .*manifest says 30 samples, the recording has 10"):
        cal.calibrate(man, example_needle())


def test_wrong_layout_recording_names_the_line(tmp_path):
    man = _write_jig(tmp_path, example_needle(), _plan())
    lab_like = Needle.from_dict({**example_needle().to_dict(), "n_channels": 4,
                                 "active_areas": [{"distance_from_tip_mm": d, "calibration_1_per_m_per_nm": [[0] * 4] * 2}
                                                  for d in (70.0, 26.0, 11.0)]})
    with pytest.raises(NeedleShapeError, match="manifest.csv line 2 .*expected 12"):
        cal.calibrate(man, lab_like)


def test_validate_uncalibrated_needle(tmp_path):
    man = _write_jig(tmp_path, example_needle(), _plan())
    blank = Needle.from_jhu_dict({k: v for k, v in example_needle().to_jhu_dict().items() if k != "Calibration Matrices"})
    with pytest.raises(CalibrationError, match="no calibration matrices"):
        cal.validate(man, blank)
    # but it can be calibrated, which is the point
    assert cal.calibrate(man, blank).needle.calibrated


# ====================================================================== CLI
def _run(capsys, *argv):
    code = main(["calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


@real
def test_cli_jig_real(tmp_path, capsys):
    needle = JIG / "needle_params_3CH-4AA-0002.json"
    before = _digest(needle)
    out = tmp_path / "new.json"
    code, stdout, err = _run(capsys, "jig", JIG / "manifest.csv", "--needle", needle, "-o", out,
                             "--report", tmp_path / "rep.md", "--csv", tmp_path / "t.csv")
    assert code == 0, err
    assert "| AA1 | 101 | 24 |" in stdout and "Comparison on the same validation rows" in stdout
    written = json.loads(out.read_text())
    original = json.loads(needle.read_text())
    assert list(written) == list(original)  # the lab's format, every key kept, in order
    assert written["weights"] == original["weights"]
    assert written["Calibration Matrices"] != original["Calibration Matrices"]
    assert _digest(needle) == before
    assert (tmp_path / "rep.md").read_text().startswith("Calibration (jig")
    table = (tmp_path / "t.csv").read_text().splitlines()
    assert len(table) == 1 + 2 * 24  # new fit and input, 24 groups each
    assert Needle.from_file(out).calibration.shape == (4, 2, 3)


@real
def test_cli_refuses_to_overwrite_input(tmp_path, capsys):
    copy = tmp_path / "needle.json"
    shutil.copy(JIG / "needle_params_3CH-4AA-0002.json", copy)
    before = _digest(copy)
    code, _, err = _run(capsys, "jig", JIG / "manifest.csv", "--needle", copy, "-o", copy)
    assert code == 2 and err.count("\n") == 1 and "refusing to overwrite an input" in err
    assert _digest(copy) == before


@real
def test_cli_validate_compare(tmp_path, capsys):
    code, stdout, err = _run(capsys, "validate", JIG / "manifest.csv", "--needle", JIG / "needle_params_3CH-4AA-0002.json",
                             "--compare", JIG / "needle_params_3CH-4AA-0002_older-version.json", "--csv", tmp_path / "v.csv")
    assert code == 0, err
    assert stdout.count("Validation of") == 2 and "B mean vector error" in stdout
    assert len((tmp_path / "v.csv").read_text().splitlines()) == 1 + 48


def test_cli_beam_example(tmp_path, capsys):
    out = tmp_path / "beam.json"
    code, stdout, err = _run(capsys, "beam", cal.beam_example_path(), "--needle", example_needle_path(), "-o", out,
                             "--format", "jhu", "--aa-weights", "residual")
    assert code == 0, err
    d = json.loads(out.read_text())
    assert "Calibration Matrices" in d and sum(d["weights"].values()) == pytest.approx(1.0)
    code, stdout, err = _run(capsys, "beam", cal.beam_example_path(), "--needle", example_needle_path(),
                             "-o", tmp_path / "own.json")
    assert code == 0 and json.loads((tmp_path / "own.json").read_text())["format"] == "needleshape-needle"


def test_cli_errors_are_one_line(tmp_path, capsys):
    man = _write_jig(tmp_path, example_needle(), _plan())
    (tmp_path / "r02.txt").unlink()
    out = tmp_path / "new.json"
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", out)
    assert code == 2 and err.count("\n") == 1 and "line 4: recording r02.txt not found" in err
    assert not out.exists()
    code, _, err = _run(capsys, "beam", man, "--needle", example_needle_path(), "-o", out)
    assert code == 2 and err.count("\n") == 1  # a missing recording or the wrong method: one line either way
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", tmp_path / "no" / "x.json")
    assert code == 2 and err.count("\n") == 1
    (tmp_path / "r02.txt").write_text((tmp_path / "r01.txt").read_text())
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", out,
                        "--report", tmp_path / "rep.md", "--csv", tmp_path / "no" / "t.csv")
    assert code == 2 and "output folder" in err and not out.exists() and not (tmp_path / "rep.md").exists()


def test_cli_wrong_method_and_bad_options(tmp_path, capsys):
    man = _write_jig(tmp_path, example_needle(), _plan())
    out = tmp_path / "new.json"
    code, _, err = _run(capsys, "beam", man, "--needle", example_needle_path(), "-o", out)
    assert code == 2 and "a jig manifest; use 'calibrate jig'" in err and not out.exists()
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", out, "--angles", "x")
    assert code == 2 and "angle convention 'x'" in err and not out.exists()
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", out,
                        "--plot", tmp_path / "nope" / "deeper")  # one level is created, not a tree
    assert code == 2 and "does not exist" in err and not out.exists() and not (tmp_path / "nope").exists()
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", man)
    assert code == 2 and "refusing to overwrite" in err
    code, _, err = _run(capsys, "validate", man, "--needle", example_needle_path(), "--csv", man)
    assert code == 2 and "refusing to overwrite" in err


def test_cli_warnings_go_to_stderr(tmp_path, capsys):
    man = _write_jig(tmp_path, example_needle(), _plan(), lost={1: (1, 2, 10)})
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", tmp_path / "n.json")
    assert code == 0
    assert "warning: manifest.csv line 3 (r01.txt): AA3 left out" in err and "Traceback" not in err


def test_cli_plot(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    man = _write_jig(tmp_path, example_needle(), _plan(), noise=0.002)
    code, _, err = _run(capsys, "jig", man, "--needle", example_needle_path(), "-o", tmp_path / "n.json", "--plot", tmp_path)
    assert code == 0, err
    png = tmp_path / "calibration_jig_shifts.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_validation_decodes_like_fbg_curvatures(tmp_path):
    needle = example_needle()
    man = _write_jig(tmp_path, needle, _plan(), noise=0.003)
    m = cal.load_measurements(cal.read_manifest(man), needle, ("validation",))[0]
    rep = cal.validate(man, needle, measurements=[m])
    per_sample = np.stack([fbg.curvatures(needle, s, m.reference_nm) for s in m.wavelengths_nm]) * 1e3
    for g in rep.groups:
        assert np.allclose(g.measured_mean_1_per_m, per_sample[:, g.aa - 1].mean(axis=0))
        err = np.linalg.norm(per_sample[:, g.aa - 1] - m.target_1_per_m[g.aa - 1], axis=1)
        assert g.vector_error_mean == pytest.approx(err.mean()) and g.vector_error_std == pytest.approx(err.std(ddof=1))


def test_multicore_needle_with_central_core(tmp_path):
    # 4 channels, channel 1 the central core: 3 compensated channels but only 2 bending directions
    d = example_needle().to_dict()
    rng = np.random.default_rng(3)
    d.update(n_channels=4, central_core_channel=1)
    for aa in d["active_areas"]:
        aa["calibration_1_per_m_per_nm"] = rng.normal(0, 2, (2, 3)).tolist()
    mcf = Needle.from_dict(d)
    man = _write_jig(tmp_path, mcf, _plan())
    res = cal.calibrate(man, mcf)
    # exact on the directions bending excites: every validation curvature decoded without error
    rep = cal.validate(man, res.needle)
    assert all(g.vector_error_mean < 1e-6 for g in rep.groups)
    assert res.needle.calibration.shape == (3, 2, 3) and np.all(np.isfinite(res.fit.condition_number))
    # minimum norm: C's rows lie in the span of the shifts the calibration rows produced
    for a in range(3):
        shifts = np.stack([m.shift_nm[:, a] for m in res.measurements])
        span = np.linalg.pinv(shifts) @ shifts
        assert np.linalg.matrix_rank(shifts, tol=1e-9) == 2
        assert np.allclose(res.needle.calibration[a] @ span, res.needle.calibration[a], atol=1e-8)


def test_set_column_pairs_references(tmp_path):
    needle = example_needle()
    man = _write_jig(tmp_path, needle, _plan())
    # a second, different reference at 0 deg (another set), right after set A's own one
    other = fbg.read_recording(tmp_path / "r00.txt", 3, 3).wavelengths_nm + np.array([0.2, -0.1, -0.1])[None, :, None]
    fbg.write_interrogator_log(tmp_path / "refB.txt", other)
    lines = man.read_text().splitlines()
    lines.insert(2, "refB.txt,reference,0,0,10")
    plain = tmp_path / "plain.csv"
    plain.write_text("\n".join(lines) + "\n")
    with_set = tmp_path / "sets.csv"
    tagged = [lines[0] + ",set"] + [ln + (",B" if ln.startswith("refB") else ",A") for ln in lines[1:]]
    with_set.write_text("\n".join(tagged) + "\n")
    exact = _truth(needle)
    assert not np.allclose(cal.calibrate(plain, needle).needle.calibration, exact, atol=1e-3)  # paired with refB
    res = cal.calibrate(with_set, needle)
    assert np.allclose(res.needle.calibration, exact, atol=1e-8)
    assert {m.reference_row.path.name for m in res.measurements if m.row.angle_deg == 0} == {"r00.txt"}
