"""One command line: --needle everywhere, -o/--output for every writer, one tissue vocabulary, fit-theta0 -o."""

import json

import numpy as np
import pytest

from needleshape import evaluate, fbg
from needleshape import simulate as sm
from needleshape import tissue as tm
from needleshape.cli import build_parser
from needleshape.cli.sense import default_example
from needleshape.needle import Needle
from _cli import run




def _subparsers(parser):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def _commands():
    out = {}
    for name, p in _subparsers(build_parser()):
        subs = dict(_subparsers(p))
        if subs:
            out.update({f"{name} {k}": v for k, v in subs.items()})
        else:
            out[name] = p
    return out


def test_the_needle_is_never_positional_and_writers_use_dash_o():
    for name, p in _commands().items():
        options = {s for a in p._actions for s in a.option_strings}
        positionals = [a.dest for a in p._actions if not a.option_strings]
        assert "needle" not in positionals, name
        for gone in ("--out", "--report-dir", "--json-out"):
            assert gone not in options, name
    writers = ["sense", "simulate", "evaluate", "demo", "fit-theta0", "calibrate jig", "calibrate beam",
               "camera-calibrate", "extract-needle", "stereo-calibrate", "extract-needle-stereo", "replay"]
    cmds = _commands()
    for name in writers:
        options = {s for a in cmds[name]._actions for s in a.option_strings}
        assert {"-o", "--output"} <= options, name
    assert "--json" not in {s for a in cmds["fit-theta0"]._actions for s in a.option_strings}


def test_sense_takes_needle_option(tmp_path, capsys):
    needle, rec, ref = default_example()
    code, out, err = run(["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90"], capsys)
    assert code == 0, err
    code, out, err = run(["sense", needle, rec, "--reference", ref, "--depth", "90"], capsys)
    assert code == 2 and err.startswith("needleshape sense: error:") and len(err.splitlines()) == 1


@pytest.mark.parametrize("command, tissue, expect", [
    ("sense", "soft-hard", "soft-hard-jig or soft-hard-beam"),
    ("sense", "soft", "soft-jig or soft-beam"),
    ("simulate", "soft-hard-jig", "physical phantom"),
])
def test_tissue_vocabulary_points_to_the_other_name(tmp_path, capsys, command, tissue, expect):
    needle, rec, ref = default_example()
    if command == "sense":
        argv = ["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", "--tissue", tissue]
    else:
        argv = ["simulate", "--tissue", tissue, "--trials", "1", "--samples", "2", "-o", tmp_path / "sim"]
    code, out, err = run(argv, capsys)
    assert code == 2 and expect in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"needleshape {command}: error:")
    assert not (tmp_path / "sim").exists()


def test_tissue_helps_say_what_they_take():
    cmds = _commands()
    sense_help = cmds["sense"].format_help()
    sim_help = cmds["simulate"].format_help()
    assert "kappa_c" in sense_help and "soft-hard-jig" in sense_help
    assert "physical phantom" in sim_help and "not the model's kappa_c" in " ".join(sim_help.split())


def _trial(tmp_path, needle, theta0, name):
    from needleshape import rod

    sol = rod.integrate([0.0017, 0, 0], 0.0017, 90.0, needle.stiffness, theta0_rad=np.radians(theta0))
    s = needle.aa_s_mm(90.0)
    k = np.stack([np.interp(s, sol.s_mm, sol.curvature[:, j]) for j in range(2)], 1)
    ref = sm.default_reference_wavelengths(needle)
    w = fbg.wavelengths_for_curvatures(needle, k, ref)
    rec, refp, truth = tmp_path / f"{name}.txt", tmp_path / "ref.txt", tmp_path / f"{name}_truth.csv"
    fbg.write_interrogator_log(rec, w[None])
    fbg.write_interrogator_log(refp, ref[None])
    pts = sol.positions_mm[::4]
    evaluate.write_truth(truth, np.column_stack([pts[:, 2], pts[:, 1]]))
    return rec, refp, truth


def test_fit_theta0_writes_the_shapes_at_the_fitted_theta0(tmp_path, capsys):
    from needleshape.needle import example_needle

    needle = example_needle()
    npath = needle.save(tmp_path / "needle.json")
    a, ref, ta = _trial(tmp_path, needle, 1.0, "a")
    b, _, tb = _trial(tmp_path, needle, 2.0, "b")
    out = tmp_path / "fit"
    code, text, err = run(["fit-theta0", a, b, "--needle", npath, "--reference", ref, "--depth", "90",
                           "--truth", ta, tb, "-o", out, "--method", "lie-group"], capsys)
    assert code == 0, err
    fits = json.loads((out / "theta0.json").read_text())
    assert [t["shape"] for t in fits["trials"]] == ["shape_01.csv", "shape_02.csv"]
    decode = fbg.CurvatureDecoder(Needle.from_file(npath), fbg.read_recording(ref, 3, 3).mean())
    for trial, rec in zip(fits["trials"], (a, b)):
        s, p = evaluate.read_shape(out / trial["shape"])
        kappa = decode(fbg.read_recording(rec, 3, 3).mean())
        expected = tm.estimate_in_tissue(Needle.from_file(npath), kappa, 90.0, theta0_deg=trial["theta0_deg"])
        np.testing.assert_allclose(p[-1], expected.tip_mm, atol=1e-5)
        assert s[-1] == pytest.approx(90.0)
    # the shapes differ by the fitted rotation: trial b's tip is turned further about x
    np.testing.assert_allclose([t["theta0_deg"] for t in fits["trials"]], [1.0, 2.0], atol=0.2)
    # what a new insertion in this set-up is told: the mean, and the sd of a new draw about it (Student's, n = 2)
    th = [t["theta0_deg"] for t in fits["trials"]]
    widen = np.sqrt(1 + 1 / 2) * 12.706204736174707 / 1.959963984540054
    assert fits["theta0_deg"]["prediction_sd"] == pytest.approx(np.std(th, ddof=1) * widen, rel=1e-9)
    assert f"--theta0 {np.mean(th):.4f} --theta0-sd {np.std(th, ddof=1) * widen:.4f}" in text
    # a rerun replaces the folder whole: no shape of the two-trial run is left
    code, _, err = run(["fit-theta0", a, "--needle", npath, "--reference", ref, "--depth", "90", "--truth", ta,
                        "-o", out], capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [".needleshape", "shape_01.csv", "theta0.json"]
    assert json.loads((out / "theta0.json").read_text())["theta0_deg"]["prediction_sd"] is None  # one trial: no spread
