"""Typed, bounded arguments (issue 13 section 3), help lines (issue 12 item 9), exit codes (item 11), docs."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from needleshape.cli import EXIT_NOT_CONVERGED, WORKFLOWS, _args, build_parser
from needleshape.cli.sense import default_example
from _cli import run




@pytest.mark.parametrize("argv, option", [
    (["simulate-interrogator", "--port", "99999"], "--port"),
    (["simulate-interrogator", "--port", "65535"], "--port"),  # its peak stream would be 65536
    (["simulate-interrogator", "--rate-hz", "nan"], "--rate-hz"),
    (["bench", "-n", "99999999999999999999"], "-n"),
    (["bench", "-n", "0"], "-n"),
    (["simulate", "--samples", "1e20", "-o", "x"], "--samples"),
    (["simulate", "--trials", "99999999", "-o", "x"], "--trials"),
    (["simulate", "--depth", "inf", "-o", "x"], "--depth"),
    (["simulate", "--trials", "10000", "--samples", "1000000", "-o", "x"], "--samples"),
    (["sense", "f.txt", "--needle", "n.json", "--ds", "1e-12"], "--ds"),
    (["sense", "f.txt", "--needle", "n.json", "--depth", "-1"], "--depth"),
    (["sense", "f.txt", "--needle", "n.json", "--theta0", "1e400"], "--theta0"),
    (["demo", "--trials", "1e20"], "--trials"),
    (["demo", "--trials", "100000000000"], "--trials"),
    (["fit-theta0", "f.txt", "--needle", "n", "--truth", "t", "--bound", "90"], "--bound"),
    (["evaluate", "a.csv", "--truth", "t.csv", "--digits", "-1"], "--digits"),
    (["extract-needle", "i.png", "--px-per-mm", "inf", "--origin-px", "0", "0", "--axis-deg", "0", "-o", "t.csv"],
     "--px-per-mm"),
    # live's own options (checked by the live module): the cases of issue 13
    (["live", "--interrogator", "hyperion://[::1", "--needle", "n.json", "--depth", "90"], "hyperion://[::1"),
    (["live", "--interrogator", "hyperion://127.0.0.1", "--needle", "n.json", "--depth", "90", "--stale-after", "-1"],
     "--stale-after"),
    (["live", "--interrogator", "hyperion://127.0.0.1", "--needle", "n.json", "--depth", "90", "--stale-after", "nan"],
     "--stale-after"),
    (["live", "--interrogator", "hyperion://127.0.0.1", "--needle", "n.json", "--depth", "90",
      "--reference-samples", "1e20"], "--reference-samples"),
    (["sense", "f.txt", "--needle", "n.json", "--entry-stiffness", "-5"], "--entry-stiffness"),
    (["live", "--interrogator", "hyperion://127.0.0.1", "--needle", "n.json", "--depth", "90", "--entry-stiffness", "0"],
     "--entry-stiffness"),
    (["live", "--interrogator", "hyperion://127.0.0.1", "--needle", "n.json", "--depth", "90", "--entry-stiffness",
      "inf"], "--entry-stiffness"),
    (["bag", "sense", "in", "--needle", "n.json", "-o", "out", "--entry-stiffness", "nan"], "--entry-stiffness"),
    (["bag", "sense", "in", "--needle", "n.json", "-o", "out", "--entry-stiffness", "3000", "--method", "lie-group"],
     "--entry-stiffness is the bayesian method's"),
    (["bag", "sense", "in", "--needle", "n.json", "-o", "out", "--entry-stiffness-sd", "30"], "give --entry-stiffness too"),
    (["sense", "f.txt", "--needle", "n.json", "--entry-stiffness", "3000", "--entry-stiffness-sd", "-1"],
     "--entry-stiffness-sd"),
])
def test_out_of_range_arguments_are_one_line_naming_the_option(tmp_path, capsys, monkeypatch, argv, option):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(argv, capsys)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    prog = " ".join(argv[:2]) if argv[0] == "bag" else argv[0]  # bag's subcommands name themselves
    assert err.startswith(f"needleshape {prog}: error:") and option in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_the_error_bar_scales_bound_is_the_methods():
    # sense, live, bag sense and replay take --error-bar-scale in (0, 100], as the bayesian method takes it
    from needleshape import bayesian

    assert _args.ERROR_BAR_SCALE_MAX == bayesian.ERROR_BAR_SCALE_MAX
    parse = _args.real(0.0, _args.ERROR_BAR_SCALE_MAX, lo_open=True)
    for text in ("1e-3", "1", "100"):
        assert bayesian.check_error_bar_scale(parse(text)) == float(text)
    names = {name for name, parser in OWN if any("--error-bar-scale" in a.option_strings for a in parser._actions)}
    assert {"sense", "live", "bag sense", "replay"} <= names


def test_the_type_helpers():
    assert _args.integer(1, 5)("3") == 3
    for bad in ("1e3", "3.0", "", "1" * 40, "six"):
        with pytest.raises(argparse.ArgumentTypeError):
            _args.integer(0, None)(bad)
    assert _args.real(0, 1, lo_open=True)("1") == 1.0
    for bad in ("0", "nan", "-inf", "2", "x" * 100):
        with pytest.raises(argparse.ArgumentTypeError):
            _args.real(0, 1, lo_open=True)(bad)
    assert _args.host_port()("[::1]:8765") == ("::1", 8765)
    assert _args.host_port()("localhost:80") == ("localhost", 80)
    assert _args.host_port(none=True)("none") is None
    for bad in ("[::1", "::1:80", "host:99999", "host:", ":80", "a b:1"):
        with pytest.raises(argparse.ArgumentTypeError):
            _args.host_port()(bad)


def _leaves(parser, prefix=""):
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
    if sub is None:
        yield prefix.strip(), parser
        return
    for name, child in sub.choices.items():
        yield from _leaves(child, f"{prefix} {name}")


OWN = list(_leaves(build_parser()))


@pytest.mark.parametrize("name, parser", OWN, ids=[n for n, _ in OWN])
def test_every_option_has_help_with_its_default_and_no_raw_metavar(name, parser):
    one_of = {a for g in parser._mutually_exclusive_groups if g.required for a in g._group_actions}
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            continue
        what = f"{name} {'/'.join(action.option_strings) or action.dest}"
        assert action.help and len(action.help) > 10, what
        if action.option_strings and action.nargs != 0 and action.choices is None:
            assert action.metavar is not None, f"{what}: raw metavar {action.dest.upper()}"
        takes_value = action.nargs != 0 and not isinstance(action, argparse._StoreConstAction)
        if action.option_strings and takes_value and not action.required and action not in one_of:
            assert "default" in action.help, f"{what}: the help does not state the default"
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            assert "default" in action.help, f"{what}: the help does not say what happens without the flag"


def test_numbers_name_their_unit():
    cmds = dict(_leaves(build_parser()))
    expect = {("sense", "--depth"): "mm", ("sense", "--theta0"): "deg", ("sense", "--ds"): "mm",
              ("sense", "--sigma"): "1/mm", ("simulate", "--noise-pm"): "pm", ("simulate-interrogator", "--rate-hz"): "Hz",
              ("bench", "--depth"): "mm", ("fit-theta0", "--bound"): "deg", ("extract-needle", "--max-gap-px"): "px"}
    for (cmd, opt), unit in expect.items():
        action = next(a for a in cmds[cmd]._actions if opt in a.option_strings)
        assert unit in action.help, (cmd, opt)


def test_top_level_help_is_grouped_with_sense_first(capsys):
    code, out, _ = run([], capsys)  # `needleshape` alone prints the help
    assert code == 0
    assert out.index("shape from FBG recordings:") < out.index("calibration:") < out.index("live sensing:")
    lines = [ln.split()[0] for ln in out.splitlines() if ln.startswith("  ") and not ln.startswith("   ")]
    commands = [c for c in lines if not c.startswith("-")]
    assert commands[0] == "sense"
    assert "needleshape docs" in out and "exit codes" in out
    assert "docs/" not in out  # no repository paths
    registered = {n for n, _ in _leaves(build_parser())}
    for _, names in WORKFLOWS:
        for n in names:
            assert any(r == n or r.startswith(n + " ") for r in registered) or n == "bag", n


def test_command_groups_alone_print_their_help(capsys):
    code, out, _ = run(["calibrate"], capsys)
    assert code == 0 and "jig" in out and "validate" in out


def test_errors_name_the_sub_command(capsys):
    code, _, err = run(["sense", "--no-such-option"], capsys)
    assert code == 2 and err.startswith("needleshape sense: error:")
    code, _, err = run(["calibrate", "jig", "m.csv", "--needle", "n", "-o", "o", "--bogus"], capsys)
    assert code == 2 and err.startswith("needleshape calibrate jig: error:") and "--bogus" in err


def test_docs_are_readable_from_the_command(capsys):
    code, out, _ = run(["docs"], capsys)
    assert code == 0 and "conventions" in out and "tissue" in out
    code, out, _ = run(["docs", "conventions"], capsys)
    assert code == 0 and "## Numbering" in out and "Samples are numbered from 0" in out
    code, _, err = run(["docs", "nope"], capsys)
    assert code == 2 and "topics:" in err


def test_the_wheel_ships_the_docs(tmp_path):
    # setup.py's build_py copies docs/*.md into the package, so a pip-installed user has them; built in a
    # copy (the real setup.py and docs, a stub package) so the test leaves the checkout as it was
    import shutil

    root = Path(__file__).resolve().parents[1]
    proj = tmp_path / "proj"
    (proj / "src" / "needleshape").mkdir(parents=True)
    (proj / "src" / "needleshape" / "__init__.py").write_text("")
    shutil.copy(root / "setup.py", proj)
    shutil.copytree(root / "docs", proj / "docs")
    (proj / "pyproject.toml").write_text('[project]\nname = "needleshape"\nversion = "0"\n\n'
                                         '[tool.setuptools.packages.find]\nwhere = ["src"]\n')
    out = tmp_path / "lib"
    r = subprocess.run([sys.executable, "setup.py", "-q", "build_py", "--build-lib", str(out)], cwd=proj,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    shipped = out / "needleshape" / "docs"
    assert (shipped / "conventions.md").read_text() == (root / "docs" / "conventions.md").read_text()
    assert {p.name for p in shipped.glob("*.md")} == {p.name for p in (root / "docs").glob("*.md")}


def test_swapped_recordings_do_not_converge_exit_3_and_still_write(tmp_path, capsys):
    needle, rec, ref = default_example()
    out = tmp_path / "shape.csv"
    # the insertion given as the reference and the reference as the insertion
    # (the lie-group fit: its kappa_c >= 0 cannot follow a needle bent the wrong way)
    code, _, err = run(["sense", ref, "--needle", needle, "--reference", rec, "--depth", "90", "-o", out,
                        "--method", "lie-group"], capsys)
    assert code == EXIT_NOT_CONVERGED == 3
    assert out.read_text().startswith("s_mm,x_mm,y_mm,z_mm\n")
    assert len(err.strip().splitlines()) == 1 and "did not converge" in err and "exit code 3" in err
    assert "reference" in err  # says what to check
    # the default method is a closed form (nothing to converge): the swap gives the mirrored shape, and a warning
    code, _, err = run(["sense", ref, "--needle", needle, "--reference", rec, "--depth", "90", "-o", out], capsys)
    assert code == 0 and len(err.strip().splitlines()) == 1 and "against its bevel" in err and "swapped" in err
    code, _, err = run(["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", "-o", out], capsys)
    assert code == 0 and err == ""  # the bundled needle states its length and material: no note on every run


def test_exit_codes_are_documented(capsys):
    code, out, _ = run(["docs", "conventions"], capsys)
    assert "| 3 | a fit did not converge" in out
    assert "3 a fit did not converge" in " ".join(build_parser().format_help().split())
