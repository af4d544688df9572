"""Fuzzing the camera and stereo calibration readers (JSON through _io.read_json)."""

from __future__ import annotations

import json

import pytest
from hypothesis import given

from _fuzz import assert_held, fuzz_settings, input_case

imaging = pytest.importorskip("needleshape.imaging")

CAMERA = {"format": "needleshape-camera", "version": 1, "image_size": [640, 480],
          "camera_matrix": [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]],
          "dist_coeffs": [0.01, -0.02, 0.0, 0.0, 0.0], "rms_reprojection_px": 0.31,
          "views": [{"image": "a.png", "rms_px": 0.3}, {"image": "b.png", "rms_px": 0.32}],
          "rejected": [], "board": [9, 6], "square_mm": 5.0}
STEREO = {"format": "needleshape-stereo", "version": 1, "left": CAMERA, "right": CAMERA,
          "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "translation_mm": [60.0, 0.0, 0.0],
          "rms_reprojection_px": 0.4, "pairs": ["a.png", "b.png"]}
ORIGINALS = {"camera.json": json.dumps(CAMERA).encode(), "stereo.json": json.dumps(STEREO).encode()}


def run(case, folder) -> None:
    name, content = case
    path = folder / name
    path.write_bytes(content)
    (imaging.CameraCalibration if name == "camera.json" else imaging.StereoCalibration).load(path)


def test_originals_load(tmp_path):
    for item in ORIGINALS.items():
        run(item, tmp_path)


@fuzz_settings(200)
@given(case=input_case(ORIGINALS))
def test_fuzz_calibration_files(tmp_path_factory, case):
    assert_held(lambda: run(case, tmp_path_factory.mktemp("cam")))
