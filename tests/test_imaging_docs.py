"""docs/imaging.md runs as written on the bundled example images, and its outputs are right.

The shell blocks of the doc run in order, in one bash, in an empty folder, with the installed
``needleshape`` and ``python`` first on PATH; the Python block runs in another empty folder. The
outputs are then judged against the rendered truth (needleshape.imaging.examples).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("skimage")

from scipy.spatial import cKDTree  # noqa: E402

from needleshape.evaluate import read_truth  # noqa: E402
from needleshape.imaging import examples, render  # noqa: E402

DOC = Path(__file__).resolve().parents[1] / "docs" / "imaging.md"


def _blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", DOC.read_text(encoding="utf-8"), flags=re.S | re.M)


@pytest.fixture(scope="module")
def doc_run(tmp_path_factory) -> Path:
    """The folder the doc's shell commands ran in."""
    if shutil.which("bash") is None:
        pytest.skip("no bash")
    work = tmp_path_factory.mktemp("imaging-doc")
    script = "set -euo pipefail\n" + "\n".join(_blocks("sh"))
    # this python, and the needleshape entry point installed beside it, first on PATH
    env = dict(os.environ, PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    if shutil.which("needleshape", path=env["PATH"]) is None:
        pytest.skip("the needleshape command is not installed beside this python")
    proc = subprocess.run(["bash", "-c", script], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"docs/imaging.md failed:\n{proc.stdout}\n{proc.stderr}"
    (work / "stdout.txt").write_text(proc.stdout)
    (work / "stderr.txt").write_text(proc.stderr)
    return work


def test_the_doc_has_the_commands():
    commands = re.findall(r"^needleshape ([a-z-]+)", "\n".join(_blocks("sh")), flags=re.M)
    assert commands == [
        "camera-calibrate",
        "extract-needle",
        "extract-needle",
        "stereo-calibrate",
        "extract-needle-stereo",
    ]


def test_the_shipped_images_are_what_the_renderer_makes():
    shipped = sorted(p.name for p in examples.folder().glob("*.png"))
    made = examples.images()
    assert shipped == sorted(made)
    assert sum(p.stat().st_size for p in examples.folder().glob("*.png")) < 400_000
    for name in ("board_1.png", "needle.png", "right.png"):
        image = cv2.imread(str(examples.folder() / name), cv2.IMREAD_UNCHANGED)
        # the same pixels, up to a grey level where a platform's resampling rounds the other way
        diff = np.abs(image.astype(int) - made[name].astype(int))
        assert image.shape == (render.SIZE[1], render.SIZE[0]) and diff.max() <= 1 and diff.mean() < 0.01


def test_camera_calibration_from_the_doc(doc_run):
    cam = json.loads((doc_run / "camera.json").read_text())
    assert cam["rms_reprojection_px"] < 0.2 and len(cam["views"]) == 5 and cam["rejected"] == []
    k = np.array(cam["camera_matrix"])
    np.testing.assert_allclose(np.diag(k)[:2], np.diag(render.CAMERA_MATRIX)[:2], rtol=0.01)
    assert cam["dist_coeffs"][0] == pytest.approx(render.DIST_COEFFS[0], abs=0.02)
    assert "RMS reprojection error" in (doc_run / "stdout.txt").read_text()


def _errors(points: np.ndarray, dense: np.ndarray) -> tuple[float, float]:
    """RMS distance (mm) of ``points`` from the dense true centerline, and the tip error (mm)."""
    d, _ = cKDTree(dense).query(points)
    return float(np.sqrt(np.mean(d**2))), float(np.linalg.norm(points[-1] - dense[-1]))


@pytest.mark.parametrize("name", ["truth.csv", "truth_board.csv"])
def test_needle_truth_from_the_doc(doc_run, name):
    got = read_truth(doc_run / name)
    assert got.in_plane
    rms, tip = _errors(np.column_stack([got.z, got.y]), examples.NEEDLE.inserted())
    print(f"\ndocs/imaging.md {name}: centerline RMS {rms:.3f} mm, tip error {tip:.3f} mm")
    assert rms < 0.1 and tip < 0.2
    assert got.z[0] == pytest.approx(0.0, abs=1e-9) and got.y[-1] < -8.0  # bends towards image down


def test_debug_images_from_the_doc(doc_run):
    for name in ("image", "response", "mask", "skeleton", "overlay"):
        picture = cv2.imread(str(doc_run / "debug" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert picture is not None and picture.shape[:2] == (render.SIZE[1], render.SIZE[0])
    assert {p.name for p in (doc_run / "debug3d").iterdir()} >= {"left_overlay.png", "right_overlay.png"}


def test_stereo_truth_from_the_doc(doc_run):
    stereo = json.loads((doc_run / "stereo.json").read_text())
    rotation, translation = examples.stereo_pose()
    assert stereo["rms_reprojection_px"] < 0.3
    np.testing.assert_allclose(stereo["translation_mm"], translation, atol=0.5)
    got = read_truth(doc_run / "truth3d.csv")
    assert not got.in_plane
    # the true needle in the insertion frame: z along the axis, y towards the left image's up
    truth = examples.STEREO_NEEDLE
    rot = cv2.Rodrigues(examples.STEREO_PLANE[0])[0]

    def to_camera(zy: np.ndarray) -> np.ndarray:
        plane = truth.to_plane(zy)
        return np.column_stack([plane, np.zeros(len(plane))]) @ rot.T + examples.STEREO_PLANE[1]

    origin, ahead = to_camera(np.array([[0.0, 0.0], [10.0, 0.0]]))
    z = (ahead - origin) / np.linalg.norm(ahead - origin)
    up = np.array([0.0, -1.0, 0.0])
    y = up - (up @ z) * z
    y /= np.linalg.norm(y)
    dense = (to_camera(truth.inserted()) - origin) @ np.column_stack([np.cross(y, z), y, z])
    rms, tip = _errors(got.points_mm, dense)
    print(f"\ndocs/imaging.md truth3d.csv: RMS {rms:.3f} mm, tip error {tip:.3f} mm")
    assert rms < 0.2 and tip < 0.3
    assert math.isclose(got.points_mm[0, 2], 0.0, abs_tol=1e-9)


def test_the_python_block_runs(tmp_path, monkeypatch, capsys):
    (block,) = _blocks("python")
    monkeypatch.chdir(tmp_path)
    exec(compile(block, str(DOC), "exec"), {})  # noqa: S102 - the doc's own snippet
    out = capsys.readouterr().out
    rms = float(re.search(r"RMS reprojection error ([0-9.]+) px", out).group(1))
    tip = [float(v) for v in re.search(r"tip \(z, y\) mm: \[\s*([-0-9.]+)\s+([-0-9.]+)\s*\]", out).groups()]
    assert rms < 0.2 and (tmp_path / "camera.json").is_file()
    np.testing.assert_allclose(tip, examples.NEEDLE.inserted()[-1], atol=0.2)
