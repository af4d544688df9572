"""Stereo: the lab's left/right set-up; pose calibration, triangulation, ``x_mm,y_mm,z_mm`` truth."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .._io import display_path, read_json, shorten
from ..errors import InputFileError
from .board import board_object_points, find_board
from .camera import CameraCalibration, calibrate_camera, undistort_image, undistort_points
from .centerline import NeedleExtraction, extract_needle
from .image import _check_origin, _grey
from .truth import _clip_resample

STEREO_FORMAT = "needleshape-stereo"


@dataclass(frozen=True)
class StereoCalibration:
    """Two calibrated cameras and the pose of the right one relative to the left.

    A point ``X_l`` (mm) in the left camera frame is ``X_r = rotation @ X_l + translation_mm`` in
    the right camera frame. Pixels refer to the undistorted images of each camera.

    Attributes
    ----------
    left, right : CameraCalibration
    rotation : ndarray (3, 3)
    translation_mm : ndarray (3,)
    rms_px : float
        RMS reprojection error of the stereo fit, pixels.
    pairs : tuple of str
        Names of the image pairs used.
    """

    left: CameraCalibration
    right: CameraCalibration
    rotation: np.ndarray
    translation_mm: np.ndarray
    rms_px: float = float("nan")
    pairs: tuple[str, ...] = ()

    def projection_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """3x4 projection matrices of the undistorted left and right images (left frame, mm)."""
        p_left = self.left.camera_matrix @ np.hstack([np.eye(3), np.zeros((3, 1))])
        p_right = self.right.camera_matrix @ np.hstack([self.rotation, self.translation_mm.reshape(3, 1)])
        return p_left, p_right

    def fundamental(self) -> np.ndarray:
        """Fundamental matrix F of the undistorted images: ``x_r^T F x_l = 0``."""
        t = self.translation_mm
        tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        e = tx @ self.rotation
        return np.linalg.inv(self.right.camera_matrix).T @ e @ np.linalg.inv(self.left.camera_matrix)

    def to_dict(self) -> dict:
        """JSON-ready dictionary (the format :meth:`from_dict` reads)."""
        return {
            "format": STEREO_FORMAT,
            "version": 1,
            "left": self.left.to_dict(),
            "right": self.right.to_dict(),
            "rotation": np.asarray(self.rotation, dtype=float).tolist(),
            "translation_mm": np.asarray(self.translation_mm, dtype=float).ravel().tolist(),
            "rms_reprojection_px": float(self.rms_px),
            "pairs": list(self.pairs),
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "stereo") -> "StereoCalibration":
        """Inverse of :meth:`to_dict`; raises InputFileError naming ``source`` on bad content."""
        try:
            if d.get("format") != STEREO_FORMAT:
                raise ValueError(f"not a {STEREO_FORMAT} file (format = {shorten(repr(d.get('format')), 60)})")
            rot = np.asarray(d["rotation"], dtype=float)
            t = np.asarray(d["translation_mm"], dtype=float).ravel()
            # entries of a rotation are in [-1, 1]: check that first, so huge numbers do not overflow the product
            if (rot.shape != (3, 3) or not np.all(np.abs(rot) <= 1.0 + 1e-6)
                    or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6)):
                raise ValueError("rotation must be a 3x3 rotation matrix")
            if t.shape != (3,) or not np.all(np.isfinite(t)):
                raise ValueError("translation_mm must hold 3 finite numbers")
            left = CameraCalibration.from_dict(d["left"], f"{source} (left)")
            right = CameraCalibration.from_dict(d["right"], f"{source} (right)")
            rms = float(d.get("rms_reprojection_px", float("nan")))
            pairs = tuple(str(p) for p in d.get("pairs") or ())
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputFileError(f"{source}: bad stereo calibration: {shorten(str(exc), 200)}") from None
        return cls(left, right, rot, t, rms, pairs)

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically)."""
        from .._io import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "StereoCalibration":
        """Read a file written by :meth:`save`."""
        d = read_json(path, "stereo calibration file")
        return cls.from_dict(d, source=display_path(path))


def stereo_calibrate(
    left_images: Sequence[np.ndarray],
    right_images: Sequence[np.ndarray],
    board: tuple[int, int],
    square_mm: float,
    *,
    left: CameraCalibration | None = None,
    right: CameraCalibration | None = None,
    names: Sequence[str] | None = None,
    min_pairs: int = 3,
    max_rms_px: float = 2.0,
) -> StereoCalibration:
    """Calibrate a stereo pair from simultaneous checkerboard views.

    Each camera's intrinsics are taken from ``left`` / ``right`` if given, else calibrated by
    :func:`calibrate_camera` from its own views; then only the relative pose is fitted (intrinsics
    fixed), which is the better-conditioned problem.

    Parameters
    ----------
    left_images, right_images : sequences of ndarray
        Pair ``i`` was recorded at the same instant by both cameras.
    board, square_mm
        Checkerboard inner corners and square size (mm); the translation comes out in mm.
    left, right : CameraCalibration, optional
    names : sequence of str, optional
        Names of the pairs.
    min_pairs : int
        Fewest pairs with the board seen by both cameras.
    max_rms_px : float
        Largest acceptable RMS reprojection error of the stereo fit, pixels.

    Returns
    -------
    StereoCalibration
    """
    if len(left_images) != len(right_images):
        raise InputFileError(f"stereo calibration: {len(left_images)} left but {len(right_images)} right images")
    names = list(names) if names is not None else [f"pair {i + 1}" for i in range(len(left_images))]
    if left is None:
        left = calibrate_camera(left_images, board, square_mm, names=[f"{n} (left)" for n in names])
    if right is None:
        right = calibrate_camera(right_images, board, square_mm, names=[f"{n} (right)" for n in names])
    obj = board_object_points(board, square_mm).astype(np.float32)
    pts_l, pts_r, used = [], [], []
    for name, il, ir in zip(names, left_images, right_images, strict=True):
        left.check_image(il, f"{name} (left)")
        right.check_image(ir, f"{name} (right)")
        cl, cr = find_board(il, board), find_board(ir, board)
        if cl is None or cr is None:
            continue
        pts_l.append(cl.astype(np.float32).reshape(-1, 1, 2))
        pts_r.append(cr.astype(np.float32).reshape(-1, 1, 2))
        used.append(name)
    if len(used) < min_pairs:
        raise InputFileError(
            f"stereo calibration: the {board[0]}x{board[1]} board was found in both images of "
            f"{len(used)} of {len(names)} pairs; at least {min_pairs} needed"
        )
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    result = cv2.stereoCalibrate(
        [obj] * len(used),
        pts_l,
        pts_r,
        left.camera_matrix,
        left.dist_coeffs,
        right.camera_matrix,
        right.dist_coeffs,
        tuple(left.image_size),
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=criteria,
    )
    rms, rot, t = result[0], result[5], result[6]
    if not rms < max_rms_px:
        # the usual cause: one camera numbers the board's corners from the other end (a board
        # seen upside down by one of them), or the pairs were not recorded simultaneously
        raise InputFileError(
            f"stereo calibration: RMS reprojection error {rms:.2f} px; are the pairs simultaneous and the "
            f"board's corner order the same in both cameras (board not upside down in one)?"
        )
    return StereoCalibration(
        left, right, np.asarray(rot, dtype=float), np.asarray(t, dtype=float).ravel(), float(rms), tuple(used)
    )


def triangulate_centerlines(
    left_px: np.ndarray,
    right_px: np.ndarray,
    stereo: StereoCalibration,
    *,
    min_angle_deg: float = 10.0,
) -> np.ndarray:
    """3D needle points from its centerlines in the undistorted left and right images.

    Each left point is matched to where its epipolar line crosses the right centerline; points
    whose epipolar line runs nearly along the needle (closer than ``min_angle_deg``) are left out,
    since the crossing is ill-defined there.

    Parameters
    ----------
    left_px, right_px : ndarray (n, 2), (m, 2)
        Ordered centerlines (e.g. :attr:`NeedleExtraction.centerline_px` of the undistorted
        images), pixels.
    stereo : StereoCalibration
    min_angle_deg : float

    Returns
    -------
    ndarray (k, 3)
        Points in the left camera frame, mm, in the order of ``left_px`` (k <= n).

    Raises
    ------
    InputFileError
        If fewer than two points can be matched (the centerlines do not correspond).
    """
    left_px = np.asarray(left_px, dtype=float).reshape(-1, 2)
    right_px = np.asarray(right_px, dtype=float).reshape(-1, 2)
    f = stereo.fundamental()
    lines = np.column_stack([left_px, np.ones(len(left_px))]) @ f.T  # (a, b, c) in the right image
    lines /= np.hypot(lines[:, 0], lines[:, 1])[:, None]
    rh = np.column_stack([right_px, np.ones(len(right_px))])
    seg = np.diff(right_px, axis=0)
    seg_dir = seg / np.maximum(np.hypot(*seg.T), 1e-12)[:, None]
    sin_min = math.sin(math.radians(min_angle_deg))
    keep_l, matched, prev = [], [], None
    for i, line in enumerate(lines):
        d = rh @ line  # signed distances of the right centerline from the epipolar line
        cross = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) <= 0)
        cross = cross[d[cross] != d[cross + 1]]
        if cross.size == 0:
            continue
        # several crossings (a strongly bent needle): stay next to the previous match
        j = int(cross[0] if prev is None else cross[np.argmin(np.abs(cross - prev))])
        # |sin| of the angle between the needle and the epipolar line (direction (b, -a))
        if abs(seg_dir[j] @ line[:2]) < sin_min:
            continue
        frac = d[j] / (d[j] - d[j + 1])
        matched.append(right_px[j] + frac * seg[j])
        keep_l.append(i)
        prev = j
    if len(matched) < 2:
        raise InputFileError("stereo: the left and right centerlines have fewer than 2 matching points")
    p_left, p_right = stereo.projection_matrices()
    xh = cv2.triangulatePoints(p_left, p_right, left_px[keep_l].T, np.asarray(matched).T)
    return (xh[:3] / xh[3]).T


@dataclass(frozen=True)
class GroundTruth3D:
    """Needle centerline in the 3D insertion frame, from a stereo pair.

    The frame: origin at the insertion point, z along the insertion axis, y perpendicular to it
    towards the left image's up, x = y × z (away from the left camera when the axis runs across
    the image); ``flip_y`` turns x and y by 180 degrees about z.

    Attributes
    ----------
    x_mm, y_mm, z_mm : ndarray (n,)
        Points from the insertion point (z = 0) to the tip, ``step_mm`` apart along the needle.
    points_camera_mm : ndarray (k, 3)
        All triangulated centerline points, left camera frame, mm.
    origin_camera_mm : ndarray (3,)
        Insertion point in the left camera frame, mm.
    axes : ndarray (3, 3)
        Columns: the insertion frame's x, y, z axes in the left camera frame.
    left, right : NeedleExtraction
        The needle in each undistorted image.
    images : (ndarray, ndarray)
        The undistorted left and right images.
    clicks_px : ndarray (2, 2, 2)
        ``[camera, point, (u, v)]``: insertion point and axis point in each undistorted image.
    """

    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    points_camera_mm: np.ndarray
    origin_camera_mm: np.ndarray
    axes: np.ndarray
    left: NeedleExtraction
    right: NeedleExtraction
    images: tuple[np.ndarray, np.ndarray]
    clicks_px: np.ndarray

    @property
    def tip_mm(self) -> np.ndarray:
        """Tip ``(x, y, z)`` in mm."""
        return np.array([self.x_mm[-1], self.y_mm[-1], self.z_mm[-1]])

    def to_csv(self) -> str:
        """The 3D ground-truth CSV the evaluation reads: header ``x_mm,y_mm,z_mm``."""
        rows = "".join(f"{x:.4f},{y:.4f},{z:.4f}\n" for x, y, z in zip(self.x_mm, self.y_mm, self.z_mm, strict=True))
        return "x_mm,y_mm,z_mm\n" + rows


def stereo_ground_truth(
    left_image: np.ndarray,
    right_image: np.ndarray,
    stereo: StereoCalibration,
    *,
    origin_px: tuple[Sequence[float], Sequence[float]],
    axis_point_px: tuple[Sequence[float], Sequence[float]],
    recorded_coords: bool = False,
    flip_y: bool = False,
    step_mm: float = 0.5,
    threshold: float | None = None,
    source: tuple[str, str] = ("left image", "right image"),
    **extract_options,
) -> GroundTruth3D:
    """3D needle ground truth from a stereo pair: undistort, extract, triangulate, insertion frame.

    Parameters
    ----------
    left_image, right_image : ndarray (H, W)
        The pair as recorded.
    stereo : StereoCalibration
    origin_px : ((u, v) left, (u, v) right)
        The insertion point in each undistorted image (recorded images with ``recorded_coords``).
    axis_point_px : ((u, v) left, (u, v) right)
        A second point on the insertion axis, towards the tip, in each image.
    recorded_coords : bool
        The points were read off the recorded images; they are undistorted first.
    flip_y : bool
        Turn the frame by 180 degrees about z (y towards image down, x towards the camera).
    step_mm : float
        Spacing of the output points along the needle, mm.
    threshold : float, optional
        Threshold of :func:`extract_needle` for both images.
    source : (str, str)
        Names of the images for messages.
    **extract_options
        Further keywords of :func:`extract_needle`.

    Returns
    -------
    GroundTruth3D
    """
    if not step_mm > 0:
        raise InputFileError(f"--step-mm {step_mm}: must be positive")
    cams = (stereo.left, stereo.right)
    images, clicks, extractions = [], [], []
    for image, cam, o, a, name in zip((left_image, right_image), cams, origin_px, axis_point_px, source, strict=True):
        grey = _grey(image, name)
        cam.check_image(grey, name)
        _check_origin(o, grey.shape, name)
        pts = np.array([o, a], dtype=float).reshape(2, 2)
        if recorded_coords:
            pts = undistort_points(pts, cam)
        grey = undistort_image(grey, cam)
        _check_origin(pts[0], grey.shape, name)
        if np.hypot(*(pts[1] - pts[0])) < 1.0:
            raise InputFileError(f"{name}: the axis point must lie at least 1 px from the insertion point")
        axis_deg = math.degrees(math.atan2(-(pts[1, 1] - pts[0, 1]), pts[1, 0] - pts[0, 0]))
        extractions.append(
            extract_needle(
                grey, origin_px=pts[0], axis_deg=axis_deg, threshold=threshold, source=name, **extract_options
            )
        )
        images.append(grey)
        clicks.append(pts)
    p_left, p_right = stereo.projection_matrices()
    xh = cv2.triangulatePoints(p_left, p_right, clicks[0].T, clicks[1].T)
    origin, ahead = (xh[:3] / xh[3]).T
    z = ahead - origin
    if np.linalg.norm(z) < 1e-6:
        raise InputFileError(f"{source[0]}: the insertion point and the axis point triangulate to the same point")
    z /= np.linalg.norm(z)
    up = np.array([0.0, -1.0, 0.0])  # image up of the left camera
    if abs(up @ z) > 0.98:
        raise InputFileError(
            f"{source[0]}: the insertion axis runs along the image's vertical in depth; y is undefined"
        )
    y = up - (up @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    if flip_y:
        x, y = -x, -y
    axes = np.column_stack([x, y, z])
    points = triangulate_centerlines(extractions[0].centerline_px, extractions[1].centerline_px, stereo)
    xyz = _clip_resample((points - origin) @ axes, step_mm, source[0], z_col=2)
    return GroundTruth3D(
        x_mm=xyz[:, 0],
        y_mm=xyz[:, 1],
        z_mm=xyz[:, 2],
        points_camera_mm=points,
        origin_camera_mm=origin,
        axes=axes,
        left=extractions[0],
        right=extractions[1],
        images=(images[0], images[1]),
        clicks_px=np.array(clicks),
    )
