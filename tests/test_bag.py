"""ROS 2 bags: ``needleshape bag info``, ``bag sense`` and ``live --record-bag``.

Fixture bags are written in the tests with the rosbags writer (both storages) from the simulator:
a scripted insertion with the stage pose and camera ground truth on the lab's topics.
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from needleshape import estimate, fbg  # noqa: E402
from needleshape.cli import main as cli_main  # noqa: E402
from needleshape.errors import NeedleShapeError  # noqa: E402
from needleshape.interrogators.frame import PeakFrame, assign_peaks  # noqa: E402
from needleshape.interrogators.scenario import Scenario, ScenarioSource  # noqa: E402
from needleshape.needle import example_needle  # noqa: E402
from needleshape.ros import messages as rm  # noqa: E402
from needleshape.ros import typestore  # noqa: E402
from needleshape.ros.bag import BagWriter, bag_info  # noqa: E402
from needleshape.ros.reprocess import SenseOptions, sense_bag  # noqa: E402
from needleshape.ros.simulated import T0_NS, write_simulated_bag  # noqa: E402
from needleshape.ros.topics import Topics  # noqa: E402
from _net import free_ports  # noqa: E402

STILL_S = 0.3
# a ramp (40 -> 60 mm), a pause, a second ramp to 90 mm and a pause: the stage moves while sampled
SCENARIO = Scenario(keyframes=((0.0, 40.0), (0.3, 60.0), (0.6, 60.0), (0.9, 90.0)), noise_nm=3e-4,
                    lost_peak_probability=0.002, temperature_drift_nm_per_s=0.002, seed=3)
DURATION_S = 1.2
# camera frames in the pauses and one on the second ramp (bag times from the start, s)
TRUTH_S = (STILL_S + 0.45, STILL_S + 0.75, STILL_S + 1.1)


@pytest.fixture(scope="module")
def needle(needle_0004):
    return needle_0004  # the lab's real 3CH-4AA needle file (no reference wavelengths in it)


@pytest.fixture(scope="module")
def source(needle):
    return ScenarioSource(needle, SCENARIO)


@pytest.fixture(scope="module")
def bags(tmp_path_factory, needle):
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for storage in ("sqlite3", "mcap"):
        out[storage] = write_simulated_bag(root / f"sim_{storage}", needle, SCENARIO, duration_s=DURATION_S,
                                           still_s=STILL_S, truth_times_s=TRUTH_S, storage=storage)
    return out


@pytest.fixture(scope="module")
def reference_file(tmp_path_factory, source):
    path = tmp_path_factory.mktemp("ref") / "ref.txt"
    fbg.write_interrogator_log(path, source.reference_nm[None])
    return path


@pytest.fixture(scope="module")
def needle_file(shared_data):
    return shared_data / "needles" / "needle_params_3CH-4AA-0004.json"


def read_bag(path):
    """{topic: [(log ns, message)]} and {topic: msgtype} of a bag, with rosbags' own reader."""
    out, types = {}, {}
    with AnyReader([Path(path)], default_typestore=typestore()) as r:
        for c in r.connections:
            types[c.topic] = c.msgtype
        for con, ns, raw in r.messages(connections=r.connections):
            out.setdefault(con.topic, []).append((ns, r.deserialize(raw, con.msgtype)))
    return out, types


def left_over(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ------------------------------------------------------------------------------------------- messages
def test_pose_array_orientations_are_the_frames(needle, source):
    _, sol = source.solve(80.0)
    msg = rm.pose_array(sol.positions_mm, sol.frames, 123_456_789_012, "needle")
    assert msg.__msgtype__ == "geometry_msgs/msg/PoseArray" and msg.header.frame_id == "needle"
    assert rm.stamp_ns(msg.header.stamp) == 123_456_789_012
    raw = typestore().serialize_cdr(msg, msg.__msgtype__)
    back = typestore().deserialize_cdr(raw, msg.__msgtype__)
    assert np.allclose(rm.positions_of(back), sol.positions_mm, atol=0, rtol=0)
    frames = rm.frames_of(back)
    assert np.allclose(frames, sol.frames, atol=1e-12)
    q = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in back.poses])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    # the body z axis of each pose is the tangent of the centreline (points towards the tip)
    tangent = np.diff(sol.positions_mm, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", frames[1:, :, 2], tangent) > 0.999)
    with pytest.raises(NeedleShapeError):
        rm.pose_array(np.full((3, 3), np.nan), sol.frames[:3], 0, "needle")


def test_wavelength_layouts_of_the_lab_and_of_the_standard():
    chans = [np.array([1530.0, 1538.0]), np.array([1530.25]), np.array([1530.5, 1538.5])]
    msg = rm.wavelengths_message(chans)
    assert [d.label for d in msg.layout.dim] == ["CH1", "CH2", "CH3"]
    assert [(d.size, d.stride) for d in msg.layout.dim] == [(16, 8), (8, 8), (16, 8)]  # bytes, as the lab's talker
    assert [c.tolist() for c in rm.channels_of(msg, "x")] == [c.tolist() for c in chans]
    dim = typestore().types["std_msgs/msg/MultiArrayDimension"]
    std = rm.float64_array(np.arange(5.0), [dim(label="CH1", size=2, stride=5), dim(label="CH2", size=3, stride=3)])
    assert [c.tolist() for c in rm.channels_of(std, "x")] == [[0, 1], [2, 3, 4]]
    bad = rm.float64_array(np.arange(5.0), [dim(label="CH1", size=16, stride=8)])
    with pytest.raises(NeedleShapeError, match="do not add up"):
        rm.channels_of(bad, "bag: /t")
    curv = np.array([[1e-3, -2e-3], [3e-3, 4e-3]])
    cm = rm.curvatures_message(curv)
    assert [d.label for d in cm.layout.dim] == ["x", "y"]
    assert np.allclose(cm.data, [1.0, 3.0, -2.0, 4.0])  # [w1 of AA1..n, w2 of AA1..n] in 1/m
    assert np.allclose(rm.curvatures_of(cm), curv)


def test_remapping_topics_and_namespaces():
    t = Topics().remapped(["/needle:=/lab/needle2", "/stage/state/needle_pose:=/robot/pose"])
    assert t.raw == "/lab/needle2/sensor/raw" and t.shape == "/lab/needle2/state/current_shape"
    assert t.stage == "/robot/pose"
    assert Topics().remapped(["/needle/sensor:=/s"]).raw == "/s/raw"
    assert Topics().remapped(["/needlex:=/y"]) == Topics()  # a namespace, not a string prefix
    with pytest.raises(NeedleShapeError):
        Topics().remapped(["needle"])


# ------------------------------------------------------------------------------------------- info
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_info(bags, storage, capsys):
    assert cli_main(["bag", "info", str(bags[storage])]) == 0
    out = capsys.readouterr().out
    assert f"storage:   {storage}" in out
    n = int(round((STILL_S + DURATION_S) * 1000))
    assert re.search(rf"/needle/sensor/raw\s+std_msgs/msg/Float64MultiArray\s+{n} msgs\s+1000 Hz", out)
    assert re.search(r"insertion stage\s+/stage/state/needle_pose\s+present", out)
    assert re.search(r"camera ground truth\s+/needle/state/gt_shape\s+present \(3 msgs\)", out)
    assert re.search(r"/needle/state/current_shape\s+absent", out)
    info = bag_info(bags[storage])
    assert info.topic("/stage/state/needle_pose").count == int(round((STILL_S + DURATION_S) * 100)) + 1
    assert abs(info.duration_s - (STILL_S + DURATION_S)) < 0.05


# ------------------------------------------------------------------------------------------- round trip
def sense_shapes(needle, bag, reference_nm, every):
    """What `needleshape sense` computes on the same samples: decode + the default method's stream."""
    data, _ = read_bag(bag)
    stage = data["/stage/state/needle_pose"]
    st_t = np.array([ns for ns, _ in stage])
    st_d = np.array([m.pose.position.y for _, m in stage])
    from needleshape import methods

    decode = fbg.CurvatureDecoder(needle, reference_nm)
    stream = methods.estimator(methods.DEFAULT_METHOD, needle, theta0_deg=0.0, ds_mm=0.5)  # warm-started
    out = {}
    for i, (ns, msg) in enumerate(data["/needle/sensor/raw"]):
        if i % every:
            continue
        depth = st_d[np.searchsorted(st_t, ns, side="right") - 1]
        if depth <= 0:
            continue
        grid = assign_peaks(PeakFrame.from_channels(rm.channels_of(msg, "x"), 0.0), reference_nm, 3.6)
        out[ns] = stream.update(decode(grid), depth)
    return out


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_round_trip_shapes_match_sense_and_messages_are_standard(bags, storage, needle, needle_file, source,
                                                                  reference_file, tmp_path, capsys):
    out = tmp_path / "out"
    every = 13
    assert cli_main(["bag", "sense", str(bags[storage]), "--needle", str(needle_file), "-o", str(out),
                     "--reference", str(reference_file), "--every", str(every), "--quiet"]) == 0
    assert left_over(tmp_path) == ["out"]  # no temporary folder left
    files = sorted(p.name for p in out.iterdir())
    assert files == [".needleshape", "metadata.yaml", f"out.{'db3' if storage == 'sqlite3' else 'mcap'}"]
    data, types = read_bag(out)
    src, src_types = read_bag(bags[storage])
    # every input message is copied, unchanged
    for topic, msgs in src.items():
        assert types[topic] == src_types[topic] and len(data[topic]) == len(msgs)
    for (ns_a, a), (ns_b, b) in zip(src["/needle/sensor/raw"][:50], data["/needle/sensor/raw"][:50]):
        assert ns_a == ns_b and np.array_equal(a.data, b.data)
    # the outputs, with exactly the standard types
    assert types["/needle/state/current_shape"] == "geometry_msgs/msg/PoseArray"
    for t in ("curvatures", "kappac", "winit"):
        assert types[f"/needle/state/{t}"] == "std_msgs/msg/Float64MultiArray"
    assert types["/needle/state/tip_radius95"] == "std_msgs/msg/Float64"  # the default method's error bar
    std = typestore().types
    shapes = data["/needle/state/current_shape"]
    for ns, msg in shapes:
        assert type(msg).__dataclass_fields__.keys() == std["geometry_msgs/msg/PoseArray"].__dataclass_fields__.keys()
        assert rm.stamp_ns(msg.header.stamp) == ns and msg.header.frame_id == "needle"
    # the shapes are `sense`'s on the same samples
    ref = sense_shapes(needle, bags[storage], source.reference_nm, every)
    paired = [ns for ns, _ in shapes if ns in ref]
    assert len(paired) >= 0.9 * len(ref) > 60
    worst = 0.0
    for ns, msg in shapes:
        if ns not in ref:
            continue
        r = ref[ns]
        pos = rm.positions_of(msg)
        assert pos.shape == r.positions_mm.shape  # one pose every ds = 0.5 mm from 0 to the depth
        worst = max(worst, float(np.abs(pos - r.positions_mm).max()))
        assert np.allclose(rm.frames_of(msg), r.frames, atol=1e-6)
    assert worst < 1e-4, worst
    # the lab's state topics alongside each shape
    k = dict(data["/needle/state/kappac"])
    w = dict(data["/needle/state/winit"])
    c = dict(data["/needle/state/curvatures"])
    ns0 = paired[len(paired) // 2]
    assert np.allclose(k[ns0].data, ref[ns0].kappa_c, atol=1e-7) and np.allclose(w[ns0].data, ref[ns0].w_init, atol=1e-7)
    assert [d.label for d in c[ns0].layout.dim] == ["x", "y"] and len(c[ns0].data) == 2 * needle.n_aa
    # ground truth: the per-depth report (pauses at 60 and 90 mm, one frame on the ramp)
    text = capsys.readouterr().out
    assert "3 shape(s) against /needle/state/gt_shape" in text
    assert "| 60 | 1 |" in text and "| 90 | 1 |" in text


def test_ground_truth_paired_by_its_own_stamps_and_report(bags, needle_file, reference_file, tmp_path, capsys):
    rep = tmp_path / "rep"
    out = tmp_path / "out"
    assert cli_main(["bag", "sense", str(bags["mcap"]), "--needle", str(needle_file), "-o", str(out),
                     "--reference", str(reference_file), "--rate", "20", "--report", str(rep), "--quiet",
                     "--method", "lie-group"]) == 0  # the simulator's own model: errors are numerical only
    assert sorted(p.name for p in rep.iterdir()) == ["errors.csv", "summary.csv", "summary.md"]
    rows = (rep / "errors.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:3] == ["truth_stamp_ns", "sample", "depth_mm"] and len(rows) == 4
    for row, t_s in zip(rows[1:], TRUTH_S):
        f = dict(zip(header, row.split(",")))
        # paired with the sample at the frame's stamp, not at its (30 ms later) log time
        assert int(f["truth_stamp_ns"]) == T0_NS + int(round(t_s * 1e9))
        assert int(f["sample"]) == int(round(t_s * 1000))
        assert abs(float(f["depth_mm"]) - SCENARIO.depth_mm(t_s - STILL_S)) < 0.35  # stage at 100 Hz
        assert float(f["tip_error_mm"]) < 0.05 and float(f["rmse_mm"]) < 0.05
    summary = (rep / "summary.csv").read_text().splitlines()
    assert summary[0].startswith("depth_mm,n,tip_error_mm_mean")


def test_reference_taken_before_the_stage_moves(bags, needle, needle_file, reference_file, tmp_path, capsys):
    a, b = tmp_path / "captured", tmp_path / "given"
    common = ["--every", "50", "--quiet"]  # aligned with the 150 reference samples
    assert cli_main(["bag", "sense", str(bags["sqlite3"]), "--needle", str(needle_file), "-o", str(a),
                     "--reference-samples", "150", *common]) == 0
    out = capsys.readouterr().out
    assert "reference: the first 150 samples of /needle/sensor/raw, before the stage moved" in out
    assert cli_main(["bag", "sense", str(bags["sqlite3"]), "--needle", str(needle_file), "-o", str(b),
                     "--reference", str(reference_file), *common]) == 0
    sa = dict(read_bag(a)[0]["/needle/state/current_shape"])
    sb = dict(read_bag(b)[0]["/needle/state/current_shape"])
    assert min(sa) >= T0_NS + 150 * 1_000_000  # no shape from the reference samples
    common_ns = sorted(set(sa) & set(sb))
    assert len(common_ns) > 20
    tips = [np.linalg.norm(rm.positions_of(sa[n])[-1] - rm.positions_of(sb[n])[-1]) for n in common_ns]
    assert max(tips) < 0.1  # the captured reference differs from the true one by noise and drift only


def test_processed_shifts_give_the_raw_shapes(needle, needle_file, reference_file, tmp_path):
    scenario = Scenario(keyframes=((0.0, 50.0), (0.3, 70.0)), noise_nm=3e-4, temperature_drift_nm_per_s=0.002, seed=7)
    bag = write_simulated_bag(tmp_path / "bag", needle, scenario, duration_s=0.4, still_s=0.05, storage="mcap")
    a, b = tmp_path / "raw", tmp_path / "proc"
    common = ["--every", "6", "--quiet", "--needle", str(needle_file)]
    assert cli_main(["bag", "sense", str(bag), "-o", str(a), "--reference", str(reference_file), *common]) == 0
    assert cli_main(["bag", "sense", str(bag), "-o", str(b), "--processed", *common]) == 0
    sa = dict(read_bag(a)[0]["/needle/state/current_shape"])
    sb = dict(read_bag(b)[0]["/needle/state/current_shape"])
    assert sorted(sa) == sorted(sb) and len(sa) > 50
    # the shifts are the raw peaks minus the same reference: the same curvatures, the same shape
    assert max(np.abs(rm.positions_of(sa[n]) - rm.positions_of(sb[n])).max() for n in sa) < 1e-6


def test_remapped_topics_and_storage_conversion(needle, needle_file, reference_file, tmp_path, capsys):
    lab = Topics().remapped(["/needle:=/needle2"])
    bag = write_simulated_bag(tmp_path / "ns", needle, Scenario.steady(70.0, seed=4), duration_s=0.2, still_s=0.05,
                              storage="sqlite3", topics=lab)
    out = tmp_path / "out"
    assert cli_main(["bag", "sense", str(bag), "--needle", str(needle_file), "-o", str(out), "--quiet",
                     "--reference", str(reference_file), "-r", "/needle:=/needle2", "--storage", "mcap",
                     "--every", "10"]) == 0
    assert (out / "out.mcap").is_file()
    data, _ = read_bag(out)
    assert len(data["/needle2/state/current_shape"]) == 20 and "/needle/state/current_shape" not in data
    # a bag that already holds shapes on the output topics: those are not copied (and stderr says so)
    capsys.readouterr()
    again = tmp_path / "again"
    assert cli_main(["bag", "sense", str(out), "--needle", str(needle_file), "-o", str(again), "--quiet",
                     "--reference", str(reference_file), "-r", "/needle:=/needle2", "--every", "20"]) == 0
    assert "20 input messages on /needle2/state/current_shape not copied" in capsys.readouterr().err
    data2, _ = read_bag(again)
    assert len(data2["/needle2/state/current_shape"]) == 10
    assert len(data2["/needle2/sensor/raw"]) == len(data["/needle2/sensor/raw"])


def test_tip_radius95_written_when_the_method_has_one(bags, needle, reference_file, tmp_path, monkeypatch):
    import dataclasses

    from needleshape import methods

    calls = {"n": 0}

    def barred(needle, curv, depth, *, ds_mm=0.5, theta0_deg=0.0):
        calls["n"] += 1
        res = estimate.estimate_shape(needle, curv, depth, ds_mm=ds_mm, theta0_deg=theta0_deg)
        # NaN (no error bar) every other sample: nothing is published for those
        return dataclasses.replace(res, tip_radius95_mm=math.nan if calls["n"] % 2 else 0.25)

    monkeypatch.setitem(methods.METHODS, "barred", barred)
    ref = fbg.read_recording(reference_file, needle.n_channels, needle.n_aa).mean()
    rep = sense_bag(bags["sqlite3"], needle, tmp_path / "out", SenseOptions(method="barred", every=50, reference_nm=ref))
    data, types = read_bag(tmp_path / "out")
    assert types["/needle/state/tip_radius95"] == "std_msgs/msg/Float64"
    values = [m.data for _, m in data["/needle/state/tip_radius95"]]
    assert rep.tip_radius95 == len(values) == rep.shapes // 2 > 5 and set(values) == {0.25}


def test_the_guides_stiffness_turns_the_bags_shapes(bags, needle, reference_file, tmp_path):
    # bag sense passes the guide's stiffness and its sd to the default method: the shapes turn about the
    # insertion point (same distances from it), and a calibrated sd narrows the published error bar
    ref = fbg.read_recording(reference_file, needle.n_channels, needle.n_aa).mean()
    out = {}
    for name, extra in (("rigid", {}), ("gives", {"entry_stiffness_nmm_per_rad": 2000.0}),
                        ("known", {"entry_stiffness_nmm_per_rad": 2000.0, "entry_stiffness_sd_nmm_per_rad": 100.0})):
        sense_bag(bags["sqlite3"], needle, tmp_path / name, SenseOptions(method="bayesian", every=200, reference_nm=ref,
                                                                         **extra))
        data, _ = read_bag(tmp_path / name)
        out[name] = ([rm.positions_of(m) for _, m in data["/needle/state/current_shape"]],
                     [m.data for _, m in data["/needle/state/tip_radius95"]])
    deepest = int(np.argmax([p[-1, 2] for p in out["rigid"][0]]))
    a, b, k = (out[n][0][deepest] for n in ("rigid", "gives", "known"))
    assert np.linalg.norm(a[-1] - b[-1]) > 0.01 and np.array_equal(b, k)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), np.linalg.norm(a, axis=1), atol=1e-6)
    ra, rb, rk = (out[n][1][deepest] for n in ("rigid", "gives", "known"))
    assert rb > rk > ra
    with pytest.raises(NeedleShapeError, match="give --entry-stiffness too"):
        sense_bag(bags["sqlite3"], needle, tmp_path / "bad", SenseOptions(method="bayesian", reference_nm=ref,
                                                                          entry_stiffness_sd_nmm_per_rad=100.0))


def test_theta0s_sd_widens_the_bags_error_bar(bags, needle, reference_file, tmp_path):
    ref = fbg.read_recording(reference_file, needle.n_channels, needle.n_aa).mean()
    out = {}
    for name, extra in (("known", {}), ("loose", {"theta0_sd_deg": 0.5})):
        sense_bag(bags["sqlite3"], needle, tmp_path / name, SenseOptions(method="bayesian", every=200, reference_nm=ref,
                                                                         **extra))
        data, _ = read_bag(tmp_path / name)
        out[name] = ([rm.positions_of(m) for _, m in data["/needle/state/current_shape"]],
                     np.array([m.data for _, m in data["/needle/state/tip_radius95"]]))
    assert all(np.array_equal(a, b) for a, b in zip(out["known"][0], out["loose"][0]))
    assert np.all(out["loose"][1] > out["known"][1])
    with pytest.raises(NeedleShapeError, match="theta0_sd_deg"):
        sense_bag(bags["sqlite3"], needle, tmp_path / "bad", SenseOptions(method="lie-group", reference_nm=ref,
                                                                          theta0_sd_deg=0.5))


def test_the_error_bar_scale_widens_the_bags_error_bar(bags, needle, needle_file, reference_file, tmp_path, capsys):
    # bag sense --error-bar-scale 2: the same shapes, each published bar wider (its model-form part doubled, the
    # readings' part as it was); a method without a bar refuses it, before any work
    out = {}
    for name, extra in (("tuned", []), ("wide", ["--error-bar-scale", "2"])):
        assert cli_main(["bag", "sense", str(bags["sqlite3"]), "--needle", str(needle_file), "-o", str(tmp_path / name),
                         "--reference", str(reference_file), "--every", "200", "--quiet", *extra]) == 0
        data, _ = read_bag(tmp_path / name)
        out[name] = ([rm.positions_of(m) for _, m in data["/needle/state/current_shape"]],
                     np.array([m.data for _, m in data["/needle/state/tip_radius95"]]))
    capsys.readouterr()
    assert len(out["tuned"][0]) == len(out["wide"][0]) > 3
    assert all(np.array_equal(a, b) for a, b in zip(out["tuned"][0], out["wide"][0]))
    assert np.all(out["tuned"][1] < out["wide"][1]) and np.all(out["wide"][1] < 2 * out["tuned"][1])
    err = run_error(["bag", "sense", str(bags["sqlite3"]), "--needle", str(needle_file), "-o", str(tmp_path / "lg"),
                     "--method", "lie-group", "--error-bar-scale", "2"], capsys)
    assert "--error-bar-scale scales the bayesian method's error bar" in err and not (tmp_path / "lg").exists()
    ref = fbg.read_recording(reference_file, needle.n_channels, needle.n_aa).mean()
    with pytest.raises(NeedleShapeError, match="error_bar_scale"):
        sense_bag(bags["sqlite3"], needle, tmp_path / "bad", SenseOptions(method="lie-group", error_bar_scale=2.0,
                                                                          reference_nm=ref))


def test_bad_error_bar_scales_are_refused_by_bag_senses_arguments(tmp_path, capsys):
    for bad in ("0", "-1", "nan", "101", "abc"):
        with pytest.raises(SystemExit) as exc:
            cli_main(["bag", "sense", "in", "--needle", "n.json", "-o", str(tmp_path / "out"),
                      "--error-bar-scale", bad])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and err.startswith("needleshape bag sense: error: argument --error-bar-scale"), err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------- bad input
def run_error(args, capsys) -> str:
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert re.match(r"needleshape bag (sense|info): error: ", err) and "\n" not in err and "Traceback" not in err, err
    return err


def test_bad_bags_give_one_line_naming_bag_and_topic(bags, needle, needle_file, tmp_path, capsys):
    out = tmp_path / "out"
    sense = ["--needle", str(needle_file), "-o", str(out), "--quiet"]
    # not a bag
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"this is not sqlite" * 20)
    assert str(junk) in run_error(["bag", "sense", str(junk), *sense], capsys)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    assert "not a ROS 2 bag" in run_error(["bag", "info", str(text)], capsys)
    folder = tmp_path / "folder"
    folder.mkdir()
    assert "no metadata.yaml" in run_error(["bag", "info", str(folder)], capsys)
    assert "bag not found" in run_error(["bag", "info", str(tmp_path / "nope")], capsys)
    # truncated bags (both storages)
    for storage, ext in (("sqlite3", "db3"), ("mcap", "mcap")):
        cut = tmp_path / f"cut_{storage}"
        shutil.copytree(bags[storage], cut)
        f = cut / f"{bags[storage].name}.{ext}"
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
        err = run_error(["bag", "sense", str(cut), *sense], capsys)
        assert str(cut) in err
    # missing topic (renamed away)
    err = run_error(["bag", "sense", str(bags["mcap"]), *sense, "-r", "/needle/sensor/raw:=/other/raw"], capsys)
    assert str(bags["mcap"]) in err and "no topic /other/raw" in err
    # wrongly typed topic
    wrong = tmp_path / "wrong"
    with BagWriter(wrong, "sqlite3") as w:
        w.add_topic("/needle/sensor/raw", "geometry_msgs/msg/PoseStamped")
    err = run_error(["bag", "sense", str(wrong), *sense], capsys)
    assert "/needle/sensor/raw is geometry_msgs/msg/PoseStamped, expected std_msgs/msg/Float64MultiArray" in err
    # the needle does not match the wavelengths (3 x 3 needle, 3 x 4 bag)
    other = tmp_path / "needle3x3.json"
    example_needle().save(other)
    err = run_error(["bag", "sense", str(bags["mcap"]), "--needle", str(other), "-o", str(out), "--depth", "50"],
                    capsys)
    assert "/needle/sensor/raw: 12 wavelengths in the first message, the needle has 9" in err
    # no stage messages and no --depth
    nostage = tmp_path / "nostage"
    with BagWriter(nostage, "mcap") as w:
        w.add_topic("/needle/sensor/raw", "std_msgs/msg/Float64MultiArray")
        w.add_topic("/stage/state/needle_pose", "geometry_msgs/msg/PoseStamped")
        for i in range(30):
            w.write("/needle/sensor/raw", T0_NS + i * 10**6, rm.wavelengths_message(list(needle_wavelengths(needle))))
    err = run_error(["bag", "sense", str(nostage), *sense], capsys)
    assert str(nostage) in err and "/stage/state/needle_pose: no insertion stage messages; give --depth" in err
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())
    # ... and with --depth it works
    assert cli_main(["bag", "sense", str(nostage), *sense, "--depth", "60", "--reference-samples", "10"]) == 0
    capsys.readouterr()
    # an existing output is never touched
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "x").write_text("mine")
    assert "not written by needleshape" in run_error(["bag", "sense", str(bags["mcap"]), "--needle",
                                                      str(needle_file), "-o", str(keep)], capsys)
    assert (keep / "x").read_text() == "mine"
    assert "input bag" in run_error(["bag", "sense", str(bags["mcap"]), "--needle", str(needle_file),
                                     "-o", str(bags["mcap"] / "x")], capsys)
    # a bag needleshape wrote is replaced whole by a rerun, but never while it is the input
    again = ["bag", "sense", str(nostage), "--needle", str(needle_file), "--depth", "60", "--quiet",
             "--reference-samples", "10"]
    assert cli_main(again + ["-o", str(out), "--every", "5"]) == 0
    assert cli_main(again + ["-o", str(out), "--every", "10"]) == 0
    assert len(read_bag(out)[0]["/needle/state/current_shape"]) == 2
    capsys.readouterr()
    assert "input bag" in run_error(["bag", "sense", str(out), "--needle", str(needle_file), "--depth", "60",
                                     "-o", str(out)], capsys)


def needle_wavelengths(needle):
    return ScenarioSource(needle, Scenario.steady(60.0)).reference_nm


@pytest.fixture(scope="module")
def small_bags(tmp_path_factory, needle):
    root = tmp_path_factory.mktemp("small")
    return {s: write_simulated_bag(root / f"s_{s}", needle, Scenario.steady(60.0, seed=5), duration_s=0.03,
                                   still_s=0.02, truth_times_s=(0.04,), storage=s) for s in ("sqlite3", "mcap")}


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(storage=st.sampled_from(["sqlite3", "mcap"]), cut=st.floats(0.0, 1.0),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), max_size=6))
def test_damaged_bags_raise_only_needleshape_errors(small_bags, needle, tmp_path_factory, storage, cut, flips):
    src = small_bags[storage]
    work = tmp_path_factory.mktemp("dmg")
    bag = work / "b"
    shutil.copytree(src, bag)
    f = next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    data = bytearray(f.read_bytes())
    for where, x in flips:
        data[int(where * (len(data) - 1))] ^= x
    f.write_bytes(bytes(data[: max(1, int(cut * len(data)))] if cut < 0.98 else data))
    out = work / "out"
    for call in (lambda: bag_info(bag),
                 lambda: sense_bag(bag, needle, out, SenseOptions(method="lie-group", depth_mm=60.0,
                                                                  reference_samples=5))):
        try:
            call()
        except NeedleShapeError as exc:
            assert "\n" not in str(exc)
    # a failed run leaves nothing behind: either a complete bag or no bag, never a temporary folder
    assert all(not p.name.startswith(".out") for p in work.iterdir())


# ------------------------------------------------------------------------------------------- live
def test_live_record_bag_replays_into_bag_sense(tmp_path):
    pytest.importorskip("websockets")
    from needleshape.interrogators import HyperionClient, HyperionSimulator
    from needleshape.live import FixedDepth, LiveSession, ShapePipeline
    from needleshape.ros.record import LiveBagRecorder

    needle = example_needle()
    source = ScenarioSource(needle, Scenario.steady(80.0, noise_nm=2e-4, seed=6))
    path = tmp_path / "live"
    published = []

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(80.0)
        rec = LiveBagRecorder(path, storage="mcap", shape_rate_hz=50.0)
        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, FixedDepth(80.0),
                                  on_shape=lambda s: (rec(s), published.append(s)))
            await session.run(0.5)
        return rec

    rec = asyncio.run(main())
    assert rec.close() == path and rec.error is None and rec.dropped == 0
    data, types = read_bag(path)
    raw = data["/needle/sensor/raw"]
    assert len(raw) == len(published) > 30  # every published shape's sample (fewer on a loaded machine)
    span_s = (raw[-1][0] - raw[0][0]) * 1e-9
    shapes = data["/needle/state/current_shape"]
    assert 0.5 * 50 * span_s <= len(shapes) <= 50 * span_s + 2 and rec.shapes == len(shapes)
    assert all(m.pose.position.y == 80.0 for _, m in data["/stage/state/needle_pose"])
    # the recorded bag reprocesses to the live shapes
    ref = tmp_path / "ref.txt"
    fbg.write_interrogator_log(ref, source.reference_nm[None])
    needle_file = tmp_path / "needle.json"
    needle.save(needle_file)
    out = tmp_path / "again"
    assert cli_main(["bag", "sense", str(path), "--needle", str(needle_file), "-o", str(out), "--reference", str(ref),
                     "--quiet"]) == 0
    again = dict(read_bag(out)[0]["/needle/state/current_shape"])
    tips = [np.linalg.norm(rm.positions_of(m)[-1] - rm.positions_of(again[ns])[-1]) for ns, m in shapes]
    assert len(tips) == len(shapes) and max(tips) < 1e-4


def test_live_cli_record_bag_refuses_a_folder_of_the_user(tmp_path, capsys):
    from needleshape.needle import example_needle_path

    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "x").write_text("mine")
    assert cli_main(["live", "--interrogator", "hyperion://127.0.0.1:1", "--needle", str(example_needle_path()),
                     "--depth", "90", "--record-bag", str(keep), "--serve", "none", "--duration", "0.1"]) == 2
    assert "not written by needleshape" in capsys.readouterr().err
    assert os.listdir(keep) == ["x"]


def test_quaternions_follow_scipy_scalar_last():
    r = Rotation.from_euler("xyz", [0.3, -0.2, 0.1]).as_matrix()
    msg = rm.pose_array(np.zeros((1, 3)), r[None], 0, "needle")
    o = msg.poses[0].orientation
    assert np.allclose([o.x, o.y, o.z, o.w], Rotation.from_matrix(r).as_quat())


def test_live_cli_record_bag_end_to_end(tmp_path):
    """`needleshape live --record-bag` against the simulated Hyperion: the bag is complete and standard."""
    import subprocess
    import sys

    from needleshape.needle import example_needle_path

    port = free_ports(3)
    ref, out = tmp_path / "ref.txt", tmp_path / "session"
    sim = subprocess.Popen([sys.executable, "-m", "needleshape", "simulate-interrogator", "--port", str(port),
                            "--depth", "80", "--write-reference", str(ref), "--duration", "20"],
                           stdout=subprocess.PIPE, text=True)
    try:
        assert f"127.0.0.1:{port}" in sim.stdout.readline()
        live = subprocess.run([sys.executable, "-m", "needleshape", "live", "--interrogator", f"hyperion://127.0.0.1:{port}",
                               "--needle", str(example_needle_path()), "--reference", str(ref), "--depth", "80",
                               "--serve", "none", "--record-bag", str(out), "--duration", "1.0"],
                              check=False, capture_output=True, text=True, timeout=60)
    finally:
        sim.terminate()
        sim.wait(10)
    assert live.returncode == 0, live.stderr
    assert f"shapes in the bag {out}" in live.stderr, live.stderr
    assert not any(p.name.startswith(".session") for p in tmp_path.iterdir())
    data, types = read_bag(out)
    assert types["/needle/state/current_shape"] == "geometry_msgs/msg/PoseArray"
    assert types["/needle/sensor/raw"] == "std_msgs/msg/Float64MultiArray"
    assert types["/stage/state/needle_pose"] == "geometry_msgs/msg/PoseStamped"
    assert len(data["/needle/sensor/raw"]) > 100 and len(data["/needle/state/current_shape"]) >= 5
    ns, shape = data["/needle/state/current_shape"][-1]
    pos = rm.positions_of(shape)
    assert shape.header.frame_id == "needle" and rm.stamp_ns(shape.header.stamp) == ns
    assert abs(pos[-1, 2] - 80.0) < 5.0 and len(pos) == 161  # 80 mm at 0.5 mm
