"""Image files and arrays: reading, grey conversion, points inside an image."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputFileError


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


def _check_origin(origin_px: Sequence[float], shape: tuple[int, ...], source: str) -> None:
    h, w = shape[:2]
    u0, v0 = (float(x) for x in origin_px)
    if not (math.isfinite(u0) and math.isfinite(v0)):
        raise InputFileError(f"{source}: origin ({u0:g}, {v0:g}) px is not a finite position")
    if not (0.0 <= u0 <= w - 1 and 0.0 <= v0 <= h - 1):
        raise InputFileError(f"{source}: origin ({u0:g}, {v0:g}) px lies outside the {w}x{h} px image")
