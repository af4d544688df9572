import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from needleshape import fbg, rod
from needleshape.cli import main
from needleshape.cli.sense import default_example


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # usage errors (argparse): bad option values
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sense_on_the_bundled_example(tmp_path, capsys):
    needle, rec, ref = default_example()
    out = tmp_path / "shape.csv"
    pj = tmp_path / "p.json"
    code, _, err = run(["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90", "-o", str(out), "--params-json", str(pj),
                        "--method", "lie-group"], capsys)
    assert code == 0, err
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert out.read_text().splitlines()[0] == "s_mm,x_mm,y_mm,z_mm"
    assert table[0].tolist() == [0, 0, 0, 0] and table[-1, 0] == 90.0
    assert table.shape == (181, 4)
    params = json.loads(pj.read_text())
    assert params["converged"] and params["aa_used"] == [1, 2, 3]
    # the example was generated with kc = 0.0017 1/mm and theta0 = 1.3 deg
    assert params["kappa_c_per_mm"][0] == pytest.approx(0.0017, rel=0.05)
    unc = params["noise_uncertainty"]  # 3 AAs: 6 components for 4 parameters, so sigma comes from the residuals
    assert unc["sigma_estimated_from_residuals"] and all(v >= 0 for v in unc["tip_std_mm"])


def test_each_sample_and_methods(tmp_path, capsys):
    needle, rec, ref = default_example()
    code, out, err = run(["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90", "--each", "--ds", "1"], capsys)
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == "sample,s_mm,x_mm,y_mm,z_mm"
    assert len(lines) == 1 + 100 * 91
    for method in ("interpolation", "constant-curvature"):
        code, out, err = run(["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90", "--method", method], capsys)
        assert code == 0 and out.splitlines()[0] == "s_mm,x_mm,y_mm,z_mm"


def test_depth_from_csv_column(tmp_path, capsys, needle_0004):
    ref = np.linspace(1530, 1565, 12).reshape(3, 4)
    sol = rod.integrate([0.002, 0, 0], 0.002, 95.0, needle_0004.stiffness)
    s = needle_0004.aa_s_mm(95.0)
    k = np.stack([np.interp(s, sol.s_mm, sol.curvature[:, j]) for j in range(2)], 1)
    w = fbg.wavelengths_for_curvatures(needle_0004, k, ref)
    fbg.write_csv(tmp_path / "r.csv", fbg.Recording(np.stack([w, w]), np.array([0.0, 0.001]), np.array([95.0, 95.0])))
    fbg.write_csv(tmp_path / "ref.csv", fbg.Recording(ref[None]))
    code, out, err = run(["sense", "--needle", needle_0004.source, str(tmp_path / "r.csv"), "--reference", str(tmp_path / "ref.csv")], capsys)
    assert code == 0, err
    assert float(out.splitlines()[-1].split(",")[0]) == 95.0


def digest(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.parametrize("case", ["depth0", "deep", "shallow", "channels", "garbage", "missing", "nan_ref", "badjson", "noref"])
def test_bad_input_one_line_no_traceback_output_untouched(tmp_path, capsys, case):
    needle, rec, ref = default_example()
    out = tmp_path / "shape.csv"
    out.write_text("keep me\n")
    args = ["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", "-o", str(out)]
    if case == "depth0":
        args[args.index("--depth") + 1] = "0"
    elif case == "deep":
        args[args.index("--depth") + 1] = "500"
    elif case == "shallow":
        args[args.index("--depth") + 1] = "5"
    elif case == "channels":
        bad = tmp_path / "bad.txt"
        bad.write_text("12-00-00.000000: 1550.1, 1550.2\n")
        args[1] = str(bad)
    elif case == "garbage":
        bad = tmp_path / "bad.txt"
        bad.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
        args[1] = str(bad)
    elif case == "missing":
        args[1] = str(tmp_path / "nope.txt")
    elif case == "nan_ref":
        bad = tmp_path / "ref.txt"
        bad.write_text("12-00-00.000000: " + ", ".join(["0"] + ["1550"] * 8) + "\n")
        args[5] = str(bad)
    elif case == "badjson":
        bad = tmp_path / "n.json"
        bad.write_text('{"length": 200, "# channels": 3,')
        args[3] = str(bad)
    elif case == "noref":
        args = ["sense", rec, "--needle", needle, "--depth", "90", "-o", str(out)]
    before = digest(out)
    code, stdout, err = run(args, capsys)
    assert code != 0
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and err.startswith("needleshape sense: error:")
    assert digest(out) == before


def test_output_may_not_be_an_input(tmp_path, capsys):
    needle, rec, ref = default_example()
    copy = tmp_path / "rec.txt"
    copy.write_bytes(open(rec, "rb").read())
    before = digest(copy)
    code, _, err = run(["sense", "--needle", needle, str(copy), "--reference", ref, "--depth", "90", "-o", str(copy)], capsys)
    assert code != 0 and "overwrite" in err
    assert digest(copy) == before


def test_console_script_and_usage_errors():
    r = subprocess.run([sys.executable, "-m", "needleshape", "sense"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "required" in r.stderr
    r = subprocess.run([sys.executable, "-m", "needleshape", "bench", "--json", "-n", "200"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["median_us"] > 0 and result["p99_us"] >= result["median_us"]


def test_lost_peak_in_every_sample_is_left_out_with_a_warning(tmp_path, capsys):
    needle, rec, ref = default_example()
    lines = open(rec).read().splitlines()
    # CH2 AA3 (value 6 of 9, channel-major) lost in every sample, as interrogators report it: 0 nm
    bad = []
    for line in lines:
        stamp, values = line.split(": ")
        vals = values.split(", ")
        vals[5] = "0"
        bad.append(f"{stamp}: {', '.join(vals)}")
    f = tmp_path / "lost.txt"
    f.write_text("\n".join(bad) + "\n")
    pj = tmp_path / "p.json"
    code, out, err = run(["sense", "--needle", needle, str(f), "--reference", ref, "--depth", "90", "--params-json", str(pj)], capsys)
    assert code == 0
    assert "AA 3 left out (lost peak)" in err
    assert json.loads(pj.read_text())["aa_used"] == [1, 2]


@pytest.mark.parametrize("extra, message", [
    (["--ds", "0"], "--ds"),
    (["--ds", "nan"], "--ds"),
    (["--depth", "-1"], "--depth"),
    (["-o", "/nonexistent-folder/shape.csv"], "output folder"),
    (["--entry-stiffness", "0"], "--entry-stiffness"),
    (["--entry-stiffness", "inf"], "--entry-stiffness"),
    (["--entry-stiffness", "stiff"], "--entry-stiffness"),
    (["--entry-stiffness", "3000", "--method", "lie-group"], "--entry-stiffness is the bayesian method's"),
    (["--theta0-sd", "-0.1"], "--theta0-sd"),
    (["--theta0-sd", "21"], "--theta0-sd"),
    (["--theta0-sd", "nan"], "--theta0-sd"),
    (["--theta0-sd", "0.5", "--method", "interpolation"], "--theta0-sd widens the bayesian method's error bar"),
    (["--error-bar-scale", "0"], "--error-bar-scale"),
    (["--error-bar-scale", "-1"], "--error-bar-scale"),
    (["--error-bar-scale", "nan"], "--error-bar-scale"),
    (["--error-bar-scale", "101"], "--error-bar-scale"),
    (["--error-bar-scale", "abc"], "--error-bar-scale"),
    (["--error-bar-scale", "2", "--method", "lie-group"], "--error-bar-scale scales the bayesian method's error bar"),
])
def test_bad_options_fail_before_any_work(capsys, extra, message):
    needle, rec, ref = default_example()
    args = ["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90", *extra]
    code, out, err = run(args, capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and message in err


def test_theta0s_sd_widens_the_error_bar_and_leaves_the_shape(tmp_path, capsys):
    # --theta0-sd: theta0 known only to within its sd; tip_radius95_mm counts the turn about x it allows (~L x sd)
    needle, rec, ref = default_example()
    base = ["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90"]
    out = {}
    for sd in ("0", "0.5"):
        shape, pj = tmp_path / f"{sd}.csv", tmp_path / f"{sd}.json"
        code, _, err = run([*base, "-o", str(shape), "--params-json", str(pj), "--theta0-sd", sd], capsys)
        assert code == 0, err
        out[sd] = (shape.read_text(), json.loads(pj.read_text())["tip_radius95_mm"])
    code, _, _ = run([*base, "-o", str(tmp_path / "none.csv"), "--params-json", str(tmp_path / "none.json")], capsys)
    assert code == 0 and json.loads((tmp_path / "none.json").read_text())["tip_radius95_mm"] == out["0"][1]
    assert out["0.5"][0] == out["0"][0]
    line = 1.96 * 90 * np.radians(0.5)  # the 95 % sphere of the turn alone: a line of sd ~L x sd(theta0)
    assert max(out["0"][1], 0.95 * line) < out["0.5"][1] < out["0"][1] + line


def test_the_error_bar_scale_widens_the_error_bar_and_leaves_the_shape(tmp_path, capsys):
    # --error-bar-scale c: the model-form part of tip_radius95_mm times c, the readings' part as it was (so the bar
    # grows, by less than c); 1 is the default; the shape is the same
    needle, rec, ref = default_example()
    base = ["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90"]
    out = {}
    for name, extra in (("default", []), ("1", ["--error-bar-scale", "1"]), ("2", ["--error-bar-scale", "2"])):
        shape, pj = tmp_path / f"{name}.csv", tmp_path / f"{name}.json"
        code, _, err = run([*base, "-o", str(shape), "--params-json", str(pj), *extra], capsys)
        assert code == 0, err
        out[name] = (shape.read_text(), json.loads(pj.read_text())["tip_radius95_mm"])
    assert out["1"] == out["default"] and out["2"][0] == out["default"][0]
    assert out["default"][1] < out["2"][1] < 2 * out["default"][1]


def test_theta0_from_fit_theta0s_file(tmp_path, capsys):
    # --theta0 THETA0.json: the fit's mean, and its sd for a new insertion as --theta0-sd's default (a stated
    # --theta0-sd wins; a method without an error bar takes the mean alone); a bad file is one line, never written over
    needle, rec, ref = default_example()
    base = ["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90"]
    fit = tmp_path / "theta0.json"
    fit.write_text(json.dumps({"trials": [], "theta0_deg": {"mean": 1.2, "std": 0.3, "n": 6, "prediction_sd": 0.42}}))
    radius = {}
    for name, extra in (("file", ["--theta0", str(fit)]), ("numbers", ["--theta0", "1.2", "--theta0-sd", "0.42"]),
                        ("stated", ["--theta0", str(fit), "--theta0-sd", "0"]), ("known", ["--theta0", "1.2"])):
        shape, pj = tmp_path / f"{name}.csv", tmp_path / f"{name}.json"
        code, _, err = run([*base, "-o", str(shape), "--params-json", str(pj), *extra], capsys)
        assert code == 0, err
        radius[name] = (shape.read_text(), json.loads(pj.read_text())["tip_radius95_mm"])
    assert radius["file"] == radius["numbers"]
    assert radius["stated"] == radius["known"] and radius["known"][1] < radius["file"][1]
    code, _, err = run([*base, "-o", str(tmp_path / "lg.csv"), "--theta0", str(fit), "--method", "lie-group"], capsys)
    assert code == 0, err
    for text, message in ((str(tmp_path / "none.json"), "no such theta0 fit"), (needle, "no 'theta0_deg' object"),
                          ("200", "out of range"), ("nan", "not a finite number")):
        code, out, err = run([*base, "--theta0", text], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    before = fit.read_bytes()
    code, _, err = run([*base, "--theta0", str(fit), "-o", str(fit)], capsys)
    assert code == 2 and fit.read_bytes() == before


def test_the_guides_stiffness_turns_the_shape_and_its_sd_sizes_the_error_bar(tmp_path, capsys):
    # a guide that gives lets the base tilt by its moment over k: the shape turns about the insertion point (the
    # same distance from it everywhere), tip_radius95_mm counts the tilt's uncertainty (sd k: the tilt itself)
    needle, rec, ref = default_example()
    base = ["sense", "--needle", needle, rec, "--reference", ref, "--depth", "90"]
    out = {}
    for name, extra in (("rigid", []), ("gives", ["--entry-stiffness", "2000"]),
                        ("calibrated", ["--entry-stiffness", "2000", "--entry-stiffness-sd", "200"])):
        shape, pj = tmp_path / f"{name}.csv", tmp_path / f"{name}.json"
        code, _, err = run([*base, "-o", str(shape), "--params-json", str(pj), *extra], capsys)
        assert code == 0, err
        out[name] = (np.loadtxt(shape, delimiter=",", skiprows=1), json.loads(pj.read_text())["tip_radius95_mm"])
    rigid, gives, calibrated = (out[k][0][:, 1:] for k in ("rigid", "gives", "calibrated"))
    assert np.linalg.norm(gives[-1] - rigid[-1]) > 0.05
    np.testing.assert_allclose(np.linalg.norm(gives, axis=1), np.linalg.norm(rigid, axis=1), atol=2e-6)  # CSV digits
    np.testing.assert_array_equal(calibrated, gives)
    assert out["gives"][1] > 1.5 * out["rigid"][1] and out["rigid"][1] < out["calibrated"][1] < out["gives"][1]
    code, _, err = run([*base, "--entry-stiffness-sd", "200"], capsys)
    assert code == 2 and "give --entry-stiffness too" in err and err.count("\n") == 1
