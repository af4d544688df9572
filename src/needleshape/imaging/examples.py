"""The bundled example images (``needleshape/data/imaging``), rendered by :mod:`.render`.

One synthetic camera (480x360 px, strong barrel distortion) looks at:

- ``board_1.png`` ... ``board_5.png``: a 9x6 checkerboard (5 mm squares) in five poses, for
  ``camera-calibrate``;
- ``needle.png``: a phantom with a 10 mm grid and a 0.9 mm needle (:data:`NEEDLE`) seen straight
  on at 5.5 px/mm, for ``extract-needle``; ``grid.png``: a 7x5 checkerboard (8 mm squares) lying
  in the needle's plane, photographed from the same pose, for ``extract-needle --board``;
- ``l_1.png`` ... ``l_3.png`` with ``r_1.png`` ... ``r_3.png``: the 9x6 board seen at the same
  instants by the left camera and by a second camera of the same make 30 mm below it, for
  ``stereo-calibrate``; ``left.png`` / ``right.png``: a needle (:data:`STEREO_NEEDLE`) in a tilted
  plane seen by both, for ``extract-needle-stereo``.

``python -m needleshape.imaging.examples DIR`` writes them (deterministic: fixed seeds) and
prints the insertion points to give the commands. docs/imaging.md runs on them; the tests check
that those commands recover the rendered truth.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from . import render

#: The needle of ``needle.png``: inserted along +u of the image at 5.5 px/mm, bending towards
#: image down; its insertion point is plane point (0, 0).
NEEDLE = render.NeedleTruth(origin_mm=(0.0, 0.0), axis_deg=0.0, length_mm=75.0, curvature_per_mm=0.003)
#: 520 px focal length / 94.5 mm = 5.5 px/mm, the paper's 55 px per 10 mm grid square.
FRONTAL_DISTANCE_MM = 94.5
#: Pose of the needle plane in ``needle.png``: frontal, the insertion point on pixel (40, 140) of
#: the ideal (undistorted) image.
FRONTAL = (
    np.zeros(3),
    np.array([(40.0 - 246.0) / 520.0 * FRONTAL_DISTANCE_MM, (140.0 - 176.0) / 520.0 * FRONTAL_DISTANCE_MM, FRONTAL_DISTANCE_MM]),
)
#: The board of ``grid.png`` and where its first inner corner lies in the needle plane (mm).
PLANE_BOARD, PLANE_SQUARE_MM, PLANE_BOARD_ORIGIN_MM = (7, 5), 8.0, (12.0, -16.0)
#: Calibration poses of the 9x6 board: (rx, ry) degrees and board centre in the camera frame, mm.
CALIBRATION_POSES = [
    (0, 0, (0, 0, 85)),
    (30, 0, (0, 0, 85)),
    (-25, 10, (0, 0, 85)),
    (10, 25, (-18, -12, 85)),
    (-20, -20, (-18, 12, 85)),
]
#: Stereo: the right camera 30 mm below the left one, converging on a point 110 mm away.
STEREO_CENTRE_MM = np.array([0.0, 30.0, 0.0])
STEREO_POSES = [(0, 0, (0, 0, 100)), (25, 10, (-10, -5, 100)), (-20, -15, (10, 5, 105))]
STEREO_NEEDLE = render.NeedleTruth(
    origin_mm=(-30.0, -3.0), axis_deg=2.0, length_mm=60.0, curvature_per_mm=0.004, behind_mm=5.0
)
STEREO_PLANE = render.pose(20.0, 10.0, (0.0, 0.0, 110.0), pivot=np.array([0.0, 0.0, 0.0]))
#: Noise of the example images, grey levels: none (beyond 8-bit rounding), since noise makes the
#: PNGs ten times larger (the tests judge the chain with noise).
NOISE = 0.0


def folder() -> Path:
    """The installed example images' folder (``needleshape/data/imaging``)."""
    return Path(str(resources.files("needleshape") / "data" / "imaging"))


def stereo_pose() -> tuple[np.ndarray, np.ndarray]:
    """``(rotation, translation_mm)`` of the right camera: ``X_r = rotation @ X_l + translation``."""
    r_cam = cv2.Rodrigues(np.array([math.atan2(30.0, 110.0), 0.0, 0.0]))[0]  # right camera axes, left frame
    return r_cam.T, -r_cam.T @ STEREO_CENTRE_MM


def _right(plane_pose: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A plane pose seen from the left camera, as the right camera sees it."""
    rotation, translation = stereo_pose()
    rot = rotation @ cv2.Rodrigues(np.asarray(plane_pose[0], dtype=float))[0]
    return cv2.Rodrigues(rot)[0].ravel(), rotation @ plane_pose[1] + translation


#: Distance of the second clicked point along the insertion axis, mm.
AXIS_POINT_MM = 40.0


@dataclass(frozen=True)
class Clicks:
    """Insertion point and a point 40 mm along the insertion axis, recorded (distorted) pixels.

    The farther the second point, the less a rounding of the clicks tilts the axis.
    """

    origin_px: np.ndarray
    axis_px: np.ndarray


def needle_clicks() -> Clicks:
    """Where the insertion point and the axis lie in the recorded ``needle.png``."""
    px = render.project(NEEDLE.to_plane(np.array([[0.0, 0.0], [AXIS_POINT_MM, 0.0]])), *FRONTAL)
    return Clicks(px[0], px[1])


def stereo_clicks() -> tuple[Clicks, Clicks]:
    """The same for ``left.png`` and ``right.png``."""
    pts = STEREO_NEEDLE.to_plane(np.array([[0.0, 0.0], [AXIS_POINT_MM, 0.0]]))
    left = render.project(pts, *STEREO_PLANE)
    right = render.project(pts, *_right(STEREO_PLANE))
    return Clicks(left[0], left[1]), Clicks(right[0], right[1])


def images() -> dict[str, np.ndarray]:
    """All example images by file name (8-bit grey, 480x360)."""
    board = render.checkerboard_scene()
    out = {}
    for i, (rx, ry, c) in enumerate(CALIBRATION_POSES):
        out[f"board_{i + 1}.png"] = render.render(board, *render.pose(rx, ry, c), ss=2, noise=NOISE, seed=100 + i)
    out["needle.png"] = render.render(render.phantom_scene(NEEDLE), *FRONTAL, noise=NOISE, seed=110)
    # the plane board: same plane and camera pose, the board's own origin moved within the plane
    rvec, tvec = FRONTAL
    offset = np.array([*PLANE_BOARD_ORIGIN_MM, 0.0])
    out["grid.png"] = render.render(
        render.checkerboard_scene(PLANE_BOARD, PLANE_SQUARE_MM), rvec, tvec + offset, ss=2, noise=NOISE, seed=111
    )
    for i, (rx, ry, c) in enumerate(STEREO_POSES):
        pose = render.pose(rx, ry, c)
        out[f"l_{i + 1}.png"] = render.render(board, *pose, ss=2, noise=NOISE, seed=120 + i)
        out[f"r_{i + 1}.png"] = render.render(board, *_right(pose), ss=2, noise=NOISE, seed=130 + i)
    scene = render.phantom_scene(STEREO_NEEDLE)
    out["left.png"] = render.render(scene, *STEREO_PLANE, noise=NOISE, seed=140)
    out["right.png"] = render.render(scene, *_right(STEREO_PLANE), noise=NOISE, seed=141)
    return out


def write(target: str | Path) -> list[Path]:
    """Write :func:`images` as PNG into ``target`` (created if missing); returns the paths."""
    target = Path(target)
    target.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, image in images().items():
        path = target / name
        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
            raise OSError(f"{path}: could not write")
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m needleshape.imaging.examples DIR", file=sys.stderr)
        return 2
    paths = write(argv[0])
    print(f"wrote {len(paths)} images ({sum(p.stat().st_size for p in paths) / 1024:.0f} KB) to {argv[0]}")
    c = needle_clicks()
    print(f"needle.png: insertion point {c.origin_px.round(2)} px, axis point {c.axis_px.round(2)} px (recorded)")
    for side, c in zip(("left", "right"), stereo_clicks(), strict=True):
        print(f"{side}.png: insertion point {c.origin_px.round(2)} px, axis point {c.axis_px.round(2)} px (recorded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
