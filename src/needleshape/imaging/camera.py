"""One camera: Zhang's calibration (:class:`CameraCalibration`, saved as JSON) and undistortion."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .._io import display_path, read_json, shorten
from ..errors import InputFileError
from .board import board_object_points, find_board

CAMERA_FORMAT = "needleshape-camera"


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics of one camera from Zhang's method.

    Attributes
    ----------
    camera_matrix : ndarray (3, 3)
        ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist_coeffs : ndarray (n,)
        OpenCV's distortion coefficients ``k1, k2, p1, p2, k3, ...`` (dimensionless).
    image_size : (int, int)
        ``(width, height)`` in pixels of the images it was made from.
    rms_px : float
        RMS reprojection error of all board corners, pixels.
    view_rms_px : ndarray (n_views,)
        RMS reprojection error per view used, pixels.
    views : tuple of str
        Names of the views used.
    rejected : tuple of str
        Names of the images in which no board was found.
    board : (cols, rows) or None
        Inner corners of the checkerboard.
    square_mm : float or None
        Checkerboard square size, mm.
    """

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    image_size: tuple[int, int]
    rms_px: float = float("nan")
    view_rms_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    views: tuple[str, ...] = ()
    rejected: tuple[str, ...] = ()
    board: tuple[int, int] | None = None
    square_mm: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready dictionary (the format :meth:`from_dict` reads)."""
        return {
            "format": CAMERA_FORMAT,
            "version": 1,
            "image_size": [int(v) for v in self.image_size],
            "camera_matrix": np.asarray(self.camera_matrix, dtype=float).tolist(),
            "dist_coeffs": np.asarray(self.dist_coeffs, dtype=float).ravel().tolist(),
            "rms_reprojection_px": float(self.rms_px),
            "views": [
                {"image": name, "rms_px": float(err)} for name, err in zip(self.views, self.view_rms_px, strict=True)
            ],
            "rejected": list(self.rejected),
            "board": list(self.board) if self.board is not None else None,
            "square_mm": self.square_mm,
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "camera") -> "CameraCalibration":
        """Inverse of :meth:`to_dict`; raises InputFileError naming ``source`` on bad content."""
        try:
            if d.get("format") != CAMERA_FORMAT:
                raise ValueError(f"not a {CAMERA_FORMAT} file (format = {shorten(repr(d.get('format')), 60)})")
            k = np.asarray(d["camera_matrix"], dtype=float)
            dist = np.asarray(d["dist_coeffs"], dtype=float).ravel()
            size = tuple(int(v) for v in d["image_size"])
            if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
                raise ValueError("camera_matrix must be a finite 3x3 matrix with positive focal lengths")
            if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
                raise ValueError("dist_coeffs must hold 4, 5, 8, 12 or 14 finite numbers")
            if len(size) != 2 or min(size) <= 0:
                raise ValueError("image_size must be [width, height]")
            views = d.get("views") or []
            board = d.get("board")
            return cls(
                camera_matrix=k,
                dist_coeffs=dist,
                image_size=size,  # type: ignore[arg-type]
                rms_px=float(d.get("rms_reprojection_px", float("nan"))),
                view_rms_px=np.array([float(v["rms_px"]) for v in views]),
                views=tuple(str(v["image"]) for v in views),
                rejected=tuple(str(v) for v in d.get("rejected") or ()),
                board=tuple(int(v) for v in board) if board else None,  # type: ignore[arg-type]
                square_mm=float(d["square_mm"]) if d.get("square_mm") is not None else None,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputFileError(f"{source}: bad camera calibration: {shorten(str(exc), 200)}") from None

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically)."""
        from .._io import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "CameraCalibration":
        """Read a file written by :meth:`save`."""
        d = read_json(path, "camera calibration file")
        return cls.from_dict(d, source=display_path(path))

    def check_image(self, image: np.ndarray, source: str = "image") -> None:
        """Raise InputFileError unless ``image`` has the calibrated size."""
        h, w = np.asarray(image).shape[:2]
        if (w, h) != tuple(self.image_size):
            raise InputFileError(
                f"{source}: image is {w}x{h} px but the camera was calibrated at "
                f"{self.image_size[0]}x{self.image_size[1]} px"
            )


def calibrate_camera(
    images: Sequence[np.ndarray],
    board: tuple[int, int],
    square_mm: float,
    *,
    names: Sequence[str] | None = None,
    fix_k3: bool = True,
    min_views: int = 3,
) -> CameraCalibration:
    """Calibrate a camera by Zhang's method from checkerboard views.

    Parameters
    ----------
    images : sequence of ndarray (H, W)
        Views of the same planar checkerboard in different poses, all the same size.
    board : (cols, rows)
        Inner corners of the board.
    square_mm : float
        Square size, mm (sets the unit of the extrinsics only; intrinsics do not depend on it).
    names : sequence of str, optional
        Names of the views for messages and the result (default ``view 1``, ...).
    fix_k3 : bool
        Keep the sixth-order radial term at zero; with a handful of views it mostly fits noise.
    min_views : int
        Fewest views with a detected board to attempt a calibration.

    Returns
    -------
    CameraCalibration

    Raises
    ------
    InputFileError
        If images differ in size or fewer than ``min_views`` show the board.
    """
    names = list(names) if names is not None else [f"view {i + 1}" for i in range(len(images))]
    if len(names) != len(images):
        raise ValueError("names and images differ in length")
    obj = board_object_points(board, square_mm).astype(np.float32)
    size = None
    used, rejected, img_pts = [], [], []
    for name, image in zip(names, images, strict=True):
        h, w = np.asarray(image).shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise InputFileError(f"{name}: image is {w}x{h} px, the first view is {size[0]}x{size[1]} px")
        corners = find_board(image, board)
        if corners is None:
            rejected.append(name)
        else:
            used.append(name)
            img_pts.append(corners.astype(np.float32).reshape(-1, 1, 2))
    if len(used) < min_views:
        raise InputFileError(
            f"{names[0] if len(names) == 1 else 'calibration images'}: a {board[0]}x{board[1]} "
            f"board was found in {len(used)} of {len(names)} images; at least {min_views} needed"
        )
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj] * len(used), img_pts, size, None, None, flags=flags, criteria=criteria
    )
    view_rms = []
    for pts, rvec, tvec in zip(img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
        view_rms.append(float(np.sqrt(np.mean(np.sum((proj - pts) ** 2, axis=-1)))))
    return CameraCalibration(
        camera_matrix=np.asarray(k, dtype=float),
        dist_coeffs=np.asarray(dist, dtype=float).ravel(),
        image_size=size,  # type: ignore[arg-type]
        rms_px=float(rms),
        view_rms_px=np.array(view_rms),
        views=tuple(used),
        rejected=tuple(rejected),
        board=tuple(board),  # type: ignore[arg-type]
        square_mm=float(square_mm),
    )


def undistort_image(image: np.ndarray, camera: CameraCalibration) -> np.ndarray:
    """Remove lens distortion; the result keeps the camera matrix (same pixel scale and centre).

    Parameters
    ----------
    image : ndarray (H, W) or (H, W, 3)
        Image of the calibrated size.
    camera : CameraCalibration

    Returns
    -------
    ndarray, same shape and dtype
        The image an ideal pinhole camera with ``camera.camera_matrix`` would record.
    """
    camera.check_image(image)
    return cv2.undistort(np.asarray(image), camera.camera_matrix, camera.dist_coeffs)


def undistort_points(points_px: np.ndarray, camera: CameraCalibration) -> np.ndarray:
    """Map distorted pixel positions to the undistorted image of :func:`undistort_image`.

    Parameters
    ----------
    points_px : ndarray (n, 2)
        ``(u, v)`` pixels in the recorded image.

    Returns
    -------
    ndarray (n, 2)
        ``(u, v)`` pixels in the undistorted image.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    # more iterations than OpenCV's default five: strong barrel distortion needs them
    out = cv2.undistortPoints(pts, camera.camera_matrix, camera.dist_coeffs, P=camera.camera_matrix, criteria=criteria)
    return out.reshape(-1, 2)
