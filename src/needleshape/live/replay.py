"""Offline replay of a live recording: the same pipeline on the recorded raw samples, streamed.

:class:`~needleshape.live.pipeline.ShapePipeline` is deterministic, so running it again on the raw
samples of a recording, with the same settings, the same reference captures at the same samples
and the same warm-start chain, gives the shapes the live session published. The recording is read
in blocks (:class:`~needleshape.live.recording.RecordingReader`) and each shape is handed to the
caller and forgotten: memory does not grow with the length of the recording.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import methods
from ..errors import EstimationError, InputFileError, NeedleShapeError
from .pipeline import DepthReading, LiveShape, ShapePipeline
from .recording import RecordingReader


@dataclass(frozen=True)
class ReplayResult:
    """What a replay did, and how its shapes compare with the ones published live.

    Attributes
    ----------
    path : Path
        The file replayed.
    needle : Needle
    finished : bool
        False for the ``.partial`` of a session that did not end.
    n_samples : int
        Raw samples replayed (fewer than declared when the end of an unfinished recording is cut off).
    n_shapes : int
        Shapes recomputed.
    n_recorded : int
        Shapes the live session recorded.
    n_compared : int
        Recorded shapes whose sample gave a recomputed shape.
    max_tip_difference_mm : float
        Largest distance between a recomputed and a recorded tip, mm: 0 when the replay reproduces
        the session; inf when one of them is a shape and the other a failure; NaN if nothing was compared.
    n_events : int
    processing_errors : int
        Samples whose processing raised (the live session counts and skips them the same way).
    torn : bool
        The last block of an unfinished recording was cut off and left out.
    """

    path: Path
    needle: object
    finished: bool
    n_samples: int
    n_shapes: int
    n_recorded: int
    n_compared: int
    max_tip_difference_mm: float
    n_events: int
    processing_errors: int
    torn: bool


class _TipComparison:
    """Recorded tips against recomputed ones, both in sample order, one block of the file at a time."""

    def __init__(self, blocks: Iterator[tuple[np.ndarray, np.ndarray]]) -> None:
        self._blocks = blocks
        self._index = np.zeros(0, np.int64)
        self._tip = np.zeros((0, 3))
        self._k = 0
        self.compared = 0
        self.max_mm = -math.inf

    def add(self, shape: LiveShape) -> None:
        while True:
            while self._k < self._index.size and self._index[self._k] < shape.index:
                self._k += 1
            if self._k < self._index.size:
                break
            block = next(self._blocks, None)
            if block is None:
                return
            self._index, self._tip = block
            self._k = 0
        if self._index[self._k] != shape.index:
            return
        recorded, now = self._tip[self._k], shape.tip_mm
        fin_r, fin_n = np.isfinite(recorded).all(), np.isfinite(now).all()
        if fin_r and fin_n:
            with np.errstate(over="ignore"):  # a hostile 1e300 tip: an infinite difference, no warning
                d = float(np.linalg.norm(now - recorded))
        else:
            d = 0.0 if fin_r == fin_n else math.inf
        self.compared += 1
        self.max_mm = max(self.max_mm, d)

    def finish(self) -> None:
        for _ in self._blocks:  # checks the rest of shapes/index too
            pass


def replay(recording: str | os.PathLike | RecordingReader, *,
           on_shape: Callable[[LiveShape], None] | None = None, method: str | None = None,
           theta0_sd_deg: float | None = None, error_bar_scale: float | None = None) -> ReplayResult:
    """Recompute every shape of a recording with the same pipeline and settings.

    Parameters
    ----------
    recording : path-like or RecordingReader
        The recording (``FILE``, or ``FILE.partial`` of a session that did not end), or one
        already opened (then left open).
    on_shape : callable(LiveShape), optional
        Called with every recomputed shape, in order; the shape is not kept, so memory stays
        bounded however long the recording.
    method : str, optional
        A key of :data:`needleshape.methods.METHODS`; default the method the session used (from
        the recording's settings), so that replay reproduces it. Another method recomputes the
        session with it (same reference, captures and depths) for comparison.
    theta0_sd_deg : float, optional
        How well theta0 was known (deg; bayesian method): the recomputed error bars count it (the shapes do not
        change). Default: the session's setting.
    error_bar_scale : float, optional
        Multiplies the model-form part of the recomputed error bars (bayesian method; the shapes do not change), as
        ``needleshape calibrate error-bar`` fits it. Default: the session's setting.

    Returns
    -------
    ReplayResult

    Raises
    ------
    InputFileError
        If the file is missing, not a needleshape live recording, or malformed (naming what).
    """
    if isinstance(recording, RecordingReader):
        return _replay(recording, on_shape, method, theta0_sd_deg, error_bar_scale)
    with RecordingReader(recording) as reader:
        return _replay(reader, on_shape, method, theta0_sd_deg, error_bar_scale)


def _replay(reader: RecordingReader, on_shape, method: str | None, theta0_sd_deg: float | None,
            error_bar_scale: float | None = None) -> ReplayResult:
    needle, config = reader.needle, reader.config
    if method is not None:
        if method not in methods.METHODS:
            raise EstimationError(f"unknown method {method!r} (one of {', '.join(methods.METHODS)})")
        config = {**config, "method": method}
        if method != "bayesian":  # the guide's stiffness, theta0's sd and the bar's scale are the bayesian method's
            config["entry_stiffness_nmm_per_rad"] = config["entry_stiffness_sd_nmm_per_rad"] = None
            config["theta0_sd_deg"] = config["error_bar_scale"] = None
    if theta0_sd_deg is not None:  # the caller's, not the file's: refused as such, before the file's settings
        from ..bayesian import check_theta0_sd

        sd = check_theta0_sd(theta0_sd_deg)
        if config.get("method", "lie-group") != "bayesian":
            raise EstimationError(f"--theta0-sd widens the bayesian method's error bar (tip_radius95_mm); the "
                                  f"{config.get('method', 'lie-group')} method of this replay has none")
        config = {**config, "theta0_sd_deg": sd}
    if error_bar_scale is not None:  # the caller's too, refused as such
        from ..bayesian import check_error_bar_scale

        scale = check_error_bar_scale(error_bar_scale)
        if config.get("method", "lie-group") != "bayesian":
            raise EstimationError(f"--error-bar-scale scales the bayesian method's error bar (tip_radius95_mm); the "
                                  f"{config.get('method', 'lie-group')} method of this replay has none")
        config = {**config, "error_bar_scale": scale}
    try:
        pipeline = ShapePipeline.from_config(needle, config)
    except NeedleShapeError as exc:
        raise InputFileError(f"{reader.path}: attribute 'config': unusable pipeline settings ({exc})") from None
    except Exception as exc:  # the settings were checked; this is the file boundary's safety net
        raise InputFileError(f"{reader.path}: attribute 'config': unusable pipeline settings "
                             f"({type(exc).__name__}: {exc})") from None
    if config.get("initial_reference_nm") is None and not pipeline.capturing:
        pipeline.capture_reference()
    comparison = _TipComparison(reader.recorded_tips())
    captures = reader.captures
    n = n_shapes = errors = 0
    length = float(needle.length_mm)
    for i, (frame, reading, reconnected) in enumerate(reader.samples()):
        n += 1
        if i in captures:
            pipeline.capture_reference(min(captures[i], reader.n_samples - i))
        # the same steps as LiveSession.handle_frame, so that the same shapes come out
        try:
            if reading is None:
                if pipeline.capturing:
                    pipeline.process(frame, DepthReading(length))
                else:
                    pipeline.samples += 1
                continue
            shape = pipeline.process(frame, reading, reconnected=reconnected)
        except Exception:  # noqa: BLE001 - the live session counts such a sample and goes on; so does replay
            errors += 1
            continue
        if shape is None:
            continue
        n_shapes += 1
        comparison.add(shape)
        if on_shape is not None:
            on_shape(shape)
    comparison.finish()
    diff = comparison.max_mm if comparison.compared else math.nan
    return ReplayResult(reader.path, needle, reader.finished, n, n_shapes, reader.n_shapes, comparison.compared, diff,
                        reader.n_events, errors, getattr(reader, "torn", False))
