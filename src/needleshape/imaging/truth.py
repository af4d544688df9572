"""Needle ground truth from one image (:func:`needle_ground_truth`): the whole chain, ``z_mm,y_mm``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputFileError
from .board import find_board
from .camera import CameraCalibration, undistort_image, undistort_points
from .centerline import NeedleExtraction, extract_needle
from .image import _check_origin, _grey
from .plane import PlaneFrame, plane_frame_from_board, plane_frame_from_scale


@dataclass(frozen=True)
class GroundTruth:
    """Needle centerline in the insertion frame, from one image.

    Attributes
    ----------
    z_mm, y_mm : ndarray (n,)
        Points from the insertion point (z = 0) to the tip, ``step_mm`` apart along the needle.
    extraction : NeedleExtraction
        The pixel-level result (in the undistorted image).
    frame : PlaneFrame
    image : ndarray (H, W)
        The (undistorted) image the needle was extracted from.
    origin_offset_mm : float
        Distance of the insertion point from the needle's centerline, mm (large values mean the
        origin was not placed on the needle).
    behind_mm : float
        Length of the visible needle before the insertion point (z < 0), left out of the
        result, mm. Longer than the result usually means a reversed ``axis_deg``.
    """

    z_mm: np.ndarray
    y_mm: np.ndarray
    extraction: NeedleExtraction
    frame: PlaneFrame
    image: np.ndarray
    origin_offset_mm: float
    behind_mm: float = 0.0

    @property
    def tip_mm(self) -> np.ndarray:
        """Tip ``(z, y)`` in mm."""
        return np.array([self.z_mm[-1], self.y_mm[-1]])

    def to_csv(self) -> str:
        """The ground-truth CSV the evaluation reads: header ``z_mm,y_mm``."""
        rows = "".join(f"{z:.4f},{y:.4f}\n" for z, y in zip(self.z_mm, self.y_mm, strict=True))
        return "z_mm,y_mm\n" + rows


def _clip_resample(points: np.ndarray, step_mm: float, source: str, z_col: int = 0) -> np.ndarray:
    """The part of an ordered polyline (n, d) at z >= 0, resampled every ``step_mm`` of arclength."""
    z = points[:, z_col]
    neg = np.flatnonzero(z < 0)
    if neg.size == len(z):
        raise InputFileError(f"{source}: the needle lies entirely behind the insertion point (z < 0)")
    if neg.size:
        k = int(neg[-1])  # the last point behind the insertion point; keep what follows it
        if k == len(z) - 1:
            raise InputFileError(f"{source}: the needle's tip lies behind the insertion point (z < 0)")
        f = -z[k] / (z[k + 1] - z[k])
        start = points[k] + f * (points[k + 1] - points[k])
        points = np.vstack([start, points[k + 1 :]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if s[-1] <= 0:
        raise InputFileError(f"{source}: the needle has no length beyond the insertion point")
    grid = np.arange(0.0, s[-1], step_mm)
    if s[-1] - grid[-1] > 1e-6 * step_mm:
        grid = np.append(grid, s[-1])
    return np.column_stack([np.interp(grid, s, points[:, j]) for j in range(points.shape[1])])


def needle_ground_truth(
    image: np.ndarray,
    *,
    origin_px: Sequence[float],
    axis_deg: float | None = None,
    axis_point_px: Sequence[float] | None = None,
    px_per_mm: float | None = None,
    board: tuple[int, int] | None = None,
    square_mm: float | None = None,
    board_image: np.ndarray | None = None,
    camera: CameraCalibration | None = None,
    flip_y: bool = False,
    step_mm: float = 0.5,
    threshold: float | None = None,
    recorded_coords: bool = False,
    source: str = "image",
    **extract_options,
) -> GroundTruth:
    """Needle ground truth from one image: undistort, extract, map to the insertion frame.

    Parameters
    ----------
    image : ndarray (H, W) or (H, W, 3)
        The needle image as recorded.
    origin_px : (u, v)
        Insertion point in the undistorted image (the recorded image without ``camera``), px.
    axis_deg : float, optional
        Insertion direction in that image, degrees counter-clockwise from +u on screen.
    axis_point_px : (u, v), optional
        Instead of ``axis_deg``: a second point on the insertion axis, beyond the insertion point
        (e.g. clicked along the needle guide). Exactly one of the two is given.
    px_per_mm : float, optional
        Scale in the needle plane, px/mm. Exactly one of ``px_per_mm`` and ``board`` is given.
    board, square_mm : optional
        A checkerboard lying in the needle plane: inner corners ``(cols, rows)`` and square (mm);
        found in ``board_image`` (same camera pose, e.g. recorded before the insertion) or in
        ``image`` itself.
    camera : CameraCalibration, optional
        Undistort ``image`` (and ``board_image``) with it first.
    flip_y : bool
        +y towards image down.
    step_mm : float
        Spacing of the output points along the needle, mm.
    threshold : float, optional
        Threshold on the dark-structure response (see :func:`extract_needle`).
    recorded_coords : bool
        ``origin_px`` and ``axis_deg`` / ``axis_point_px`` were read off the recorded image, not the
        undistorted one; they are undistorted with ``camera`` first (``axis_deg`` then as the
        direction at the insertion point, since lines bend in the recorded image).
    source : str
        Name of the image for messages.
    **extract_options
        Further keywords of :func:`extract_needle`.

    Returns
    -------
    GroundTruth
    """
    if (px_per_mm is None) == (board is None):
        raise InputFileError("give exactly one of --px-per-mm and --board")
    if not step_mm > 0:
        raise InputFileError(f"--step-mm {step_mm}: must be positive")
    if (axis_deg is None) == (axis_point_px is None):
        raise InputFileError("give exactly one of --axis-deg and --axis-px")
    grey = _grey(image, source)
    _check_origin(origin_px, grey.shape, source)
    o = np.asarray(origin_px, dtype=float)
    if axis_point_px is not None:
        second = np.asarray(axis_point_px, dtype=float).reshape(2)
        if not np.all(np.isfinite(second)) or np.hypot(*(second - o)) < 1.0:
            raise InputFileError("--axis-px: must be a finite point at least 1 px from --origin-px")
    else:
        # a point a few px along the axis: where the axis leaves the insertion point
        a = math.radians(axis_deg)
        second = o + 5.0 * np.array([math.cos(a), -math.sin(a)])
    if camera is not None:
        camera.check_image(grey, source)
        grey = undistort_image(grey, camera)
        if recorded_coords:
            o, second = undistort_points(np.array([o, second]), camera)
            _check_origin(o, grey.shape, source)
    elif recorded_coords:
        raise InputFileError("recorded-image coordinates need a camera calibration to be undistorted")
    origin_px = o
    axis_deg = math.degrees(math.atan2(-(second[1] - o[1]), second[0] - o[0]))
    if px_per_mm is not None:
        frame = plane_frame_from_scale(px_per_mm, origin_px, axis_deg, flip_y=flip_y)
    else:
        if square_mm is None:
            raise InputFileError("--board needs --square MM")
        bimg = grey if board_image is None else _grey(board_image, "board image")
        if board_image is not None and camera is not None:
            camera.check_image(bimg, "board image")
            bimg = undistort_image(bimg, camera)
        corners = find_board(bimg, board)
        if corners is None:
            where = "board image" if board_image is not None else source
            raise InputFileError(f"{where}: no {board[0]}x{board[1]} checkerboard found")
        frame = plane_frame_from_board(corners, board, square_mm, origin_px, axis_deg, flip_y=flip_y)
    ext = extract_needle(
        grey, origin_px=origin_px, axis_deg=axis_deg, threshold=threshold, source=source, **extract_options
    )
    zy = frame.to_needle_frame(ext.centerline_px)
    offset = float(np.min(np.hypot(zy[:, 0], zy[:, 1])))
    total = float(np.sum(np.hypot(*np.diff(zy, axis=0).T)))
    zy = _clip_resample(zy, step_mm, source)
    inserted = float(np.sum(np.hypot(*np.diff(zy, axis=0).T)))
    return GroundTruth(
        z_mm=zy[:, 0],
        y_mm=zy[:, 1],
        extraction=ext,
        frame=frame,
        image=grey,
        origin_offset_mm=offset,
        behind_mm=max(total - inserted, 0.0),
    )
