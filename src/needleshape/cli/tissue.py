"""``needleshape fit-theta0``: the initial rotation angle theta0 fitted to ground truth (Table V).

Also the argument converters of ``--tissue`` and ``--rotations`` shared with ``needleshape sense``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .. import fbg
from .. import tissue as tm
from .._io import atomic_folder, atomic_write_text, check_outputs
from ..methods import DEFAULT_METHOD, METHODS
from ..errors import DepthError, NeedleShapeError
from ..needle import Needle
from . import EXIT_NOT_CONVERGED
from ._args import LoadAction, real


#: The simulator's physical phantoms (``needleshape simulate --tissue``), named here to point users
#: who give one to ``sense`` at the model presets measured in it.
PHANTOMS = ("soft", "hard", "soft-hard")

TISSUE_HELP = ("model tissue (eq. 3): each layer's kappa_c (1/mm at 90 mm) and thickness (mm). A tissue JSON "
               f"file, or a preset: {', '.join(tm.PRESETS)} = the paper's Table II kappa_c measured in the soft, "
               "hard or soft-hard (layer boundary at 45 mm) phantom with the jig or the beam calibration. "
               "lie-group: kappa_c fixed, omega_init fitted; bayesian: the layers split the load (other methods: "
               "ignored; default: one layer)")


def model_tissue_hint(text: str) -> str | None:
    """A clearer message when a simulator phantom name is given where a model tissue is wanted."""
    if text in PHANTOMS:
        return (f"{text!r} is a simulator phantom (needleshape simulate --tissue); the model needs kappa_c values: "
                f"give {text}-jig or {text}-beam (Table II, jig or beam calibration) or a model tissue JSON file")
    return None


def add_model_options(p: argparse.ArgumentParser) -> None:
    """``--tissue``, ``--rotations`` and ``--fit-kappa-c`` (lie-group model only).

    ``args.tissue``/``args.rotations`` are parsed values; ``args.tissue_file``/``args.rotations_file``
    the files they came from (None for a preset or an inline list), for the output checks.
    """
    p.add_argument("--tissue", action=LoadAction, loader=tm.load_tissue, hint=model_tissue_hint, default=None,
                   metavar="PRESET|TISSUE.json", help=TISSUE_HELP)
    p.add_argument("--rotations", action=LoadAction, loader=tm.load_rotations, default=None,
                   metavar="DEPTH:DEG[,...]|FILE",
                   help="needle rotations during insertion: at insertion depth DEPTH (mm) turned by DEG (deg) about "
                        "its axis, e.g. 60:180, or a file of such events (bayesian and lie-group methods; default: none; "
                        "`needleshape docs tissue`)")
    p.add_argument("--fit-kappa-c", action="store_true",
                   help="with --tissue: fit every reached layer's kappa_c too, instead of fixing them (default: fixed)")
    p.set_defaults(tissue_file=None, rotations_file=None)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit-theta0", help="fit the initial rotation angle theta0 to ground-truth points",
        description="Fit theta0 (R(0) = Rot_x(theta0)) of one or more trials by minimising the RMSE (eq. 10) "
                    "between the model shape and ground-truth points (Kim et al., Fig. 8 and Table V).")
    p.add_argument("fbg", metavar="FBG", nargs="+", help="recording(s), one per trial (interrogator log or CSV)")
    p.add_argument("--needle", required=True, metavar="NEEDLE.json", help="needle file (the lab's JSON or needleshape's own)")
    p.add_argument("--truth", metavar="POINTS.csv", nargs="+", required=True,
                   help="ground truth per trial, in the order of FBG: CSV z_mm,y_mm (images) or x_mm,y_mm,z_mm")
    p.add_argument("--reference", metavar="REF", help="recording of the unstrained needle, averaged "
                                                      "(default: the needle file's reference wavelengths)")
    p.add_argument("--depth", type=real(0.0, 10_000.0, lo_open=True), metavar="MM",
                   help="insertion depth L (mm; default: each recording's depth_mm column)")
    p.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"shape method whose theta0 is fitted (default {DEFAULT_METHOD})")
    add_model_options(p)
    p.add_argument("--bound", type=real(0.0, 90.0, lo_open=True, hi_open=True), default=10.0, metavar="DEG",
                   help="search theta0 in [-DEG, DEG] (deg, default 10)")
    p.add_argument("--ds", type=real(0.01, 10.0), default=0.5, metavar="MM",
                   help="spacing of the shapes' points along the needle (mm, 0.01-10, default 0.5)")
    p.add_argument("-o", "--output", type=Path, metavar="DIR",
                   help="write theta0.json (per-trial fits, statistics) and shape_NN.csv (trial NN's shape at its "
                        "fitted theta0) into DIR (created; a rerun replaces it whole; default: print the table only)")
    p.set_defaults(handler=run)


def _reference(args, needle: Needle) -> np.ndarray:
    if args.reference:
        ref = fbg.read_recording(args.reference, needle.n_channels, needle.n_aa).mean()
        if np.isnan(ref).any():
            raise NeedleShapeError(f"{args.reference}: peaks lost in every sample of the reference")
        return ref
    if needle.reference_wavelengths_nm is None:
        raise NeedleShapeError(f"{args.needle}: the needle file has no reference wavelengths; give --reference REF")
    return needle.reference_wavelengths_nm


def _depth(args, rec: fbg.Recording, path: str) -> float:
    if args.depth is not None:
        return float(args.depth)
    if rec.depth_mm is None:
        raise DepthError(f"{path}: no --depth given and the recording has no depth_mm column")
    if np.ptp(rec.depth_mm) > 1e-9:
        raise DepthError(f"{path}: the depth changes during the recording; give --depth")
    return float(rec.depth_mm[0])


def _json_list(a: np.ndarray) -> list:
    """Floats for JSON, None for NaN (the baselines have no w_init)."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(a, dtype=float).reshape(-1)]


def run(args: argparse.Namespace) -> int:
    if len(args.truth) != len(args.fbg):
        raise NeedleShapeError(f"{len(args.fbg)} recording(s) but {len(args.truth)} --truth file(s); give one truth per recording")
    needle = Needle.from_file(args.needle)
    inputs = [args.needle, args.reference, *args.fbg, *args.truth, args.tissue_file, args.rotations_file]
    check_outputs(inputs, [], records=[args.output])
    decode = fbg.CurvatureDecoder(needle, _reference(args, needle))
    if args.method not in ("lie-group", "bayesian") and (args.tissue is not None or args.rotations is not None):
        print(f"needleshape fit-theta0: note: --tissue/--rotations apply to the bayesian and lie-group methods only; "
              f"{args.method} ignores them", file=sys.stderr)
    rows, shapes, not_converged = [], [], []
    from .. import evaluate  # scipy.interpolate: imported only when this command runs

    for i, (fbg_path, truth_path) in enumerate(zip(args.fbg, args.truth), start=1):
        rec = fbg.read_recording(fbg_path, needle.n_channels, needle.n_aa)
        depth = _depth(args, rec, fbg_path)
        truth = evaluate.read_truth(truth_path)
        kappa = decode(rec.mean())

        def shape_for(th: float, kappa=kappa, depth=depth):
            if args.method == "bayesian":
                return METHODS[args.method](needle, kappa, depth, theta0_deg=th, ds_mm=args.ds, tissue=args.tissue,
                                            rotations=args.rotations)
            if args.method != "lie-group":
                return METHODS[args.method](needle, kappa, depth, theta0_deg=th, ds_mm=args.ds)
            return tm.estimate_in_tissue(needle, kappa, depth, args.tissue, rotations=args.rotations, theta0_deg=th,
                                         fit_kappa_c=args.fit_kappa_c, ds_mm=args.ds)

        try:
            fit = tm.fit_theta0(shape_for, truth, bound_deg=args.bound)
        except NeedleShapeError as exc:
            raise type(exc)(f"trial {i} ({fbg_path}): {exc}") from None
        if not fit.result.converged:
            not_converged.append(i)
            print(f"needleshape fit-theta0: warning: trial {i}: the fit {fit.result.message}", file=sys.stderr)
        if abs(abs(fit.theta0_deg) - args.bound) < 1e-2 * args.bound:
            print(f"needleshape fit-theta0: warning: trial {i}: theta0 at the search bound {args.bound} deg", file=sys.stderr)
        rows.append({"trial": i, "fbg": fbg_path, "truth": truth_path, "depth_mm": depth, "theta0_deg": fit.theta0_deg,
                     "rmse_mm": fit.rmse_mm, "tip_error_mm": fit.tip_error_mm,
                     "method": args.method, "kappa_c_per_mm": _json_list(fit.result.kappa_c),
                     "w_init_per_mm": _json_list(fit.result.w_init)})
        shapes.append(fit.result)
    stat = tm.theta0_statistics(r["theta0_deg"] for r in rows)
    lines = ["trial  theta0_deg   rmse_mm  tip_error_mm  fbg  truth"]
    lines += [f"{r['trial']:5d}  {r['theta0_deg']:10.4f}  {r['rmse_mm']:8.4f}  {r['tip_error_mm']:12.4f}  {r['fbg']}  {r['truth']}"
              for r in rows]
    std = f"{stat.std:.4f}" if stat.n > 1 else "-"
    lines.append(f"theta0: mean {stat.mean:.4f} deg, std {std} deg over {stat.n} trial(s)")
    predicted = tm.theta0_prediction_sd(r["theta0_deg"] for r in rows)  # NaN for one trial
    if math.isfinite(predicted):
        also = "" if args.output is None else f", or --theta0 {args.output}/theta0.json"
        lines.append(f"a new insertion in this set-up: --theta0 {stat.mean:.4f} --theta0-sd {predicted:.4f}{also} (sense, "
                     "live, bag sense; the sd widens the bayesian method's tip_radius95_mm)")
    if args.output is not None:
        width = max(2, len(str(len(rows))))
        for r in rows:
            r["shape"] = f"shape_{r['trial']:0{width}d}.csv"
        payload = {"trials": rows, "theta0_deg": {"mean": stat.mean, "std": stat.std if stat.n > 1 else None, "n": stat.n,
                                                  "prediction_sd": predicted if math.isfinite(predicted) else None},
                   "tissue": args.tissue.to_dict() if args.tissue is not None else None,
                   "rotations": args.rotations.to_text() if args.rotations is not None else None}
        with atomic_folder(args.output, what="needleshape fit-theta0") as folder:
            atomic_write_text(folder / "theta0.json", json.dumps(payload, indent=2) + "\n")
            for r, shape in zip(rows, shapes):
                evaluate.write_shape(folder / r["shape"], shape.s_mm, shape.positions_mm)
        lines.append(f"wrote {args.output}/theta0.json and {len(rows)} shape(s) at the fitted theta0")
    sys.stdout.write("\n".join(lines) + "\n")
    if not_converged:
        print(f"needleshape fit-theta0: warning: the fit of trial(s) {', '.join(map(str, not_converged))} did not "
              f"converge; their theta0 is doubtful (everything was written; exit code {EXIT_NOT_CONVERGED})",
              file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0
