"""``needleshape sense``: FBG recording -> needle shape (CSV, .npz, .mat, .h5) and a figure."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .. import fbg
from .._io import atomic_write_text, check_outputs
from ..methods import DEFAULT_METHOD, METHODS
from ..errors import DepthError, NeedleShapeError
from ..needle import Needle, example_needle_path
from ..shape_files import shape_csv, shape_format, write_shapes
from . import EXIT_NOT_CONVERGED
from ._args import (add_entry_stiffness, add_error_bar_scale, add_theta0, check_entry_stiffness, entry_options,
                    error_bar_options, real, theta0_options)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sense", help="needle shape from an FBG recording (file -> shape CSV, .npz, .mat, .h5, figure)",
        description="Estimate the inserted needle's shape from FBG wavelengths (eqs. 1-9 of Kim et al.): "
                    "the average of all samples, or one shape per sample (--each). Shapes run from the "
                    "insertion point (s = 0) to the tip, in mm in the insertion frame "
                    "(`needleshape docs conventions`).",
        epilog=f"Exit code {EXIT_NOT_CONVERGED}: a fit did not converge; the shape is still written and stderr "
               "says which sample and why. Exit code 2: bad input, nothing written.")
    p.add_argument("fbg", metavar="FBG", help="recording: the lab's interrogator log, or CSV with CH{c}_AA{a} columns "
                                             "(optional time_s, depth_mm)")
    p.add_argument("--needle", required=True, metavar="NEEDLE.json", help="needle file (the lab's JSON or needleshape's own)")
    p.add_argument("--reference", metavar="REF", help="recording of the unstrained needle, averaged "
                                                      "(default: the needle file's reference wavelengths)")
    p.add_argument("--depth", type=real(0.0, 10_000.0, lo_open=True), metavar="MM",
                   help="insertion depth L (mm; default: the recording's depth_mm column)")
    add_theta0(p, 180.0, "initial rotation angle theta0, R(0) = Rot_x(theta0) (deg, default 0)")
    p.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"shape method (default {DEFAULT_METHOD})")
    p.add_argument("--ds", type=real(0.01, 10.0), default=0.5, metavar="MM",
                   help="spacing of the output points along the needle (mm, 0.01-10, default 0.5)")
    p.add_argument("--each", action="store_true",
                   help="one shape per sample, numbered from 0 (default: one shape from the average of all samples)")
    p.add_argument("-o", "--output", metavar="SHAPE.csv|.npz|.mat|.h5",
                   help="write the shape here; the extension picks the format (CSV s_mm,x_mm,y_mm,z_mm; NumPy, MATLAB "
                        "or HDF5 with the same table plus curvatures: `needleshape docs conventions`; default: CSV "
                        "on stdout)")
    p.add_argument("--params-json", metavar="FILE.json",
                   help="also write tip_radius95_mm (the 95 %% error sphere of the tip, bayesian method), kappa_c, w_init, "
                        "cost, AAs used (numbered from 1) as JSON (default: none)")
    p.add_argument("--plot", metavar="FIGURE.png",
                   help="also draw the shape in three views (yz, xz, xy; mm) as PNG (needs needleshape[plot]; default: none)")
    p.add_argument("--truth", metavar="POINTS.csv",
                   help="ground truth drawn in --plot: CSV z_mm,y_mm (image) or x_mm,y_mm,z_mm (default: none)")
    p.add_argument("--sigma", type=real(0.0, 1.0, lo_open=True), metavar="1/MM",
                   help="lie-group: curvature noise for the noise-only figure noise_uncertainty in --params-json "
                        "(1/mm; default: from the residuals)")
    add_entry_stiffness(p)
    add_error_bar_scale(p)
    from .tissue import add_model_options

    add_model_options(p)  # --tissue, --rotations, --fit-kappa-c
    p.set_defaults(handler=run)


def _model_kwargs(args, needle, depth_mm: float) -> dict:
    """Keyword arguments of the model beyond the single layer (tissue, rotations).

    The baselines take no tissue: they get nothing (with a note on stderr, once). With rotations
    the fit runs in the needle's turned frame; :func:`run` turns the shape into the insertion frame.
    """
    tissue, rotations = getattr(args, "tissue", None), getattr(args, "rotations", None)
    if tissue is None and rotations is None:
        return {}
    if args.method == "bayesian":  # layers and rotations split its load; it returns the insertion frame
        return {"tissue": tissue, "rotations": rotations}
    if args.method != "lie-group":
        if not getattr(args, "_tissue_note", False):
            print(f"needleshape sense: note: --tissue/--rotations apply to the bayesian and lie-group methods only; "
                  f"{args.method} ignores them", file=sys.stderr)
            args._tissue_note = True
        return {}
    from ..tissue import model_kwargs

    return model_kwargs(depth_mm, tissue, rotations=rotations, theta0_deg=args.theta0,
                        fit_kappa_c=getattr(args, "fit_kappa_c", False))


def run(args: argparse.Namespace) -> int:
    inputs = [args.needle, args.fbg, args.reference, args.truth, args.tissue_file, args.rotations_file, args.theta0_file]
    check_outputs(inputs, [args.output, args.params_json, args.plot])
    if args.output is not None:
        shape_format(args.output)  # an unknown extension, or .h5 without h5py: before any work
    if args.truth is not None and args.plot is None:
        raise NeedleShapeError("--truth is drawn in the --plot figure; give --plot FIGURE.png too")
    check_entry_stiffness(args)
    theta0_kw = theta0_options(args)  # refused for a method without an error bar, before any work
    bar_kw = error_bar_options(args)  # so is --error-bar-scale
    if args.plot is not None:
        _plot_ready(args.plot)
    needle = Needle.from_file(args.needle)
    truth = None
    if args.truth is not None:
        from ..evaluate import read_truth

        truth = read_truth(args.truth)
    rec = fbg.read_recording(args.fbg, needle.n_channels, needle.n_aa)
    if args.reference:
        # a grating lost in every sample averages to NaN, which the decoder refuses, naming it
        reference = fbg.read_recording(args.reference, needle.n_channels, needle.n_aa).mean()
    elif needle.reference_wavelengths_nm is None:
        raise NeedleShapeError(f"{args.needle}: the needle file has no reference wavelengths; give --reference REF")
    else:
        reference = None  # the needle file's own
    decode = fbg.CurvatureDecoder(needle, reference, reference_source=args.reference or args.needle)

    if args.each:
        samples = list(rec.wavelengths_nm)
        depths = _depths(args, rec, len(samples))
    else:
        samples = [rec.mean()]
        depths = _depths(args, rec, 1)
    method = METHODS[args.method]
    results = []
    not_converged = []
    previous = None
    for i, (sample, depth) in enumerate(zip(samples, depths)):  # samples are numbered from 0
        where = f"sample {i}: " if args.each else ""
        kappa = decode(sample)
        kw = dict(theta0_deg=args.theta0, ds_mm=args.ds, **_model_kwargs(args, needle, depth))
        if args.method == "bayesian":
            from ..bayesian import NOISE_PM

            # the average of n samples has 1/sqrt(n) of one sample's interrogator noise
            kw["noise_pm"] = NOISE_PM if args.each else NOISE_PM / math.sqrt(max(len(rec.wavelengths_nm), 1))
            kw.update(entry_options(args), **theta0_kw, **bar_kw)
        if args.method == "lie-group" and previous is not None:
            n_params = kw["intrinsic"].n_params if kw.get("intrinsic") is not None else 1
            if previous.eta.size == 3 + n_params:
                kw["x0"] = previous.eta  # warm start from the previous sample
        try:
            res = method(needle, kappa, depth, **kw)
        except (TypeError, ValueError) as exc:
            raise NeedleShapeError(f"{args.fbg}: {where}{exc}") from None
        except NeedleShapeError as exc:
            raise type(exc)(f"{args.fbg}: {where}{exc}") from None
        if args.method == "lie-group" and getattr(args, "rotations", None) is not None:
            from ..tissue import to_insertion_frame

            res = to_insertion_frame(res, args.rotations)  # the fit ran in the needle's turned frame
        if not res.converged:
            not_converged.append(i)
        elif res.message not in ("converged", "no fit", "closed form"):  # lost peaks, too few AAs
            print(f"needleshape sense: warning: {where}{res.message}", file=sys.stderr)
        previous = res
        results.append(res)
    for note in needle.assumptions:
        print(f"needleshape sense: note: {note}", file=sys.stderr)

    if args.params_json is not None:
        payload = [_params(r, args.sigma) for r in results]
        if args.each:
            for i, item in enumerate(payload):
                item["sample"] = i
        atomic_write_text(args.params_json, json.dumps(payload if args.each else payload[0], indent=2) + "\n")
    if args.output is not None:
        write_shapes(args.output, results, with_sample=args.each)
    else:
        sys.stdout.write(shape_csv(results, with_sample=args.each))
    if args.plot is not None:
        from ..plot import save_three_view

        name = f"{Path(args.fbg).name} ({args.method}" + (f", {len(results)} samples)" if args.each else ")")
        save_three_view(args.plot, results, truth, title=name)
    if not_converged:
        _report_not_converged(args, results, not_converged)
        return EXIT_NOT_CONVERGED
    _warn_against_bevel(args, results)
    return 0


#: |omega_1| (1/mm) below which a bend's direction is not judged (noise, a nearly straight needle).
AGAINST_BEVEL_PER_MM = 2e-4


def _warn_against_bevel(args, results) -> None:
    """Warn when the AAs bend the needle against its bevel (omega_1 < 0), with no rotation given.

    A bevel-tip needle bends towards its bevel (omega_1 > 0, docs/conventions.md). Curvatures of the
    opposite sign (and none of the bevel's beyond noise) are what swapped insertion and reference recordings give; a method
    without the bevel in its model (a closed form) then returns the mirrored shape without a
    complaint, which is also what a needle turned by 180 degrees would look like: hence a warning,
    not an error.
    """
    if getattr(args, "rotations", None) is not None or abs(args.theta0) >= 90:
        return
    against = [i for i, r in enumerate(results)
               if r.measured.size and r.measured[:, 0].min() < -AGAINST_BEVEL_PER_MM
               and r.measured[:, 0].max() < AGAINST_BEVEL_PER_MM]
    if not against:
        return
    which = f"in {len(against)} of {len(results)} samples " if args.each else ""
    print(f"needleshape sense: warning: the needle bends against its bevel {which}(omega_1 < 0, tip "
          f"y = {results[against[0]].positions_mm[-1, 1]:+.2f} mm): were the insertion and the reference recordings "
          "swapped? If the needle was turned by 180 degrees, give --rotations or --theta0", file=sys.stderr)


def _report_not_converged(args, results, indices: list[int]) -> None:
    """One line on stderr: which fits did not converge, why it matters, what was written."""
    first = results[indices[0]]
    which = (f"{len(indices)} of {len(results)} samples (first: sample {indices[0]})" if args.each
             else "the fit")
    detail = first.message.removeprefix("did not converge").strip("; ")
    print(f"needleshape sense: warning: {which} did not converge after {first.iterations} iterations "
          f"(cost {first.cost:.3g}{'; ' + detail if detail else ''}): the measured curvatures do not fit the model; "
          "check that the reference is the unstrained needle and the depth is right. The shape was written anyway; "
          f"exit code {EXIT_NOT_CONVERGED}", file=sys.stderr)


def _plot_ready(path) -> None:
    if not str(path).lower().endswith(".png"):
        raise NeedleShapeError(f"--plot {path}: the figure is written as PNG; give a .png file name")
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise NeedleShapeError("--plot needs matplotlib: pip install needleshape[plot]") from None


def _params(result, sigma) -> dict:
    out = result.params()
    if result.method != "lie-group":
        return out
    try:
        unc = result.noise_uncertainty(sigma)
    except NeedleShapeError as exc:
        out["noise_uncertainty"] = f"not estimated: {exc}"
        return out
    # the fit's scatter under curvature noise only: not the shape's error (tip_radius95_mm is, where a
    # method computes one)
    out["noise_uncertainty"] = {
        "sigma_per_mm": unc.sigma_per_mm,
        "sigma_estimated_from_residuals": unc.sigma_estimated,
        "eta_std_per_mm": unc.eta_std.tolist(),
        "tip_std_mm": unc.tip_std_mm.tolist(),
        "note": "curvature noise only, linearised around the fit; calibration and model-form error are not included "
                "(see tip_radius95_mm and --method bayesian)",
    }
    return out


def _depths(args, rec: fbg.Recording, n: int) -> list[float]:
    if args.depth is not None:
        return [args.depth] * n
    if rec.depth_mm is None:
        raise DepthError(f"{args.fbg}: no --depth given and the recording has no depth_mm column")
    if n == 1:
        if np.ptp(rec.depth_mm) > 1e-9:
            raise DepthError(f"{args.fbg}: the depth changes during the recording ({rec.depth_mm.min()}-{rec.depth_mm.max()} mm); use --each or --depth")
        return [float(rec.depth_mm[0])]
    return [float(d) for d in rec.depth_mm]


def default_example() -> tuple[str, str, str]:
    """The bundled needle and recordings (for the README's example)."""
    from importlib import resources

    base = resources.files("needleshape") / "data"
    return str(example_needle_path()), str(base / "example_insertion.txt"), str(base / "example_reference.txt")
