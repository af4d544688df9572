"""Tests of needleshape.imaging on images rendered with a known camera, lens and needle.

The renderer (:mod:`needleshape.imaging.render`) traces every (supersampled) pixel of a camera
with radial lens distortion back to the scene plane and evaluates the scene there analytically: a
checkerboard for calibration views, or a phantom (bright, textured, with a 10 mm grid) holding a
dark needle of known centerline. Blur and noise follow. Sizes are small (480x360) so the module
runs in seconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("skimage")

from needleshape import imaging  # noqa: E402
from needleshape.errors import InputFileError  # noqa: E402
from needleshape.imaging.render import (  # noqa: E402 - the renderer; the example images are made with it too
    BOARD,
    NEEDLE_DIAMETER_MM,
    SIZE,
    SQUARE_MM,
    NeedleTruth,
    checkerboard_scene,
    phantom_scene,
    project,
    render,
)
from needleshape.imaging.render import CAMERA_MATRIX as K_TRUE  # noqa: E402
from needleshape.imaging.render import DIST_COEFFS as DIST_TRUE  # noqa: E402
from needleshape.imaging.render import pose as _pose  # noqa: E402


# --------------------------------------------------------------------------------------------
# scenes of the tests
# --------------------------------------------------------------------------------------------
Z_FRONTAL_MM = 94.5  # 520 px / 94.5 mm = 5.5 px/mm, the paper's 55 px per 10 mm grid
FRONTAL = (np.zeros(3), np.array([(40 - 246) * Z_FRONTAL_MM / 520, (140 - 176) * Z_FRONTAL_MM / 520, Z_FRONTAL_MM]))
TRUTH = NeedleTruth(origin_mm=(0.0, 0.0), axis_deg=4.0, length_mm=75.0, curvature_per_mm=0.003)

# a tilted view of the needle plane, with an 11x7 board (8 mm squares) lying in that plane
PLANE_BOARD, PLANE_SQUARE_MM = (11, 7), 8.0
TILTED = _pose(15.0, -8.0, (0.0, 0.0, 115.0), pivot=np.array([40.0, 24.0, 0.0]))
TRUTH_TILTED = NeedleTruth(origin_mm=(4.0, 20.0), axis_deg=-3.0, length_mm=70.0, curvature_per_mm=0.004)

CALIBRATION_POSES = [  # (rx, ry) degrees and board centre in the camera frame (mm)
    (0, 0, (0, 0, 85)),
    (30, 0, (0, 0, 85)),
    (-25, 10, (0, 0, 85)),
    (10, 25, (-18, -12, 85)),
    (-10, -25, (18, -12, 85)),
    (20, 20, (15, 10, 88)),
    (-20, -20, (-18, 12, 85)),
]


def user_inputs(truth: NeedleTruth, pose, camera) -> tuple[np.ndarray, float]:
    """Insertion point and axis as a user reads them off the (undistorted) image."""
    px = project(truth.to_plane(np.array([[0.0, 0.0], [10.0, 0.0]])), *pose)
    if camera is not None:
        px = imaging.undistort_points(px, camera)
    d = px[1] - px[0]
    return px[0], math.degrees(math.atan2(-d[1], d[0]))


def user_scale(truth: NeedleTruth, pose, camera) -> float:
    """px/mm as a user reads it off the undistorted grid: a 50 mm span along the needle."""
    px = imaging.undistort_points(project(truth.to_plane(np.array([[0.0, 0.0], [50.0, 0.0]])), *pose), camera)
    return float(np.hypot(*(px[1] - px[0]))) / 50.0


def centerline_errors(z_mm: np.ndarray, y_mm: np.ndarray, truth: NeedleTruth) -> tuple[float, float]:
    """RMS distance (mm) of the points from the true inserted centerline, and the tip error (mm)."""
    from scipy.spatial import cKDTree

    dense = truth.inserted()
    d, _ = cKDTree(dense).query(np.column_stack([z_mm, y_mm]))
    tip = float(np.hypot(z_mm[-1] - dense[-1, 0], y_mm[-1] - dense[-1, 1]))
    return float(np.sqrt(np.mean(d**2))), tip


@pytest.fixture(scope="module")
def board_views() -> list[np.ndarray]:
    return [
        render(checkerboard_scene(), *_pose(rx, ry, c), ss=2, seed=i) for i, (rx, ry, c) in enumerate(CALIBRATION_POSES)
    ]


@pytest.fixture(scope="module")
def camera(board_views) -> imaging.CameraCalibration:
    return imaging.calibrate_camera(board_views, BOARD, SQUARE_MM)


@pytest.fixture(scope="module")
def frontal_image() -> np.ndarray:
    return render(phantom_scene(TRUTH), *FRONTAL, seed=11)


# --------------------------------------------------------------------------------------------
# camera calibration
# --------------------------------------------------------------------------------------------
def test_board_corners_match_the_rendered_truth(board_views):
    from scipy.spatial import cKDTree

    obj = imaging.board_object_points(BOARD, SQUARE_MM)[:, :2]
    rx, ry, c = CALIBRATION_POSES[1]
    true_px = project(obj, *_pose(rx, ry, c))
    found = imaging.find_board(board_views[1], BOARD)
    assert found.shape == (BOARD[0] * BOARD[1], 2)
    d, _ = cKDTree(true_px).query(found)
    assert d.max() < 0.5


def test_calibration_recovers_the_lens(camera):
    assert len(camera.views) == len(CALIBRATION_POSES) and camera.rejected == ()
    assert camera.rms_px < 0.2
    assert camera.view_rms_px.shape == (len(CALIBRATION_POSES),)
    np.testing.assert_allclose(np.diag(camera.camera_matrix)[:2], np.diag(K_TRUE)[:2], rtol=0.01)
    np.testing.assert_allclose(camera.camera_matrix[:2, 2], K_TRUE[:2, 2], atol=4.0)
    assert camera.dist_coeffs[0] == pytest.approx(DIST_TRUE[0], abs=0.02)
    # the distortion itself: where every recorded pixel lands in the undistorted image. The two
    # undistorted images may differ by a homography (a slightly different camera matrix and a
    # rotation of the camera, which the extrinsics absorb); what is left is distortion error.
    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, 25), np.linspace(0, SIZE[1] - 1, 19))
    grid = np.column_stack([u.ravel(), v.ravel()])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    ideal = cv2.undistortPoints(grid.reshape(-1, 1, 2), K_TRUE, DIST_TRUE, P=K_TRUE, criteria=crit).reshape(-1, 2)
    found = imaging.undistort_points(grid, camera)
    h, _ = cv2.findHomography(found, ideal, 0)
    found = cv2.perspectiveTransform(found.reshape(-1, 1, 2), h).reshape(-1, 2)
    distortion_px = np.hypot(*(ideal - grid).T)
    error_px = np.hypot(*(found - ideal).T)
    central = np.all(np.abs(grid - [SIZE[0] / 2, SIZE[1] / 2]) < [0.4 * SIZE[0], 0.4 * SIZE[1]], axis=1)
    print(
        f"\nlens: up to {distortion_px.max():.1f} px of distortion; calibrated model off by "
        f"{np.sqrt(np.mean(error_px**2)):.3f} px RMS, {error_px[central].max():.3f} px max in the central 80%, "
        f"{error_px.max():.3f} px max in the corners"
    )
    assert distortion_px.max() > 30.0  # the lens matters ...
    assert np.sqrt(np.mean(error_px**2)) < 0.15  # ... and the calibration removes it
    assert error_px[central].max() < 0.2 and error_px.max() < 1.0  # the corners are extrapolated


def test_calibration_needs_three_boards(board_views, frontal_image):
    with pytest.raises(InputFileError, match="found in 2 of 3 images; at least 3"):
        imaging.calibrate_camera([board_views[0], frontal_image, board_views[1]], BOARD, SQUARE_MM)
    with pytest.raises(InputFileError, match="differs|px, the first view"):
        imaging.calibrate_camera([board_views[0], board_views[1][:-2]], BOARD, SQUARE_MM)


def test_calibration_lists_images_without_a_board(board_views, frontal_image):
    cam = imaging.calibrate_camera(board_views[:4] + [frontal_image], BOARD, SQUARE_MM, names=list("abcde"))
    assert cam.views == ("a", "b", "c", "d") and cam.rejected == ("e",)


def test_camera_file_round_trip(camera, tmp_path):
    path = camera.save(tmp_path / "camera.json")
    back = imaging.CameraCalibration.load(path)
    np.testing.assert_array_equal(back.camera_matrix, camera.camera_matrix)
    np.testing.assert_array_equal(back.dist_coeffs, camera.dist_coeffs)
    assert back.image_size == camera.image_size and back.views == camera.views
    assert back.rms_px == camera.rms_px and back.board == BOARD and back.square_mm == SQUARE_MM
    bad = tmp_path / "bad.json"
    d = {"format": "needleshape-camera", "camera_matrix": [[1, 0], [0, 1]], "dist_coeffs": [0] * 4}
    d["image_size"] = [4, 4]
    bad.write_text(json.dumps(d))
    with pytest.raises(InputFileError, match="bad.json: bad camera calibration: camera_matrix"):
        imaging.CameraCalibration.load(bad)
    bad.write_text("{")
    with pytest.raises(InputFileError, match="bad.json: camera calibration file is not valid JSON"):
        imaging.CameraCalibration.load(bad)


def test_undistort_image_and_points_agree(camera, board_views):
    view = board_views[3]
    corners = imaging.find_board(view, BOARD)
    flat = imaging.find_board(imaging.undistort_image(view, camera), BOARD)
    moved = imaging.undistort_points(corners, camera)
    assert np.max(np.hypot(*(moved - corners).T)) > 5.0
    assert np.max(np.hypot(*(flat - moved).T)) < 0.3
    with pytest.raises(InputFileError, match="calibrated at 480x360"):
        imaging.undistort_image(view[:300], camera)


# --------------------------------------------------------------------------------------------
# pixels -> mm
# --------------------------------------------------------------------------------------------
def test_scale_frame_axes_follow_the_image():
    up = imaging.plane_frame_from_scale(2.0, (100.0, 100.0), 90.0)  # needle going up the image
    zy = up.to_needle_frame(np.array([[100.0, 100.0], [100.0, 90.0], [110.0, 100.0], [90.0, 100.0]]))
    np.testing.assert_allclose(zy, [[0, 0], [5, 0], [0, -5], [0, 5]], atol=1e-12)
    right = imaging.plane_frame_from_scale(2.0, (0.0, 0.0), 0.0)
    np.testing.assert_allclose(right.to_needle_frame(np.array([[4.0, -6.0]])), [[2.0, 3.0]])
    flipped = imaging.plane_frame_from_scale(2.0, (0.0, 0.0), 0.0, flip_y=True)
    np.testing.assert_allclose(flipped.to_needle_frame(np.array([[4.0, -6.0]])), [[2.0, -3.0]])
    assert right.mm_per_px() == pytest.approx(0.5)


def test_board_frame_is_metric_and_ignores_the_board_orientation():
    # a board seen straight on at 4 px/mm with its corner order reversed: same frame as the scale
    board, sq = (5, 4), 10.0
    obj = imaging.board_object_points(board, sq)[:, :2]
    corners = (obj * 4.0 + [50.0, 30.0])[::-1]
    frame = imaging.plane_frame_from_board(corners, board, sq, (60.0, 70.0), 30.0)
    ref = imaging.plane_frame_from_scale(4.0, (60.0, 70.0), 30.0)
    pts = np.array([[60.0, 70.0], [120.0, 40.0], [75.0, 150.0]])
    np.testing.assert_allclose(frame.to_needle_frame(pts), ref.to_needle_frame(pts), atol=1e-9)


def test_bad_frame_inputs_are_refused():
    with pytest.raises(InputFileError, match="px-per-mm"):
        imaging.plane_frame_from_scale(0.0, (1, 1), 0.0)
    with pytest.raises(InputFileError, match="corners given"):
        imaging.plane_frame_from_board(np.zeros((5, 2)), (3, 3), 5.0, (1, 1), 0.0)


# --------------------------------------------------------------------------------------------
# needle extraction and accuracy
# --------------------------------------------------------------------------------------------
def test_extraction_orders_the_needle_and_finds_its_width(frontal_image):
    origin, axis = user_inputs(TRUTH, FRONTAL, None)
    ext = imaging.extract_needle(frontal_image, origin_px=origin, axis_deg=axis)
    line = ext.centerline_px
    assert -0.5 < line[0, 0] < 2.0 and line[-1, 0] > 400  # from the left border to the tip
    assert not ext.tip_at_border
    # the same needle cut by the right border of the image: its tip is not visible
    cut = imaging.extract_needle(frontal_image[:, :400], origin_px=origin, axis_deg=axis)
    assert cut.tip_at_border and 398.0 < cut.tip_px[0] <= 399.0
    assert np.all(np.hypot(*np.diff(line, axis=0).T) < 1.5)  # dense, no jumps
    assert ext.width_px == pytest.approx(NEEDLE_DIAMETER_MM * 5.5, abs=1.5)
    assert ext.mask.dtype == bool and ext.mask[int(round(line[200, 1])), int(round(line[200, 0]))]
    # reversed axis: the same line, the other way round
    rev = imaging.extract_needle(frontal_image, origin_px=origin, axis_deg=axis + 180.0)
    np.testing.assert_allclose(rev.centerline_px[0], line[-1], atol=1e-6)


def test_ground_truth_within_the_paper_bound_after_undistortion(frontal_image, camera):
    origin, axis = user_inputs(TRUTH, FRONTAL, camera)
    px_per_mm = user_scale(TRUTH, FRONTAL, camera)
    gt = imaging.needle_ground_truth(frontal_image, origin_px=origin, axis_deg=axis, px_per_mm=px_per_mm, camera=camera)
    rms, tip = centerline_errors(gt.z_mm, gt.y_mm, TRUTH)
    print(f"\nfrontal view, calibrated camera: centerline RMS {rms:.3f} mm, tip error {tip:.3f} mm")
    assert rms < 0.2 and tip < 0.2
    assert gt.z_mm[0] == pytest.approx(0.0, abs=1e-9) and gt.origin_offset_mm < 0.1
    assert np.all(np.diff(gt.z_mm) > 0)
    np.testing.assert_allclose(np.hypot(np.diff(gt.z_mm), np.diff(gt.y_mm))[:-1], 0.5, rtol=0.02)
    assert gt.y_mm[-1] < -5.0  # bends towards -y (image down): the curve, not only the axis
    assert 6.0 < gt.behind_mm < 12.0  # the ~40 px from the image border to the insertion point
    # the same image without undistortion is off by more than the bound: the calibration matters
    origin_raw, axis_raw = user_inputs(TRUTH, FRONTAL, None)
    raw = imaging.needle_ground_truth(frontal_image, origin_px=origin_raw, axis_deg=axis_raw, px_per_mm=px_per_mm)
    # the insertion point and a second axis point read off the recorded image instead
    raw_px = project(TRUTH.to_plane(np.array([[0.0, 0.0], [10.0, 0.0]])), *FRONTAL)
    recorded = imaging.needle_ground_truth(
        frontal_image,
        origin_px=raw_px[0],
        axis_point_px=raw_px[1],
        px_per_mm=px_per_mm,
        camera=camera,
        recorded_coords=True,
    )
    np.testing.assert_allclose(recorded.frame.origin_px, gt.frame.origin_px, atol=1e-6)
    assert recorded.frame.axis_deg == pytest.approx(gt.frame.axis_deg, abs=1e-6)
    np.testing.assert_allclose(recorded.y_mm, gt.y_mm, atol=1e-6)
    # an axis angle read off the recorded image is taken as the direction at the insertion point
    tangent = imaging.needle_ground_truth(
        frontal_image,
        origin_px=raw_px[0],
        axis_deg=axis_raw,
        px_per_mm=px_per_mm,
        camera=camera,
        recorded_coords=True,
    )
    assert centerline_errors(tangent.z_mm, tangent.y_mm, TRUTH)[0] < 0.2
    with pytest.raises(InputFileError, match="need a camera"):
        imaging.needle_ground_truth(
            frontal_image, origin_px=origin_raw, axis_deg=0.0, px_per_mm=5.5, recorded_coords=True
        )
    raw_rms, raw_tip = centerline_errors(raw.z_mm, raw.y_mm, TRUTH)
    print(f"same image without undistortion: centerline RMS {raw_rms:.3f} mm, tip error {raw_tip:.3f} mm")
    assert raw_rms > 0.3
    flipped = imaging.needle_ground_truth(
        frontal_image, origin_px=origin, axis_deg=axis, px_per_mm=px_per_mm, camera=camera, flip_y=True
    )
    np.testing.assert_allclose(flipped.y_mm, -gt.y_mm)
    assert gt.to_csv().splitlines()[0] == "z_mm,y_mm" and len(gt.to_csv().splitlines()) == len(gt.z_mm) + 1


@pytest.mark.parametrize("axis_deg, curvature, noise", [(90.0, 0.008, 8.0), (-50.0, 0.001, 2.0), (215.0, 0.008, 8.0)])
def test_accuracy_for_any_direction_bend_and_noise(camera, axis_deg, curvature, noise):
    # a 55 mm needle centred in a frontal view, inserted in any direction of the image
    a = math.radians(axis_deg)
    truth = NeedleTruth(
        origin_mm=(-27.5 * math.cos(a), 27.5 * math.sin(a)),
        axis_deg=axis_deg,
        length_mm=55.0,
        curvature_per_mm=curvature,
    )
    pose = (np.zeros(3), np.array([0.0, 0.0, Z_FRONTAL_MM]))
    image = render(phantom_scene(truth), *pose, noise=noise, seed=int(abs(axis_deg)))
    origin, axis = user_inputs(truth, pose, camera)
    gt = imaging.needle_ground_truth(
        image, origin_px=origin, axis_deg=axis, px_per_mm=user_scale(truth, pose, camera), camera=camera
    )
    rms, tip = centerline_errors(gt.z_mm, gt.y_mm, truth)
    assert rms < 0.2 and tip < 0.2
    assert gt.y_mm[-1] == pytest.approx(truth.inserted()[-1, 1], abs=0.2)  # the sign of y holds in any direction


def test_ground_truth_from_a_board_in_the_tilted_needle_plane(camera):
    image = render(phantom_scene(TRUTH_TILTED), *TILTED, seed=5)
    board_image = render(checkerboard_scene(PLANE_BOARD, PLANE_SQUARE_MM), *TILTED, ss=2, seed=6)
    origin, axis = user_inputs(TRUTH_TILTED, TILTED, camera)
    gt = imaging.needle_ground_truth(
        image,
        origin_px=origin,
        axis_deg=axis,
        board=PLANE_BOARD,
        square_mm=PLANE_SQUARE_MM,
        board_image=board_image,
        camera=camera,
    )
    rms, tip = centerline_errors(gt.z_mm, gt.y_mm, TRUTH_TILTED)
    print(f"\ntilted view, board homography: centerline RMS {rms:.3f} mm, tip error {tip:.3f} mm")
    assert rms < 0.2 and tip < 0.2
    # a uniform scale cannot describe a tilted plane: the homography is what makes it accurate
    scale = 1.0 / gt.frame.mm_per_px()
    flat = imaging.needle_ground_truth(image, origin_px=origin, axis_deg=axis, px_per_mm=scale, camera=camera)
    print("uniform scale instead:", centerline_errors(flat.z_mm, flat.y_mm, TRUTH_TILTED))
    assert centerline_errors(flat.z_mm, flat.y_mm, TRUTH_TILTED)[1] > 0.5
    with pytest.raises(InputFileError, match="no 11x7 checkerboard found"):
        imaging.needle_ground_truth(image, origin_px=origin, axis_deg=axis, board=PLANE_BOARD, square_mm=8.0)


def test_gaps_are_bridged_and_spurs_ignored(camera):
    image = render(phantom_scene(TRUTH, gap_z_mm=(38.0, 39.5), spur=True), *FRONTAL, seed=12)
    origin, axis = user_inputs(TRUTH, FRONTAL, camera)
    px_per_mm = user_scale(TRUTH, FRONTAL, camera)
    gt = imaging.needle_ground_truth(image, origin_px=origin, axis_deg=axis, px_per_mm=px_per_mm, camera=camera)
    mask = gt.extraction.mask
    assert cv2.connectedComponents(mask.astype(np.uint8))[0] - 1 == 2  # two pieces, one needle
    rms, tip = centerline_errors(gt.z_mm, gt.y_mm, TRUTH)
    assert rms < 0.2 and tip < 0.2
    with pytest.raises(InputFileError, match="2 separate dark regions"):
        imaging.needle_ground_truth(
            image, origin_px=origin, axis_deg=axis, px_per_mm=px_per_mm, camera=camera, max_gap_px=3.0
        )


def test_specular_highlight_and_vignetting(camera):
    image = render(phantom_scene(TRUTH, highlight=True), *FRONTAL, seed=15)
    h, w = image.shape
    v, u = np.mgrid[0:h, 0:w]
    shading = 1.0 - 0.175 * (((u - w / 2) / (w / 2)) ** 2 + ((v - h / 2) / (h / 2)) ** 2)  # 35% darker corners
    image = np.clip(image * shading, 0, 255).astype(np.uint8)
    origin, axis = user_inputs(TRUTH, FRONTAL, camera)
    gt = imaging.needle_ground_truth(
        image, origin_px=origin, axis_deg=axis, px_per_mm=user_scale(TRUTH, FRONTAL, camera), camera=camera
    )
    rms, tip = centerline_errors(gt.z_mm, gt.y_mm, TRUTH)
    assert rms < 0.2 and tip < 0.2


def test_a_faint_needle_on_a_wide_grid_needs_the_second_threshold(camera):
    # a needle only 65 grey levels dark on 0.5 mm grid lines 45 levels dark: Otsu's threshold
    # catches the grid, the three-class one does not
    image = render(phantom_scene(TRUTH, needle_grey=130.0, grid_mm=0.5), *FRONTAL, seed=4)
    origin, axis = user_inputs(TRUTH, FRONTAL, camera)
    gt = imaging.needle_ground_truth(
        image, origin_px=origin, axis_deg=axis, px_per_mm=user_scale(TRUTH, FRONTAL, camera), camera=camera
    )
    rms, tip = centerline_errors(gt.z_mm, gt.y_mm, TRUTH)
    assert rms < 0.2 and tip < 0.2
    from skimage.filters import threshold_otsu

    otsu = threshold_otsu(gt.extraction.response)
    assert gt.extraction.threshold > otsu
    with pytest.raises(InputFileError, match="is a network"):
        imaging.extract_needle(gt.image, origin_px=origin, axis_deg=axis, threshold=otsu)


def test_no_needle_fails_clearly():
    image = render(phantom_scene(None), *FRONTAL, seed=13)
    with pytest.raises(InputFileError, match="^phantom.png: no needle found"):
        imaging.extract_needle(image, origin_px=(40, 140), source="phantom.png")
    blank = np.random.default_rng(0).normal(200, 2, (120, 160))
    with pytest.raises(InputFileError, match="no needle found"):
        imaging.extract_needle(blank)


def test_threshold_can_be_set(frontal_image):
    ext = imaging.extract_needle(frontal_image, axis_deg=4.0, threshold=90.0)
    assert ext.threshold == 90.0 and ext.contrast > 90.0
    auto = imaging.extract_needle(frontal_image, axis_deg=4.0)
    assert ext.mask.sum() < auto.mask.sum()  # a higher threshold keeps less of the blurred edge
    with pytest.raises(InputFileError, match="no needle found"):
        imaging.extract_needle(frontal_image, threshold=400.0)


def test_two_separate_blobs_fail_clearly():
    image = render(phantom_scene(TRUTH, second_blob=True), *FRONTAL, seed=14)
    with pytest.raises(InputFileError, match="found 2 separate dark regions"):
        imaging.extract_needle(image, origin_px=(40, 140), axis_deg=4.0)


@pytest.mark.parametrize("origin", [(-1.0, 100.0), (100.0, 360.0), (480.0, 10.0), (-30.0, -30.0)])
def test_origin_outside_the_image_fails_clearly(frontal_image, origin):
    with pytest.raises(InputFileError, match="^needle.png: origin .* px lies outside the 480x360 px image"):
        imaging.needle_ground_truth(frontal_image, origin_px=origin, axis_deg=0.0, px_per_mm=5.5, source="needle.png")
    with pytest.raises(InputFileError, match="lies outside"):
        imaging.extract_needle(frontal_image, origin_px=origin)
    with pytest.raises(InputFileError, match="not a finite position"):
        imaging.extract_needle(frontal_image, origin_px=(float("nan"), 5.0))


def test_bad_images_are_refused(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        imaging.read_image(tmp_path / "missing.png")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    with pytest.raises(InputFileError, match="junk.png: not an image"):
        imaging.read_image(junk)
    with pytest.raises(InputFileError, match="2D image"):
        imaging.extract_needle(np.zeros(10))


# --------------------------------------------------------------------------------------------
# stereo
# --------------------------------------------------------------------------------------------
def _right_pose(rvec: np.ndarray, tvec: np.ndarray, rotation: np.ndarray, translation: np.ndarray):
    """A plane pose seen from the left camera, as the right camera sees it."""
    rot = rotation @ cv2.Rodrigues(rvec)[0]
    return cv2.Rodrigues(rot)[0].ravel(), rotation @ tvec + translation


@dataclass(frozen=True)
class StereoScene:
    lefts: list  # board views, left camera
    rights: list  # the same instants, right camera
    raws: list  # needle images, left and right, as recorded
    clicks: list  # insertion point and a point 10 mm along the axis, recorded px, per camera
    rotation: np.ndarray
    translation: np.ndarray
    truth: NeedleTruth
    plane_pose: tuple


@pytest.fixture(scope="module")
def stereo_scene() -> StereoScene:
    # right camera 30 mm below the left one, converging on a point 110 mm away; the needle runs
    # across the vertical epipolar lines
    centre_r = np.array([0.0, 30.0, 0.0])
    r_cam = cv2.Rodrigues(np.array([math.atan2(30.0, 110.0), 0.0, 0.0]))[0]  # right camera axes in the left frame
    rotation, translation = r_cam.T, -r_cam.T @ centre_r
    board_poses = [(0, 0, (0, 0, 100)), (25, 10, (-10, -5, 100)), (-20, -15, (10, 5, 105)), (10, -25, (0, 8, 95))]
    lefts, rights = [], []
    for i, (rx, ry, c) in enumerate(board_poses):
        pose = _pose(rx, ry, c)
        lefts.append(render(checkerboard_scene(), *pose, ss=2, seed=40 + i))
        rights.append(render(checkerboard_scene(), *_right_pose(*pose, rotation, translation), ss=2, seed=50 + i))
    truth = NeedleTruth(origin_mm=(-30.0, -3.0), axis_deg=2.0, length_mm=60.0, curvature_per_mm=0.004, behind_mm=5.0)
    plane_pose = _pose(20.0, 10.0, (0.0, 0.0, 110.0), pivot=np.array([0.0, 0.0, 0.0]))
    scene = phantom_scene(truth)
    raws, clicks = [], []
    for pose, seed in ((plane_pose, 60), (_right_pose(*plane_pose, rotation, translation), 61)):
        raws.append(render(scene, *pose, seed=seed))
        clicks.append(project(truth.to_plane(np.array([[0.0, 0.0], [10.0, 0.0]])), *pose))
    return StereoScene(lefts, rights, raws, clicks, rotation, translation, truth, plane_pose)


@pytest.mark.parametrize("rotation", [[[1e200, 0, 0], [0, 1, 0], [0, 0, 1]], [[float("nan")] * 3] * 3,
                                      [[2.0, 0, 0], [0, 0.5, 0], [0, 0, 1]]])
def test_stereo_file_with_a_rotation_that_is_none_is_refused_quietly(camera, stereo_scene, rotation):
    # huge entries must not overflow the orthogonality check (a RuntimeWarning), NaN must not pass it
    import warnings

    d = imaging.stereo_calibrate(stereo_scene.lefts, stereo_scene.rights, BOARD, SQUARE_MM, left=camera,
                                 right=camera).to_dict()
    d["rotation"] = rotation
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputFileError, match="rotation must be a 3x3 rotation matrix"):
            imaging.StereoCalibration.from_dict(d, "pair.json")


def test_stereo_triangulates_the_needle(camera, stereo_scene):
    sc = stereo_scene
    lefts, rights, raws, clicks = sc.lefts, sc.rights, sc.raws, sc.clicks
    translation, truth, plane_pose = sc.translation, sc.truth, sc.plane_pose
    stereo = imaging.stereo_calibrate(lefts, rights, BOARD, SQUARE_MM, left=camera, right=camera)
    assert stereo.rms_px < 0.3 and len(stereo.pairs) == len(lefts)
    np.testing.assert_allclose(stereo.translation_mm, translation, atol=0.5)
    back = imaging.StereoCalibration.from_dict(stereo.to_dict())
    np.testing.assert_array_equal(back.rotation, stereo.rotation)

    ends = []
    for raw, click in zip(raws, clicks, strict=True):
        image = imaging.undistort_image(raw, camera)
        px = imaging.undistort_points(click, camera)
        d = px[1] - px[0]
        ends.append(imaging.extract_needle(image, origin_px=px[0], axis_deg=math.degrees(math.atan2(-d[1], d[0]))))
    points = imaging.triangulate_centerlines(ends[0].centerline_px, ends[1].centerline_px, stereo)
    plane = truth.to_plane(truth.needle_frame())
    true_3d = (cv2.Rodrigues(plane_pose[0])[0] @ np.column_stack([plane, np.zeros(len(plane))]).T).T + plane_pose[1]
    from scipy.spatial import cKDTree

    tree = cKDTree(true_3d)
    absolute = float(np.sqrt(np.mean(tree.query(points)[0] ** 2)))
    # the shape: after the rigid motion that fits best (iterated closest points, Kabsch); the small
    # intrinsics errors of the calibration mostly move the whole reconstruction
    moved = points.copy()
    for _ in range(30):
        target = true_3d[tree.query(moved)[1]]
        mp, mt = moved.mean(axis=0), target.mean(axis=0)
        u, _, vt = np.linalg.svd((moved - mp).T @ (target - mt))
        rot = vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
        moved = (moved - mp) @ rot.T + mt
    shape = float(np.sqrt(np.mean(tree.query(moved)[0] ** 2)))
    print(
        f"\nstereo: {len(points)} points; RMS distance from the true 3D centerline {absolute:.3f} mm "
        f"in the left camera frame, {shape:.3f} mm after the best rigid motion"
    )
    assert len(points) > 0.8 * len(ends[0].centerline_px)
    assert shape < 0.2 and absolute < 0.5
    # a left centerline matched against an unrelated right one finds nothing
    with pytest.raises(InputFileError, match="fewer than 2 matching points"):
        imaging.triangulate_centerlines(ends[0].centerline_px, ends[1].centerline_px + [600.0, 0.0], stereo)

    # 3D ground truth in the insertion frame, from the insertion point and an axis point clicked
    # in both recorded images
    gt = imaging.stereo_ground_truth(
        raws[0],
        raws[1],
        stereo,
        origin_px=(clicks[0][0], clicks[1][0]),
        axis_point_px=(clicks[0][1], clicks[1][1]),
        recorded_coords=True,
    )
    # the same frame built from the true geometry: z along the axis, y towards the left image's up
    plane_rot = cv2.Rodrigues(plane_pose[0])[0]
    o_true, a_true = (
        plane_rot @ np.array([*p, 0.0]) + plane_pose[1] for p in truth.to_plane(np.array([[0.0, 0], [10, 0]]))
    )
    z = (a_true - o_true) / np.linalg.norm(a_true - o_true)
    up = np.array([0.0, -1.0, 0.0])
    y = up - (up @ z) * z
    y /= np.linalg.norm(y)
    expected = (true_3d - o_true) @ np.column_stack([np.cross(y, z), y, z])
    expected = expected[expected[:, 2] >= 0]
    xyz = np.column_stack([gt.x_mm, gt.y_mm, gt.z_mm])
    rms3 = float(np.sqrt(np.mean(cKDTree(expected).query(xyz)[0] ** 2)))
    tip3 = float(np.linalg.norm(gt.tip_mm - expected[-1]))
    print(f"stereo ground truth in the insertion frame: RMS {rms3:.3f} mm, tip error {tip3:.3f} mm")
    assert rms3 < 0.2 and tip3 < 0.3
    assert gt.z_mm[0] == pytest.approx(0.0, abs=1e-9) and np.hypot(gt.x_mm[0], gt.y_mm[0]) < 0.2
    assert gt.to_csv().splitlines()[0] == "x_mm,y_mm,z_mm"
    flipped = imaging.stereo_ground_truth(
        raws[0],
        raws[1],
        stereo,
        origin_px=(clicks[0][0], clicks[1][0]),
        axis_point_px=(clicks[0][1], clicks[1][1]),
        recorded_coords=True,
        flip_y=True,
    )
    np.testing.assert_allclose(flipped.x_mm, -gt.x_mm, atol=1e-9)
    np.testing.assert_allclose(flipped.y_mm, -gt.y_mm, atol=1e-9)
    np.testing.assert_allclose(flipped.z_mm, gt.z_mm, atol=1e-9)


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------
def test_cli_calibrate_then_extract(tmp_path, board_views, frontal_image, capsys):
    from needleshape.cli import main

    paths = []
    for i, view in enumerate(board_views):
        paths.append(tmp_path / f"board{i}.png")
        cv2.imwrite(str(paths[-1]), view)
    camera_json = tmp_path / "camera.json"
    assert main(["camera-calibrate", *map(str, paths), "--board", "9x6", "--square", "5", "-o", str(camera_json)]) == 0
    assert "RMS reprojection error" in capsys.readouterr().out
    cam = imaging.CameraCalibration.load(camera_json)
    assert cam.rms_px < 0.2 and len(cam.views) == len(paths)

    needle_png = tmp_path / "needle.png"
    cv2.imwrite(str(needle_png), frontal_image)
    origin, axis = user_inputs(TRUTH, FRONTAL, cam)
    out, debug = tmp_path / "truth.csv", tmp_path / "debug"
    args = [
        "extract-needle",
        str(needle_png),
        "--camera",
        str(camera_json),
        "--px-per-mm",
        str(user_scale(TRUTH, FRONTAL, cam)),
        "--origin-px",
        str(origin[0]),
        str(origin[1]),
        "--axis-deg",
        str(axis),
        "-o",
        str(out),
        "--debug",
        str(debug),
    ]
    assert main(args) == 0
    assert "points to" in capsys.readouterr().out
    assert out.read_text().splitlines()[0] == "z_mm,y_mm"
    from needleshape.evaluate import read_truth

    truth = read_truth(out)  # the evaluation reads what extract-needle writes
    assert truth.in_plane
    assert centerline_errors(truth.z, truth.y, TRUTH)[0] < 0.2
    for name in ("mask", "skeleton", "overlay", "response", "image"):
        picture = cv2.imread(str(debug / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert picture is not None and picture.shape[:2] == (SIZE[1], SIZE[0])
    # the insertion point and a second axis point clicked in the recorded image: the same truth
    raw_px = project(TRUTH.to_plane(np.array([[0.0, 0.0], [10.0, 0.0]])), *FRONTAL)
    out2 = tmp_path / "truth2.csv"
    args2 = args[: args.index("--origin-px")] + ["--origin-px", *map(str, raw_px[0]), "--axis-px", *map(str, raw_px[1])]
    assert main([*args2, "--recorded-coords", "-o", str(out2)]) == 0
    np.testing.assert_allclose(read_truth(out2).points_mm, truth.points_mm, atol=2e-4)
    # a debug folder holding the input under a debug image's name: refused, nothing written
    clash = tmp_path / "clash"
    clash.mkdir()
    (clash / "image.png").write_bytes(needle_png.read_bytes())
    args3 = [clash / "image.png" if a == str(needle_png) else a for a in args]
    args3[args3.index("--debug") + 1] = str(clash)
    args3[args3.index("-o") + 1] = str(tmp_path / "truth3.csv")
    assert main(list(map(str, args3))) == 2
    assert "refusing to overwrite an input" in capsys.readouterr().err
    assert sorted(p.name for p in clash.iterdir()) == ["image.png"] and not (tmp_path / "truth3.csv").exists()
    # a reversed axis still gives a (short) result, with a warning
    args[args.index("--axis-deg") + 1] = str(axis + 180.0)
    assert main(args) == 0
    assert "is --axis-deg reversed?" in capsys.readouterr().err


def test_cli_errors_are_one_line_and_keep_outputs(tmp_path, capsys):
    from needleshape.cli import main

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((120, 160), 200, np.uint8))
    out = tmp_path / "truth.csv"
    out.write_text("keep me\n")
    code = main(
        [
            "extract-needle",
            str(blank),
            "--px-per-mm",
            "5.5",
            "--origin-px",
            "10",
            "10",
            "--axis-deg",
            "0",
            "-o",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "blank.png: no needle found" in err
    assert out.read_text() == "keep me\n"
    code = main(
        [
            "extract-needle",
            str(blank),
            "--px-per-mm",
            "5.5",
            "--origin-px",
            "500",
            "10",
            "--axis-deg",
            "0",
            "-o",
            str(out),
        ]
    )
    assert code == 2 and "outside the 160x120 px image" in capsys.readouterr().err
    code = main(
        ["extract-needle", str(blank), "--board", "9x6", "--origin-px", "5", "5", "--axis-deg", "0", "-o", str(out)]
    )
    assert code == 2 and "--board needs --square" in capsys.readouterr().err
    code = main(
        [
            "extract-needle",
            str(blank),
            "--px-per-mm",
            "5.5",
            "--origin-px",
            "5",
            "5",
            "--axis-deg",
            "0",
            "-o",
            str(blank),
        ]
    )
    assert code == 2 and "refusing to overwrite an input" in capsys.readouterr().err
    code = main(["camera-calibrate", str(blank), "--board", "9x6", "--square", "5", "-o", str(tmp_path / "c.json")])
    assert code == 2 and "found in 0 of 1 images" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()
    with pytest.raises(SystemExit) as info:
        main(["camera-calibrate", str(blank), "--board", "9by6", "--square", "5", "-o", "c.json"])
    assert info.value.code == 2


def test_cli_stereo(tmp_path, camera, stereo_scene, capsys):
    from needleshape.cli import main
    from needleshape.evaluate import read_truth

    sc = stereo_scene
    cam_json = camera.save(tmp_path / "camera.json")
    lefts, rights = [], []
    for i, (lv, rv) in enumerate(zip(sc.lefts, sc.rights, strict=True)):
        lefts.append(tmp_path / f"l{i}.png")
        rights.append(tmp_path / f"r{i}.png")
        cv2.imwrite(str(lefts[-1]), lv)
        cv2.imwrite(str(rights[-1]), rv)
    stereo_json = tmp_path / "stereo.json"
    args = ["stereo-calibrate", "--left", *map(str, lefts), "--right", *map(str, rights), "--board", "9x6"]
    args += ["--square", "5", "--left-camera", str(cam_json), "--right-camera", str(cam_json), "-o", str(stereo_json)]
    assert main(args) == 0
    assert "baseline 30." in capsys.readouterr().out
    stereo = imaging.StereoCalibration.load(stereo_json)
    np.testing.assert_allclose(stereo.translation_mm, sc.translation, atol=0.5)

    paths = [tmp_path / "left.png", tmp_path / "right.png"]
    for path, raw in zip(paths, sc.raws, strict=True):
        cv2.imwrite(str(path), raw)
    (ol, ar), (orr, arr) = sc.clicks
    out, debug = tmp_path / "truth3d.csv", tmp_path / "debug"
    args = ["extract-needle-stereo", *map(str, paths), "--stereo", str(stereo_json), "--recorded-coords"]
    args += ["--origin-px", *map(str, [*ol, *orr]), "--axis-px", *map(str, [*ar, *arr]), "-o", str(out)]
    assert main([*args, "--debug", str(debug)]) == 0
    assert "left centerline points matched" in capsys.readouterr().out
    got = read_truth(out)
    assert not got.in_plane and got.points_mm.shape[1] == 3
    expected = imaging.stereo_ground_truth(
        *sc.raws, stereo, origin_px=(ol, orr), axis_point_px=(ar, arr), recorded_coords=True
    )
    np.testing.assert_allclose(got.points_mm, np.column_stack([expected.x_mm, expected.y_mm, expected.z_mm]), atol=2e-4)
    assert {p.name for p in debug.iterdir()} >= {"left_overlay.png", "right_overlay.png", "right_mask.png"}
    # unequal image lists are refused in one line
    code = main(
        ["stereo-calibrate", "--left", str(lefts[0]), "--right", *map(str, rights[:2])]
        + ["--board", "9x6", "--square", "5", "-o", str(tmp_path / "s.json")]
    )
    assert code == 2 and "--left has 1 images but --right has 2" in capsys.readouterr().err


def test_commands_without_the_imaging_extra_say_what_to_install(monkeypatch, tmp_path, capsys):
    import sys

    import needleshape
    from needleshape.cli import main

    monkeypatch.setitem(sys.modules, "cv2", None)  # as if opencv were not installed
    monkeypatch.delitem(sys.modules, "needleshape.imaging")
    monkeypatch.delattr(needleshape, "imaging")
    args = ["extract-needle", str(tmp_path / "x.png"), "--px-per-mm", "5", "--origin-px", "1", "1", "--axis-deg", "0"]
    assert main([*args, "-o", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install needleshape[imaging]" in err
