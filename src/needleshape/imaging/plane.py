"""Undistorted pixels -> millimetres in the needle plane (:class:`PlaneFrame`), by a scale or a board."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputFileError
from .board import board_object_points


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts = np.atleast_2d(np.asarray(pts, dtype=float))
    q = np.column_stack([pts, np.ones(len(pts))]) @ h.T
    return q[:, :2] / q[:, 2:3]


@dataclass(frozen=True)
class PlaneFrame:
    """Undistorted image pixels -> the insertion frame (z, y) in the needle plane, mm.

    Attributes
    ----------
    homography : ndarray (3, 3)
        Maps homogeneous pixels ``(u, v, 1)`` to a metric frame of the needle plane (mm).
    origin_px : ndarray (2,)
        Insertion point in the image.
    axis_deg : float
        Insertion direction in the image (degrees counter-clockwise from +u, on screen).
    origin_mm : ndarray (2,)
        Insertion point in the plane frame.
    z_axis, y_axis : ndarray (2,)
        Unit vectors of the insertion frame's z and y in the plane frame; y is towards image up
        (or down with ``flip_y``).
    flip_y : bool
    """

    homography: np.ndarray
    origin_px: np.ndarray
    axis_deg: float
    origin_mm: np.ndarray
    z_axis: np.ndarray
    y_axis: np.ndarray
    flip_y: bool = False

    def to_needle_frame(self, points_px: np.ndarray) -> np.ndarray:
        """Map ``(u, v)`` pixels, shape (n, 2), to ``(z, y)`` mm, shape (n, 2)."""
        p = _apply_h(self.homography, points_px) - self.origin_mm
        return np.column_stack([p @ self.z_axis, p @ self.y_axis])

    def mm_per_px(self) -> float:
        """Local scale at the insertion point, mm per pixel (mean of both image directions)."""
        o = np.asarray(self.origin_px, dtype=float)
        d = _apply_h(self.homography, np.array([o, o + [1.0, 0.0], o + [0.0, 1.0]]))
        return 0.5 * (float(np.hypot(*(d[1] - d[0]))) + float(np.hypot(*(d[2] - d[0]))))


def _plane_frame(h: np.ndarray, origin_px: Sequence[float], axis_deg: float, flip_y: bool) -> PlaneFrame:
    o = np.asarray(origin_px, dtype=float).reshape(2)
    if not np.all(np.isfinite(o)) or not math.isfinite(axis_deg):
        raise InputFileError("--origin-px/--axis-deg: must be finite numbers")
    a = math.radians(axis_deg)
    along = np.array([math.cos(a), -math.sin(a)])  # image v grows downwards
    up = np.array([-math.sin(a), -math.cos(a)])  # 90 degrees counter-clockwise of the axis, on screen
    step = 20.0  # px; a homography maps lines to lines, so any step gives the same axis
    q = _apply_h(h, np.array([o, o + step * along, o + step * up]))
    z = q[1] - q[0]
    z /= np.hypot(*z)
    y = np.array([-z[1], z[0]])
    # the plane frame may be mirrored relative to the image (board orientation): pick the
    # perpendicular on the side of image up
    if y @ (q[2] - q[0]) < 0:
        y = -y
    if flip_y:
        y = -y
    return PlaneFrame(
        homography=h, origin_px=o, axis_deg=float(axis_deg), origin_mm=q[0], z_axis=z, y_axis=y, flip_y=flip_y
    )


def plane_frame_from_scale(
    px_per_mm: float, origin_px: Sequence[float], axis_deg: float, *, flip_y: bool = False
) -> PlaneFrame:
    """Needle-plane frame from a uniform scale (fronto-parallel camera, e.g. 5.5 px/mm).

    Parameters
    ----------
    px_per_mm : float
        Image scale in the needle plane, pixels per millimetre (the paper: 55 px per 10 mm grid).
    origin_px : (u, v)
        Insertion point in the (undistorted) image, pixels.
    axis_deg : float
        Insertion direction, degrees counter-clockwise from the image's +u axis on screen.
    flip_y : bool
        Make +y point towards image down.
    """
    if not (px_per_mm > 0 and math.isfinite(px_per_mm)):
        raise InputFileError(f"--px-per-mm {px_per_mm}: must be a positive number")
    h = np.diag([1.0 / px_per_mm, 1.0 / px_per_mm, 1.0])
    return _plane_frame(h, origin_px, axis_deg, flip_y)


def plane_frame_from_board(
    corners_px: np.ndarray,
    board: tuple[int, int],
    square_mm: float,
    origin_px: Sequence[float],
    axis_deg: float,
    *,
    flip_y: bool = False,
) -> PlaneFrame:
    """Needle-plane frame from a checkerboard lying in the needle plane (a homography).

    Parameters
    ----------
    corners_px : ndarray (cols*rows, 2)
        Board corners in the (undistorted) image, as :func:`find_board` returns them.
    board, square_mm
        The board's inner corners and square size (mm).
    origin_px, axis_deg, flip_y
        As for :func:`plane_frame_from_scale`.
    """
    obj = board_object_points(board, square_mm)[:, :2]
    corners_px = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    if corners_px.shape[0] != obj.shape[0]:
        raise InputFileError(f"--board: {corners_px.shape[0]} corners given for a {board[0]}x{board[1]} board")
    h, _ = cv2.findHomography(corners_px, obj, 0)
    if h is None:
        raise InputFileError("--board: the board corners do not determine a homography")
    return _plane_frame(h, origin_px, axis_deg, flip_y)
