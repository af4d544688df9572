"""Intermediate images of a ground-truth extraction (:func:`debug_images`), for the user to check."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .centerline import NeedleExtraction
from .image import _uint8
from .stereo import GroundTruth3D
from .truth import GroundTruth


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


def debug_images(truth: GroundTruth | GroundTruth3D) -> dict[str, np.ndarray]:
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
