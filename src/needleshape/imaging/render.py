"""Synthetic camera images of checkerboards and needles, with a known camera, lens and needle.

The renderer traces every (supersampled) pixel of a pinhole camera with radial lens distortion
back to the scene plane and evaluates the scene there analytically: a checkerboard for
calibration views, or a phantom (bright, textured, with a 10 mm grid) holding a dark needle of
known centerline (:class:`NeedleTruth`). Box filtering over the subpixels, blur and noise follow.
The tests judge the imaging chain on these images, and the bundled example images
(:mod:`.examples`) are made with it. Everything is deterministic for a given ``seed``.

Poses are OpenCV's ``(rvec, tvec)`` of the scene plane in the camera frame (mm); plane points are
``(X, Y)`` mm with ``Z = 0``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

#: The synthetic camera: image size (width, height) px, camera matrix and distortion (OpenCV's
#: k1, k2, p1, p2, k3; strong barrel distortion, radial only).
SIZE = (480, 360)
CAMERA_MATRIX = np.array([[520.0, 0.0, 246.0], [0.0, 520.0, 176.0], [0.0, 0.0, 1.0]])
DIST_COEFFS = np.array([-0.28, 0.09, 0.0, 0.0, 0.0])
#: The default calibration board: inner corners (cols, rows) and square size, mm.
BOARD = (9, 6)
SQUARE_MM = 5.0
#: The needle's diameter, mm (the paper's 0.9 mm needle).
NEEDLE_DIAMETER_MM = 0.9


def _undistort_normalized(xd: np.ndarray, yd: np.ndarray, k1: float, k2: float) -> tuple[np.ndarray, np.ndarray]:
    """Invert r_d = r (1 + k1 r^2 + k2 r^4) by Newton's method (radial model only)."""
    rd = np.hypot(xd, yd)
    r = rd.copy()
    for _ in range(10):  # quadratic convergence: ~1e-15 after 6 steps at these radii
        f = r * (1 + k1 * r**2 + k2 * r**4) - rd
        df = 1 + 3 * k1 * r**2 + 5 * k2 * r**4
        r = r - f / df
    scale = np.where(rd > 0, r / np.maximum(rd, 1e-300), 1.0)
    return xd * scale, yd * scale


BOARD_CENTRE_MM = np.array([(BOARD[0] - 1) * SQUARE_MM / 2, (BOARD[1] - 1) * SQUARE_MM / 2, 0.0])


def pose(
    rx_deg: float, ry_deg: float, centre: tuple[float, float, float], pivot=BOARD_CENTRE_MM
) -> tuple[np.ndarray, np.ndarray]:
    """Plane pose (Rodrigues vector, translation) putting plane point ``pivot`` at camera ``centre``.

    The plane is turned by ``rx_deg`` about the camera's x axis after ``ry_deg`` about its y axis;
    ``centre`` is in mm in the camera frame.
    """
    rot = cv2.Rodrigues(np.radians([rx_deg, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.radians([0.0, ry_deg, 0.0]))[0]
    return cv2.Rodrigues(rot)[0].ravel(), np.asarray(centre, dtype=float) - rot @ np.asarray(pivot, dtype=float)


def project(points_mm: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, k=CAMERA_MATRIX, dist=DIST_COEFFS) -> np.ndarray:
    """Plane points (n, 2) mm -> recorded (distorted) pixels ``(u, v)`` (n, 2) of the synthetic camera."""
    obj = np.column_stack([points_mm, np.zeros(len(points_mm))])
    return cv2.projectPoints(obj, rvec, tvec, k, dist)[0].reshape(-1, 2)


@functools.lru_cache(maxsize=4)
def _rays(ss: int) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised rays (x, y) of every subpixel of the true camera (cached)."""
    w, h = SIZE
    jj, ii = np.meshgrid(np.arange(w * ss), np.arange(h * ss))
    u = (jj + 0.5) / ss - 0.5  # OpenCV: integer coordinates are pixel centres
    v = (ii + 0.5) / ss - 0.5
    xd = (u - CAMERA_MATRIX[0, 2]) / CAMERA_MATRIX[0, 0]
    yd = (v - CAMERA_MATRIX[1, 2]) / CAMERA_MATRIX[1, 1]
    return _undistort_normalized(xd, yd, DIST_COEFFS[0], DIST_COEFFS[1])


def render(scene, rvec, tvec, *, ss: int = 3, blur_px: float = 0.7, noise: float = 2.0, seed: int = 0) -> np.ndarray:
    """Render ``scene(X, Y) -> grey`` (plane coordinates in mm) through the synthetic camera.

    Parameters
    ----------
    scene : callable
        Grey level (0-255) at plane points, arrays of any shape.
    rvec, tvec : ndarray (3,)
        Pose of the plane in the camera frame (Rodrigues vector, translation in mm).
    ss : int
        Subpixels per pixel and direction (box-filtered).
    blur_px : float
        Gaussian blur (sigma, px) after the box filter.
    noise : float
        Standard deviation of the additive Gaussian noise, grey levels.
    seed : int
        Seed of the noise.

    Returns
    -------
    ndarray (360, 480) uint8
    """
    x, y = _rays(ss)
    rot = cv2.Rodrigues(np.asarray(rvec, dtype=float))[0]
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    lam = (rot[:, 2] @ tvec) / (d @ rot[:, 2])  # ray (x, y, 1) meets the plane Z_world = 0
    pw = (lam[..., None] * d - tvec) @ rot  # R^T (P_c - t)
    img = scene(pw[..., 0], pw[..., 1]).astype(np.float32)
    img = cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA)  # box average of the subpixels
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def checkerboard_scene(board=BOARD, square_mm=SQUARE_MM):
    """A checkerboard (``board`` inner corners, first corner at the plane origin, mm) on white paper."""
    cols, rows = board
    s = square_mm

    def scene(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        inside = (X >= -s) & (X < cols * s) & (Y >= -s) & (Y < rows * s)
        black = (np.floor(X / s) + np.floor(Y / s)) % 2 == 0
        paper = (X >= -2.5 * s) & (X < (cols + 1.5) * s) & (Y >= -2.5 * s) & (Y < (rows + 1.5) * s)
        out = np.full(X.shape, 110.0)
        out[paper] = 235.0
        out[inside & black] = 25.0
        return out

    return scene


@dataclass(frozen=True)
class NeedleTruth:
    """A needle in the plane: straight up to the insertion point, then an arc."""

    origin_mm: tuple[float, float]  # insertion point, plane coordinates
    axis_deg: float  # insertion direction in the plane (X right, Y down): (cos A, -sin A)
    length_mm: float  # inserted length
    curvature_per_mm: float  # > 0 bends towards -y of the insertion frame
    behind_mm: float = 40.0  # visible length before the insertion point

    def needle_frame(self, n: int = 4001) -> np.ndarray:
        """Dense centerline (z, y) in the insertion frame, from behind the origin to the tip."""
        s = np.linspace(-self.behind_mm, self.length_mm, n)
        k = self.curvature_per_mm
        arc = s > 0
        z = np.where(arc, np.sin(k * s) / k, s)
        y = np.where(arc, -(1 - np.cos(k * s)) / k, 0.0)
        return np.column_stack([z, y])

    def to_plane(self, zy: np.ndarray) -> np.ndarray:
        """Insertion-frame points (n, 2) -> plane points (X, Y) mm."""
        a = math.radians(self.axis_deg)
        along = np.array([math.cos(a), -math.sin(a)])
        up = np.array([-math.sin(a), -math.cos(a)])
        return np.asarray(self.origin_mm) + zy[:, :1] * along + zy[:, 1:] * up

    def inserted(self) -> np.ndarray:
        """Dense inserted centerline (z, y), z >= 0, from the insertion point to the tip."""
        zy = self.needle_frame()
        return zy[zy[:, 0] >= 0]


def phantom_scene(
    truth: NeedleTruth | None,
    *,
    second_blob: bool = False,
    gap_z_mm: tuple[float, float] | None = None,
    spur: bool = False,
    highlight: bool = False,
    needle_grey: float = 45.0,
    grid_mm: float = 0.2,
):
    """Bright textured phantom with a thin 10 mm grid and (optionally) the dark needle.

    ``gap_z_mm`` hides the needle over that range of z (glare); ``spur`` adds a short dark scratch
    touching the needle; ``second_blob`` a dark blob well away from it; ``highlight`` a specular
    stripe along the shaft's middle. The background is 195 grey levels, grid lines 45 darker.
    """
    rng = np.random.default_rng(7)
    waves = [
        (rng.uniform(0.05, 0.4), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi), rng.uniform(2, 5))
        for _ in range(6)
    ]

    def darken(
        out: np.ndarray, X: np.ndarray, Y: np.ndarray, line: np.ndarray, radius: float, keep=None, value: float = 45.0
    ) -> None:
        pts = np.column_stack([X.ravel(), Y.ravel()])
        lo, hi = line.min(axis=0) - 2 * radius, line.max(axis=0) + 2 * radius
        near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        dist, idx = cKDTree(line).query(pts[near], distance_upper_bound=2 * radius)
        hit = dist <= radius
        # flat end face: nothing beyond the plane normal to the tangent at the end
        tan = (line[-1] - line[-2]) / np.hypot(*(line[-1] - line[-2]))
        hit &= (pts[near] - line[-1]) @ tan <= 0
        if keep is not None:
            hit &= keep(np.minimum(idx, len(line) - 1))
        out.ravel()[near[hit]] = value

    def scene(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        out = np.full(X.shape, 195.0)
        for k, ang, ph, amp in waves:  # slow texture of the phantom
            out += amp * np.sin(k * (X * np.cos(ang) + Y * np.sin(ang)) + ph)
        g = grid_mm / 2
        grid = (np.abs((X + 5.0) % 10.0 - 5.0) < g) | (np.abs((Y + 5.0) % 10.0 - 5.0) < g)
        out[grid] -= 45.0  # printed grid lines, by default fainter and thinner than the needle
        if truth is None:
            return out
        zy = truth.needle_frame()
        keep = None
        if gap_z_mm is not None:
            keep = lambda i: (zy[i, 0] < gap_z_mm[0]) | (zy[i, 0] > gap_z_mm[1])  # noqa: E731
        darken(out, X, Y, truth.to_plane(zy), NEEDLE_DIAMETER_MM / 2, keep, value=needle_grey)
        if highlight:  # 0.16 mm wide, a third of the way back to the background
            darken(out, X, Y, truth.to_plane(zy), 0.08, keep, value=150.0)
        if spur:  # a 3 mm scratch leaving the needle at 50 degrees, at z = 30 mm
            base = zy[np.argmin(np.abs(zy[:, 0] - 30.0))]
            t = np.linspace(0.0, 3.0, 200)[:, None]
            line = base + t * np.array([math.cos(math.radians(50)), math.sin(math.radians(50))])
            darken(out, X, Y, truth.to_plane(line), 0.35)
        if second_blob:
            c = truth.to_plane(np.array([[30.0, 18.0]]))[0]
            out[np.hypot(X - c[0], Y - c[1]) < 2.0] = 45.0
        return out

    return scene


