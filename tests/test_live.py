"""The live pipeline: reference capture, shapes per sample, depth sources, faults (reconnect,
stale stream, lost peaks, malformed frames, silent depth source), recording and replay, publishing.

Sessions run against the simulated interrogators on loopback for about a second each."""

from __future__ import annotations

import asyncio
import json
import struct
import time

import numpy as np
import pytest

from needleshape import fbg
from needleshape.cli import main as cli_main
from needleshape.errors import EstimationError, InputFileError, NeedleShapeError
from needleshape.interrogators import (
    HyperionClient,
    HyperionSimulator,
    PeakFrame,
    SM130Client,
    SM130Simulator,
    hyperion,
)
from needleshape.interrogators.scenario import Scenario, ScenarioSource
from needleshape.live import (
    DepthReading,
    FixedDepth,
    LiveSession,
    ScheduleDepth,
    ShapePipeline,
    StreamDepth,
)
from needleshape.needle import example_needle

h5py = pytest.importorskip("h5py")
websockets = pytest.importorskip("websockets")

from needleshape.live.recording import Recorder
from needleshape.live.replay import replay
from needleshape.live.server import ShapeServer
from _net import free_ports

DEPTH = 90.0


@pytest.fixture(scope="module")
def needle():
    return example_needle()


@pytest.fixture(scope="module")
def source(needle):
    return ScenarioSource(needle, Scenario.steady(DEPTH))


def frames_of(wavelengths, t0=0.0, rate=1000.0):
    return [PeakFrame.from_channels(list(w), t0 + i / rate) for i, w in enumerate(wavelengths)]


def config_for(pipeline):
    return pipeline.config()


# -- pipeline ------------------------------------------------------------------------------------------
def test_reference_capture_then_shape_matches_the_rod(needle, source):
    rng = np.random.default_rng(1)
    straight = source.reference_nm + rng.normal(0, 2e-4, (20, *source.reference_nm.shape))
    straight[3, 1, 2] = np.nan  # a lost peak during the capture is ignored, not averaged as 0
    pipe = ShapePipeline(needle, reference_samples=20)
    assert pipe.capturing
    frames = [PeakFrame.from_channels([row[np.isfinite(row)] for row in w], i * 1e-3) for i, w in enumerate(straight)]
    out = [pipe.process(f, DepthReading(DEPTH)) for f in frames]
    assert all(o is None for o in out) and not pipe.capturing
    assert np.allclose(pipe.reference_nm, np.nanmean(straight, axis=0), atol=1e-12)
    bent = source.clean_wavelengths(0.0)
    shape = pipe.process(PeakFrame.from_channels(list(bent), 1.0), DepthReading(DEPTH))
    truth = source.solve(DEPTH)[1]
    assert shape.index == 20 and shape.flags == ()
    assert np.linalg.norm(shape.tip_mm - truth.tip_mm) < 0.05  # reference noise only
    assert shape.tip_mm[1] < -1.0  # eq. 2 bends the needle towards -y


def test_the_guides_stiffness_turns_the_live_shape_and_is_recorded(needle, source):
    # a guide that gives: the bayesian shape takes the base's tilt and its bar the tilt's uncertainty; the setting
    # and its sd are in the pipeline's config, so a recording replays with them; another method takes none
    wl = source.clean_wavelengths(0.0)
    rigid = ShapePipeline(needle, reference_nm=source.reference_nm)
    gives = ShapePipeline(needle, reference_nm=source.reference_nm, entry_stiffness_nmm_per_rad=2000.0)
    known = ShapePipeline(needle, reference_nm=source.reference_nm, entry_stiffness_nmm_per_rad=2000.0,
                          entry_stiffness_sd_nmm_per_rad=100.0)
    a, b, k = (p.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH)) for p in (rigid, gives, known))
    assert np.linalg.norm(a.tip_mm - b.tip_mm) > 0.05 and np.array_equal(b.tip_mm, k.tip_mm)
    assert b.result.tip_radius95_mm > 1.5 * a.result.tip_radius95_mm > k.result.tip_radius95_mm > a.result.tip_radius95_mm
    again = ShapePipeline.from_config(needle, known.config())
    assert (again.entry_stiffness_nmm_per_rad, again.entry_stiffness_sd_nmm_per_rad) == (2000.0, 100.0)
    assert rigid.config()["entry_stiffness_nmm_per_rad"] is None and rigid.config()["entry_stiffness_sd_nmm_per_rad"] is None
    c = again.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH))
    assert c.result.tip_radius95_mm == k.result.tip_radius95_mm and np.array_equal(c.tip_mm, k.tip_mm)
    with pytest.raises(NeedleShapeError, match="lie-group takes none"):
        ShapePipeline(needle, reference_nm=source.reference_nm, method="lie-group", entry_stiffness_nmm_per_rad=2000.0)
    for bad in (0.0, -1.0, float("inf"), float("nan"), "stiff", True):
        with pytest.raises(NeedleShapeError, match="entry_stiffness_nmm_per_rad"):
            ShapePipeline(needle, reference_nm=source.reference_nm, entry_stiffness_nmm_per_rad=bad)
    for bad in (-1.0, float("inf"), float("nan"), "x", True):
        with pytest.raises(NeedleShapeError, match="entry_stiffness_sd_nmm_per_rad"):
            ShapePipeline(needle, reference_nm=source.reference_nm, entry_stiffness_nmm_per_rad=2000.0,
                          entry_stiffness_sd_nmm_per_rad=bad)
    with pytest.raises(NeedleShapeError, match="give both"):
        ShapePipeline(needle, reference_nm=source.reference_nm, entry_stiffness_sd_nmm_per_rad=100.0)


def test_theta0s_sd_widens_the_live_error_bar_and_is_recorded(needle, source):
    # how well theta0 is known widens the bayesian bar (not the shape); it is in the config, so a recording
    # replays with it (one made before it, without: theta0 known); another method has no bar to widen
    wl = source.clean_wavelengths(0.0)
    known = ShapePipeline(needle, reference_nm=source.reference_nm)
    loose = ShapePipeline(needle, reference_nm=source.reference_nm, theta0_sd_deg=0.5)
    a, b = (p.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH)) for p in (known, loose))
    assert np.array_equal(a.tip_mm, b.tip_mm) and b.result.tip_radius95_mm > 2 * a.result.tip_radius95_mm
    again = ShapePipeline.from_config(needle, loose.config())
    assert again.theta0_sd_deg == 0.5 and known.config()["theta0_sd_deg"] is None
    c = again.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH))
    assert c.result.tip_radius95_mm == b.result.tip_radius95_mm
    old = {k: v for k, v in loose.config().items() if k != "theta0_sd_deg"}
    assert ShapePipeline.from_config(needle, old).theta0_sd_deg is None
    with pytest.raises(NeedleShapeError, match="lie-group has none"):
        ShapePipeline(needle, reference_nm=source.reference_nm, method="lie-group", theta0_sd_deg=0.5)
    for bad in (-1.0, 21.0, float("inf"), float("nan"), "x", True):
        with pytest.raises(NeedleShapeError, match="theta0_sd_deg"):
            ShapePipeline(needle, reference_nm=source.reference_nm, theta0_sd_deg=bad)


def test_the_error_bar_scale_widens_the_live_error_bar_and_is_recorded(needle, source):
    # error_bar_scale multiplies the model-form part of the bayesian bar (not the shape); it is in the config, so a
    # recording replays with it (one made before it, without: 1, as tuned); another method has no bar to scale
    wl = source.clean_wavelengths(0.0)
    tuned = ShapePipeline(needle, reference_nm=source.reference_nm)
    wide = ShapePipeline(needle, reference_nm=source.reference_nm, error_bar_scale=2)
    a, b = (p.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH)) for p in (tuned, wide))
    assert np.array_equal(a.tip_mm, b.tip_mm)
    assert a.result.tip_radius95_mm < b.result.tip_radius95_mm < 2 * a.result.tip_radius95_mm
    assert wide.error_bar_scale == 2.0 and isinstance(wide.error_bar_scale, float)
    again = ShapePipeline.from_config(needle, wide.config())
    assert again.error_bar_scale == 2.0 and tuned.config()["error_bar_scale"] is None
    c = again.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH))
    assert c.result.tip_radius95_mm == b.result.tip_radius95_mm and np.array_equal(c.tip_mm, b.tip_mm)
    old = {k: v for k, v in wide.config().items() if k != "error_bar_scale"}
    assert ShapePipeline.from_config(needle, old).error_bar_scale is None
    with pytest.raises(NeedleShapeError, match="lie-group has none"):
        ShapePipeline(needle, reference_nm=source.reference_nm, method="lie-group", error_bar_scale=2.0)
    for bad in (0.0, -1.0, 101.0, float("inf"), float("nan"), "x", True):
        with pytest.raises(NeedleShapeError, match="error_bar_scale"):
            ShapePipeline(needle, reference_nm=source.reference_nm, error_bar_scale=bad)


def test_live_cli_passes_the_error_bar_scale_to_its_pipeline(needle, source, monkeypatch, capsys):
    # `live --error-bar-scale 2` builds the pipeline with it (caught as built, before anything is connected):
    # the same shape as without, a wider bar
    import needleshape.live as live_pkg
    from needleshape.needle import example_needle_path

    built = []

    def caught(*args, **kwargs):
        built.append(live_pkg.pipeline.ShapePipeline(*args, **kwargs))
        raise NeedleShapeError("caught by the test")

    monkeypatch.setattr(live_pkg, "ShapePipeline", caught)
    base = ["live", "--needle", str(example_needle_path()), "--depth", str(DEPTH), "--serve", "none",
            "--interrogator", "hyperion://127.0.0.1:9"]
    for extra in ([], ["--error-bar-scale", "2"]):
        assert cli_main(base + extra) == 2 and "caught by the test" in capsys.readouterr().err
    tuned, wide = built
    assert (tuned.error_bar_scale, wide.error_bar_scale) == (None, 2.0)
    wl = source.clean_wavelengths(0.0)
    for p in built:
        p.set_reference(source.reference_nm)  # the needle file has none: the session would capture it first
    a, b = (p.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH)) for p in built)
    assert np.array_equal(a.tip_mm, b.tip_mm)
    assert a.result.tip_radius95_mm < b.result.tip_radius95_mm < 2 * a.result.tip_radius95_mm


def test_replay_with_an_error_bar_scale(needle, source, tmp_path, capsys):
    # a recording replays with its session's scale, or the caller's: the same shapes, wider bars; a method
    # without a bar refuses the caller's (and drops the session's)
    path = tmp_path / "run.h5"
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    rec = Recorder(path, needle, pipe.config(), n_eta=pipe.n_eta)
    wl = source.clean_wavelengths(0.0)
    for i in range(4):
        f = PeakFrame.from_channels(list(wl), 0.001 * i)
        rec.add_sample(f, DepthReading(DEPTH - i), 0.0, False)
        rec.add_shape(pipe.process(f, DepthReading(DEPTH - i)))
    rec.close()
    radii = {}
    for scale in (None, 2.0):
        got = []
        again = replay(path, on_shape=lambda s, got=got: got.append(s.result.tip_radius95_mm), error_bar_scale=scale)
        assert again.n_compared == 4 and again.max_tip_difference_mm < 1e-9
        radii[scale] = np.array(got)
    assert np.all(radii[None] < radii[2.0]) and np.all(radii[2.0] < 2 * radii[None])
    with pytest.raises(EstimationError, match="lie-group method of this replay has none"):
        replay(path, method="lie-group", error_bar_scale=2.0)
    for bad in (0.0, 101.0, float("nan"), True):
        with pytest.raises(EstimationError, match="error_bar_scale must be"):
            replay(path, error_bar_scale=bad)
    narrow, wide = tmp_path / "narrow.csv", tmp_path / "wide.csv"
    assert cli_main(["replay", str(path), "-o", str(narrow)]) == 0
    assert cli_main(["replay", str(path), "-o", str(wide), "--error-bar-scale", "2"]) == 0
    r_narrow, r_wide = (np.loadtxt(t, delimiter=",", skiprows=1)[:, -1] for t in (narrow, wide))
    np.testing.assert_allclose(r_wide, radii[2.0], atol=1e-6)  # the track's 6 digits
    assert np.all(r_narrow < r_wide)
    capsys.readouterr()
    assert cli_main(["replay", str(path), "--method", "lie-group", "--error-bar-scale", "2"]) == 2
    err = capsys.readouterr().err
    assert "--error-bar-scale scales" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for bad in ("0", "-1", "nan", "101", "abc"):
        with pytest.raises(SystemExit) as exc:
            cli_main(["replay", str(path), "--error-bar-scale", bad])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "--error-bar-scale" in err and len(err.strip().splitlines()) == 1, (bad, err)
    # a session recorded with a scale replays with it; another method drops it
    scaled = tmp_path / "scaled.h5"
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm, error_bar_scale=2.0)
    rec = Recorder(scaled, needle, pipe.config(), n_eta=pipe.n_eta)
    f = PeakFrame.from_channels(list(wl), 0.0)
    rec.add_sample(f, DepthReading(DEPTH), 0.0, False)
    rec.add_shape(pipe.process(f, DepthReading(DEPTH)))
    rec.close()
    got = []
    assert replay(scaled, on_shape=lambda s: got.append(s.result.tip_radius95_mm)).max_tip_difference_mm < 1e-9
    assert got == [radii[2.0][0]]
    assert replay(scaled, method="lie-group").n_shapes == 1


def test_lost_peak_leaves_its_aa_out_and_is_flagged(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    wl = source.clean_wavelengths(0.0)
    peaks = list(wl)
    peaks[2] = wl[2][[0, 2]]  # channel 3 lost the grating of AA 2
    shape = pipe.process(PeakFrame.from_channels(peaks, 0.0), DepthReading(DEPTH))
    assert "lost_peaks" in shape.flags
    assert np.isnan(shape.wavelengths_nm[2, 1]) and np.isnan(shape.curvatures[1]).all()
    assert 1 not in shape.result.aa_index.tolist() and shape.result.aa_used.size == 2
    full = pipe.process(PeakFrame.from_channels(list(wl), 0.001), DepthReading(DEPTH))
    assert full.flags == () and full.result.aa_used.size == 3


def test_temperature_drift_is_compensated(needle, source):
    # a step of 0.8 nm from one sample to the next is far past the plausibility limit (tested
    # below): here the compensation alone, without the jump check
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm, max_jump_nm=None)
    wl = source.clean_wavelengths(0.0)
    a = pipe.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH))
    b = pipe.process(PeakFrame.from_channels(list(wl + 0.8), 0.001), DepthReading(DEPTH))  # +0.8 nm on every grating
    assert np.allclose(a.curvatures, b.curvatures, atol=1e-12)
    assert np.linalg.norm(a.tip_mm - b.tip_mm) < 1e-6
    assert a.flags == () and b.flags == ()


def test_no_aa_inserted_gives_a_flagged_sample_not_an_exception(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    shape = pipe.process(PeakFrame.from_channels(list(source.reference_nm), 0.0), DepthReading(5.0))
    assert "estimation_failed" in shape.flags and shape.result is None and "active area" in shape.message
    assert np.isnan(shape.tip_mm).all()


def test_theta0_from_the_depth_source_rotates_the_shape(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    wl = list(source.clean_wavelengths(0.0))
    a = pipe.process(PeakFrame.from_channels(wl, 0.0), DepthReading(DEPTH, 0.0))
    b = pipe.process(PeakFrame.from_channels(wl, 0.001), DepthReading(DEPTH, 90.0))
    assert b.theta0_deg == 90.0
    # R0 = Rot_x(90 deg) turns the insertion direction from +z to -y
    assert b.tip_mm[1] < -80 and abs(a.tip_mm[2] - b.tip_mm[2]) > 50


# -- depth sources -------------------------------------------------------------------------------------
def test_schedule_depth(tmp_path):
    p = tmp_path / "sched.csv"
    p.write_text("time_s,depth_mm,theta0_deg\n0,30,0\n2,90,10\n")
    s = ScheduleDepth(p)
    assert s.read(1.0) == DepthReading(60.0, 5.0, False)
    assert s.read(5.0).depth_mm == 90.0
    bad = tmp_path / "bad.csv"
    bad.write_text("t,d\n0,1\n")
    with pytest.raises(InputFileError, match="time_s,depth_mm"):
        ScheduleDepth(bad)
    bad.write_text("time_s,depth_mm\n0,abc\n")
    with pytest.raises(InputFileError, match="non-numeric"):
        ScheduleDepth(bad)
    with pytest.raises(InputFileError, match="not found"):
        ScheduleDepth(tmp_path / "missing.csv")
    with pytest.raises(NeedleShapeError):
        FixedDepth(-3)


def test_stream_depth_parses_lines_and_goes_stale():
    s = StreamDepth("tcp://127.0.0.1:9", stale_after_s=0.5)
    assert s.read(0.0) is None
    s.feed(b'{"depth_mm": 42.5, "theta0_deg": 3}\n')
    for junk in (b"not json", b'{"depth": 1}', b'{"depth_mm": -4}', b"[1, 2]"):
        s.feed(junk)
    assert s.bad_messages == 4 and s.messages == 1
    assert s.read(0.0) == DepthReading(42.5, 3.0, False)
    s.last_message -= 0.6  # as if the stage had been silent for 0.6 s
    assert s.read(0.0) == DepthReading(42.5, 3.0, True)
    for bad in ("http://x:1", "tcp://host", "udp://:5"):
        with pytest.raises(NeedleShapeError):
            StreamDepth(bad)


# -- sessions ------------------------------------------------------------------------------------------
async def _stage_server(lines_then_silence):
    async def serve(reader, writer):
        for line in lines_then_silence:
            writer.write(line)
            await writer.drain()
            await asyncio.sleep(0.01)
        await asyncio.sleep(10)

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


def _subscribe(url: str, seconds: float, out: list) -> None:
    from websockets.sync.client import connect

    from websockets.exceptions import ConnectionClosed

    with connect(url, max_size=None) as ws:
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            try:
                out.append(json.loads(ws.recv(timeout=1.0)))
            except ConnectionClosed:  # the session ended first (a slow machine)
                break


def test_session_publishes_every_sample_records_and_replays(needle, source, tmp_path):
    path = tmp_path / "run.h5"
    received = []

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        server = ShapeServer("127.0.0.1", 0)
        recorder = Recorder(path, needle, config_for(pipe))
        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, FixedDepth(DEPTH),
                                  recorder=recorder, server=server)
            task = asyncio.create_task(session.run(1.2))
            await asyncio.sleep(0.2)
            # the subscriber reads in its own thread (as another program would), not in the
            # session's event loop, where it would get one message per turn of the loop
            await asyncio.to_thread(_subscribe, f"ws://127.0.0.1:{server.port}/shapes?curvature=1", 0.5, received)
            await task
        return session

    session = asyncio.run(main())
    assert session.samples > 600 and session.shapes == session.samples  # nothing dropped
    assert session.processing_errors == 0 and session.bad_frames == 0
    assert len(session.latencies_s) == session.shapes
    shapes = [m for m in received if m["type"] == "shape"]
    statuses = [m for m in received if m["type"] == "status"]
    assert len(shapes) > 100 and statuses and statuses[-1]["connected"] and statuses[-1]["reference"] == "ready"
    idx = [m["index"] for m in shapes]
    assert idx == list(range(idx[0], idx[0] + len(idx)))  # a full-rate subscriber sees every shape in order
    m = shapes[-1]
    for key in ("time_s", "depth_mm", "tip_mm", "points_mm", "kappa_c_per_mm", "w_init_per_mm",
                "aa_curvature_per_mm", "curvature_per_mm", "flags", "latency_ms"):
        assert key in m
    # the default method's estimate of a noise-free insertion of the model (its prior may pull it by some 10 µm)
    assert m["depth_mm"] == DEPTH and np.allclose(m["tip_mm"], source.solve(DEPTH)[1].tip_mm, atol=0.05)
    assert m["tip_radius95_mm"] is None or m["tip_radius95_mm"] > 0
    assert np.allclose(m["points_mm"][-1], m["tip_mm"], atol=1e-3)
    # the recording holds every raw sample and shape; replay recomputes the same shapes
    assert path.exists() and not path.with_name(path.name + ".partial").exists()
    with h5py.File(path) as f:
        assert f["raw/timestamp_s"].shape[0] == session.samples
        assert f["shapes/index"].shape[0] == session.shapes
        assert np.all(np.diff(f["raw/timestamp_s"][:]) > 0)
    result = replay(path)
    assert result.n_shapes == session.shapes == result.n_compared
    assert result.max_tip_difference_mm < 1e-9
    out = tmp_path / "shapes.csv"
    assert cli_main(["replay", str(path), "-o", str(out), "--every", "100"]) == 0
    lines = out.read_text().splitlines()
    assert lines[0].startswith("sample,time_s,depth_mm,theta0_deg,tip_x_mm,tip_y_mm,tip_z_mm,flags")
    assert len(lines) == 1 + -(-session.shapes // 100)  # the tip track of every 100th shape
    assert cli_main(["replay", str(path), "-o", str(path)]) == 2  # never overwrite the input
    # replayed with how well theta0 was known: the same shapes, wider bars; a method without a bar refuses it
    radii = {}
    for sd in (None, 0.5):
        got = []
        again = replay(path, on_shape=lambda s, got=got: got.append(s.result.tip_radius95_mm), theta0_sd_deg=sd)
        assert again.n_compared == session.shapes and again.max_tip_difference_mm < 1e-9
        radii[sd] = np.array(got)
    assert np.all(radii[0.5] > 2 * radii[None])
    with pytest.raises(EstimationError, match="lie-group method of this replay has none"):
        replay(path, method="lie-group", theta0_sd_deg=0.5)
    with pytest.raises(EstimationError, match="theta0_sd_deg must be"):
        replay(path, theta0_sd_deg=-1.0)
    track = tmp_path / "track.csv"
    assert cli_main(["replay", str(path), "-o", str(track), "--every", "100", "--theta0-sd", "0.5"]) == 0
    wide = np.loadtxt(track, delimiter=",", skiprows=1)[:, -1]
    narrow = np.loadtxt(out, delimiter=",", skiprows=1)[:, -1]
    assert np.all(wide > 2 * narrow)


def test_session_survives_simulator_kill_and_restart(needle, source, tmp_path):
    path = tmp_path / "restart.h5"
    statuses = []

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        sim = HyperionSimulator(source, rate_hz=1000)
        await sim.start()
        port = sim.port
        session = LiveSession(lambda: HyperionClient("127.0.0.1", port, timeout_s=0.3), pipe, FixedDepth(DEPTH),
                              recorder=Recorder(path, needle, config_for(pipe)))
        session._publish_status_orig = session._publish_status

        def spy():
            statuses.append(session.status())
            session._publish_status_orig()

        session._publish_status = spy
        task = asyncio.create_task(session.run(2.6))
        await asyncio.sleep(0.6)
        before = session.shapes
        await sim.stop()  # the instrument dies
        await asyncio.sleep(0.8)
        during = session.shapes
        sim2 = HyperionSimulator(source, rate_hz=1000, port=port)
        await sim2.start()
        await task
        await sim2.stop()
        return session, before, during

    session, before, during = asyncio.run(main())
    assert before > 300 and session.shapes > during + 300  # it came back and went on
    assert session.reconnects == 1 and session.connection_errors
    assert any(not s["connected"] for s in statuses) and any(s["stale"] for s in statuses[1:])
    assert statuses[-1]["connected"]
    reconnected = [s for s in [session.last_shape] if s]  # the flag is on the first shape after it
    with h5py.File(path) as f:
        flags = f["shapes/flags"][:]
        events = [json.loads(e)["event"] for e in f["events"].asstr()[:]]
        assert f["raw/timestamp_s"].shape[0] == session.samples
    assert np.count_nonzero(flags & 4) == 1  # exactly one shape flagged "reconnected"
    assert events[:1] == ["connected"] and "disconnected" in events and "stale" in events
    assert events.count("connected") == 2
    assert replay(path).max_tip_difference_mm < 1e-9
    assert reconnected


def test_session_marks_stale_stream_and_silent_depth_source(needle, source):
    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        stage, stage_port = await _stage_server([b'{"depth_mm": 90.0}\n', b"garbage\n", b'{"depth_mm": 90.0}\n'])
        depth = StreamDepth(f"tcp://127.0.0.1:{stage_port}", stale_after_s=0.3)
        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, depth)
            task = asyncio.create_task(session.run(2.0))
            await asyncio.sleep(1.0)
            stale_depth = session.last_shape
            async with HyperionClient("127.0.0.1", sim.port) as ctl:
                await ctl.enable_streaming(False)  # the instrument stops sending: the stream goes quiet
            await asyncio.sleep(0.8)
            stale = session.stale, session.connected
            await task
        stage.close()
        return session, depth, stale_depth, stale

    _, depth, stale_depth, (stale, connected) = asyncio.run(main())
    assert depth.messages == 2 and depth.bad_messages == 1
    assert "depth_stale" in stale_depth.flags and stale_depth.depth_mm == 90.0  # held, flagged
    assert stale and connected  # still connected, but marked stale


def test_session_on_malformed_frames_keeps_going(needle, source):
    good = [hyperion.encode_response(hyperion.encode_peaks(PeakFrame.from_channels(list(source.clean_wavelengths(0)), 100 + i * 1e-3), 1))
            for i in range(400)]
    bad = hyperion.encode_response(hyperion.encode_peaks(PeakFrame.from_channels(list(source.clean_wavelengths(0)), 0.0), 1)[:-5])
    out_of_step = struct.pack("<BBHI", 0, 0, 0, 0x7FFFFFFF)
    connections = []

    async def serve_stream(reader, writer):
        connections.append(writer)
        writer.write(b"".join(good[:100]) + bad + b"".join(good[100:200]) + out_of_step + b"".join(good[200:]))
        await writer.drain()
        await asyncio.sleep(5)

    async def serve_command(reader, writer):
        try:
            while True:
                _, _, n, m = struct.unpack("<BBHI", await reader.readexactly(8))
                await reader.readexactly(n + m)
                writer.write(hyperion.encode_response(message="ok"))
        except asyncio.IncompleteReadError:
            pass

    async def main():
        cmd = await asyncio.start_server(serve_command, "127.0.0.1", 0)
        port = cmd.sockets[0].getsockname()[1]
        try:
            stream = await asyncio.start_server(serve_stream, "127.0.0.1", port + 1)
        except OSError:
            cmd.close()
            pytest.skip("the port after the command port is taken")
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        session = LiveSession(lambda: HyperionClient("127.0.0.1", port), pipe, FixedDepth(DEPTH))
        await session.run(0.8)
        cmd.close()
        stream.close()
        return session

    session = asyncio.run(main())
    # frames before the out-of-step header, then a reconnection that delivers the whole burst again
    assert len(connections) >= 2 and session.reconnects >= 1
    assert session.bad_frames >= 2 and session.processing_errors == 0
    assert session.shapes == session.samples >= 200 + 400


def test_sm130_session_with_lost_peaks(needle):
    src = ScenarioSource(needle, Scenario.steady(DEPTH, lost_peak_probability=0.05, noise_nm=2e-4, seed=3))

    async def main():
        pipe = ShapePipeline(needle, reference_nm=src.reference_nm)
        pipe.warm_up(DEPTH)
        shapes = []
        async with SM130Simulator(src, rate_hz=1000) as sim:
            session = LiveSession(lambda: SM130Client("127.0.0.1", sim.port), pipe, FixedDepth(DEPTH), on_shape=shapes.append)
            await session.run(0.8)
        return session, shapes

    session, shapes = asyncio.run(main())
    assert session.shapes == session.samples > 400
    lost = [s for s in shapes if "lost_peaks" in s.flags]
    # P(some of 9 peaks lost) = 1 - 0.95**9 = 37 %
    assert 0.25 < len(lost) / len(shapes) < 0.5
    for s in lost:
        complete = np.isfinite(s.curvatures).all(axis=1)
        if complete.any():  # an AA left is enough for a shape
            assert s.result is not None and set(s.result.aa_index.tolist()) == set(np.flatnonzero(complete).tolist())
        else:
            assert s.result is None and "estimation_failed" in s.flags
    truth = src.solve(DEPTH)[1].tip_mm
    assert np.median([np.linalg.norm(s.tip_mm - truth) for s in shapes if s.result is not None]) < 0.2


def test_live_cli_rejects_bad_arguments(tmp_path, capsys):
    from needleshape.needle import example_needle_path

    assert cli_main(["live", "--interrogator", "ftp://x", "--needle", str(example_needle_path()), "--depth", "90"]) == 2
    assert "unknown interrogator protocol" in capsys.readouterr().err
    bogus = tmp_path / "x.h5"
    bogus.write_text("not hdf5")
    assert cli_main(["replay", str(bogus)]) == 2
    assert "not an HDF5 recording" in capsys.readouterr().err
    scen = tmp_path / "s.json"
    scen.write_text('{"keyframes": [[0, 10]], "warp": 9}')
    with pytest.raises(InputFileError, match="unknown scenario keys"):
        Scenario.from_file(scen)


def test_udp_depth_source():
    import socket

    port = free_ports()

    async def main():
        src = StreamDepth(f"udp://127.0.0.1:{port}")
        task = asyncio.create_task(src.run())
        await asyncio.sleep(0.1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b'{"depth_mm": 33.5}\n{"depth_mm": 34.0, "theta0_deg": 2}', ("127.0.0.1", port))
            s.sendto(b"junk", ("127.0.0.1", port))
        for _ in range(50):
            await asyncio.sleep(0.02)
            if src.messages == 2 and src.bad_messages == 1:
                break
        task.cancel()
        return src

    src = asyncio.run(main())
    assert src.messages == 2 and src.bad_messages == 1
    assert src.read(0.0) == DepthReading(34.0, 2.0, False)


def test_zmq_publishing(needle, source):
    zmq = pytest.importorskip("zmq")
    from needleshape.live.server import ZmqPublisher

    port = free_ports()
    pub = ZmqPublisher(f"tcp://127.0.0.1:{port}")
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt_string(zmq.SUBSCRIBE, "")
    sub.connect(f"tcp://127.0.0.1:{port}")

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, FixedDepth(DEPTH), zmq=pub)
            await session.run(0.8)
        return session

    session = asyncio.run(main())
    got = []
    while sub.poll(100):
        got.append(json.loads(sub.recv_string()))
    sub.close(linger=0)
    shapes = [m for m in got if m["type"] == "shape"]
    assert len(shapes) > 100 and any(m["type"] == "status" for m in got)
    assert shapes[-1]["index"] <= session.shapes and len(shapes[-1]["points_mm"]) == 61


def test_cli_simulator_live_and_replay_end_to_end(tmp_path):
    import subprocess
    import sys

    from needleshape.needle import example_needle_path

    port = free_ports(3)
    web = free_ports()
    ref, rec = tmp_path / "ref.txt", tmp_path / "run.h5"
    sim = subprocess.Popen([sys.executable, "-m", "needleshape", "simulate-interrogator", "--port", str(port),
                            "--depth", "80", "--write-reference", str(ref), "--duration", "20"],
                           stdout=subprocess.PIPE, text=True)
    try:
        line = sim.stdout.readline()
        assert f"127.0.0.1:{port}" in line and f"tcp://127.0.0.1:{port + 2}" in line
        live = subprocess.run([sys.executable, "-m", "needleshape", "live", "--interrogator", f"hyperion://127.0.0.1:{port}",
                               "--needle", str(example_needle_path()), "--reference", str(ref),
                               "--depth-source", f"tcp://127.0.0.1:{port + 2}", "--serve", f"127.0.0.1:{web}",
                               "--record", str(rec), "--duration", "3"], check=False, capture_output=True, text=True, timeout=60)
    finally:
        sim.terminate()
        sim.wait(10)
    assert live.returncode == 0, live.stderr
    assert "0 bad frames" in live.stderr and f"recorded to {rec}" in live.stderr
    # the terminal says what happened to the link (a status line comes every 5 s by default: not in 3 s)
    assert f"connecting to hyperion://127.0.0.1:{port}" in live.stderr
    assert f"connected to hyperion://127.0.0.1:{port}" in live.stderr
    depths = []
    result = replay(rec, on_shape=lambda s: depths.append(s.depth_mm))
    assert result.n_shapes == len(depths) > 500, live.stderr
    assert result.max_tip_difference_mm < 1e-9
    assert set(depths) == {80.0}
    assert fbg.read_recording(ref, 3, 3).wavelengths_nm.shape == (1, 3, 3)


def test_tissue_and_rotations_match_the_tissue_module(needle, source, tmp_path):
    tm = pytest.importorskip("needleshape.tissue")
    tissue = tm.preset("soft-hard-jig")
    rotations = tm.parse_rotations("50:180")
    wl = source.clean_wavelengths(0.0)
    curv = fbg.curvatures(needle, wl, source.reference_nm)
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm, tissue=tissue, rotations=rotations,
                         method="lie-group")
    shape = pipe.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH))
    ref = tm.estimate_in_tissue(needle, curv, DEPTH, tissue, rotations=rotations)
    assert np.allclose(shape.result.kappa_c, tissue.kappa_c)  # fixed at the layers' values
    assert np.linalg.norm(shape.tip_mm - ref.tip_mm) < 1e-6
    # the settings survive a recording: replay gives the same shapes
    path = tmp_path / "tissue.h5"
    rec = Recorder(path, needle, pipe.config(), n_eta=pipe.n_eta)
    pipe2 = ShapePipeline.from_config(needle, pipe.config())
    for i in range(5):
        f = PeakFrame.from_channels(list(wl), 0.001 * i)
        s = pipe2.process(f, DepthReading(DEPTH + i))
        rec.add_sample(f, DepthReading(DEPTH + i), 0.0, False)
        rec.add_shape(s)
    rec.close()
    out = replay(path)
    assert out.n_shapes == out.n_compared == 5 and out.max_tip_difference_mm < 1e-9
    with h5py.File(path) as f:
        assert f["shapes/eta"].shape == (5, 3 + tissue.n_layers)


def test_reference_captured_at_start_and_on_command_then_insertion(needle, tmp_path):
    """No reference given: the first samples (needle outside the tissue, straight) are averaged; a
    client asks for a new capture over the WebSocket; then the stage pushes the needle in."""
    src = ScenarioSource(needle, Scenario.steady(5.0, noise_nm=2e-4, temperature_drift_nm_per_s=0.01, seed=2))
    path = tmp_path / "capture.h5"
    statuses = []

    async def main():
        pipe = ShapePipeline(needle, reference_samples=150)
        pipe.warm_up(DEPTH)
        server = ShapeServer("127.0.0.1", 0)
        async with HyperionSimulator(src, rate_hz=1000, stage_port=0) as sim:
            depth = StreamDepth(f"tcp://127.0.0.1:{sim.stage_port}")
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, depth, server=server,
                                  recorder=Recorder(path, needle, pipe.config(), n_eta=pipe.n_eta))
            task = asyncio.create_task(session.run(2.2))
            await asyncio.sleep(0.5)
            first_reference = pipe.reference_nm.copy()
            async with websockets.connect(f"ws://127.0.0.1:{server.port}/shapes?max_hz=5", max_queue=None) as ws:
                await ws.send(json.dumps({"command": "capture_reference", "n_samples": 100, "token": server.token}))
                for _ in range(40):
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
                    if msg["type"] == "status":
                        statuses.append(msg["reference"])
                    if "capturing" in statuses and statuses[-1] == "ready":
                        break
            sim.set_depth(DEPTH)
            await task
        return session, first_reference

    session, first_reference = asyncio.run(main())
    assert statuses.count("capturing") >= 1 and statuses[-1] == "ready"
    # the drift (0.01 nm/s) between the two captures shows that the second one replaced the first
    change = np.abs(session.pipeline.reference_nm - first_reference)
    assert 1e-3 < change.min() and change.max() < 0.03
    last = session.last_shape
    assert last.depth_mm == DEPTH and not last.flags
    truth = src.solve(DEPTH)[1].tip_mm
    assert np.linalg.norm(last.tip_mm - truth) < 0.3  # a reference from noisy, drifting samples
    with h5py.File(path) as f:
        events = [json.loads(e) for e in f["events"].asstr()[:]]
        assert f["references"].shape[0] == 2
    assert [e["event"] for e in events].count("reference_ready") == 2
    assert any(e["event"] == "capture_reference" and e["n_samples"] == 100 for e in events)
    assert replay(path).max_tip_difference_mm < 1e-9


def test_silent_link_is_reopened(needle, source):
    """An instrument that stops sending without closing (a pulled cable) is reconnected."""

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, FixedDepth(DEPTH),
                                  reconnect_after_s=0.6)
            task = asyncio.create_task(session.run(2.0))
            await asyncio.sleep(0.4)
            sim.streaming = False  # the instrument goes quiet but keeps the connection open
            await asyncio.sleep(0.9)
            quiet = session.shapes
            await task
        return session, quiet

    session, quiet = asyncio.run(main())
    # the new connection enables streaming again (the client always does), so shapes resume (about 700 in the
    # 0.7 s left on a quiet machine; a loaded one computes fewer, which is the benchmarks' business)
    assert session.reconnects == 1 and session.shapes > quiet + 50
    assert any("no data" in e for e in session.connection_errors)


# -- the WebSocket server under hostile clients ----------------------------------------------------------
def _token_of(page: str) -> str:
    import re

    return re.search(r'<meta name="needleshape-token" content="([^"]+)">', page).group(1)


async def _http_get(port: int, path: str = "/", host: str | None = None) -> tuple[int, str]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: {host or f'127.0.0.1:{port}'}\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    data = await reader.read()
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body.decode("utf-8", "replace")


async def _refused_status(url: str, **kwargs) -> int | None:
    """The HTTP status a WebSocket handshake is refused with (None: accepted)."""
    try:
        async with websockets.connect(url, **kwargs):
            return None
    except websockets.InvalidStatus as exc:
        return exc.response.status_code


def test_server_refuses_foreign_origins_and_rebound_host_names(needle, source):
    async def main():
        server = ShapeServer("127.0.0.1", 0, allow_origins=["http://dashboard.lab:8080"])
        await server.start()
        port = server.port
        url = f"ws://127.0.0.1:{port}/shapes"
        try:
            verdicts = {
                "no origin (a program)": await _refused_status(url),
                "own page": await _refused_status(url, origin=f"http://127.0.0.1:{port}"),
                "own page by name": await _refused_status(f"ws://localhost:{port}/shapes", origin=f"http://localhost:{port}"),
                "allowed dashboard": await _refused_status(url, origin="http://dashboard.lab:8080"),
                "foreign page": await _refused_status(url, origin="http://evil.example"),
                "own host, other port": await _refused_status(url, origin=f"http://127.0.0.1:{port + 1}"),
                "null origin": await _refused_status(url, origin="null"),
                # DNS rebinding: evil.example resolves to 127.0.0.1, the browser names it in Host and Origin
                "rebound name": await _refused_status(url, origin=f"http://evil.example:{port}",
                                                      additional_headers={"Host": f"evil.example:{port}"}),
            }
            page_ok = await _http_get(port)
            page_rebound = await _http_get(port, host=f"evil.example:{port}")
        finally:
            await server.stop()
        return verdicts, page_ok, page_rebound, server

    verdicts, (status_ok, page), (status_rebound, body_rebound), server = asyncio.run(main())
    assert verdicts == {"no origin (a program)": None, "own page": None, "own page by name": None,
                        "allowed dashboard": None, "foreign page": 403, "own host, other port": 403,
                        "null origin": 403, "rebound name": 403}
    assert status_ok == 200 and _token_of(page) == server.token
    assert status_rebound == 403 and server.token not in body_rebound  # a rebinding page never sees the token
    assert server.refused["origin"] == 3 and server.refused["host"] == 2


def test_commands_need_the_token_and_valid_fields(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)

    async def main():
        server = ShapeServer("127.0.0.1", 0)
        session = LiveSession(lambda: None, pipe, FixedDepth(DEPTH), server=server)
        await server.start()
        replies = {}
        try:
            _, page = await _http_get(server.port)
            token = _token_of(page)
            async with websockets.connect(f"ws://127.0.0.1:{server.port}/shapes") as ws:
                async def ask(name, message):
                    await ws.send(message if isinstance(message, str) else json.dumps(message))
                    replies[name] = (json.loads(await asyncio.wait_for(ws.recv(), 2.0)), session._pending_capture)

                await ask("no token", {"command": "capture_reference"})
                wrong = token[:-1] + ("y" if token.endswith("x") else "x")  # never the token itself
                await ask("wrong token", {"command": "capture_reference", "token": wrong})
                await ask("token not a string", {"command": "capture_reference", "token": 1})
                await ask("huge n", {"command": "capture_reference", "n_samples": 1e12, "token": token})
                await ask("zero n", {"command": "capture_reference", "n_samples": 0, "token": token})
                await ask("bool n", {"command": "capture_reference", "n_samples": True, "token": token})
                await ask("text n", {"command": "capture_reference", "n_samples": "100", "token": token})
                await ask("fractional n", {"command": "capture_reference", "n_samples": 10.5, "token": token})
                await ask("unknown field", {"command": "capture_reference", "depth": 3, "token": token})
                await ask("unknown command", {"command": "shutdown", "token": token})
                await ask("not an object", "[1, 2]")
                await ask("not JSON", "capture_reference")
                await ask("NaN", '{"command": "capture_reference", "n_samples": NaN, "token": "%s"}' % token)
                await ask("deep", "[" * 2000 + "]" * 2000)
                await ask("good", {"command": "capture_reference", "n_samples": 150, "token": token})
                await ask("default n", {"command": "capture_reference", "token": token})
                try:  # past the 4 KiB limit of a client message: the server hangs up
                    await ws.send(json.dumps({"command": "capture_reference", "pad": "x" * 10_000, "token": token}))
                    await asyncio.wait_for(ws.recv(), 2.0)
                    too_big = "answered"
                except websockets.ConnectionClosed as exc:
                    too_big = exc.rcvd.code if exc.rcvd else "closed"
        finally:
            await server.stop()
        return replies, server, too_big

    replies, server, too_big = asyncio.run(main())
    for name, (reply, pending) in replies.items():
        if name in ("good", "default n"):
            assert reply == {"type": "reply", "command": "capture_reference", "ok": True}, name
        else:
            assert reply["type"] == "error" and reply["message"], name
    assert all(pending is None for name, (_, pending) in replies.items() if name not in ("good", "default n"))
    assert replies["good"][1] == 150 and replies["default n"][1] == pipe.reference_samples
    assert "token" in replies["no token"][0]["message"] and "token" in replies["wrong token"][0]["message"]
    assert "1..60000" in replies["huge n"][0]["message"]
    assert server.rejected_commands == len(replies) - 2 and server.commands == 2
    assert too_big == 1009  # message too big


def test_read_only_server_and_command_rate(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)

    async def main():
        server = ShapeServer("127.0.0.1", 0, allow_commands=False)
        session = LiveSession(lambda: None, pipe, FixedDepth(DEPTH), server=server)
        await server.start()
        try:
            async with websockets.connect(f"ws://127.0.0.1:{server.port}/shapes") as ws:
                await ws.send(json.dumps({"command": "capture_reference", "token": server.token}))
                read_only = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
            server.allow_commands = True
            async with websockets.connect(f"ws://127.0.0.1:{server.port}/shapes") as ws:
                for _ in range(30):  # a burst past 20 commands per second
                    await ws.send(json.dumps({"command": "capture_reference", "token": server.token}))
                burst = [json.loads(await asyncio.wait_for(ws.recv(), 2.0)) for _ in range(30)]
        finally:
            await server.stop()
        return read_only, burst, session

    read_only, burst, session = asyncio.run(main())
    assert read_only["type"] == "error" and "read-only" in read_only["message"]
    assert [m["type"] for m in burst].count("reply") == 20
    assert all("too many commands" in m["message"] for m in burst if m["type"] == "error")


def test_client_limit(needle, source):
    async def main():
        server = ShapeServer("127.0.0.1", 0, max_clients=2)
        await server.start()
        url = f"ws://127.0.0.1:{server.port}/shapes"
        try:
            async with websockets.connect(url), websockets.connect(url):
                await asyncio.sleep(0.05)
                third = await _refused_status(url)
            await asyncio.sleep(0.05)
            after = await _refused_status(url)  # room again once they left
        finally:
            await server.stop()
        return third, after

    assert asyncio.run(main()) == (503, None)


def test_a_client_that_does_not_read_is_dropped_and_the_others_keep_up(needle, source):
    """One client completes the handshake, asks for the biggest messages and never reads; a second
    one reads every shape. The first is dropped within a few seconds, the server never buffers more
    than its limit for it, and the second one sees every shape in order."""
    import base64
    import os

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        server = ShapeServer("127.0.0.1", 0, max_buffer_bytes=256 << 10, slow_client_timeout_s=0.5)
        most_buffered = 0

        def watch(_shape):
            nonlocal most_buffered
            for c in list(server._subscribers):
                if c.transport is not None:
                    most_buffered = max(most_buffered, c.transport.get_write_buffer_size())

        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, FixedDepth(DEPTH),
                                  server=server, on_shape=watch)
            task = asyncio.create_task(session.run(3.0))
            await asyncio.sleep(0.2)
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            key = base64.b64encode(os.urandom(16)).decode()
            writer.write((f"GET /shapes?points=1001&curvature=1 HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
                          f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                          "Sec-WebSocket-Version: 13\r\n\r\n").encode())
            await writer.drain()
            handshake = await reader.readuntil(b"\r\n\r\n")
            writer.transport.pause_reading()  # and never read again
            import socket as _socket

            writer.get_extra_info("socket").setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF, 4096)
            got = []
            async with websockets.connect(f"ws://127.0.0.1:{server.port}/shapes?max_hz=200", max_queue=None) as ws:
                t_end = time.perf_counter() + 2.2
                while time.perf_counter() < t_end:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
                    if msg["type"] == "shape":
                        got.append(msg["index"])
            session.stop()
            await task
            writer.close()
        return server, handshake, got, most_buffered, session

    server, handshake, got, most_buffered, session = asyncio.run(main())
    assert handshake.startswith(b"HTTP/1.1 101")
    assert server.dropped_clients == 1
    assert most_buffered < (256 << 10) + 200_000  # the limit, plus at most a turn of the loop's messages
    assert len(got) > 50 and np.all(np.diff(got) > 0)  # the reader kept getting shapes, in order
    assert session.shapes == session.samples


# -- hostile inputs: the depth stage, options, frames ------------------------------------------------------
HOSTILE_DEPTH_LINES = [
    b'{"depth_mm": 50.0, "pad": "' + b"x" * 5000 + b'"}',   # too long
    b"x" * 200_000,                                        # far too long, no newline for a while
    b'{"depth_mm": 1e400}',                                # overflows to inf
    b'{"depth_mm": ' + b"9" * 400 + b"}",                  # a 400-digit integer
    b"[" * 500 + b"]" * 500,                               # nested (within the line limit)
    b'{"depth_mm": {"depth_mm": 3}}',
    b'{"depth_mm": 50.0, "theta0_deg": NaN}',              # NaN theta0
    b'{"depth_mm": NaN}',
    b'{"depth_mm": Infinity}',
    b'{"depth_mm": true}',
    b'{"depth_mm": "50"}',
    b'{"depth_mm": 50.0, "theta0_deg": 1e300}',
    b'{"depth_mm": -1}',
    b'{"depth_mm": 50.0, "theta0_deg": "x"}',
    b"\xff\xfe\x00garbage",
    b"null",
]


def test_stream_depth_rejects_each_bad_line_and_stays_alive():
    async def main():
        async def serve(reader, writer):
            writer.write(b'{"depth_mm": 40.0}\n')
            for line in HOSTILE_DEPTH_LINES:
                writer.write(line + b"\n")
            writer.write(b'{"depth_mm": 42.0, "theta0_deg": 5}\n')
            await writer.drain()
            await asyncio.sleep(5)

        stage = await asyncio.start_server(serve, "127.0.0.1", 0)
        src = StreamDepth(f"tcp://127.0.0.1:{stage.sockets[0].getsockname()[1]}")
        task = asyncio.create_task(src.run())
        for _ in range(200):
            await asyncio.sleep(0.01)
            if src.messages == 2:
                break
        alive = not task.done()
        task.cancel()
        stage.close()
        return src, alive

    src, alive = asyncio.run(main())
    assert alive and src.messages == 2 and src.bad_messages == len(HOSTILE_DEPTH_LINES)
    assert src.read(0.0) == DepthReading(42.0, 5.0, False)  # the good line after them was taken


def test_hostile_depth_lines_never_reach_the_shape(needle, source):
    """Each hostile line fed directly: rejected, the held depth unchanged, the shape made with it."""
    s = StreamDepth("udp://127.0.0.1:9")
    s.feed(b'{"depth_mm": 90.0}')
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    wl = list(source.clean_wavelengths(0.0))
    for i, line in enumerate(HOSTILE_DEPTH_LINES):
        s.feed(line)
        shape = pipe.process(PeakFrame.from_channels(wl, i * 1e-3), s.read(0.0))
        assert shape.flags == () and np.isfinite(shape.tip_mm).all() and shape.depth_mm == 90.0
    assert s.bad_messages == len(HOSTILE_DEPTH_LINES) and s.last_rejection


def test_live_cli_bounds_its_options(tmp_path, capsys):
    from needleshape.needle import example_needle_path

    base = ["live", "--needle", str(example_needle_path()), "--depth", "90", "--serve", "none"]
    cases = {
        ("--interrogator", "hyperion://[::1"): "not a valid URL",
        ("--interrogator", "hyperion://127.0.0.1:99999"): "not a valid URL",
        ("--interrogator", "hyperion://127.0.0.1:0"): "port 0",
        ("--interrogator", "hyperion://127.0.0.1/x?y"): "without path",
        ("--stale-after", "-1"): "--stale-after",
        ("--stale-after", "nan"): "--stale-after",
        ("--stale-after", "1e9"): "--stale-after",
        ("--reference-samples", "100000000"): "--reference-samples",
        ("--reference-samples", "0"): "--reference-samples",
        ("--max-clients", "0"): "--max-clients",
        ("--status-every", "nan"): "--status-every",
        ("--depth-resolution", "nan"): "--depth-resolution",
        ("--allow-origin", "evil"): "not an origin",
        ("--entry-stiffness", "3000", "--method", "lie-group"): "--entry-stiffness is the bayesian method's",
        ("--theta0-sd", "0.5", "--method", "lie-group"): "--theta0-sd widens the bayesian method's error bar",
        ("--error-bar-scale", "2", "--method", "lie-group"): "--error-bar-scale scales the bayesian method's error bar",
    }
    for extra, expected in cases.items():
        args = list(base) + list(extra)
        if extra[0] != "--interrogator":
            args += ["--interrogator", "hyperion://127.0.0.1:9"]
        if extra[0] == "--allow-origin":
            args[args.index("--serve") + 1] = "127.0.0.1:0"
        assert cli_main(args) == 2, extra
        err = capsys.readouterr().err
        assert expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, (extra, err)
    # --reference-samples 1e20 is not an integer, --theta0 takes a bounded number or fit-theta0's file:
    # argparse says so in one line
    for extra in (["--reference-samples", "1e20"], ["--theta0", "nan"], ["--theta0", "inf"], ["--theta0", "4000"],
                  ["--theta0", str(tmp_path / "no-theta0.json")],
                  *(["--error-bar-scale", bad] for bad in ("0", "-1", "nan", "101", "abc"))):
        with pytest.raises(SystemExit) as exc:
            cli_main(base + ["--interrogator", "hyperion://127.0.0.1:9", *extra])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, (extra, err)
    depth_too_deep = ["live", "--needle", str(example_needle_path()), "--depth", "500", "--serve", "none",
                      "--interrogator", "hyperion://127.0.0.1:9"]
    assert cli_main(depth_too_deep) == 2 and "--depth" in capsys.readouterr().err


def test_no_nan_shape_is_ever_published_unflagged(needle, source, monkeypatch):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    wl = list(source.clean_wavelengths(0.0))
    with pytest.raises(NeedleShapeError, match="theta0"):
        ShapePipeline(needle, reference_nm=source.reference_nm, theta0_deg=float("nan"))
    with pytest.raises(NeedleShapeError, match="theta0"):
        FixedDepth(90.0, float("nan"))
    for depth in (DepthReading(DEPTH, float("nan")), DepthReading(DEPTH, float("inf")), DepthReading(float("nan")),
                  DepthReading(float("inf")), DepthReading(-5.0)):
        shape = pipe.process(PeakFrame.from_channels(wl, 0.0), depth)
        assert "estimation_failed" in shape.flags and shape.result is None, depth
        assert np.isnan(shape.tip_mm).all()
    # a fit that comes back non-finite (whatever the cause) is an estimation failure
    good = pipe.process(PeakFrame.from_channels(wl, 0.001), DepthReading(DEPTH))
    assert good.flags == ()
    real_update = pipe.estimator.update

    def nan_update(curv, depth_mm):
        r = real_update(curv, depth_mm)
        r.positions_mm[-1, 0] = np.nan
        return r

    monkeypatch.setattr(pipe.estimator, "update", nan_update)
    bad = pipe.process(PeakFrame.from_channels(wl, 0.002), DepthReading(DEPTH))
    assert "estimation_failed" in bad.flags and bad.result is None and "non-finite" in bad.message
    from needleshape.live.server import encode_shape, shape_message

    assert shape_message(bad)["tip_mm"] is None and "NaN" not in encode_shape(bad)
    monkeypatch.undo()
    assert pipe.process(PeakFrame.from_channels(wl, 0.003), DepthReading(DEPTH)).flags == ()  # and it recovers


def _no_constant(name):
    raise AssertionError(f"{name} in a published message")


def test_random_frames_never_give_an_unflagged_non_finite_shape(needle, source):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from needleshape.live.server import encode_shape

    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    base = source.clean_wavelengths(0.0)
    values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1.0, 1.0),
                       st.sampled_from([0.0, 1e308, -1e308, 5e-324]))

    @settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(st.tuples(st.integers(0, 2), st.integers(0, 2), values), max_size=4),
           st.lists(st.integers(0, 2), max_size=2), st.floats(allow_nan=True, allow_infinity=True))
    def check(changes, dropped, depth):
        wl = base.copy()
        for c, a, v in changes:
            wl[c, a] = v if abs(v) > 1.0 or not np.isfinite(v) else wl[c, a] + v
        peaks = [np.delete(wl[c], [a for a in dropped[:1]]) if c in dropped else wl[c] for c in range(3)]
        shape = pipe.process(PeakFrame.from_channels(peaks, 0.0), DepthReading(depth))
        if shape.result is not None:
            assert np.isfinite(shape.tip_mm).all() and np.isfinite(shape.result.positions_mm).all()
        else:
            assert "estimation_failed" in shape.flags
        json.loads(encode_shape(shape), parse_constant=_no_constant)  # strict JSON: no NaN, no Infinity

    check()


def _corrupted_stream_verdicts(needle, protocol: str, n_frames: int = 3000, seed: int = 7):
    """Frames of a noisy, drifting insertion, 1 % of them with one byte changed, parsed as the client
    parses them and processed; returns counts and the tip errors of the corrupted frames accepted
    with flags 0 (against the same frame uncorrupted)."""
    from needleshape.interrogators import sm130

    src = ScenarioSource(needle, Scenario(keyframes=((0.0, 85.0), (3.0, 95.0)), noise_nm=2e-4,
                                          temperature_drift_nm_per_s=1e-3, seed=seed))
    rng = np.random.default_rng(seed)
    live = ShapePipeline(needle, reference_nm=src.reference_nm)
    clean = ShapePipeline(needle, reference_nm=src.reference_nm, max_jump_nm=None)
    counts = {"corrupted": 0, "framing": 0, "protocol": 0, "flagged": 0, "accepted": 0}
    errors = []
    for k in range(n_frames):
        t = k * 1e-3
        frame = PeakFrame.from_channels(src.peaks(t), 1000.0 + t)
        depth = DepthReading(float(src.depth_mm(t)))
        if protocol == "hyperion":
            data = bytearray(hyperion.encode_response(hyperion.encode_peaks(frame, 1)))
        else:
            data = bytearray(sm130.encode_reply(sm130.encode_data(frame, 1)))
        corrupt = rng.random() < 0.01
        if corrupt:
            counts["corrupted"] += 1
            i = int(rng.integers(len(data)))
            data[i] = (data[i] + int(rng.integers(1, 256))) % 256
        reference = clean.process(frame, depth)
        try:
            if protocol == "hyperion":
                status, _, msg_len, content_len = struct.unpack_from("<BBHI", data)
                if 8 + msg_len + content_len != len(data) or content_len > hyperion.MAX_CONTENT_BYTES:
                    raise ConnectionError("out of step")  # the client reconnects: the frame is not used
                if status != 0:
                    raise ValueError("status")
                got = hyperion.decode_peaks(bytes(data[8 + msg_len:]))
            else:
                try:
                    n = int(bytes(data[:10]).decode("ascii").strip())
                except (UnicodeDecodeError, ValueError):
                    raise ConnectionError("prefix") from None
                if n != len(data) - 10:
                    raise ConnectionError("out of step")
                got = sm130.decode_data(bytes(data[10:]))
        except ConnectionError:
            counts["framing"] += 1
            continue
        except (ValueError, hyperion.InterrogatorProtocolError, sm130.SM130Error):
            counts["protocol"] += 1
            continue
        shape = live.process(got, depth)
        if not corrupt:
            continue
        if shape.flags:
            counts["flagged"] += 1
        else:
            counts["accepted"] += 1
            errors.append(float(np.linalg.norm(shape.tip_mm - reference.tip_mm)))
    return counts, np.array(errors), live


@pytest.mark.parametrize("protocol", ["hyperion", "sm130"])
def test_corrupted_frames_are_never_accepted_with_a_wrong_tip(needle, protocol):
    counts, errors, live = _corrupted_stream_verdicts(needle, protocol)
    assert counts["corrupted"] > 15
    assert sum(v for k, v in counts.items() if k != "corrupted") == counts["corrupted"]
    # what got through unflagged is a byte that hardly moved a peak (its low-order bytes)
    assert errors.size == counts["accepted"]
    assert errors.size == 0 or errors.max() < 0.25, errors  # MAX_JUMP_NM x the most sensitive grating
    # and the clean frames were not flagged: nearly every flag is a corrupted frame (plus the one
    # after it at most)
    assert live.implausible_samples <= 2 * (counts["flagged"] + counts["accepted"]) + 2


def test_a_frame_with_thousands_of_peaks_is_left_out_cheaply(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    wl = source.clean_wavelengths(0.0)
    pipe.process(PeakFrame.from_channels(list(wl), 0.0), DepthReading(DEPTH))
    # 3 x 32,767 peaks, the most the counts can say: each channel's true peaks buried in them
    flood = [np.r_[wl[c], np.linspace(1500, 1600, 32_767 - 3)] for c in range(3)]
    content = hyperion.encode_peaks(PeakFrame.from_channels(flood, 1.0), 1)
    frame = hyperion.decode_peaks(content)
    assert frame.counts.tolist() == [32_767] * 3
    shape = pipe.process(frame, DepthReading(DEPTH))
    assert "implausible" in shape.flags and "estimation_failed" in shape.flags and shape.result is None
    assert "32767 peaks" in shape.message
    # a single channel flooded: that channel's gratings are left out, the frame is not accepted as is
    one = [flood[0], wl[1], wl[2]]
    shape = pipe.process(PeakFrame.from_channels(one, 1.001), DepthReading(DEPTH))
    assert "implausible" in shape.flags and shape.result is None
    assert pipe.process(PeakFrame.from_channels(list(wl), 1.002), DepthReading(DEPTH)).flags == ()


def test_jump_check_flags_a_spike_and_follows_a_real_step(needle, source):
    pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
    wl = source.clean_wavelengths(0.0)
    f = lambda w, t: PeakFrame.from_channels(list(w), t)  # noqa: E731
    assert pipe.process(f(wl, 0.0), DepthReading(DEPTH)).flags == ()
    spike = wl.copy()
    spike[0, 2] += 0.2
    s = pipe.process(f(spike, 0.001), DepthReading(DEPTH))
    assert s.flags == ("implausible",) and 2 not in s.result.aa_index.tolist() and "channel 1, AA 3" in s.message
    assert pipe.process(f(wl, 0.002), DepthReading(DEPTH)).flags == ()  # the spike is over
    # a real step (the needle moved, the stage jumped): held for confirm_samples - 1 samples, then followed
    step = source.clean_wavelengths(0.0) + np.array([0.1, -0.05, -0.05])[:, None]
    flags = [pipe.process(f(step, 0.003 + i * 1e-3), DepthReading(DEPTH)).flags for i in range(4)]
    assert all("implausible" in fl for fl in flags[:2]) and flags[2:] == [(), ()]
    assert pipe.implausible_samples == 3


def test_live_says_on_the_terminal_when_it_cannot_reach_the_interrogator_and_its_status():
    import subprocess
    import sys

    from needleshape.needle import example_needle_path

    port = free_ports()  # nothing listens there
    live = subprocess.run([sys.executable, "-m", "needleshape", "live", "--interrogator", f"hyperion://127.0.0.1:{port}",
                           "--needle", str(example_needle_path()), "--depth", "90", "--serve", "none",
                           "--duration", "2.5", "--status-every", "0.8"],
                          check=False, capture_output=True, text=True, timeout=60)
    assert live.returncode == 0, live.stderr
    lines = live.stderr.splitlines()
    assert lines[0] == f"needleshape live: connecting to hyperion://127.0.0.1:{port}"
    retries = [ln for ln in lines if "retrying in" in ln]
    assert retries and "ConnectionRefusedError" in retries[0] and "retrying in 0.1 s" in retries[0]
    # the backoff doubles: each new delay is said once
    delays = [float(ln.rsplit("retrying in ", 1)[1].split()[0]) for ln in retries]
    assert delays == sorted(delays) and len(set(delays)) == len(delays)
    status = [ln for ln in lines if "samples/s" in ln]
    assert status and "0 samples/s" in status[0] and "STALE" in status[0] and "rejected:" in status[0]
    assert "Traceback" not in live.stderr


def test_console_reports_state_changes_and_a_status_line(needle, source):
    import io

    from needleshape.cli.live import _Console

    out = io.StringIO()
    console = _Console("hyperion://x", out)
    for kind, detail in [("connecting", {}), ("retrying", {"delay_s": 0.1, "reason": "refused"}),
                         ("retrying", {"delay_s": 0.1, "reason": "refused"}),  # unchanged: not repeated
                         ("connected", {}), ("stale", {"silent_s": 0.5}), ("disconnected", {"reason": "reset"}),
                         ("capture_reference", {"n_samples": 200}), ("reference_ready", {})]:
        console.on_event(kind, detail)
    said = out.getvalue().splitlines()
    assert said == ["needleshape live: connecting to hyperion://x",
                    "needleshape live: no link to hyperion://x (refused); retrying in 0.1 s",
                    "needleshape live: connected to hyperion://x",
                    "needleshape live: no data from hyperion://x for 0.50 s: shapes are stale",
                    "needleshape live: lost hyperion://x (reset)",
                    "needleshape live: capturing a reference over the next 200 samples (needle straight, unloaded)",
                    "needleshape live: reference ready"]

    async def main():
        pipe = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipe.warm_up(DEPTH)
        async with HyperionSimulator(source, rate_hz=1000) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipe, FixedDepth(DEPTH),
                                  server=ShapeServer("127.0.0.1", 0))
            task = asyncio.create_task(session.run(1.0))
            await asyncio.sleep(0.5)
            console.status_line(session)  # the first interval
            await asyncio.sleep(0.4)
            line = console.status_line(session)
            await task
        return line

    line = asyncio.run(main())
    rate = float(line.split(" samples/s")[0])
    assert 300 < rate < 1500 and "p99" in line and "0 without a shape" in line and "live" in line
    assert "0 clients, 0 dropped, 0 commands refused" in line


def test_latency_settings_apply_while_sessions_run_and_are_restored():
    import gc
    import sys

    from needleshape.live import session as live_session

    before = sys.getswitchinterval()
    assert gc.get_freeze_count() == 0
    with live_session.latency_settings():
        assert sys.getswitchinterval() == min(before, live_session.SWITCH_INTERVAL_S)
        assert gc.get_freeze_count() > 0 and gc.isenabled()
        with live_session.latency_settings():  # a second session in the same process
            pass
        assert sys.getswitchinterval() == min(before, live_session.SWITCH_INTERVAL_S)  # the first still runs
        assert gc.get_freeze_count() > 0
    assert sys.getswitchinterval() == before and gc.get_freeze_count() == 0
    with pytest.raises(RuntimeError):
        with live_session.latency_settings():
            raise RuntimeError("a session that fails")
    assert sys.getswitchinterval() == before and gc.get_freeze_count() == 0


def test_server_writes_an_old_shape_at_once_and_a_fresh_one_on_the_loops_turn(monkeypatch):
    from needleshape.live import server as live_server

    srv = ShapeServer("127.0.0.1", 0)
    flushed, scheduled = [], []
    monkeypatch.setattr(srv, "_flush", lambda: flushed.append(len(srv._pending)) or srv._pending.clear())
    monkeypatch.setattr(srv, "_schedule_flush", lambda: scheduled.append(len(srv._pending)))
    monkeypatch.setattr(srv, "_can_send", lambda *a: True)
    monkeypatch.setattr(srv, "_queue", lambda *a: True)
    monkeypatch.setattr(live_server, "encode_shape", lambda *a: "{}")

    class Sub:
        last_sent, min_interval_s, kind = -1e9, 0.0, (None, True)

    srv._subscribers = {object(): Sub()}

    class Shape:
        def __init__(self, age_s):
            self.receipt_s = time.perf_counter() - age_s

    srv.publish(Shape(0.0))  # just received: waits for the loop's turn, with whatever follows
    assert scheduled == [1] and flushed == []
    time.sleep(live_server.FLUSH_AFTER_S * 4)  # the next frame of a burst took a while
    srv.publish(Shape(0.0))  # the oldest waiting is now old: both are written at once
    assert flushed == [2] and srv._pending == []
    srv.publish(Shape(live_server.FLUSH_AFTER_S * 4))  # a slow fit: written at once
    assert flushed == [2, 1] and scheduled == [1]


def test_latency_settings_leave_an_applications_own_freeze_alone():
    import gc

    from needleshape.live import session as live_session

    gc.freeze()
    try:
        frozen = gc.get_freeze_count()
        with live_session.latency_settings():
            assert gc.get_freeze_count() == frozen
        assert gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()


def test_message_numbers_are_printfs_text_digit_for_digit():
    # the compiled formatter of the shape messages (live.server._fill) against printf, on values
    # built to sit on and next to the rounding ties of each decimal count
    from needleshape.live.server import _fill

    rng = np.random.default_rng(5)
    for d in (0, 3, 4, 8):
        ties = (rng.integers(-10**6, 10**6, 400) + 0.5) / 10**d
        values = np.concatenate([
            rng.normal(size=400) * 10.0 ** rng.uniform(-10, 6, 400),
            ties, np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf),
            rng.integers(-10**9, 10**9, 400) / 2.0 ** rng.integers(1, 30, 400),  # exact binary ties
            [0.0, -0.0, -1e-12, 1e-12, 0.5, -0.5, 2.5, -2.5, 0.125, 99.99995],
        ])
        template = "[" + ",".join([f"%.{d}f"] * values.size) + "]"
        assert _fill(template, values) == template % tuple(values.tolist())
    # beyond 2^52 / 10^d the exact fixed-point path hands over to printf itself
    assert _fill("[%.4f,%.8f]", np.array([1e300, -0.1])) == "[%.4f,%.8f]" % (1e300, -0.1)
