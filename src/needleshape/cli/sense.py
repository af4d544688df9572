"""``needleshape sense``: FBG recording -> needle shape CSV."""

from __future__ import annotations

import argparse
import io
import json
import math
import sys

import numpy as np

from .. import fbg
from .._io import atomic_write_text, check_outputs
from ..methods import DEFAULT_METHOD, METHODS
from ..errors import DepthError, NeedleShapeError
from ..needle import Needle, example_needle_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sense", help="needle shape from an FBG recording",
        description="Estimate the inserted needle's shape from FBG wavelengths (eqs. 1-9 of Kim et al.).")
    p.add_argument("fbg", metavar="FBG", help="recording: interrogator log or CSV with CH{c}_AA{a} columns")
    p.add_argument("--needle", required=True, metavar="NEEDLE.json", help="needle file (the lab's JSON or needleshape's own)")
    p.add_argument("--reference", metavar="REF", help="recording of the unstrained needle (default: the needle file's reference wavelengths)")
    p.add_argument("--depth", type=float, metavar="MM", help="insertion depth (mm); default: the recording's depth_mm column")
    p.add_argument("--theta0", type=float, default=0.0, metavar="DEG", help="initial rotation angle theta0 (deg), R(0) = Rot_x(theta0)")
    p.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"shape method (default {DEFAULT_METHOD}; see needleshape.methods)")
    p.add_argument("--ds", type=float, default=0.5, metavar="MM", help="integration step (mm, default 0.5)")
    p.add_argument("--each", action="store_true", help="one shape per sample instead of the average of all samples")
    p.add_argument("-o", "--output", metavar="SHAPE.csv", help="write the shape here (default: stdout)")
    p.add_argument("--params-json", metavar="FILE", help="write kappa_c, w_init, cost, AAs used, uncertainty as JSON")
    p.add_argument("--sigma", type=float, metavar="PER_MM",
                   help="curvature noise (1/mm) for the uncertainty in --params-json (default: from the residuals)")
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
    if args.method != "lie-group":
        if not getattr(args, "_tissue_note", False):
            print(f"needleshape sense: note: --tissue/--rotations apply to the lie-group method only; "
                  f"{args.method} ignores them", file=sys.stderr)
            args._tissue_note = True
        return {}
    from ..tissue import model_kwargs

    return model_kwargs(depth_mm, tissue, rotations=rotations, theta0_deg=args.theta0,
                        fit_kappa_c=getattr(args, "fit_kappa_c", False))


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.ds) and args.ds > 0):
        raise NeedleShapeError(f"--ds: the integration step must be > 0 mm, got {args.ds}")
    if args.depth is not None and not (math.isfinite(args.depth) and args.depth > 0):
        raise DepthError(f"--depth: the insertion depth must be > 0 mm, got {args.depth}")
    inputs = [args.needle, args.fbg, args.reference, args.tissue_file, args.rotations_file]
    check_outputs(inputs, [args.output, args.params_json])
    out, pjson = args.output, args.params_json
    needle = Needle.from_file(args.needle)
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
    previous = None
    for i, (sample, depth) in enumerate(zip(samples, depths)):
        kappa = decode(sample)
        kw = dict(theta0_deg=args.theta0, ds_mm=args.ds, **_model_kwargs(args, needle, depth))
        if args.method == "lie-group" and previous is not None:
            n_params = kw["intrinsic"].n_params if kw.get("intrinsic") is not None else 1
            if previous.eta.size == 3 + n_params:
                kw["x0"] = previous.eta  # warm start from the previous sample
        try:
            res = method(needle, kappa, depth, **kw)
        except (TypeError, ValueError) as exc:
            raise NeedleShapeError(f"sample {i + 1}: {exc}") from None
        except NeedleShapeError as exc:
            raise type(exc)(f"{args.fbg}: sample {i + 1}: {exc}" if args.each else f"{args.fbg}: {exc}") from None
        if args.method == "lie-group" and getattr(args, "rotations", None) is not None:
            from ..tissue import to_insertion_frame

            res = to_insertion_frame(res, args.rotations)  # the fit ran in the needle's turned frame
        if res.message not in ("converged", "no fit"):  # lost peaks, too few AAs, no convergence
            where = f"sample {i + 1}: " if args.each else ""
            print(f"needleshape sense: warning: {where}{res.message}", file=sys.stderr)
        previous = res
        results.append(res)
    for note in needle.assumptions:
        print(f"needleshape sense: note: {note}", file=sys.stderr)

    text = _shape_csv(results, each=args.each)
    if pjson is not None:
        payload = [_params(r, args.sigma) for r in results]
        payload = payload if args.each else payload[0]
        atomic_write_text(pjson, json.dumps(payload, indent=2) + "\n")
    if out is not None:
        atomic_write_text(out, text)
    else:
        sys.stdout.write(text)
    return 0


def _params(result, sigma) -> dict:
    out = result.params()
    if result.method != "lie-group":
        return out
    try:
        unc = result.uncertainty(sigma)
    except NeedleShapeError as exc:
        out["uncertainty"] = f"not estimated: {exc}"
        return out
    out["uncertainty"] = {
        "sigma_per_mm": unc.sigma_per_mm,
        "sigma_estimated_from_residuals": unc.sigma_estimated,
        "eta_std": unc.eta_std.tolist(),
        "tip_std_mm": unc.tip_std_mm.tolist(),
        "note": "linearised around the fit; model error is not included",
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


def _shape_csv(results, each: bool) -> str:
    buf = io.StringIO()
    buf.write(("sample," if each else "") + "s_mm,x_mm,y_mm,z_mm\n")
    for i, r in enumerate(results):
        table = np.column_stack([r.s_mm, r.positions_mm])
        for row in table:
            buf.write((f"{i + 1}," if each else "") + ",".join(f"{v:.6f}" for v in row) + "\n")
    return buf.getvalue()


def default_example() -> tuple[str, str, str]:
    """The bundled needle and recordings (for the README's example)."""
    from importlib import resources

    base = resources.files("needleshape") / "data"
    return str(example_needle_path()), str(base / "example_insertion.txt"), str(base / "example_reference.txt")
