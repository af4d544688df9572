"""``needleshape calibrate jig|beam|validate|entry|error-bar``: fit and validate FBG calibration matrices, the
guide's rotational stiffness (``entry``, :mod:`needleshape.entry`) and the error bar's model-form scale
(``error-bar``, :mod:`needleshape.errorbar`).

``jig`` and ``beam`` write the new needle with its calibration error (``calibration_error``, from the
fit's residuals and the validation rows; ``docs/calibration.md``) when the output is needleshape's
format; the lab's format has no key for it, so the command then warns and the report alone has it.

Examples::

    needleshape calibrate jig manifest.csv --needle needle.json -o new_needle.json --report report.md
    needleshape calibrate beam manifest.csv --needle needle.json -o new_needle.json
    needleshape calibrate validate manifest.csv --needle new_needle.json --compare needle.json --csv table.csv
    needleshape calibrate entry trials.csv --needle needle.json --json entry.json
    needleshape calibrate error-bar trials.csv --needle needle.json --json error_bar.json
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from .. import calibration as cal
from .._io import atomic_write_text, check_outputs
from ._args import add_entry_stiffness, add_theta0_sd, real
from ..errors import CalibrationError
from ..needle import Needle


#: ``calibrate error-bar --truth-sd`` default (mm): the paper's camera resolves 0.18 mm per pixel and its extraction
#: is good to ~0.2 mm (taken as 2 sd).
TRUTH_SD_MM = 0.1


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "calibrate", help="fit and validate FBG calibration matrices (jig or beam theory)",
        description="Fit FBG calibration matrices from a manifest of recordings (jig grooves or a "
                    "cantilever beam) and validate them like Table I of Kim et al.")
    sub = parser.add_subparsers(dest="calibrate_command", metavar="METHOD", parser_class=type(parser))

    def common(p: argparse.ArgumentParser, *, output: bool) -> None:
        p.add_argument("manifest", type=Path, metavar="MANIFEST.csv",
                       help="manifest CSV of the recordings (`needleshape docs calibration`)")
        p.add_argument("--needle", type=Path, required=True, metavar="NEEDLE.json",
                       help="needle file (the lab's JSON or needleshape's own)")
        if output:
            p.add_argument("-o", "--output", type=Path, required=True, metavar="NEW_NEEDLE.json",
                           help="new needle file (never an input)")
            p.add_argument("--format", choices=("jhu", "needleshape"), default=None,
                           help="format of the new needle file (default: the input needle's)")
            p.add_argument("--aa-weights", default=None, metavar="W1,W2,...|residual",
                           help="per-AA weights to store, AA1 first: numbers, or 'residual' for inverse residual "
                                "variance (default: keep the input's)")
            p.add_argument("--report", type=Path, default=None, metavar="REPORT.md",
                           help="also write the report (markdown) here (default: stdout only)")
        p.add_argument("--csv", type=Path, default=None, metavar="TABLE.csv",
                       help="also write the validation table as CSV (default: none)")
        p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                       help="write shift-vs-curvature plots (Fig. 4) into DIR, created if missing (needs "
                            "needleshape[plot]; default: none)")

    jig = sub.add_parser("jig", help="grooves of known constant curvature at several bending angles")
    common(jig, output=True)
    jig.add_argument("--angles", default=cal.DEFAULT_ANGLE_CONVENTION, metavar="CONVENTION",
                     help=f"curvature direction at 0 and 90 deg (default '{cal.DEFAULT_ANGLE_CONVENTION}', the "
                          "lab's; 'lab' is an alias)")
    jig.set_defaults(handler=_fit)

    beam = sub.add_parser("beam", help="cantilever with known tip deflections in two perpendicular planes")
    common(beam, output=True)
    beam.set_defaults(handler=_fit, angles=cal.DEFAULT_ANGLE_CONVENTION)

    val = sub.add_parser("validate", help="Table I style validation of a needle's calibration")
    common(val, output=False)
    val.add_argument("--compare", type=Path, default=None, metavar="OTHER_NEEDLE.json",
                     help="a second calibration to compare on the same validation rows (default: none)")
    val.add_argument("--angles", default=cal.DEFAULT_ANGLE_CONVENTION, metavar="CONVENTION",
                     help=f"jig angle convention, as for 'calibrate jig' (default '{cal.DEFAULT_ANGLE_CONVENTION}')")
    val.add_argument("--on", choices=("validation", "calibration"), default="validation",
                     help="rows to validate on (default: validation)")
    val.set_defaults(handler=_validate)

    ent = sub.add_parser("entry", help="the guide's rotational stiffness at the insertion point, from imaged insertions",
                         description="Fit the rotational stiffness with which the guide holds the needle (the base "
                                     "tilts by its moment over it, which no FBG sees) to insertions with image truth: "
                                     "the default method's shapes with a rigid hold, turned about the insertion point "
                                     "by compliance x base moment, against the truth's points. Prints the stiffness "
                                     "and its sd (the trials' leave-one-out scatter and the shapes' own error in the "
                                     "base's angle), to give to sense/live/bag sense as --entry-stiffness and "
                                     "--entry-stiffness-sd; a give within 2 sd of none is a rigid hold.")
    ent.add_argument("manifest", type=Path, metavar="MANIFEST.csv",
                     help="CSV of the insertions, one per row: fbg (recording), truth (CSV z_mm,y_mm or x_mm,y_mm,z_mm), "
                          "depth_mm; optional reference (recording of the unstrained needle) and theta0_deg; paths "
                          "relative to the manifest")
    ent.add_argument("--needle", type=Path, required=True, metavar="NEEDLE.json",
                     help="needle file (the lab's JSON or needleshape's own)")
    ent.add_argument("--theta0", type=real(-180.0, 180.0), default=0.0, metavar="DEG",
                     help="theta0 of the rows without theta0_deg (deg, default 0)")
    ent.add_argument("--fit-theta0", action="store_true",
                     help="also fit one offset of every trial's theta0 (default: theta0 as given)")
    ent.add_argument("--match", choices=("z", "arclength", "closest"), default="z",
                     help="how truth points meet the shape (default z, as `evaluate`)")
    ent.add_argument("--json", type=Path, default=None, metavar="FIT.json",
                     help="also write the fit as JSON (never an input; default: none)")
    ent.set_defaults(handler=_entry)

    bar = sub.add_parser("error-bar", help="the error bar's model-form scale, from imaged insertions",
                         description="Check the default method's 95 % error bar (tip_radius95_mm) on insertions with "
                                     "image truth and fit the scale of its model-form part (the regimes' residuals and "
                                     "spread, set on simulated tissues) to them: the error bar's size the trials "
                                     "support, with the harness's scale as the prior. Prints the scale, its sd and the "
                                     "bar's coverage before, after and leave-one-out, to give to sense/live/bag sense "
                                     "as --error-bar-scale. The tip is the truth's last point (in-plane truth: its y "
                                     "and z). Give the options the insertions will be sensed with (--theta0-sd, "
                                     "--entry-stiffness).")
    bar.add_argument("manifest", type=Path, metavar="MANIFEST.csv",
                     help="CSV of the insertions, as for `calibrate entry`: fbg, truth, depth_mm; optional reference "
                          "and theta0_deg; paths relative to the manifest")
    bar.add_argument("--needle", type=Path, required=True, metavar="NEEDLE.json",
                     help="needle file (the lab's JSON or needleshape's own)")
    bar.add_argument("--theta0", type=real(-180.0, 180.0), default=0.0, metavar="DEG",
                     help="theta0 of the rows without theta0_deg (deg, default 0)")
    bar.add_argument("--truth-sd", type=real(0.0, 100.0), default=TRUTH_SD_MM, metavar="MM",
                     help="the image truth's own error at the tip, sd per coordinate (mm; default "
                          f"{TRUTH_SD_MM:g}: the paper's camera, 0.18 mm per pixel and an extraction good to ~0.2 mm)")
    add_theta0_sd(bar)
    add_entry_stiffness(bar)
    bar.add_argument("--json", type=Path, default=None, metavar="FIT.json",
                     help="also write the fit as JSON (never an input; default: none)")
    bar.set_defaults(handler=_error_bar, method="bayesian")


def _warn(args, message: str) -> None:
    print(f"needleshape calibrate {args.calibrate_command}: warning: {message}", file=sys.stderr)


def _outputs(args, *paths, plot_name: str | None = None) -> cal.Manifest:
    """Read the manifest and check every output against every input, before any work.

    The inputs are the manifest, the needle files and every recording the manifest lists. The
    plot folder is created if missing (one level, as for every output folder).
    """
    manifest = cal.read_manifest(args.manifest)
    inputs = [args.manifest, args.needle, getattr(args, "compare", None), *(row.path for row in manifest.rows)]
    plots = [args.plot / plot_name] if args.plot is not None else []
    check_outputs(inputs, [*paths, *plots], folders=[args.plot])
    return manifest


def _aa_weights(text: str | None):
    if text is None or text.strip().lower() == "residual":
        return None if text is None else "residual"
    try:
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise CalibrationError(f"--aa-weights {text!r}: give comma-separated numbers or 'residual'") from None


def _plot(args, measurements, needle: Needle, name: str) -> Path:
    args.plot.mkdir(exist_ok=True)  # checked up front: its parent exists and takes files
    return cal.plot_shifts(measurements, needle, args.plot / name)


def _fit(args) -> int:
    method = args.calibrate_command
    manifest = _outputs(args, args.output, args.report, args.csv, plot_name=f"calibration_{method}_shifts.png")
    needle = Needle.from_file(args.needle)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if manifest.kind != method:
            raise CalibrationError(f"{args.manifest}: a {manifest.kind} manifest; use 'calibrate {manifest.kind}'")
        result = cal.calibrate(manifest, needle, convention=args.angles, aa_weights=_aa_weights(args.aa_weights))
        parts = [result.summary_markdown()]
        if method == "jig" and needle.calibrated:
            implied, _ = cal.infer_angle_convention(manifest, needle)
            if implied != result.convention:
                _warn(args, f"the input needle's matrices imply angles '{implied}', the fit used "
                            f"'{result.convention}' (see --angles)")
        if manifest.with_role("validation"):
            measurements = cal.load_measurements(manifest, needle, ("validation",), args.angles)
            new = cal.validate(manifest, result.needle, label=f"new fit ({args.output.name})", measurements=measurements)
            result = result.with_validation(new)  # its mean errors are the evidence of the scale error
            parts.append(new.to_markdown())
            reports = [new]
            if needle.calibrated:
                old = cal.validate(manifest, needle, label=f"input ({args.needle.name})", measurements=measurements)
                parts.append(cal.comparison_markdown(new, old))
                reports.append(old)
        else:
            reports = []
            parts.append("No validation rows in the manifest.\n")
    parts.append(result.error_markdown())
    for w in caught:
        _warn(args, str(w.message))
    if (args.format or cal.needle_file_format(args.needle)) == "jhu":
        _warn(args, f"the lab's needle format has no key for the calibration error: {args.output} leaves it out "
                    "(it is in the report; --format needleshape keeps it in the needle file)")
    text = "\n".join(parts)
    if args.plot is not None:
        _plot(args, result.measurements, result.needle, f"calibration_{method}_shifts.png")
    if args.csv is not None:
        if not reports:
            raise CalibrationError(f"{args.manifest}: no validation rows for --csv")
        atomic_write_text(args.csv, _csv(reports))
    if args.report is not None:
        atomic_write_text(args.report, text)
    cal.write_calibrated_needle(result.needle, args.output, format=args.format, inputs=(args.manifest,))
    sys.stdout.write(text)
    print(f"wrote {args.output}")
    return 0


def _csv(reports) -> str:
    first, *rest = (r.to_csv() for r in reports)
    return first + "".join(r.split("\n", 1)[1] for r in rest)


def _validate(args) -> int:
    manifest = _outputs(args, args.csv, plot_name=f"validation_shifts_{args.needle.stem}.png")
    needle = Needle.from_file(args.needle)
    other = Needle.from_file(args.compare) if args.compare is not None else None
    if other is not None and (other.n_channels, other.n_aa) != (needle.n_channels, needle.n_aa):
        raise CalibrationError(f"{args.compare}: {other.n_channels} channels x {other.n_aa} AAs, "
                               f"{args.needle} has {needle.n_channels} x {needle.n_aa}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        measurements = cal.load_measurements(manifest, needle, (args.on,), args.angles)
        if not measurements:
            raise CalibrationError(f"{args.manifest}: no {args.on} rows")
        reports = [cal.validate(manifest, needle, label=args.needle.name, measurements=measurements)]
        if other is not None:
            reports.append(cal.validate(manifest, other, label=args.compare.name, measurements=measurements))
    for w in caught:
        _warn(args, str(w.message))
    text = reports[0].to_markdown()
    if other is not None:
        text += "\n" + reports[1].to_markdown() + "\n" + cal.comparison_markdown(*reports)
    if args.plot is not None:
        _plot(args, measurements, needle, f"validation_shifts_{args.needle.stem}.png")
    if args.csv is not None:
        atomic_write_text(args.csv, _csv(reports))
    sys.stdout.write(text)
    return 0


def _imaged_insertions(args):
    """The needle and the trials of a manifest of imaged insertions, every output checked against every input."""
    from .. import entry

    trials = entry.read_trials_manifest(args.manifest)
    inputs = [args.manifest, args.needle]
    for t in trials:
        inputs += [t.fbg, t.truth] + ([t.reference] if t.reference is not None else [])
    check_outputs(inputs, [args.json])
    return Needle.from_file(args.needle), trials


def _estimate_trials(args, needle: Needle, trials, estimate) -> list[tuple]:
    """(trial, theta0, estimate(curvatures, depth_mm, theta0_deg, noise_pm), truth) per trial, from the average of
    its recording; an error names the manifest line."""
    import math

    from .. import fbg
    from ..bayesian import NOISE_PM
    from ..errors import NeedleShapeError
    from ..evaluate import read_truth

    rows = []
    for t in trials:
        where = f"{args.manifest.name} line {t.line}"
        try:
            rec = fbg.read_recording(t.fbg, needle.n_channels, needle.n_aa)
            if t.reference is not None:
                reference = fbg.read_recording(t.reference, needle.n_channels, needle.n_aa).mean()
            elif needle.reference_wavelengths_nm is None:
                raise NeedleShapeError(f"{args.needle}: the needle file has no reference wavelengths; give a reference "
                                       "column")
            else:
                reference = None
            decode = fbg.CurvatureDecoder(needle, reference, reference_source=str(t.reference or args.needle))
            theta0 = args.theta0 if t.theta0_deg is None else t.theta0_deg
            # the average of n samples has 1/sqrt(n) of one sample's interrogator noise, as `sense`
            noise = NOISE_PM / math.sqrt(max(len(rec.wavelengths_nm), 1))
            value = estimate(decode(rec.mean()), t.depth_mm, theta0, noise)
            truth = read_truth(t.truth)
        except NeedleShapeError as exc:
            raise type(exc)(f"{where}: {exc}") from None
        rows.append((t, theta0, value, truth))
    return rows


def _entry(args) -> int:
    import json
    import math

    from .. import entry
    from ..bayesian import bayesian_shape

    def shape(curvatures, depth_mm, theta0, noise_pm):
        return bayesian_shape(needle, curvatures, depth_mm, theta0_deg=theta0, noise_pm=noise_pm)

    needle, trials = _imaged_insertions(args)
    rows = _estimate_trials(args, needle, trials, shape)
    shapes, truths = [r[2] for r in rows], [r[3] for r in rows]
    fit = entry.fit_entry_stiffness(shapes, truths, needle.stiffness, fit_theta0=args.fit_theta0, match=args.match)
    lines = [f"# The guide's rotational stiffness ({len(trials)} imaged insertions of {args.manifest.name})", "",
             fit.summary(), "", "| line | depth [mm] | theta0 [deg] | base tilt [deg] |", "| ---: | ---: | ---: | ---: |"]
    lines += [f"| {t.line} | {t.depth_mm:g} | {th:g} | {tilt:.3f} |" for (t, th, *_), tilt in zip(rows, fit.tilt_deg)]
    lines.append("")
    if not fit.significant:
        lines.append(f"The data show no significant give (compliance {fit.compliance_rad_per_nmm / fit.compliance_sd_rad_per_nmm:+.1f} "
                     f"sd from none, under {entry.SIGNIFICANT_SD:g}): keep the rigid hold (no --entry-stiffness).")
    else:
        lines.append(f"Use: --entry-stiffness {fit.stiffness_nmm_per_rad:.4g} --entry-stiffness-sd "
                     f"{fit.stiffness_sd_nmm_per_rad:.2g}")
    text = "\n".join(lines) + "\n"
    if args.json is not None:
        def num(x):
            return None if not math.isfinite(x) else float(x)

        doc = {"significant": fit.significant, "entry_stiffness_nmm_per_rad": num(fit.stiffness_nmm_per_rad),
               "entry_stiffness_sd_nmm_per_rad": num(fit.stiffness_sd_nmm_per_rad),
               "compliance_rad_per_nmm": fit.compliance_rad_per_nmm,
               "compliance_sd_rad_per_nmm": fit.compliance_sd_rad_per_nmm,
               "theta0_offset_deg": num(fit.theta0_offset_deg), "theta0_offset_sd_deg": num(fit.theta0_offset_sd_deg),
               "n_trials": fit.n_trials, "n_points": fit.n_points, "rms_before_mm": fit.rms_before_mm,
               "rms_after_mm": fit.rms_after_mm, "tilt_deg": [float(v) for v in fit.tilt_deg],
               "manifest": str(args.manifest), "needle": str(args.needle)}
        atomic_write_text(args.json, json.dumps(doc, indent=2) + "\n")
    sys.stdout.write(text)
    return 0


def _error_bar(args) -> int:
    import json

    from .. import errorbar
    from ..bayesian import tip_covariance
    from ._args import check_entry_stiffness, entry_options

    check_entry_stiffness(args)
    needle, trials = _imaged_insertions(args)
    options = dict(entry_options(args))
    if args.theta0_sd is not None:
        options["theta0_sd_deg"] = args.theta0_sd

    def bar(curvatures, depth_mm, theta0, noise_pm):
        return tip_covariance(needle, curvatures, depth_mm, theta0_deg=theta0, noise_pm=noise_pm, **options)

    rows = _estimate_trials(args, needle, trials, bar)
    covs, truths = [r[2] for r in rows], [r[3] for r in rows]
    errors, observed = errorbar.tip_errors([c.tip_mm for c in covs], truths)
    fit = errorbar.fit_error_bar_scale(errors, covs, observed=observed, truth_sd_mm=args.truth_sd)
    lines = [f"# The error bar's model-form scale ({len(trials)} imaged insertions of {args.manifest.name})", "",
             fit.summary(), "",
             "| line | depth [mm] | theta0 [deg] | tip error [mm] | radius at 1 [mm] | radius at the scale [mm] |",
             "| ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines += [f"| {t.line} | {t.depth_mm:g} | {th:g} | {e:.3f} | {r1:.3f} | {r2:.3f} |"
              for (t, th, *_), e, r1, r2 in zip(rows, fit.error_mm, fit.radius_before_mm, fit.radius_after_mm)]
    lines += ["", f"Use: --error-bar-scale {fit.scale:.3g}"]
    text = "\n".join(lines) + "\n"
    if args.json is not None:
        doc = {"error_bar_scale": fit.scale, "error_bar_scale_sd": fit.scale_sd, "n_trials": fit.n_trials,
               "coverage_before": fit.coverage_before, "coverage_after": fit.coverage_after,
               "coverage_leave_one_out": fit.coverage_loo, "at_bound": fit.at_bound, "truth_sd_mm": args.truth_sd,
               "tip_error_mm": [float(v) for v in fit.error_mm],
               "radius_before_mm": [float(v) for v in fit.radius_before_mm],
               "radius_after_mm": [float(v) for v in fit.radius_after_mm],
               "manifest": str(args.manifest), "needle": str(args.needle)}
        atomic_write_text(args.json, json.dumps(doc, indent=2) + "\n")
    sys.stdout.write(text)
    return 0

