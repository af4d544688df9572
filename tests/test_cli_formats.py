"""sense -o by extension (.csv, .npz, .mat, .h5), --plot with the truth (issue 12 item 14), numbering (item 10)."""

import json
import sys

import numpy as np
import pytest

from needleshape import evaluate
from needleshape.cli import main
from needleshape.cli.sense import default_example
from needleshape.methods import DEFAULT_METHOD
from _cli import run




def _sense(*extra):
    needle, rec, ref = default_example()
    return ["sense", rec, "--needle", needle, "--reference", ref, "--depth", "90", *extra]


@pytest.fixture(scope="module")
def csv_shape(tmp_path_factory):
    out = tmp_path_factory.mktemp("csv") / "shape.csv"
    assert main(_sense("-o", str(out))) == 0
    return evaluate.read_shape(out)


def test_npz_and_mat_hold_the_csv_table(tmp_path, capsys, csv_shape):
    from scipy.io import loadmat

    s, p = csv_shape
    code, _, err = run(_sense("-o", tmp_path / "shape.npz"), capsys)
    assert code == 0, err
    z = np.load(tmp_path / "shape.npz")
    np.testing.assert_allclose(z["s_mm"], s, atol=1e-6)
    np.testing.assert_allclose(z["xyz_mm"], p, atol=1e-6)
    assert z["curvature_per_mm"].shape == (s.size, 3) and np.all(z["sample"] == 0)
    np.testing.assert_allclose(z["tip_mm"][0], p[-1], atol=1e-6)

    code, _, err = run(_sense("-o", tmp_path / "shape.mat"), capsys)
    assert code == 0, err
    m = loadmat(tmp_path / "shape.mat")
    assert m["xyz_mm"].shape == (s.size, 3) and m["s_mm"].shape == (s.size, 1)  # MATLAB columns
    np.testing.assert_allclose(m["xyz_mm"], p, atol=1e-6)
    np.testing.assert_allclose(m["curvature_per_mm"], z["curvature_per_mm"])
    assert m["depth_mm"].item() == 90.0 and m["converged"].item() == 1 and str(m["method"][0]) == DEFAULT_METHOD


def test_hdf5_with_units_and_a_clear_message_without_h5py(tmp_path, capsys, monkeypatch, csv_shape):
    h5py = pytest.importorskip("h5py")
    code, _, err = run(_sense("-o", tmp_path / "shape.h5"), capsys)
    assert code == 0, err
    with h5py.File(tmp_path / "shape.h5", "r") as f:
        np.testing.assert_allclose(f["xyz_mm"][()], csv_shape[1], atol=1e-6)
        assert f["curvature_per_mm"].attrs["unit"] == "1/mm" and f["s_mm"].attrs["unit"] == "mm"
    monkeypatch.setitem(sys.modules, "h5py", None)  # as if the extra were not installed
    code, _, err = run(_sense("-o", tmp_path / "other.h5"), capsys)
    assert code == 2 and "h5py" in err and "needleshape[live]" in err and not (tmp_path / "other.h5").exists()


def test_unknown_extension_is_refused_before_the_work(tmp_path, capsys):
    code, out, err = run(_sense("-o", tmp_path / "shape.xlsx"), capsys)
    assert code == 2 and ".xlsx" in err and ".mat" in err and out == ""


def test_plot_three_views_with_the_truth(tmp_path, capsys, csv_shape):
    pytest.importorskip("matplotlib")
    s, p = csv_shape
    truth = tmp_path / "truth.csv"
    evaluate.write_truth(truth, np.column_stack([p[::10, 2], p[::10, 1] + 0.1]))
    fig = tmp_path / "shape.png"
    code, _, err = run(_sense("--plot", fig, "--truth", truth, "-o", tmp_path / "s.csv"), capsys)
    assert code == 0, err
    data = fig.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    from matplotlib.image import imread

    img = imread(fig)
    assert img.shape[1] > 2 * img.shape[0]  # three views side by side
    code, _, err = run(_sense("--truth", truth), capsys)
    assert code == 2 and "--plot" in err


def test_three_view_figure_axes_and_truth():
    pytest.importorskip("matplotlib")
    from needleshape import rod
    from needleshape.estimate import estimate_shape
    from needleshape.needle import example_needle
    from needleshape.plot import three_view_figure

    needle = example_needle()
    sol = rod.integrate([0.002, 0.001, 0], 0.002, 90.0, needle.stiffness)
    k = np.stack([np.interp(needle.aa_s_mm(90.0), sol.s_mm, sol.curvature[:, j]) for j in range(2)], 1)
    shape = estimate_shape(needle, k, 90.0)
    truth = evaluate.Truth(sol.positions_mm[::5])  # 3D truth: drawn in all three views
    fig = three_view_figure([shape], truth)
    axes = fig.get_axes()
    assert [a.get_xlabel() for a in axes] == ["z [mm]", "z [mm]", "x [mm]"]
    assert [a.get_ylabel() for a in axes] == ["y [mm] (stretched)", "x [mm] (stretched)", "y [mm]"]
    for ax in axes:
        assert any(line.get_label() == "truth (3D)" for line in ax.get_lines())
    side = axes[0].get_lines()[0]
    np.testing.assert_allclose(side.get_xdata(), shape.positions_mm[:, 2])
    np.testing.assert_allclose(side.get_ydata(), shape.positions_mm[:, 1])


def test_each_counts_samples_from_zero(tmp_path, capsys):
    pj = tmp_path / "p.json"
    code, out, err = run(_sense("--each", "--ds", "5", "--params-json", pj, "--method", "interpolation"), capsys)
    assert code == 0, err
    rows = out.splitlines()
    assert rows[0] == "sample,s_mm,x_mm,y_mm,z_mm"
    samples = sorted({int(r.split(",")[0]) for r in rows[1:]})
    assert samples == list(range(100))
    params = json.loads(pj.read_text())
    assert [p["sample"] for p in params] == list(range(100))
    assert params[0]["aa_used"] == [1, 2, 3]  # AAs from 1
    # evaluate --sample K picks the sample column K
    shapes = tmp_path / "each.csv"
    code, _, err = run(_sense("--each", "--ds", "5", "-o", shapes, "--method", "interpolation"), capsys)
    assert code == 0, err
    s0, p0 = evaluate.read_shape(shapes, 0)
    assert s0[0] == 0 and s0[-1] == 90.0
