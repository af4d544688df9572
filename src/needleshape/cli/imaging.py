"""``needleshape camera-calibrate``, ``extract-needle`` (and their stereo versions): ground truth from images.

Examples::

    needleshape camera-calibrate board_*.png --board 9x6 --square 5 -o camera.json
    needleshape extract-needle needle.png --camera camera.json --px-per-mm 5.5 \\
        --origin-px 40 140 --axis-deg 0 -o truth.csv --debug debug/
    needleshape extract-needle needle.png --camera camera.json --board 11x7 --square 8 \\
        --board-image grid.png --origin-px 40 140 --axis-deg 0 -o truth.csv
    needleshape stereo-calibrate --left l_*.png --right r_*.png --board 9x6 --square 5 -o stereo.json
    needleshape extract-needle-stereo left.png right.png --stereo stereo.json \\
        --origin-px 40 140 42 120 --axis-px 100 141 101 122 -o truth3d.csv

All need the imaging extra (``pip install needleshape[imaging]``); it is imported only when a
command runs, so the rest of the CLI works without it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes, atomic_write_text, check_output_path, check_outputs
from ..errors import NeedleShapeError
from ._args import integer, real


def _imaging():
    try:
        from .. import imaging
    except ImportError as exc:
        raise NeedleShapeError(str(exc)) from None
    return imaging


def _board(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected COLSxROWS inner corners, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: a checkerboard needs at least 2x2 inner corners")
    return cols, rows


_positive = real(0.0, 1e6, lo_open=True)  # sizes and scales: mm, px/mm
_PX = real(-1e6, 1e6)  # image coordinates (px), may lie outside the image


def _extraction_options(ext: argparse.ArgumentParser) -> None:
    """Options of the needle extraction shared by extract-needle and extract-needle-stereo."""
    ext.add_argument(
        "--threshold",
        type=real(0.0, 65535.0),
        default=None,
        metavar="T",
        help="threshold on the darkness above local background, grey levels (default: automatic, Otsu)",
    )
    ext.add_argument(
        "--bright-needle", action="store_true", help="the needle is brighter than the background (default: darker)"
    )
    ext.add_argument(
        "--min-area-px", type=integer(1, 10**8), default=40, metavar="N", help="dark regions smaller than this are noise (px, default 40)"
    )
    ext.add_argument(
        "--max-gap-px",
        type=real(0.0, 1e5),
        default=20.0,
        metavar="D",
        help="bridge gaps in the needle up to this long (px, default 20)",
    )
    ext.add_argument(
        "--step-mm",
        type=_positive,
        default=0.5,
        metavar="S",
        help="spacing of the output points along the needle (default 0.5 mm)",
    )


def register(subparsers) -> None:
    cal = subparsers.add_parser(
        "camera-calibrate",
        help="calibrate a camera by Zhang's method from checkerboard images",
        description="Calibrate a camera (intrinsics and lens distortion) by Zhang's method from "
        "images of a planar checkerboard; prints the reprojection error.",
    )
    cal.add_argument("images", nargs="+", type=Path, metavar="IMAGE", help="checkerboard views")
    cal.add_argument(
        "--board", type=_board, required=True, metavar="COLSxROWS", help="inner corners per row and column, e.g. 9x6"
    )
    cal.add_argument("--square", type=_positive, required=True, metavar="MM", help="square size, mm")
    cal.add_argument(
        "--fit-k3", action="store_true",
        help="also fit the sixth-order radial term (needs many well-spread views; default: k3 = 0)"
    )
    cal.add_argument(
        "-o", "--output", type=Path, required=True, metavar="CAMERA.json", help="camera calibration file to write"
    )
    cal.set_defaults(handler=_camera_calibrate)

    ext = subparsers.add_parser(
        "extract-needle",
        help="needle centerline (ground truth z_mm,y_mm) from a camera image",
        description="Extract the needle's centerline from a top-view image (undistorted with a "
        "camera calibration), from the insertion point to the tip, and write it in the "
        "insertion frame: z along the insertion axis, +y towards image up.",
    )
    ext.add_argument("image", type=Path, metavar="IMAGE", help="needle image")
    ext.add_argument(
        "--camera",
        type=Path,
        default=None,
        metavar="CAMERA.json",
        help="camera calibration (from camera-calibrate) to undistort with (default: none, the image as recorded)",
    )
    scale = ext.add_mutually_exclusive_group(required=True)
    scale.add_argument(
        "--px-per-mm",
        type=_positive,
        default=None,
        metavar="X",
        help="image scale in the needle plane (px/mm; the paper: 5.5)",
    )
    scale.add_argument(
        "--board",
        type=_board,
        default=None,
        metavar="COLSxROWS",
        help="a checkerboard lying in the needle plane gives the scale (homography)",
    )
    ext.add_argument("--square", type=_positive, default=None, metavar="MM",
                     help="square size of --board (mm; no default: required with --board)")
    ext.add_argument(
        "--board-image",
        type=Path,
        default=None,
        metavar="IMG",
        help="image of the --board from the same camera pose (default: IMAGE itself)",
    )
    ext.add_argument(
        "--origin-px",
        type=_PX,
        nargs=2,
        required=True,
        metavar=("U", "V"),
        help="insertion point in the (undistorted) image: column, row (px)",
    )
    axis = ext.add_mutually_exclusive_group(required=True)
    axis.add_argument(
        "--axis-deg",
        type=real(-360.0, 360.0),
        default=None,
        metavar="A",
        help="insertion direction in the image, degrees counter-clockwise from +u (0 = right, 90 = up)",
    )
    axis.add_argument(
        "--axis-px",
        type=_PX,
        nargs=2,
        default=None,
        metavar=("U", "V"),
        help="instead of --axis-deg: a second point on the insertion axis, towards the tip",
    )
    ext.add_argument(
        "--recorded-coords",
        action="store_true",
        help="--origin-px and --axis-deg/--axis-px are read off the recorded image, not the undistorted one "
        "(needs --camera; default: the undistorted image)",
    )
    ext.add_argument("--flip-y", action="store_true", help="+y towards image down (default: +y towards image up)")
    _extraction_options(ext)
    ext.add_argument(
        "-o", "--output", type=Path, required=True, metavar="TRUTH.csv", help="ground-truth CSV to write (z_mm,y_mm)"
    )
    ext.add_argument(
        "--debug",
        type=Path,
        default=None,
        metavar="DIR",
        help="write intermediate images (mask, skeleton, overlay, ...) as PNG into DIR, created if missing "
        "(default: none)",
    )
    ext.set_defaults(handler=_extract_needle)
    _register_stereo(subparsers)


def _register_stereo(subparsers) -> None:
    cal = subparsers.add_parser(
        "stereo-calibrate",
        help="calibrate a left/right camera pair from simultaneous checkerboard images",
        description="Fit the pose of the right camera relative to the left one from pairs of checkerboard "
        "images recorded at the same instant (each camera's intrinsics from --left-camera/--right-camera, "
        "or calibrated from its own images).",
    )
    cal.add_argument("--left", nargs="+", type=Path, required=True, metavar="IMAGE", help="left images")
    cal.add_argument("--right", nargs="+", type=Path, required=True, metavar="IMAGE", help="right images, same order")
    cal.add_argument(
        "--board", type=_board, required=True, metavar="COLSxROWS", help="inner corners per row and column"
    )
    cal.add_argument("--square", type=_positive, required=True, metavar="MM", help="square size, mm")
    cal.add_argument("--left-camera", type=Path, default=None, metavar="CAMERA.json", help="left intrinsics (default: calibrated from the --left images)")
    cal.add_argument("--right-camera", type=Path, default=None, metavar="CAMERA.json", help="right intrinsics (default: calibrated from the --right images)")
    cal.add_argument("-o", "--output", type=Path, required=True, metavar="STEREO.json", help="file to write")
    cal.set_defaults(handler=_stereo_calibrate)

    ext = subparsers.add_parser(
        "extract-needle-stereo",
        help="3D needle centerline (ground truth x_mm,y_mm,z_mm) from a left/right image pair",
        description="Extract the needle in both images, triangulate it and write it in the insertion frame: "
        "z along the insertion axis, y perpendicular to it towards the left image's up, x = y cross z.",
    )
    ext.add_argument("left", type=Path, metavar="LEFT", help="left camera's image")
    ext.add_argument("right", type=Path, metavar="RIGHT", help="right camera's image, same instant")
    ext.add_argument("--stereo", type=Path, required=True, metavar="STEREO.json", help="from stereo-calibrate")
    ext.add_argument(
        "--origin-px",
        type=_PX,
        nargs=4,
        required=True,
        metavar=("UL", "VL", "UR", "VR"),
        help="insertion point in the left and in the right undistorted image (px)",
    )
    ext.add_argument(
        "--axis-px",
        type=_PX,
        nargs=4,
        required=True,
        metavar=("UL", "VL", "UR", "VR"),
        help="a second point on the insertion axis, towards the tip, in both images (px)",
    )
    ext.add_argument(
        "--recorded-coords", action="store_true",
        help="the points are read off the recorded (distorted) images (default: the undistorted images)"
    )
    ext.add_argument("--flip-y", action="store_true",
                     help="turn x and y by 180 degrees about z (default: y towards the left image's up)")
    _extraction_options(ext)
    ext.add_argument("-o", "--output", type=Path, required=True, metavar="TRUTH.csv", help="CSV x_mm,y_mm,z_mm")
    ext.add_argument("--debug", type=Path, default=None, metavar="DIR",
                     help="write intermediate images as PNG into DIR, created if missing (default: none)")
    ext.set_defaults(handler=_extract_needle_stereo)


def _stereo_calibrate(args) -> int:
    imaging = _imaging()
    out = check_output_path(args.output, [*args.left, *args.right, args.left_camera, args.right_camera])
    if len(args.left) != len(args.right):
        raise NeedleShapeError(f"--left has {len(args.left)} images but --right has {len(args.right)}")
    left_cam = imaging.CameraCalibration.load(args.left_camera) if args.left_camera else None
    right_cam = imaging.CameraCalibration.load(args.right_camera) if args.right_camera else None
    stereo = imaging.stereo_calibrate(
        [imaging.read_image(p) for p in args.left],
        [imaging.read_image(p) for p in args.right],
        args.board,
        args.square,
        left=left_cam,
        right=right_cam,
        names=[f"{a} + {b}" for a, b in zip(args.left, args.right, strict=True)],
    )
    stereo.save(out)
    t = stereo.translation_mm
    print(
        f"stereo pose from {len(stereo.pairs)} of {len(args.left)} pairs: RMS reprojection error "
        f"{stereo.rms_px:.3f} px; baseline {np.linalg.norm(t):.2f} mm (t = {t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f} mm)"
    )
    print(f"wrote {out}")
    return 0


def _extract_needle_stereo(args) -> int:
    imaging = _imaging()
    out = args.output
    check_outputs([args.left, args.right, args.stereo], [out], folders=[args.debug])
    stereo = imaging.StereoCalibration.load(args.stereo)
    o, a = args.origin_px, args.axis_px
    truth = imaging.stereo_ground_truth(
        imaging.read_image(args.left),
        imaging.read_image(args.right),
        stereo,
        origin_px=((o[0], o[1]), (o[2], o[3])),
        axis_point_px=((a[0], a[1]), (a[2], a[3])),
        recorded_coords=args.recorded_coords,
        flip_y=args.flip_y,
        step_mm=args.step_mm,
        threshold=args.threshold,
        min_area_px=args.min_area_px,
        max_gap_px=args.max_gap_px,
        bright=args.bright_needle,
        source=(str(args.left), str(args.right)),
    )
    _write_debug(imaging, args.debug, truth, [args.left, args.right, args.stereo, out])
    atomic_write_text(out, truth.to_csv())
    tip = truth.tip_mm
    print(
        f"wrote {len(truth.z_mm)} points to {out}: tip at x {tip[0]:.2f} mm, y {tip[1]:.2f} mm, z {tip[2]:.2f} mm; "
        f"{len(truth.points_camera_mm)} of {len(truth.left.centerline_px)} left centerline points matched"
    )
    for side, ext in (("left", truth.left), ("right", truth.right)):
        if ext.tip_at_border:
            print(
                f"needleshape extract-needle-stereo: warning: the needle leaves the {side} image; its tip is not "
                "visible there",
                file=sys.stderr,
            )
    return 0


def _write_debug(imaging, folder: Path | None, truth, protected: list) -> None:
    """Write the debug PNGs into ``folder`` (created if missing), never over an input or the output."""
    if folder is None:
        return
    pictures = imaging.debug_images(truth)
    folder.mkdir(exist_ok=True)  # one level, checked up front like every output folder
    for name in pictures:
        check_output_path(folder / f"{name}.png", protected)
    for name, picture in pictures.items():
        atomic_write_bytes(folder / f"{name}.png", _png(imaging, picture))


def _png(imaging, image) -> bytes:
    ok, buf = imaging.cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - PNG encoding of uint8 arrays does not fail
        raise NeedleShapeError("could not encode a debug image as PNG")
    return buf.tobytes()


def _camera_calibrate(args) -> int:
    imaging = _imaging()
    out = check_output_path(args.output, args.images)
    images = [imaging.read_image(p) for p in args.images]
    camera = imaging.calibrate_camera(
        images, args.board, args.square, names=[str(p) for p in args.images], fix_k3=not args.fit_k3
    )
    camera.save(out)
    k, d = camera.camera_matrix, camera.dist_coeffs
    print(f"calibrated from {len(camera.views)} of {len(images)} images: RMS reprojection error {camera.rms_px:.3f} px")
    print(
        f"fx {k[0, 0]:.2f} fy {k[1, 1]:.2f} cx {k[0, 2]:.2f} cy {k[1, 2]:.2f} px; "
        f"k1 {d[0]:.5f} k2 {d[1]:.5f} p1 {d[2]:.5f} p2 {d[3]:.5f}" + (f" k3 {d[4]:.5f}" if d.size > 4 else "")
    )
    worst = max(zip(camera.view_rms_px, camera.views, strict=True))
    print(f"worst view: {worst[1]} ({worst[0]:.3f} px)")
    if camera.rejected:
        print(f"needleshape camera-calibrate: warning: no board found in {', '.join(camera.rejected)}", file=sys.stderr)
    print(f"wrote {out}")
    return 0


def _extract_needle(args) -> int:
    imaging = _imaging()
    out = args.output
    check_outputs([args.image, args.camera, args.board_image], [out], folders=[args.debug])
    if args.board is not None and args.square is None:
        raise NeedleShapeError("--board needs --square MM")
    if args.board is None and (args.square is not None or args.board_image is not None):
        raise NeedleShapeError("--square and --board-image go with --board")
    camera = imaging.CameraCalibration.load(args.camera) if args.camera is not None else None
    image = imaging.read_image(args.image)
    board_image = imaging.read_image(args.board_image) if args.board_image is not None else None
    truth = imaging.needle_ground_truth(
        image,
        origin_px=args.origin_px,
        axis_deg=args.axis_deg,
        axis_point_px=args.axis_px,
        px_per_mm=args.px_per_mm,
        board=args.board,
        square_mm=args.square,
        board_image=board_image,
        camera=camera,
        flip_y=args.flip_y,
        step_mm=args.step_mm,
        threshold=args.threshold,
        min_area_px=args.min_area_px,
        max_gap_px=args.max_gap_px,
        bright=args.bright_needle,
        recorded_coords=args.recorded_coords,
        source=str(args.image),
    )
    _write_debug(imaging, args.debug, truth, [args.image, args.camera, args.board_image, out])
    atomic_write_text(out, truth.to_csv())
    ext = truth.extraction
    tip = truth.tip_mm
    print(
        f"wrote {len(truth.z_mm)} points to {out}: tip at z {tip[0]:.2f} mm, y {tip[1]:.2f} mm; "
        f"needle {ext.width_px:.1f} px wide, threshold {ext.threshold:.1f}, "
        f"{truth.frame.mm_per_px():.4f} mm/px"
    )
    if ext.tip_at_border:
        print(
            "needleshape extract-needle: warning: the needle leaves the image; its tip is not visible "
            "and the last point is the image border",
            file=sys.stderr,
        )
    inserted = float(np.sum(np.hypot(np.diff(truth.z_mm), np.diff(truth.y_mm))))
    if truth.behind_mm > inserted:
        print(
            f"needleshape extract-needle: warning: {truth.behind_mm:.1f} mm of needle lie behind the insertion "
            f"point and only {inserted:.1f} mm in front of it; is --axis-deg reversed?",
            file=sys.stderr,
        )
    if truth.origin_offset_mm > 1.0:
        print(
            f"needleshape extract-needle: warning: the insertion point is {truth.origin_offset_mm:.2f} mm "
            f"from the needle's centerline",
            file=sys.stderr,
        )
    return 0
