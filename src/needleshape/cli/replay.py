"""``needleshape replay``: recompute the shapes of a live recording offline, streamed.

Examples::

    needleshape replay run.h5                         # compare with the shapes published live
    needleshape replay run.h5 -o track.csv            # the tip track, one row per shape
    needleshape replay run.h5 -o shapes.csv --shapes --every 100   # full shapes, every 100th
"""

from __future__ import annotations

import contextlib
import io
import math
import sys
import time
from pathlib import Path

import numpy as np

from .._io import atomic_writer, check_outputs
from . import _args
from ..errors import NeedleShapeError, OutputError


def register(subparsers) -> None:
    rep = subparsers.add_parser(
        "replay", help="recompute the shapes of a live recording offline",
        description="Run the live pipeline again on every raw sample of a recording (streamed: memory does not "
                    "grow with its length) and compare with the shapes published live. With -o, write the tip "
                    "track as CSV: sample (from 0), time_s (instrument), depth_mm, theta0_deg, tip_x_mm, tip_y_mm, "
                    "tip_z_mm, flags (bit mask: 1 lost_peaks, 2 depth_stale, 4 reconnected, 8 not_converged, "
                    "16 estimation_failed, 32 implausible) and tip_radius95_mm (NaN when the method gives none); with "
                    "--shapes, the full shapes (sample, s_mm, x_mm, y_mm, z_mm) instead.")
    rep.add_argument("recording", type=Path, help="HDF5 file written by `needleshape live --record` (or its .partial)")
    rep.add_argument("-o", "--output", type=Path, default=None, metavar="FILE.csv",
                     help="CSV to write (default: none, only the comparison is printed)")
    rep.add_argument("--shapes", action="store_true",
                     help="write the full shapes (a point every ds along the needle) instead of the tip track; "
                          "about 10 kB per shape (default: the tip track)")
    rep.add_argument("--every", type=_args.integer(1, 10**9), default=1, metavar="N",
                     help="write every N-th shape (default 1: all)")
    from ..methods import METHODS

    rep.add_argument("--method", choices=list(METHODS), default=None,
                     help="shape method (default: the one the session used, from the recording's settings, so "
                          "that replay reproduces it)")
    _args.add_theta0_sd(rep)
    _args.add_error_bar_scale(rep)
    rep.set_defaults(handler=_replay)


# -- replay --------------------------------------------------------------------------------------------
_TRACK_COLUMNS = "sample,time_s,depth_mm,theta0_deg,tip_x_mm,tip_y_mm,tip_z_mm,flags,tip_radius95_mm"
_SHAPE_COLUMNS = "sample,s_mm,x_mm,y_mm,z_mm"


class _Progress:
    """A one-line progress bar on a terminal (nothing when the stream is not one), at most 4 updates/s."""

    def __init__(self, total: int, stream, label: str = "replay") -> None:
        self.total, self.stream, self.label = max(1, int(total)), stream, label
        self.on = bool(getattr(stream, "isatty", lambda: False)())
        self._t0 = time.perf_counter()
        self._last = -1.0
        self._shown = False

    def update(self, done: int) -> None:
        if not self.on:
            return
        now = time.perf_counter()
        if now - self._last < 0.25:
            return
        self._last = now
        frac = min(1.0, done / self.total)
        elapsed = now - self._t0
        eta = f"{(elapsed / frac - elapsed):5.0f} s left" if frac > 0.01 and elapsed > 1 else "          "
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r{self.label}: [{bar:<30}] {100 * frac:5.1f} % of {self.total:,} samples {eta}")
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            self.stream.write("\r" + " " * 90 + "\r")
            self.stream.flush()


class _TrackWriter:
    """The tip track: one CSV row per written shape (tip_radius95_mm NaN when the method gives none)."""

    def __init__(self, out) -> None:
        from ..live.pipeline import flags_to_mask

        self.out, self._mask, self._rows = out, flags_to_mask, []
        out.write(_TRACK_COLUMNS + "\n")

    def add(self, shape) -> None:
        x, y, z = shape.tip_mm
        radius = shape.result.tip_radius95_mm if shape.result is not None else math.nan
        self._rows.append(f"{shape.index},{shape.timestamp_s:.6f},{shape.depth_mm:.4f},{shape.theta0_deg:.4f},"
                          f"{x:.6f},{y:.6f},{z:.6f},{self._mask(shape.flags)},{radius:.6f}")
        if len(self._rows) >= 4096:
            self.flush()

    def flush(self) -> None:
        if self._rows:
            self.out.write("\n".join(self._rows) + "\n")
            self._rows = []


class _ShapesWriter:
    """The full shapes: one CSV row per point along the needle."""

    def __init__(self, out) -> None:
        self.out = out
        out.write(_SHAPE_COLUMNS + "\n")

    def add(self, shape) -> None:
        r = shape.result
        if r is None:
            return
        buf = io.StringIO()
        block = np.column_stack([np.full(r.s_mm.size, shape.index), r.s_mm, r.positions_mm])
        np.savetxt(buf, block, fmt=["%d", "%.4f", "%.6f", "%.6f", "%.6f"], delimiter=",")
        self.out.write(buf.getvalue())

    def flush(self) -> None:
        pass


def _check_replay_output(output: Path, given: Path, source: Path) -> None:
    """``-o`` is neither the recording nor its ``.partial`` twin (the file read after a crash)."""
    from ..live.recording import partial_path

    twins = [given, source, partial_path(given), Path(str(source).removesuffix(".partial"))]
    for twin in twins:
        if output.resolve(strict=False) == twin.resolve(strict=False):
            raise OutputError(f"-o {output}: is the recording {given} or its .partial twin; "
                              "replay never writes onto a recording")
    check_outputs(twins, [output])


def _replay(args) -> int:
    from ..live.recording import RecordingReader, resolve_recording
    from ..live.replay import replay

    if args.shapes and args.output is None:
        raise NeedleShapeError("--shapes: give -o FILE.csv to write the shapes to")
    source = resolve_recording(args.recording)
    if args.output is not None:
        _check_replay_output(args.output, args.recording, source)
    with RecordingReader(source) as reader, contextlib.ExitStack() as stack:
        if source != args.recording:
            print(f"needleshape replay: {args.recording} not found; replaying {source} (its session did not end)",
                  file=sys.stderr)
        writer = None
        if args.output is not None:
            which = "every shape" if args.every == 1 else f"one shape in {args.every}"
            if args.shapes:
                what = f"the full shapes (sample, s_mm, x_mm, y_mm, z_mm; about 10 kB each) of {which}"
            else:
                what = f"the tip track (sample, time_s, depth_mm, theta0_deg, tip xyz, flags, tip_radius95_mm) of {which}"
            print(f"needleshape replay: {reader.n_samples:,} samples; writing {what} to {args.output}",
                  file=sys.stderr, flush=True)
            out = stack.enter_context(atomic_writer(args.output))  # renamed into place only if all went well
            writer = _ShapesWriter(out) if args.shapes else _TrackWriter(out)
        progress = _Progress(reader.n_samples, sys.stderr)
        stack.callback(progress.close)
        count = 0

        def on_shape(shape) -> None:
            nonlocal count
            if writer is not None and count % args.every == 0:
                writer.add(shape)
            count += 1
            progress.update(shape.index)

        result = replay(reader, on_shape=on_shape, method=args.method, theta0_sd_deg=args.theta0_sd,
                        error_bar_scale=args.error_bar_scale)
        if writer is not None:
            writer.flush()
    diff = result.max_tip_difference_mm
    notes = []
    if not result.finished:
        notes.append("unfinished recording" + (" (its cut-off last block left out)" if result.torn else ""))
    if result.processing_errors:
        notes.append(f"{result.processing_errors} samples not processed")
    print(f"{source}: {result.n_samples} samples, {result.n_shapes} shapes recomputed, {result.n_recorded} recorded "
          f"({result.n_compared} compared); largest tip difference {'n/a' if math.isnan(diff) else f'{diff:.3g} mm'}"
          + (f"; {'; '.join(notes)}" if notes else ""))
    if args.output is not None:
        print(f"needleshape replay: wrote {args.output}", file=sys.stderr)
    return 0
