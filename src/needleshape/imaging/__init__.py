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

The package has one module per step: :mod:`.image` (files, grey arrays), :mod:`.board`
(checkerboard corners), :mod:`.camera` (1), :mod:`.segment` and :mod:`.centerline` (2),
:mod:`.plane` (3), :mod:`.truth` (4), :mod:`.stereo` (5) and :mod:`.debug` (intermediate images).
Everything public is importable from ``needleshape.imaging``. :mod:`.render` renders synthetic
images of known needles (the tests' and the bundled examples'); :mod:`.examples` makes the example
images shipped in ``needleshape/data/imaging``.

Pixel coordinates are ``(u, v)`` = (column, row) with OpenCV's convention that integer values are
pixel centres; ``v`` grows downwards. Images are 2D grey arrays (any real dtype) or BGR arrays.
"""

from __future__ import annotations

try:  # optional dependencies: needleshape[imaging]; checked here, before any submodule loads
    import cv2  # noqa: F401 - also the CLI's PNG encoder (imaging.cv2)
    import skimage  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("needleshape.imaging needs OpenCV and scikit-image: pip install needleshape[imaging]") from exc

from .board import board_object_points, find_board
from .camera import CameraCalibration, calibrate_camera, undistort_image, undistort_points
from .centerline import NeedleExtraction, extract_needle
from .debug import debug_images
from .image import read_image
from .plane import PlaneFrame, plane_frame_from_board, plane_frame_from_scale
from .stereo import GroundTruth3D, StereoCalibration, stereo_calibrate, stereo_ground_truth, triangulate_centerlines
from .truth import GroundTruth, needle_ground_truth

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
