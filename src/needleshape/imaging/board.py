"""Checkerboards: the corners' positions on the board and their detection in an image."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputFileError
from .image import _grey, _uint8


def board_object_points(board: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner-corner positions of a checkerboard in its own plane, mm, shape (cols*rows, 3).

    Row-major in the order OpenCV reports corners: x = column index * square, y = row index *
    square, z = 0.
    """
    cols, rows = board
    if not square_mm > 0:
        raise InputFileError(f"--square {square_mm}: the square size must be positive (mm)")
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64) * float(square_mm)
    return np.hstack([grid, np.zeros((grid.shape[0], 1))])


def find_board(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Find the inner corners of a checkerboard, with sub-pixel accuracy.

    Parameters
    ----------
    image : ndarray (H, W) or (H, W, 3)
        Grey or BGR image.
    board : (cols, rows)
        Inner corners per row and per column.

    Returns
    -------
    ndarray (cols*rows, 2) or None
        Corner positions ``(u, v)`` in pixels, row-major, or None if the board is not found.
    """
    grey = _uint8(_grey(image, "image") if np.asarray(image).ndim == 3 else image)
    # the sector-based detector is the more accurate one; the classic one is the fallback for
    # boards it rejects (e.g. cut by the image border margin it needs)
    found, corners = cv2.findChessboardCornersSB(grey, board, flags=cv2.CALIB_CB_ACCURACY)
    if not found:
        found, corners = cv2.findChessboardCorners(
            grey, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not found:
            return None
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)
