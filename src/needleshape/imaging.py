"""Needle ground truth from camera images (Section III-C of Kim et al.).

The paper judges its shapes against needle centerlines extracted from top-view camera images:
the camera is calibrated by Zhang's method, each image is undistorted, the needle is segmented by
a threshold, reduced to its morphological skeleton and converted to millimetres with the grid
lying in the phantom (55 px per 10 mm). This module does the same with OpenCV and scikit-image:

1. :func:`calibrate_camera` - Zhang's method from checkerboard views (:class:`CameraCalibration`,
   saved as JSON); :func:`undistort_image` / :func:`undistort_points` with it.
2. :func:`extract_needle` - dark-structure response (black top-hat), threshold (Otsu by default),
   morphological opening, one connected needle (gaps bridged, separate blobs refused), skeleton,
   the skeleton's longest path ordered from the insertion side to the tip, and a sub-pixel
   centerline (centroid of the response across the needle, ends located at half contrast).
3. :class:`PlaneFrame` - undistorted pixels -> the insertion frame of ``docs/conventions.md`` in the
   needle plane, from a scale (:func:`plane_frame_from_scale`) or a checkerboard lying in the plane
   (:func:`plane_frame_from_board`, a homography); z runs along the insertion axis from the
   insertion point, +y towards image up.
4. :func:`needle_ground_truth` - the whole chain; :meth:`GroundTruth.to_csv` writes ``z_mm,y_mm``.
5. :func:`stereo_calibrate`, :func:`triangulate_centerlines` and :func:`stereo_ground_truth` -
   3D points from a left/right pair, and ``x_mm,y_mm,z_mm`` ground truth in the insertion frame.

Pixel coordinates are ``(u, v)`` = (column, row) with OpenCV's convention that integer values are
pixel centres; ``v`` grows downwards. Images are 2D grey arrays (any real dtype) or BGR arrays.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputFileError

try:  # optional dependencies: needleshape[imaging]
    import cv2
    from scipy import ndimage, sparse
    from scipy.interpolate import make_smoothing_spline
    from scipy.sparse import csgraph
    from skimage.filters import threshold_multiotsu, threshold_otsu
    from skimage.morphology import skeletonize
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("needleshape.imaging needs OpenCV and scikit-image: pip install needleshape[imaging]") from exc

__all__ = [
    "CameraCalibration",
    "NeedleExtraction",
    "PlaneFrame",
    "GroundTruth",
    "board_object_points",
    "find_board",
    "calibrate_camera",
    "undistort_image",
    "undistort_points",
    "extract_needle",
    "plane_frame_from_scale",
    "plane_frame_from_board",
    "needle_ground_truth",
    "debug_images",
    "read_image",
    "StereoCalibration",
    "stereo_calibrate",
    "triangulate_centerlines",
    "GroundTruth3D",
    "stereo_ground_truth",
]

CAMERA_FORMAT = "needleshape-camera"
STEREO_FORMAT = "needleshape-stereo"


# --------------------------------------------------------------------------------------------
# images and boards
# --------------------------------------------------------------------------------------------
def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as a 2D grey array (uint8 or uint16, as stored).

    Raises
    ------
    InputFileError
        If the file is missing or is not an image OpenCV can decode.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: image file not found")
    # imdecode on the bytes, not imread: imread fails silently and cannot report why
    data = np.frombuffer(path.read_bytes(), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH) if data.size else None
    if image is None:
        raise InputFileError(f"{path}: not an image OpenCV can read")
    return image


def _grey(image: np.ndarray, source: str) -> np.ndarray:
    """A 2D float32 copy of a grey or BGR image."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image[..., :3].astype(np.float32), cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or min(image.shape) < 8:
        raise InputFileError(f"{source}: expected a 2D image of at least 8x8 pixels, got shape {image.shape}")
    image = image.astype(np.float32)
    if not np.all(np.isfinite(image)):
        raise InputFileError(f"{source}: image contains NaN or infinite values")
    return image


def _uint8(image: np.ndarray) -> np.ndarray:
    """The image scaled to uint8 (OpenCV's board detectors want 8-bit input)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    lo, hi = float(np.min(image)), float(np.max(image))
    scale = 255.0 / (hi - lo) if hi > lo else 1.0
    return np.clip((image.astype(np.float64) - lo) * scale, 0, 255).astype(np.uint8)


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


# --------------------------------------------------------------------------------------------
# camera calibration
# --------------------------------------------------------------------------------------------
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
                raise ValueError(f"not a {CAMERA_FORMAT} file (format = {d.get('format')!r})")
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
            raise InputFileError(f"{source}: bad camera calibration: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically)."""
        from ._io import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "CameraCalibration":
        """Read a file written by :meth:`save`."""
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputFileError(f"{path}: camera calibration file not found") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputFileError(f"{path}: not JSON: {exc}") from None
        if not isinstance(d, dict):
            raise InputFileError(f"{path}: bad camera calibration: expected a JSON object")
        return cls.from_dict(d, source=str(path))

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


# --------------------------------------------------------------------------------------------
# needle extraction
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NeedleExtraction:
    """The needle found in one image.

    Attributes
    ----------
    centerline_px : ndarray (n, 2)
        Sub-pixel centerline ``(u, v)``, about 1 px apart, ordered from the insertion side to
        the tip; both ends sit where the needle's contrast falls to half.
    skeleton_path_px : ndarray (m, 2)
        The skeleton pixels of the path it was refined from, same order.
    response : ndarray (H, W) float32
        Dark-structure response (black top-hat of the image), grey levels.
    mask : ndarray (H, W) bool
        The cleaned needle region (all parts joined into the path).
    skeleton : ndarray (H, W) bool
        Morphological skeleton of ``mask``.
    threshold : float
        Threshold applied to ``response``, grey levels.
    width_px : float
        Needle width estimated from the mask, pixels.
    contrast : float
        Median response along the centerline, grey levels.
    tip_at_border : bool
        The needle leaves the image at its tip end: the tip found is the image border, not the
        needle's tip.
    """

    centerline_px: np.ndarray
    skeleton_path_px: np.ndarray
    response: np.ndarray
    mask: np.ndarray
    skeleton: np.ndarray
    threshold: float
    width_px: float
    contrast: float
    tip_at_border: bool = False

    @property
    def tip_px(self) -> np.ndarray:
        """The tip ``(u, v)`` in pixels."""
        return self.centerline_px[-1]


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _skeleton_graph(skeleton: np.ndarray) -> tuple[np.ndarray, sparse.csr_matrix]:
    """Skeleton pixels (row, col) and their 8-neighbour graph weighted by pixel distance."""
    rc = np.argwhere(skeleton)
    index = -np.ones(skeleton.shape, dtype=np.int64)
    index[rc[:, 0], rc[:, 1]] = np.arange(len(rc))
    h, w = skeleton.shape
    rows, cols, wts = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = rc[:, 0] + dr, rc[:, 1] + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        a = np.flatnonzero(ok)
        b = index[r2[ok], c2[ok]]
        keep = b >= 0
        rows.append(a[keep])
        cols.append(b[keep])
        wts.append(np.full(int(keep.sum()), math.hypot(dr, dc)))
    n = len(rc)
    g = sparse.coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return rc, g.tocsr()


def _longest_path(graph: sparse.csr_matrix, nodes: np.ndarray) -> np.ndarray:
    """Node indices of the longest shortest path in the connected node set (two sweeps)."""
    start = nodes[0]
    d = csgraph.dijkstra(graph, directed=False, indices=start)
    a = int(np.argmax(np.where(np.isfinite(d), d, -1)))
    d, pred = csgraph.dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(d), d, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1])


def _smooth_curve(points: np.ndarray, scale_px: float, step_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Smoothing spline through an ordered polyline, resampled every ``step_px``.

    Returns the resampled points (n, 2) and unit tangents (n, 2).
    """
    seg = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    if len(points) < 5:
        t = points[-1] - points[0]
        t = t / max(np.hypot(*t), 1e-12)
        n = max(int(round(s[-1] / step_px)), 1) + 1
        grid = np.linspace(0.0, s[-1], n)
        pts = points[0] + grid[:, None] * t
        return pts, np.tile(t, (n, 1))
    # lam weighs curvature against the squared residuals of unit-spaced samples; its fourth root
    # is roughly the length (px) over which the spline averages
    lam = float(scale_px) ** 4
    su = make_smoothing_spline(s, points[:, 0], lam=lam)
    sv = make_smoothing_spline(s, points[:, 1], lam=lam)
    n = max(int(round(s[-1] / step_px)), 1) + 1
    grid = np.linspace(0.0, s[-1], n)
    pts = np.column_stack([su(grid), sv(grid)])
    tan = np.column_stack([su.derivative()(grid), sv.derivative()(grid)])
    tan /= np.maximum(np.hypot(*tan.T), 1e-12)[:, None]
    return pts, tan


def _sample(image: np.ndarray, pts: np.ndarray, outside: float | None = None) -> np.ndarray:
    """Bilinear samples of ``image`` at ``(u, v)`` points of any leading shape.

    Points outside the image take the nearest pixel's value, or ``outside`` if given.
    """
    flat = pts.reshape(-1, 2)
    mode = "nearest" if outside is None else "constant"
    cval = 0.0 if outside is None else float(outside)
    vals = ndimage.map_coordinates(image, [flat[:, 1], flat[:, 0]], order=1, mode=mode, cval=cval)
    return vals.reshape(pts.shape[:-1])


def _refine_across(response: np.ndarray, pts: np.ndarray, tan: np.ndarray, half: float) -> np.ndarray:
    """Move each point to the centroid of the needle's response across it (sub-pixel)."""
    normal = np.column_stack([-tan[:, 1], tan[:, 0]])
    offsets = np.arange(-half, half + 1e-9, 0.25)
    for _ in range(3):  # re-centre the window: the skeleton can sit a pixel off the middle
        prof = _sample(response, pts[:, None, :] + offsets[None, :, None] * normal[:, None, :])
        # only the upper half of the profile: it is the needle, not the grid lines or texture
        # crossing the window, and it is symmetric about the centre for a blurred bar
        w = np.clip(prof - 0.5 * prof.max(axis=1, keepdims=True), 0.0, None)
        total = w.sum(axis=1)
        shift = np.where(total > 0, (w * offsets).sum(axis=1) / np.maximum(total, 1e-12), 0.0)
        shift = np.clip(shift, -1.0, 1.0)
        pts = pts + shift[:, None] * normal
    return pts


def _extend_end(response: np.ndarray, pts: np.ndarray, level: float, reach: float, fit_px: float) -> np.ndarray:
    """Extend (or cut) an ordered centerline at its last point to where the response falls to ``level``.

    The search follows a quadratic fitted to the last ``fit_px`` of the line, not its tangent, so
    that a bent needle's end is not straightened. Returns the new centerline, about 1 px spaced
    at the new part, ending at the crossing (unchanged if none is found within ``reach`` inwards).
    """
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    s = s - s[-1]  # arclength up to the end, <= 0
    near = s >= -max(fit_px, 4.0)
    deg = 2 if near.sum() >= 5 else 1
    cu = np.polyfit(s[near], pts[near, 0], deg)
    cv = np.polyfit(s[near], pts[near, 1], deg)
    taus = np.arange(0.0, reach + 1e-9, 0.25)

    def along(t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.polyval(cu, t), np.polyval(cv, t)])

    # nothing beyond the image border: a needle cut by the border ends there
    prof = _sample(response, along(taus), outside=0.0)
    outward = prof[0] >= level
    if not outward:  # already past the end: walk back onto the needle
        prof = _sample(response, along(-taus), outside=0.0)
        hits = np.flatnonzero(prof >= level)
    else:
        hits = np.flatnonzero(prof < level)
    if hits.size == 0:
        if not outward:
            return pts
        cross = float(taus[-1])
    else:
        i = int(hits[0])
        # linear interpolation of the crossing between samples i-1 and i
        f = (prof[i - 1] - level) / (prof[i - 1] - prof[i])
        cross = float(taus[i - 1] + f * (taus[i] - taus[i - 1]))
    if outward:
        t = np.append(np.arange(1.0, cross, 1.0), cross) if cross > 0 else np.empty(0)
        return np.vstack([pts, along(t)])
    keep = s < -cross
    return np.vstack([pts[keep], along(np.array([-cross]))])


def _check_origin(origin_px: Sequence[float], shape: tuple[int, ...], source: str) -> None:
    h, w = shape[:2]
    u0, v0 = (float(x) for x in origin_px)
    if not (math.isfinite(u0) and math.isfinite(v0)):
        raise InputFileError(f"{source}: origin ({u0:g}, {v0:g}) px is not a finite position")
    if not (0.0 <= u0 <= w - 1 and 0.0 <= v0 <= h - 1):
        raise InputFileError(f"{source}: origin ({u0:g}, {v0:g}) px lies outside the {w}x{h} px image")


def extract_needle(
    image: np.ndarray,
    *,
    origin_px: Sequence[float] | None = None,
    axis_deg: float | None = None,
    threshold: float | None = None,
    background_radius_px: int = 12,
    opening_radius_px: int = 1,
    min_area_px: int = 40,
    max_gap_px: float = 20.0,
    min_length_px: float = 20.0,
    min_path_fraction: float = 0.6,
    bright: bool = False,
    source: str = "image",
) -> NeedleExtraction:
    """Find the needle (a dark, thin, elongated region) and its sub-pixel centerline.

    Parameters
    ----------
    image : ndarray (H, W) or (H, W, 3)
        Grey or BGR image, preferably undistorted (:func:`undistort_image`); the needle is darker
        than its surroundings.
    origin_px : (u, v), optional
        Insertion point, pixels; must lie inside the image.
    axis_deg : float, optional
        Insertion direction in the image, degrees counter-clockwise from the +u axis as seen on
        screen (0 = to the right, 90 = up). With it the path is ordered so that its projection on
        the axis grows; otherwise from the end nearer ``origin_px``.
    threshold : float, optional
        Threshold on the dark-structure response (grey levels above the local background).
        Default: Otsu's threshold of the response, and if that does not give one needle (a dark,
        wide grid caught with it), the upper threshold of a three-class Otsu.
    background_radius_px : int
        Radius of the black top-hat; dark structures narrower than twice it are kept, slower
        shading is removed.
    opening_radius_px : int
        Radius of the morphological opening of the thresholded mask; removes lines (grid, scratches)
        and specks up to about twice it wide. Must stay below half the needle width.
    min_area_px : int
        Regions smaller than this after the opening are noise and dropped.
    max_gap_px : float
        Pieces whose skeleton ends are at most this far apart are one needle seen with a gap
        (occlusion, glare); farther pieces are separate objects and refused.
    min_length_px : float
        Shortest needle accepted.
    min_path_fraction : float
        Least share of the skeleton's pixels on its longest path; below it the region is a
        network or blob (e.g. the grid caught by too low a threshold), not a needle.
    bright : bool
        The needle is brighter than its surroundings (e.g. a lit, polished shaft on a dark
        phantom): the response is then the white top-hat.
    source : str
        Name of the image for messages.

    Returns
    -------
    NeedleExtraction

    Raises
    ------
    InputFileError
        If there is no needle, more than one separate dark region, or the origin is outside.
    """
    grey = _grey(image, source)
    if origin_px is not None:
        _check_origin(origin_px, grey.shape, source)
    # dark-structure response: closing minus image, i.e. how much darker a pixel is than the
    # background around it; removes illumination gradients and the phantom's slow texture
    kind = "bright" if bright else "dark"
    op = cv2.MORPH_TOPHAT if bright else cv2.MORPH_BLACKHAT
    response = cv2.morphologyEx(grey, op, _disk(int(background_radius_px)))
    response = cv2.GaussianBlur(response, (0, 0), 1.0)
    options = dict(
        opening_radius_px=opening_radius_px,
        min_area_px=min_area_px,
        max_gap_px=max_gap_px,
        min_length_px=min_length_px,
        min_path_fraction=min_path_fraction,
        origin_px=origin_px,
        axis_deg=axis_deg,
        kind=kind,
        source=source,
    )
    if threshold is not None:
        return _needle_at_threshold(grey, response, float(threshold), **options)
    # automatic: Otsu's threshold splits the needle from the background, unless the phantom's grid
    # is dark and wide enough to land on the needle's side; the upper threshold of a three-class
    # Otsu (background, grid, needle) is the second try
    try:
        return _needle_at_threshold(grey, response, float(threshold_otsu(response)), **options)
    except InputFileError as first:
        try:
            upper = float(threshold_multiotsu(response, classes=3)[1])
        except ValueError:  # fewer than three grey levels: nothing more to try
            raise first from None
        try:
            return _needle_at_threshold(grey, response, upper, **options)
        except InputFileError:
            raise first from None


def _needle_at_threshold(
    grey: np.ndarray,
    response: np.ndarray,
    threshold: float,
    *,
    opening_radius_px: int,
    min_area_px: int,
    max_gap_px: float,
    min_length_px: float,
    min_path_fraction: float,
    origin_px: Sequence[float] | None,
    axis_deg: float | None,
    kind: str,
    source: str,
) -> NeedleExtraction:
    """The rest of :func:`extract_needle`, for one threshold of the response."""
    mask = (response > threshold).astype(np.uint8)
    if opening_radius_px > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(int(opening_radius_px)))
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    big = [i for i in range(1, n_lab) if stats[i, cv2.CC_STAT_AREA] >= min_area_px]
    if not big:
        raise InputFileError(
            f"{source}: no needle found (no {kind} region of at least {min_area_px} px above threshold {threshold:.1f})"
        )
    mask = np.isin(labels, big)
    skeleton = skeletonize(mask)
    rc, graph = _skeleton_graph(skeleton)
    comp = labels[rc[:, 0], rc[:, 1]]
    degree = np.diff(graph.tocsr().indptr) + np.diff(graph.T.tocsr().indptr)
    ends = np.flatnonzero(degree <= 1)
    # bridge gaps: join the closest ends of two pieces when they are within max_gap_px
    parent = {c: c for c in big}

    def find(c: int) -> int:
        while parent[c] != c:
            c = parent[c]
        return c

    extra_r, extra_c, extra_w = [], [], []
    for i, ci in enumerate(big):
        ei = ends[comp[ends] == ci]
        for cj in big[i + 1 :]:
            ej = ends[comp[ends] == cj]
            if ei.size == 0 or ej.size == 0:
                continue
            d = np.hypot(*(rc[ei][:, None, :] - rc[ej][None, :, :]).transpose(2, 0, 1))
            k = np.unravel_index(np.argmin(d), d.shape)
            if d[k] <= max_gap_px:
                extra_r.append(ei[k[0]])
                extra_c.append(ej[k[1]])
                extra_w.append(float(d[k]))
                parent[find(cj)] = find(ci)
    groups: dict[int, list[int]] = {}
    for c in big:
        groups.setdefault(find(c), []).append(c)
    if len(groups) > 1:
        areas = sorted((int(sum(stats[c, cv2.CC_STAT_AREA] for c in g)) for g in groups.values()), reverse=True)
        raise InputFileError(
            f"{source}: found {len(groups)} separate {kind} regions ({', '.join(f'{a} px' for a in areas[:4])}); "
            f"expected one needle - crop the image, raise the threshold or min_area_px"
        )
    if extra_r:
        n = graph.shape[0]
        graph = graph + sparse.coo_matrix((extra_w, (extra_r, extra_c)), shape=(n, n)).tocsr()
    path = _longest_path(graph, np.arange(len(rc)))
    path_uv = rc[path][:, ::-1].astype(np.float64)
    length = float(np.sum(np.hypot(*np.diff(path_uv, axis=0).T)))
    # a needle's skeleton is one path with short spurs; a network (the phantom's grid caught by a
    # low threshold) or a blob's skeleton is not
    on_path = len(path) / len(rc)
    if on_path < min_path_fraction:
        raise InputFileError(
            f"{source}: no needle found (the {kind} region above threshold {threshold:.1f} is a network, "
            f"its longest path holds {100 * on_path:.0f}% of its skeleton); set the threshold"
        )
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    # the distance from a bar's middle pixel to the nearest background pixel is (width + 1) / 2
    width = max(float(2.0 * np.median(dist[rc[path, 0], rc[path, 1]])) - 1.0, 1.0)
    if length < max(min_length_px, 3.0 * width):
        raise InputFileError(
            f"{source}: no needle found (the {kind} region is {length:.0f} px long and {width:.0f} px "
            f"wide; a needle is long and thin)"
        )
    # order from the insertion side to the tip
    if axis_deg is not None:
        a = math.radians(float(axis_deg))
        along = path_uv @ np.array([math.cos(a), -math.sin(a)])
        if along[-1] < along[0]:
            path_uv = path_uv[::-1]
    elif origin_px is not None:
        o = np.asarray(origin_px, dtype=float)
        if np.hypot(*(path_uv[-1] - o)) < np.hypot(*(path_uv[0] - o)):
            path_uv = path_uv[::-1]
    # the skeleton forks and bends into the corners of a blunt end; drop about a width at each
    # end, and find the true ends along the line's continuation below
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path_uv, axis=0).T))])
    trim = min(width, 0.2 * s[-1])
    core = path_uv[(s >= trim) & (s <= s[-1] - trim)]
    pts, tan = _smooth_curve(core, scale_px=max(2.0 * width, 4.0))
    half = max(1.5 * width, 3.0)
    pts = _refine_across(response, pts, tan, half)
    # the refined points are already precise: smooth only lightly, since a smoothing spline
    # straightens the ends of a bent line
    pts, _ = _smooth_curve(pts, scale_px=2.0)
    contrast = float(np.median(_sample(response, pts)))
    level = 0.5 * contrast  # a blurred edge lies at half contrast
    reach = 3.0 * width + 4.0
    fit = 3.0 * width
    centerline = _extend_end(response, pts, level, reach, fit)
    centerline = _extend_end(response, centerline[::-1], level, reach, fit)[::-1]
    h, w = grey.shape
    # bilinear sampling fades to the outside over the last half pixel; keep the ends in the image
    centerline = np.clip(centerline, 0.0, [w - 1.0, h - 1.0])
    tip = centerline[-1]
    at_border = bool(min(tip[0], tip[1], w - 1 - tip[0], h - 1 - tip[1]) < 1.0)
    return NeedleExtraction(
        centerline_px=centerline,
        skeleton_path_px=path_uv,
        response=response,
        mask=mask,
        skeleton=skeleton,
        threshold=threshold,
        width_px=width,
        contrast=contrast,
        tip_at_border=at_border,
    )


# --------------------------------------------------------------------------------------------
# pixels -> millimetres in the needle plane
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# the whole chain
# --------------------------------------------------------------------------------------------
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


def _debug_set(
    image: np.ndarray, ext: NeedleExtraction, origin_px: np.ndarray, axis_deg: float
) -> dict[str, np.ndarray]:
    grey = _uint8(image)
    overlay = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    scale = 4  # draw with sub-pixel precision (fixed-point shift of 2 bits)

    def poly(pts: np.ndarray) -> np.ndarray:
        return np.round(np.asarray(pts) * scale).astype(np.int32).reshape(-1, 1, 2)

    cv2.polylines(overlay, [poly(ext.skeleton_path_px)], False, (255, 0, 0), 1, cv2.LINE_AA, shift=2)
    cv2.polylines(overlay, [poly(ext.centerline_px)], False, (0, 0, 255), 1, cv2.LINE_AA, shift=2)
    o = np.asarray(origin_px, dtype=float)
    a = math.radians(axis_deg)
    end = o + 40.0 * np.array([math.cos(a), -math.sin(a)])
    cv2.arrowedLine(overlay, tuple(poly(o).ravel()), tuple(poly(end).ravel()), (0, 200, 0), 1, cv2.LINE_AA, shift=2)
    cv2.circle(overlay, tuple(poly(o).ravel()), 4 * scale, (0, 200, 0), 1, cv2.LINE_AA, shift=2)
    return {
        "image": grey,
        "response": _uint8(ext.response),
        "mask": ext.mask.astype(np.uint8) * 255,
        "skeleton": ext.skeleton.astype(np.uint8) * 255,
        "overlay": overlay,
    }


def debug_images(truth: "GroundTruth | GroundTruth3D") -> dict[str, np.ndarray]:
    """Intermediate images of :func:`needle_ground_truth` or :func:`stereo_ground_truth`, 8-bit.

    Returns
    -------
    dict
        ``image`` (the undistorted grey image), ``response``, ``mask``, ``skeleton`` and
        ``overlay`` (BGR: skeleton path blue, centerline red, insertion point and axis green);
        for a stereo result each twice, prefixed ``left_`` and ``right_``.
    """
    if isinstance(truth, GroundTruth):
        return _debug_set(truth.image, truth.extraction, truth.frame.origin_px, truth.frame.axis_deg)
    out = {}
    for side, image, ext, (o, a) in zip(
        ("left", "right"), truth.images, (truth.left, truth.right), truth.clicks_px, strict=True
    ):
        axis_deg = math.degrees(math.atan2(-(a[1] - o[1]), a[0] - o[0]))
        out.update({f"{side}_{k}": v for k, v in _debug_set(image, ext, o, axis_deg).items()})
    return out


# --------------------------------------------------------------------------------------------
# stereo: the lab's left/right set-up
# --------------------------------------------------------------------------------------------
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
                raise ValueError(f"not a {STEREO_FORMAT} file (format = {d.get('format')!r})")
            rot = np.asarray(d["rotation"], dtype=float)
            t = np.asarray(d["translation_mm"], dtype=float).ravel()
            if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6):
                raise ValueError("rotation must be a 3x3 rotation matrix")
            if t.shape != (3,) or not np.all(np.isfinite(t)):
                raise ValueError("translation_mm must hold 3 finite numbers")
            left = CameraCalibration.from_dict(d["left"], f"{source} (left)")
            right = CameraCalibration.from_dict(d["right"], f"{source} (right)")
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputFileError(f"{source}: bad stereo calibration: {exc}") from None
        return cls(
            left,
            right,
            rot,
            t,
            float(d.get("rms_reprojection_px", float("nan"))),
            tuple(str(p) for p in d.get("pairs") or ()),
        )

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically)."""
        from ._io import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "StereoCalibration":
        """Read a file written by :meth:`save`."""
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputFileError(f"{path}: stereo calibration file not found") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputFileError(f"{path}: not JSON: {exc}") from None
        if not isinstance(d, dict):
            raise InputFileError(f"{path}: bad stereo calibration: expected a JSON object")
        return cls.from_dict(d, source=str(path))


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
