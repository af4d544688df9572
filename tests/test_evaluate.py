"""Metrics on hand-made shapes with known answers."""

import csv
import io
import math

import numpy as np
import pytest

from needleshape import evaluate as ev
from needleshape.errors import InputFileError

L = 90.0
S = np.linspace(0.0, L, 181)


def straight(offset_y=0.0, offset_x=0.0):
    return np.column_stack([np.full_like(S, offset_x), np.full_like(S, offset_y), S])


def arc(kappa, s=S):
    return np.column_stack([np.zeros_like(s), -(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa])


@pytest.mark.parametrize("match", ev.MATCHES)
def test_constant_offset(match):
    truth = np.column_stack([np.arange(0.0, 91.0, 1.0), np.zeros(91)])  # (z, y)
    e = ev.compare(straight(0.3), truth, match=match)
    assert e.rmse_mm == pytest.approx(0.3)
    assert e.rmse_3d_mm == pytest.approx(0.3)
    assert e.max_error_mm == pytest.approx(0.3)
    assert e.tip_error_mm == pytest.approx(0.3)
    assert e.tip_distance_mm == pytest.approx(0.3)
    assert e.in_plane and not e.registered and e.n_points == 91


def test_linearly_growing_error_rmse_is_eq_10():
    z = np.arange(0.0, 91.0, 3.0)
    c = 0.01
    truth = np.column_stack([z, c * z])
    e = ev.compare(straight(), truth)
    assert e.rmse_mm == pytest.approx(c * math.sqrt(np.mean(z**2)))
    assert e.tip_error_mm == pytest.approx(c * 90.0)
    assert e.max_error_mm == pytest.approx(c * 90.0)


def test_quadratic_shape_against_straight_truth_by_z():
    a = 4e-4
    shape = np.column_stack([np.zeros_like(S), a * S**2, S])  # s is not arclength here: fine for z
    zt = np.linspace(0, L, 37)
    e = ev.compare(shape, np.column_stack([zt, np.zeros_like(zt)]), match="z")
    assert e.rmse_mm == pytest.approx(math.sqrt(np.mean((a * zt**2) ** 2)), rel=1e-3)
    assert e.tip_error_mm == pytest.approx(a * L**2, rel=1e-3)


def test_3d_truth_separates_in_plane_and_out_of_plane_errors():
    truth = straight(offset_x=0.4)[::4]
    e = ev.compare(straight(), truth)
    assert not e.in_plane
    assert e.rmse_mm == pytest.approx(0.0, abs=1e-12)  # eq. 10 sees y only
    assert e.rmse_3d_mm == pytest.approx(0.4)
    assert e.tip_error_mm == pytest.approx(0.4)
    assert e.tip_distance_mm == pytest.approx(0.4)


def test_truth_reaching_past_the_shape_uses_the_end_tangent():
    shape = straight()[: -10]  # ends at z = 85
    truth = np.column_stack([[0.0, 45.0, 90.0], [0.0, 0.0, 0.0]])
    e = ev.compare(shape, truth)
    assert e.max_error_mm == pytest.approx(0.0, abs=1e-12)
    assert e.tip_distance_mm == pytest.approx(5.0)


def test_arclength_and_closest_matching_on_an_arc():
    kappa = 0.01
    model = arc(kappa)
    # the truth: the same arc sampled at other arclengths, in 3D
    st = np.linspace(0, L, 23)
    truth = arc(kappa, st)
    for match in ev.MATCHES:
        e = ev.compare(model, truth, s_mm=S, match=match)
        assert e.max_error_mm < 1e-3, match
    # a truth arc 5 % more curved: closest <= arclength distances (closest is a lower bound)
    other = arc(kappa * 1.05, st)
    by_s = ev.compare(model, other, s_mm=S, match="arclength")
    closest = ev.compare(model, other, s_mm=S, match="closest")
    assert np.all(closest.errors_mm <= by_s.errors_mm + 1e-9)
    expected_tip = np.linalg.norm(arc(kappa, np.array([L])) - arc(kappa * 1.05, np.array([L])))
    assert by_s.errors_mm[-1] == pytest.approx(expected_tip, rel=1e-3)
    assert by_s.tip_distance_mm == pytest.approx(expected_tip, rel=1e-6)


def test_shape_turning_back_in_z():
    model = arc(0.03)  # 2.7 rad: turns back
    truth = arc(0.03, np.linspace(0, L, 31))
    with pytest.raises(InputFileError, match="turns back"):
        ev.compare(model, truth, match="z")
    e = ev.compare(model, truth, match="closest")
    assert math.isnan(e.rmse_mm) and math.isnan(e.tip_error_mm)
    assert e.max_error_mm < 0.01


@pytest.mark.parametrize("match", ev.MATCHES)
def test_registration_removes_a_rigid_error_and_reports_it(match):
    th = math.radians(2.0)
    rx = np.array([[1, 0, 0], [0, math.cos(th), -math.sin(th)], [0, math.sin(th), math.cos(th)]])
    truth3 = arc(0.002)
    moved = truth3 @ rx.T + np.array([0.0, 0.2, 0.0])
    truth = truth3[::5][:, [2, 1]]  # in-plane (z, y)
    raw = ev.compare(moved, truth, match=match)
    reg = ev.compare(moved, truth, match=match, register=True)
    assert raw.rmse_3d_mm > 1.0
    assert reg.rmse_3d_mm < 0.05
    assert reg.registered and reg.registration.angle_deg == pytest.approx(2.0, abs=0.1)
    assert not raw.registered


def test_statistics_and_tables():
    truth = np.column_stack([np.arange(0.0, 91.0, 1.0), np.zeros(91)])
    errs = [ev.compare(straight(y), truth, method="model") for y in (0.1, 0.2, 0.3)]
    errs += [ev.compare(straight(y), truth, method="interpolation") for y in (1.0, 2.0)]
    summ = ev.summarize(errs)
    assert [s.method for s in summ] == ["model", "interpolation"]
    tip = summ[0].stats["tip_error_mm"]
    assert tip.mean == pytest.approx(0.2) and tip.std == pytest.approx(0.1) and tip.n == 3
    md = ev.summary_markdown(summ, title="Table III analog")
    assert "| model | 3 | 0.2000 ± 0.1000 | 0.2000 ± 0.1000 |" in md
    assert "| interpolation | 2 | 1.5000 ± 0.7071 |" in md
    rows = list(csv.DictReader(io.StringIO(ev.summary_csv(summ, extra={"tissue": "soft"}))))
    assert rows[1]["method"] == "interpolation" and float(rows[1]["rmse_mm_mean"]) == pytest.approx(1.5)
    assert rows[0]["tissue"] == "soft"
    per = list(csv.DictReader(io.StringIO(ev.errors_csv(errs))))
    assert len(per) == 5 and float(per[4]["tip_error_mm"]) == pytest.approx(2.0)
    assert ev.Stat.of([math.nan]).format() == "-"


def test_files_round_trip_and_bad_files(tmp_path):
    model = arc(0.002)
    p = ev.write_shape(tmp_path / "shape.csv", S, model)
    s, pos = ev.read_shape(p)
    assert np.allclose(s, S) and np.allclose(pos, model, atol=1e-6)
    t2 = ev.write_truth(tmp_path / "yz.csv", model[::10][:, [2, 1]])
    t3 = ev.write_truth(tmp_path / "xyz.csv", model[::10])
    assert ev.read_truth(t2).in_plane and not ev.read_truth(t3).in_plane
    assert np.allclose(ev.read_truth(t3).points_mm, model[::10], atol=1e-6)
    multi = tmp_path / "multi.csv"
    multi.write_text("sample,s_mm,x_mm,y_mm,z_mm\n0,0,0,0,0\n0,1,0,0,1\n1,0,0,0,0\n1,1,0,0.5,1\n")
    assert ev.read_shape(multi)[1][-1, 1] == 0.5 and ev.read_shape(multi, sample=0)[1][-1, 1] == 0.0
    bad = tmp_path / "bad.csv"
    bad.write_text("z_mm,q_mm\n1,2\n")
    with pytest.raises(InputFileError, match="bad.csv"):
        ev.read_truth(bad)
    bad.write_text("z_mm,y_mm\n1,x\n")
    with pytest.raises(InputFileError, match="not a number"):
        ev.read_truth(bad)
    bad.write_text("s_mm,x_mm,y_mm,z_mm\n1,0,0,0\n0,0,0,1\n")
    with pytest.raises(InputFileError, match="increasing"):
        ev.read_shape(bad)
    with pytest.raises(InputFileError, match="no sample 7"):
        ev.read_shape(multi, sample=7)
    with pytest.raises(InputFileError, match="unknown matching"):
        ev.compare(model, model, match="nearest")


def test_registration_in_3d():
    th = math.radians(1.0)
    ry = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
    truth = arc(0.003)
    moved = truth @ ry.T + np.array([0.1, 0.0, -0.2])
    raw = ev.compare(moved, truth[::7], match="closest")
    reg = ev.compare(moved, truth[::7], match="closest", register=True)
    assert raw.rmse_3d_mm > 0.5 and reg.rmse_3d_mm < 0.02
    assert reg.registration.angle_deg == pytest.approx(1.0, abs=0.05)
    assert np.allclose(reg.registration.rotation @ ry, np.eye(3), atol=1e-3)
