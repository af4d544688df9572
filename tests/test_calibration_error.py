"""The needle's calibration error: the own format's ``calibration_error`` key, and the figures the
calibration command derives from its residuals and its validation (docs/calibration.md).

Real-data tests use the lab's jig calibration of 3CH-4AA-0002 in shared/data (skipped, saying so,
when it is absent); the derivations are checked on simulated calibrations with known errors.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from _cli import run
from _fuzz import shared_data
from needleshape import calibration as cal
from needleshape import fbg
from needleshape.errors import CalibrationError as CalibrationFailed
from needleshape.errors import EstimationError, NeedleFileError
from needleshape.needle import CalibrationError, Needle, example_needle, example_needle_path

DATA = shared_data()
JIG = DATA / "jig-calibration" / "3CH-4AA-0002_2021-03-20" if DATA else None
real = pytest.mark.skipif(JIG is None or not JIG.is_dir(), reason="shared/data/jig-calibration not found")
FIGURES = CalibrationError(scale=0.05, angle_deg=0.5, common_angle_deg=1.5, floor_per_mm=4e-5, source="a test")


# ====================================================================== the file key
def test_round_trip_own_format(tmp_path):
    needle = replace(example_needle(), calibration_error=FIGURES)
    d = needle.to_dict()
    assert d["calibration_error"] == {"scale": 0.05, "angle_deg": 0.5, "common_angle_deg": 1.5,
                                      "floor_per_m": 0.04, "source": "a test"}  # 1/m in the file
    needle.save(tmp_path / "n.json")
    back = Needle.from_file(tmp_path / "n.json")
    assert back.calibration_error == FIGURES and back.calibration_error.floor_per_mm == 4e-5
    back.save(tmp_path / "again.json")
    assert (tmp_path / "again.json").read_bytes() == (tmp_path / "n.json").read_bytes()
    # a figure of 17 digits keeps 12 in the file, and the file's number then round-trips exactly
    odd = replace(needle, calibration_error=replace(FIGURES, floor_per_mm=1 / 3 * 1e-4))
    first = Needle.from_dict(json.loads(json.dumps(odd.to_dict())))
    assert first.calibration_error.floor_per_mm == pytest.approx(1 / 3 * 1e-4, rel=1e-11)
    assert Needle.from_dict(json.loads(json.dumps(first.to_dict()))).calibration_error == first.calibration_error


def test_absent_key_leaves_files_as_they_were():
    path = cal.beam_example_path().parent / "true_needle.json"  # written by Needle.to_dict
    needle = Needle.from_file(path)
    assert needle.calibration_error is None
    assert json.dumps(needle.to_dict(), indent=2) + "\n" == path.read_text()  # no key added to a file without one
    assert "calibration_error" not in example_needle().to_dict()
    null = Needle.from_dict(needle.to_dict() | {"calibration_error": None})
    assert null.calibration_error is None


def _lab_files() -> list[Path]:
    if DATA is None:
        return []
    return sorted((DATA / "needles").glob("*.json")) + sorted((DATA / "jig-calibration").glob("*/*.json"))


@pytest.mark.skipif(not _lab_files(), reason="shared/data not found")
def test_lab_files_round_trip_key_for_key():
    for f in _lab_files():
        original = json.loads(f.read_text())
        needle = Needle.from_file(f)
        assert needle.calibration_error is None
        for n in (needle, replace(needle, calibration_error=FIGURES)):
            out = n.to_jhu_dict()
            assert out == original and list(out) == list(original), f.name  # the lab's format has no such key


def test_constructed_in_code_raises_estimation_error():
    for bad in ({"scale": -0.1}, {"scale": math.nan}, {"angle_deg": 91.0}, {"common_angle_deg": math.inf},
                {"floor_per_mm": 0.2}, {"floor_per_mm": "3e-5"}, {"scale": True}, {"source": 3}):
        with pytest.raises(EstimationError, match="calibration error: "):
            CalibrationError(**bad)
    with pytest.raises(NeedleFileError, match="calibration_error must be a needle.CalibrationError"):
        replace(example_needle(), calibration_error={"scale": 0.03})


def test_hostile_file_values_name_file_and_key(tmp_path):
    good = replace(example_needle(), calibration_error=FIGURES).to_dict()
    for key, value in [("scale", math.nan), ("scale", -1.0), ("angle_deg", 1e308), ("floor_per_m", 101.0),
                       ("common_angle_deg", "1.5"), ("floor_per_m", False)]:
        f = tmp_path / "n.json"
        d = json.loads(json.dumps(good))
        d["calibration_error"][key] = value
        f.write_text(json.dumps(d))  # NaN as JSON's NaN token
        with pytest.raises(NeedleFileError) as info:
            Needle.from_file(f)
        msg = str(info.value)
        assert msg.startswith(str(f)) and f"'calibration_error' > '{key}'" in msg and "\n" not in msg, msg


def test_new_matrices_drop_the_old_error():
    needle = replace(example_needle(), calibration_error=FIGURES)
    assert needle.with_calibration(needle.calibration).calibration_error is None
    assert needle.with_calibration(needle.calibration, calibration_error=FIGURES).calibration_error == FIGURES


# ====================================================================== the floor, from the residuals
def _simulated_rows(rng, needle, sigma_1_per_m, ks=(0.5, 1.0, 1.6, 2.0, 2.5, 3.2)):
    """Jig rows at 0/90/180/270 deg whose true curvature scatters by sigma (per component) about the
    nominal one (placement scatter): shifts through the needle's exact map, fitted on the nominal."""
    conv = cal.parse_angle_convention()
    nominal = np.array([k * conv.direction(a) for a in (0, 90, 180, 270) for k in ks])  # (n, 2)
    pinv = np.stack([np.linalg.pinv(c) for c in needle.calibration])  # (n_aa, n_cal, 2): shift per 1/m
    true = nominal[:, None, :] + rng.normal(0.0, sigma_1_per_m, (len(nominal), needle.n_aa, 2))
    shifts = np.einsum("acj,naj->nca", pinv, true)
    targets = np.broadcast_to(nominal[:, None, :], true.shape).copy()
    return shifts, targets, pinv


def test_floor_is_the_residual_hand_computation():
    needle = example_needle()
    shifts, targets, _ = _simulated_rows(np.random.default_rng(3), needle, 0.05)
    fit = cal.fit_calibration_matrices(shifts, targets, n_channels=3)
    err = cal.estimate_calibration_error(fit)
    n = shifts.shape[0]
    # by hand from the residual vectors: per AA sum |r|^2 / n rows / (n - 2), averaged over the AAs
    per_aa = [np.sum(fit.residuals_1_per_m[:, a, :] ** 2) / n / (n - 2) for a in range(needle.n_aa)]
    assert err.floor_per_mm * 1e3 == pytest.approx(math.sqrt(np.mean(per_aa)), rel=1e-12)
    # and a single placement's scatter (the residual RMS per component) is sqrt(n/2) times larger
    rms_component = np.sqrt(np.mean(fit.residual_rms_1_per_m**2) / 2)
    assert rms_component / (err.floor_per_mm * 1e3) == pytest.approx(math.sqrt((n - 2) / 2), rel=1e-12)
    assert (err.scale, err.angle_deg, err.common_angle_deg) == cal.STATED_CALIBRATION_ERROR["jig"]
    assert "floor_per_m from the fit residuals" in err.source and "stated jig figures" in err.source


def test_floor_matches_the_fitted_matrices_actual_error():
    """Over many simulated calibrations, the floor is the RMS error of the fitted matrices' curvature
    at the calibration's curvatures (per component), not the single placement's scatter."""
    needle = example_needle()
    rng = np.random.default_rng(11)
    sigma = 0.08
    actual2, floor2 = [], []
    for _ in range(300):
        shifts, targets, pinv = _simulated_rows(rng, needle, sigma)
        fit = cal.fit_calibration_matrices(shifts, targets, n_channels=3)
        clean = np.einsum("acj,naj->nca", pinv, targets)  # the shifts of the nominal curvatures
        error = np.einsum("aic,nca->nai", fit.calibration, clean) - targets
        actual2.append(np.mean(error**2))
        floor2.append((cal.estimate_calibration_error(fit).floor_per_mm * 1e3) ** 2)
    n = shifts.shape[0]
    assert np.mean(floor2) == pytest.approx(np.mean(actual2), rel=0.08)
    assert np.mean(actual2) == pytest.approx(2 * sigma**2 / n, rel=0.08)  # sigma^2 * 2 parameters / n rows


def test_an_aa_on_two_rows_falls_back_to_the_stated_floor():
    fit = cal.MatrixFit(np.zeros((1, 2, 3)), np.zeros((2, 1, 2)), np.zeros(1), np.ones(1), np.array([2]))
    err = cal.estimate_calibration_error(fit)
    assert err.floor_per_mm == cal.STATED_FLOOR_PER_M / 1e3 and "leaves no residual" in err.source


def test_a_fit_that_does_not_hold_is_an_error():
    fit = cal.MatrixFit(np.zeros((1, 2, 3)), np.zeros((10, 1, 2)), np.array([1e3]), np.ones(1), np.array([10]))
    with pytest.raises(CalibrationFailed, match="residual floor"):
        cal.estimate_calibration_error(fit)
    with pytest.raises(CalibrationFailed, match="calibration method"):
        cal.estimate_calibration_error(fit, method="guess")


# ====================================================================== scale and angle, from a validation
def _jig_folder(folder: Path, needle: Needle, *, scale=1.0, turn_deg=0.0, noise=0.0, seed=2) -> Path:
    """Calibration rows exact; validation rows bend the needle by ``scale`` x their nominal
    curvature, turned by ``turn_deg`` (a groove seated deeper, the needle turned in the holder)."""
    rng = np.random.default_rng(seed)
    ref = 1530.0 + 8.0 * np.arange(needle.n_aa)[None, :] + 0.3 * np.arange(needle.n_channels)[:, None]
    conv = cal.parse_angle_convention()
    rows = []
    for a in (0, 90, 180, 270):
        rows += [("reference", a, 0.0)] + [("calibration", a, k) for k in (1.0, 2.0, 3.0)]
    rows += [("validation", 0, 1.5), ("validation", 0, 3.0), ("validation", 90, 2.5)]
    lines = ["path,role,angle_deg,curvature_1_per_m"]
    t = math.radians(turn_deg)
    turn = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    for i, (role, angle, k) in enumerate(rows):
        u = conv.direction(angle)
        if role == "validation":
            u = scale * turn @ u
        kappa = np.tile(k * u, (needle.n_aa, 1)) * 1e-3
        w = fbg.wavelengths_for_curvatures(needle, kappa, ref)
        w = w[None] + rng.normal(0, noise, (5, *w.shape))
        fbg.write_interrogator_log(folder / f"r{i:02d}.txt", w)
        lines.append(f"r{i:02d}.txt,{role},{angle:g},{k:g}")
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")
    return folder / "manifest.csv"


@pytest.mark.parametrize("scale, turn_deg", [(1.05, 2.0), (0.96, -0.5)])
def test_validation_gives_the_scale_and_angle_it_shows(tmp_path, scale, turn_deg):
    needle = example_needle()
    man = _jig_folder(tmp_path, needle, scale=scale, turn_deg=turn_deg)
    res = cal.calibrate(man, needle)
    assert res.needle.calibration_error.floor_per_mm < 1e-9  # exact calibration rows
    res = res.with_validation(cal.validate(man, res.needle, label="sim"))
    err = res.needle.calibration_error
    # every group errs by (scale - 1) of its curvature and by turn_deg: the k-weighted RMS is just that
    assert err.scale == pytest.approx(abs(scale - 1.0), rel=1e-6)
    assert err.angle_deg == pytest.approx(max(abs(turn_deg), cal.MIN_VALIDATED_ANGLE_DEG), rel=1e-6)
    assert err.common_angle_deg == cal.STATED_CALIBRATION_ERROR["jig"][2]
    assert "from the validation (9 groups of sim" in err.source and err.source.startswith("needleshape calibrate jig, manifest.csv")
    assert res.validation is not None
    assert f"scale {100 * abs(scale - 1):.2f} %" in res.error_markdown()


def test_validation_figures_are_not_below_their_minimums(tmp_path):
    needle = example_needle()
    man = _jig_folder(tmp_path, needle)
    res = cal.calibrate(man, needle)
    err = res.with_validation(cal.validate(man, res.needle)).needle.calibration_error
    assert (err.scale, err.angle_deg) == (cal.MIN_VALIDATED_SCALE, cal.MIN_VALIDATED_ANGLE_DEG)


def test_validation_less_the_floor(tmp_path):
    """With noisy rows, each group's squared error less its AA's floor^2, over the squared curvatures."""
    needle = example_needle()
    man = _jig_folder(tmp_path, needle, scale=1.04, turn_deg=1.0, noise=0.004)
    res = cal.calibrate(man, needle)
    rep = cal.validate(man, res.needle)
    err = res.with_validation(rep).needle.calibration_error
    n, rho = res.fit.n_rows_used, res.fit.residual_rms_1_per_m
    f2 = rho**2 / (n - 2)
    gs = [g for g in rep.groups if g.nominal_1_per_m > 0]
    k2 = sum(g.nominal_1_per_m**2 for g in gs)
    s2 = sum(g.magnitude_error_mean**2 - f2[g.aa - 1] for g in gs) / k2
    a2 = sum((g.nominal_1_per_m * math.radians(g.direction_error_mean_deg))**2 - f2[g.aa - 1] for g in gs) / k2
    assert err.scale == pytest.approx(max(math.sqrt(max(s2, 0)), 0.01), rel=1e-9)
    assert err.angle_deg == pytest.approx(max(math.degrees(math.sqrt(max(a2, 0))), 0.25), rel=1e-9)
    assert 0.03 < err.scale < 0.05 and 0.5 < err.angle_deg < 1.5


def test_a_validation_off_by_more_than_the_limits_is_an_error(tmp_path):
    needle = example_needle()
    man = _jig_folder(tmp_path, needle, turn_deg=150.0)  # e.g. the wrong --angles
    res = cal.calibrate(man, needle)
    with pytest.raises(CalibrationFailed, match="validated orientation error"):
        res.with_validation(cal.validate(man, res.needle))


# ====================================================================== real data and the CLI
@pytest.fixture(scope="module")
def real_fit():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lab = Needle.from_file(JIG / "needle_params_3CH-4AA-0002.json")
        res = cal.calibrate(JIG / "manifest.csv", lab)
        return res, cal.validate(JIG / "manifest.csv", res.needle, label="refit")


@real
def test_real_jig_figures(real_fit):
    res, rep = real_fit
    err = res.needle.calibration_error
    # docs/calibration.md: residual RMS 0.171, 0.165, 0.224, 0.579 1/m on 24 rows each
    assert err.floor_per_mm * 1e3 == pytest.approx(math.sqrt(np.mean(res.fit.residual_rms_1_per_m**2 / 22)), rel=1e-12)
    assert 0.06 < err.floor_per_mm * 1e3 < 0.08
    validated = res.with_validation(rep).needle.calibration_error
    assert validated.floor_per_mm == err.floor_per_mm
    # AA3 and AA4 err by 20-50 % on 0.8-1.25 1/m grooves (Table I of this copy): the scale says so
    assert 0.08 < validated.scale < 0.2 and validated.angle_deg > 1.0
    assert validated.common_angle_deg == 1.5


@real
def test_cli_writes_the_calibration_error(tmp_path, capsys, real_fit):
    res, _ = real_fit
    out = tmp_path / "own.json"
    code, stdout, err = run(["calibrate", "jig", JIG / "manifest.csv", "--needle", JIG / "needle_params_3CH-4AA-0002.json",
                             "-o", out, "--format", "needleshape"], capsys)
    assert code == 0, err
    written = json.loads(out.read_text())
    figures = written.pop("calibration_error")
    assert set(figures) == {"scale", "angle_deg", "common_angle_deg", "floor_per_m", "source"}
    assert figures["floor_per_m"] == pytest.approx(res.needle.calibration_error.floor_per_mm * 1e3, rel=1e-11)
    assert 0.08 < figures["scale"] < 0.2 and "from the validation (24 groups" in figures["source"]
    assert "Calibration error written to the needle" in stdout and "lab's needle format" not in err
    # everything else is what the command wrote before it stated the calibration error
    assert written == json.loads(json.dumps(replace(res.needle, calibration_error=None).to_dict()))
    assert Needle.from_file(out).calibration_error == CalibrationError.from_dict(figures)  # reads back


@real
def test_cli_lab_output_warns_and_stays_the_labs_format(tmp_path, capsys):
    needle = JIG / "needle_params_3CH-4AA-0002.json"
    out = tmp_path / "lab.json"
    code, stdout, err = run(["calibrate", "jig", JIG / "manifest.csv", "--needle", needle, "-o", out], capsys)
    assert code == 0, err
    written = json.loads(out.read_text())
    assert list(written) == list(json.loads(needle.read_text())) and "calibration_error" not in written
    assert err.count("lab's needle format has no key for the calibration error") == 1
    assert "Calibration error written to the needle" in stdout  # the report keeps the figures


def test_cli_beam_example_states_the_beam_figures(tmp_path, capsys):
    out = tmp_path / "beam.json"
    code, _, err = run(["calibrate", "beam", cal.beam_example_path(), "--needle", example_needle_path(), "-o", out], capsys)
    assert code == 0, err
    e = Needle.from_file(out).calibration_error
    assert e.common_angle_deg == cal.STATED_CALIBRATION_ERROR["beam"][2]
    assert e.source.startswith("needleshape calibrate beam, manifest.csv") and "from the validation" in e.source
    # the synthetic set's residuals are 0.002-0.006 1/m on 12 rows (docs/calibration.md)
    assert 5e-4 < e.floor_per_mm * 1e3 < 3e-3
