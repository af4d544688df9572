"""``needleshape bag info`` and ``needleshape bag sense``: the lab's ROS 2 bags (rosbag2 sqlite3 / MCAP).

Examples::

    needleshape bag info run.mcap
    needleshape bag sense run/ --needle needle.json -o run_shapes/ --rate 50 --report rep/
    needleshape bag sense run/ --needle needle.json -o out/ --remap /needle:=/needle2 --storage mcap
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from ..errors import DepthError, NeedleShapeError
from ..methods import DEFAULT_METHOD, METHODS

_LAB = (("raw", "peak wavelengths"), ("processed", "wavelength shifts"), ("stage", "insertion stage"),
        ("gt_shape", "camera ground truth"), ("shape", "shape"), ("curvatures", "AA curvatures"),
        ("kappac", "kappa_c"), ("winit", "omega_init"), ("tip_radius95", "tip 95% radius"))


def register(sub: argparse._SubParsersAction) -> None:
    from ._args import add_entry_stiffness, add_error_bar_scale, add_theta0, integer, real

    p = sub.add_parser("bag", help="ROS 2 bags: summary, reprocessing to shapes (rosbag2 sqlite3 and MCAP)",
                       description="Read the lab's ROS 2 recordings (rosbag2 folders, .db3 or .mcap) and reprocess "
                                   "them into shapes on the lab's topics (`needleshape docs ros2`).")
    bsub = p.add_subparsers(dest="bag_command", metavar="SUBCOMMAND")
    bsub.required = True

    info = bsub.add_parser("info", help="storage, duration, topics with types, counts and rates",
                           description="Summarise a bag: storage format, duration, every topic with its type, "
                                       "message count and rate, and which of the lab's topics are present.")
    info.add_argument("bag", metavar="BAG", help="rosbag2 folder, or a .db3 / .mcap file")
    _remap_option(info)
    info.set_defaults(handler=run_info)

    s = bsub.add_parser("sense", help="a shape per sample of a bag, written with a copy of the bag to a new bag",
                        description="Recompute the needle shape for the samples of a recorded bag (the lab's "
                                    "raw or processed FBG wavelengths and its insertion stage) and write a new bag: "
                                    "every input message copied, plus the shape (PoseArray), curvatures, kappa_c, "
                                    "omega_init and the tip's 95% radius when the method has one. With camera ground "
                                    "truth in the bag, prints tip error and RMSE (eq. 10) per depth.")
    s.add_argument("bag", metavar="BAG", help="rosbag2 folder, or a .db3 / .mcap file")
    s.add_argument("--needle", required=True, metavar="NEEDLE.json", help="needle file (the lab's JSON or needleshape's own)")
    s.add_argument("-o", "--output", required=True, metavar="OUT_BAG",
                   help="new bag folder (new, empty, or a bag needleshape wrote, which is replaced)")
    s.add_argument("--reference", metavar="REF",
                   help="recording of the unstrained needle (default: the needle file's reference wavelengths, "
                        "else the first --reference-samples samples before the stage moves)")
    s.add_argument("--reference-samples", type=integer(1, 1_000_000), default=200, metavar="N",
                   help="samples averaged into a captured reference (default 200)")
    s.add_argument("--processed", action="store_true",
                   help="read the processed topic (wavelength shifts) (default: the raw wavelengths)")
    s.add_argument("--depth", type=real(0.0, 10_000.0, lo_open=True), metavar="MM",
                   help="fixed insertion depth, mm (default: the stage topic)")
    s.add_argument("--depth-axis", choices=("x", "y", "z"), default="y",
                   help="stage pose coordinate that is the insertion depth, mm (default y, as the lab's node)")
    s.add_argument("--depth-resolution", type=real(0.0, 100.0), default=0.0, metavar="MM",
                   help="round the stage depth to this step before fitting, mm (default 0: exact)")
    add_theta0(s, 360.0, "initial rotation angle theta0, deg (default 0)")
    s.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                   help=f"shape method (default {DEFAULT_METHOD}; see needleshape.methods)")
    s.add_argument("--ds", type=real(1e-3, 10.0), default=0.5, metavar="MM",
                   help="integration step = pose spacing, mm (default 0.5)")
    from .tissue import add_model_options

    add_model_options(s)  # --tissue, --rotations, --fit-kappa-c
    add_entry_stiffness(s)
    add_error_bar_scale(s)
    every = s.add_mutually_exclusive_group()
    every.add_argument("--every", type=integer(1, 10_000_000), default=1, metavar="N",
                       help="shape for every N-th sample (default 1: all)")
    every.add_argument("--rate", type=real(0.0, 1e6, lo_open=True), default=None, metavar="HZ",
                       help="at most HZ shapes per second of bag time, Hz (default: --every)")
    _remap_option(s)
    s.add_argument("--storage", choices=("sqlite3", "mcap"), default=None, help="output storage (default: the input's)")
    s.add_argument("--frame-id", default="needle", metavar="FRAME",
                   help="header.frame_id of the shapes (default needle, as the lab's node)")
    s.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="with ground truth: write summary.md, summary.csv (per depth) and errors.csv into DIR "
                        "(default: the table on stdout only)")
    s.add_argument("--quiet", action="store_true", help="no progress bar (default: a progress bar on stderr)")
    s.set_defaults(handler=run_sense)


def _remap_option(p) -> None:
    p.add_argument("-r", "--remap", action="append", default=[], metavar="FROM:=TO",
                   help="rename a topic or a namespace, as ros2 --ros-args -r (e.g. /needle:=/needle2); repeatable "
                        "(default: the lab's names)")


def _topics(args):
    from ..ros.topics import Topics

    return Topics().remapped(args.remap)


# ------------------------------------------------------------------------------------------- info
def run_info(args) -> int:
    from ..ros.bag import bag_info

    topics = _topics(args)
    info = bag_info(args.bag)
    out = [f"bag:       {info.path}", f"storage:   {info.storage}",
           f"duration:  {info.duration_s:.3f} s", f"messages:  {info.message_count}", "topics:"]
    width = max((len(t.name) for t in info.topics), default=0)
    twidth = max((len(t.msgtype) for t in info.topics), default=0)
    for t in info.topics:
        rate = "-" if math.isnan(t.rate_hz) else f"{t.rate_hz:.4g} Hz"
        out.append(f"  {t.name:<{width}}  {t.msgtype:<{twidth}}  {t.count:>8} msgs  {rate}")
    expected = {**topics.inputs, **topics.outputs}
    out.append("lab topics:")
    for key, what in _LAB:
        name = getattr(topics, key)
        t = info.topic(name)
        if t is None:
            state = "absent"
        elif t.msgtype != expected[name]:
            state = f"PRESENT WITH TYPE {t.msgtype} (expected {expected[name]})"
        else:
            state = f"present ({t.count} msgs)"
        out.append(f"  {what:<20} {name:<{width}}  {state}")
    print("\n".join(out))
    return 0


# ------------------------------------------------------------------------------------------- sense
class _Bar:
    """A progress bar on stderr: redrawn in place on a terminal (10 times a second), a line per 10% otherwise."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = self.last = time.perf_counter()
        self.last_decile = -1

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        frac = done / total if total else 1.0
        if self.tty:
            if now - self.last < 0.1 and done < total:
                return
        elif int(frac * 10) <= self.last_decile and done < total:
            return
        self.last, self.last_decile = now, int(frac * 10)
        elapsed = now - self.t0
        rate = done / elapsed if elapsed > 0 else 0.0
        line = f"[{'#' * int(30 * frac):<30}] {done}/{total} samples  {elapsed:6.1f} s  {rate:7.0f} samples/s"
        self.stream.write(("\r" + line + ("\n" if done == total else "")) if self.tty else line + "\n")
        self.stream.flush()


def run_sense(args) -> int:
    from .. import fbg
    from .._io import check_outputs
    from ._args import check_entry_stiffness, error_bar_options, theta0_options
    from ..needle import Needle
    from ..ros.bag import check_output_bag
    from ..ros.reprocess import SenseOptions

    if not (math.isfinite(args.ds) and args.ds > 0):
        raise NeedleShapeError(f"--ds: the integration step must be > 0 mm, got {args.ds}")
    if args.depth is not None and not (math.isfinite(args.depth) and args.depth > 0):
        raise DepthError(f"--depth: the insertion depth must be > 0 mm, got {args.depth}")
    if args.every < 1:
        raise NeedleShapeError(f"--every {args.every}: must be >= 1")
    check_entry_stiffness(args)
    theta0_kw = theta0_options(args)  # refused for a method without an error bar, before any work
    bar_kw = error_bar_options(args)  # so is --error-bar-scale
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        raise NeedleShapeError(f"--rate {args.rate}: must be > 0 Hz")
    if args.reference_samples < 1:
        raise NeedleShapeError(f"--reference-samples {args.reference_samples}: must be >= 1")
    if not (math.isfinite(args.depth_resolution) and args.depth_resolution >= 0):
        raise NeedleShapeError(f"--depth-resolution {args.depth_resolution}: must be >= 0 mm")
    if args.fit_kappa_c and args.tissue is None:
        raise NeedleShapeError("--fit-kappa-c needs --tissue")
    topics = _topics(args)
    inputs = [args.bag, args.needle, args.reference, args.tissue_file, args.rotations_file, args.theta0_file]
    reports = [] if args.report is None else [args.report / n for n in ("summary.md", "summary.csv", "errors.csv")]
    check_output_bag(args.output, inputs)  # before any computing
    check_outputs(inputs + [args.output], reports, folders=[args.report])
    needle = Needle.from_file(args.needle)
    reference = None
    if args.reference:
        reference = fbg.read_recording(args.reference, needle.n_channels, needle.n_aa).mean()
    options = SenseOptions(method=args.method, theta0_deg=args.theta0, ds_mm=args.ds, tissue=args.tissue,
                           rotations=args.rotations, fit_kappa_c=args.fit_kappa_c, every=args.every, rate_hz=args.rate,
                           processed=args.processed, depth_mm=args.depth, depth_axis=args.depth_axis,
                           depth_resolution_mm=args.depth_resolution, reference_nm=reference,
                           reference_source=args.reference or "reference", reference_samples=args.reference_samples,
                           frame_id=args.frame_id, topics=topics, storage=args.storage,
                           entry_stiffness_nmm_per_rad=args.entry_stiffness,
                           entry_stiffness_sd_nmm_per_rad=args.entry_stiffness_sd,
                           theta0_sd_deg=theta0_kw.get("theta0_sd_deg"),
                           error_bar_scale=bar_kw.get("error_bar_scale"))
    bar = None if args.quiet else _Bar(sys.stderr)
    from ..ros.reprocess import depth_csv, depth_markdown, errors_csv, sense_bag

    rep = sense_bag(args.bag, needle, args.output, options, progress=bar, inputs=inputs[1:])
    for note in needle.assumptions:
        print(f"needleshape bag: note: {note}", file=sys.stderr)
    for topic, count in rep.dropped.items():
        print(f"needleshape bag: note: {count} input messages on {topic} not copied: the output rewrites that topic",
              file=sys.stderr)
    for reason, count in rep.no_shape.items():
        print(f"needleshape bag: warning: {count} sample(s) without a shape, none written (first: sample "
              f"{rep.first_no_shape[reason]}): {reason}", file=sys.stderr)
    if rep.tip_radius95 == 0:
        print(f"needleshape bag: note: {args.method} gave no tip error bar; nothing written on {topics.tip_radius95}",
              file=sys.stderr)
    print(f"{rep.output}: {rep.shapes} shapes from {rep.samples} samples of {args.bag} ({args.method}); "
          f"reference: {rep.reference}")
    if rep.truth:
        from .._io import atomic_write_text

        text = depth_markdown(rep.truth, f"{len(rep.truth)} shape(s) against {topics.gt_shape}, paired by its stamps")
        text += ("\nRMSE is eq. (10) (y at the truth's z); tip error is the lateral error at the truth's tip.\n")
        if rep.unpaired_truth:
            text += f"{rep.unpaired_truth} ground-truth message(s) had no sample within 0.1 s or no shape.\n"
        print(text, end="")
        if args.report is not None:
            args.report.mkdir(parents=True, exist_ok=True)
            for r, content in zip(reports, (text, depth_csv(rep.truth), errors_csv(rep.truth))):
                atomic_write_text(r, content)
            print(f"report: {args.report}/summary.md, summary.csv, errors.csv")
    elif args.report is not None:
        print(f"needleshape bag: note: no ground truth on {topics.gt_shape}: no report written", file=sys.stderr)
    return 0
