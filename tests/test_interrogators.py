"""Wire protocols of the Hyperion and sm130: byte layouts, clients against the simulators,
malformed frames, lost peaks and disconnects. All on loopback, each test well under a second."""

from __future__ import annotations

import asyncio
import struct

import numpy as np
import pytest

from needleshape.errors import NeedleShapeError
from needleshape.interrogators import (
    HyperionClient,
    HyperionSimulator,
    InterrogatorProtocolError,
    PeakFrame,
    SM130Client,
    SM130Simulator,
    assign_peaks,
    frame_to_grid,
    hyperion,
    open_client,
    parse_url,
    sm130,
)

BASE = np.array([[1530.0, 1540.0, 1550.0], [1531.0, 1541.0, 1551.0], [1532.0, 1542.0, 1552.0]])


class DriftSource:
    """Peaks that drift linearly in time; the 2nd grating of channel 2 is lost every 10th sample."""

    n_channels = 3

    def __init__(self, rate_hz: float = 1000.0):
        self.rate_hz = rate_hz

    def peaks(self, t_s: float) -> list[np.ndarray]:
        out = [row + 0.01 * t_s for row in BASE]
        if round(t_s * self.rate_hz) % 10 == 0:
            out[1] = out[1][[0, 2]]
        return out


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10.0))


# -- Hyperion bytes ------------------------------------------------------------------------------------
def test_hyperion_request_layout_matches_luna():
    raw = hyperion.encode_request("#SetPeakDataStreamingDivider", "4")
    options, reserved, cmd_len, arg_len = struct.unpack("<BBHI", raw[:8])
    assert (options, reserved, cmd_len, arg_len) == (0, 0, 28, 1)
    assert raw[8:] == b"#SetPeakDataStreamingDivider4"


def test_hyperion_peak_content_round_trip_and_layout():
    frame = PeakFrame.from_channels([BASE[0], BASE[1][:2], np.array([])], 1700000000.123456789, "42")
    content = hyperion.encode_peaks(frame, 42)
    length, _version, _, serial, sec, ns = struct.unpack("<HHIQII", content[:24])
    assert length == 24 + 2 * 3 and serial == 42 and sec == 1700000000
    assert abs(ns - 123456789) < 1000  # float64 time stamp: sub-microsecond
    assert np.frombuffer(content[24:30], "<i2").tolist() == [3, 2, 0]
    assert np.array_equal(np.frombuffer(content[30:], "<f8"), np.r_[BASE[0], BASE[1][:2]])
    back = hyperion.decode_peaks(content)
    assert back.counts.tolist() == [3, 2, 0]
    assert np.array_equal(back.channel(2), BASE[1][:2])
    assert back.channel(3).size == 0


@pytest.mark.parametrize(
    "mutate",
    [
        lambda c: c[:10],  # shorter than the header
        lambda c: c[:-8],  # one wavelength missing
        lambda c: c + b"\0" * 8,  # one too many
        lambda c: struct.pack("<H", 23) + c[2:],  # header length below 24
        lambda c: c[:24] + struct.pack("<h", -1) + c[26:],  # negative count
    ],
)
def test_hyperion_decode_rejects_inconsistent_content(mutate):
    content = hyperion.encode_peaks(PeakFrame.from_channels(list(BASE), 1.5), 1)
    with pytest.raises(InterrogatorProtocolError):
        hyperion.decode_peaks(mutate(content))


# -- Hyperion client against the simulator -------------------------------------------------------------
def test_hyperion_commands_and_stream():
    async def main():
        async with HyperionSimulator(DriftSource(), rate_hz=1000, serial=777) as sim:
            async with HyperionClient("127.0.0.1", sim.port) as client:
                assert sim.stream_port == sim.port + 1
                assert await client.serial_number() == "777"
                assert await client.channel_count() == 3
                with pytest.raises(hyperion.HyperionError, match="Unknown command"):
                    await client.command("#NoSuchCommand")
                frames = []
                async for frame in client.stream():
                    frames.append(frame)
                    if len(frames) == 150:
                        break
                await client.set_streaming_divider(5)
                single = await client.peaks()
                return frames, single

    frames, single = run(main())
    t = np.array([f.timestamp_s for f in frames])
    # every sample, in order, 1 ms apart: nothing dropped by the stream
    assert np.allclose(np.diff(t), 1e-3, atol=2e-6)
    assert all(f.serial == "777" for f in frames)
    lost = [f for f in frames if f.counts[1] == 2]
    assert 10 <= len(lost) <= 20
    assert single.counts.size == 3


def test_hyperion_divider_thins_the_stream():
    async def main():
        async with HyperionSimulator(DriftSource(), rate_hz=1000) as sim:
            async with HyperionClient("127.0.0.1", sim.port) as client:
                await client.set_streaming_divider(4)
                with pytest.raises(hyperion.HyperionError):
                    await client.set_streaming_divider(0)
                out = []
                async for frame in client.stream():
                    out.append(frame.timestamp_s)
                    if len(out) == 20:
                        return np.diff(out)

    assert np.allclose(run(main()), 4e-3, atol=2e-6)


def test_hyperion_disconnect_on_request_then_reconnect():
    async def main():
        async with HyperionSimulator(DriftSource(), rate_hz=1000) as sim:
            client = HyperionClient("127.0.0.1", sim.port, timeout_s=0.5)
            n = 0
            async for _ in client.stream():
                n += 1
                if n == 5:
                    sim.drop_connections(0.3)
            await client.close()  # the stream ended by itself when the instrument hung up
            with pytest.raises((ConnectionError, OSError, asyncio.IncompleteReadError, asyncio.TimeoutError)):
                fresh = HyperionClient("127.0.0.1", sim.port, timeout_s=0.5)
                await fresh.serial_number()  # refused while "down"
            await asyncio.sleep(0.35)
            async with HyperionClient("127.0.0.1", sim.port) as again:
                return n, await again.serial_number()

    n, serial = run(main())
    assert n >= 5 and serial == "1001"


def test_hyperion_client_survives_malformed_frames():
    good = hyperion.encode_response(hyperion.encode_peaks(PeakFrame.from_channels(list(BASE), 10.0), 5))
    bad_content = hyperion.encode_response(hyperion.encode_peaks(PeakFrame.from_channels(list(BASE), 11.0), 5)[:-8])
    error_status = hyperion.encode_response(b"", "overflow", status=3)
    out_of_step = struct.pack("<BBHI", 0, 0, 0, 0x7FFFFFFF)

    async def serve_stream(reader, writer):
        writer.write(good + bad_content + error_status + good + out_of_step + good)
        await writer.drain()
        await asyncio.sleep(0.5)
        writer.close()

    async def serve_command(reader, writer):
        while True:
            head = await reader.readexactly(8)
            _, _, n, m = struct.unpack("<BBHI", head)
            await reader.readexactly(n + m)
            writer.write(hyperion.encode_response(message="ok"))

    async def main():
        cmd = await asyncio.start_server(serve_command, "127.0.0.1", 0)
        port = cmd.sockets[0].getsockname()[1]
        try:
            stream = await asyncio.start_server(serve_stream, "127.0.0.1", port + 1)
        except OSError:
            pytest.skip("next port up is taken")
        client = HyperionClient("127.0.0.1", port)
        got = []
        with pytest.raises(InterrogatorProtocolError, match="out of step"):
            async for frame in client.stream():
                got.append(frame)
        await client.close()
        cmd.close()
        stream.close()
        return got, client.bad_frames

    got, bad = run(main())
    assert len(got) == 2 and bad == 2
    assert np.array_equal(got[0].wavelengths_nm, BASE.ravel())


# -- sm130 ---------------------------------------------------------------------------------------------
def test_sm130_data_layout():
    frame = PeakFrame.from_channels([BASE[0], BASE[1], BASE[2][:1]], 1234.5, "9")
    payload = sm130.encode_data(frame, 9)
    assert len(payload) == 88 + 4 * 7
    assert np.frombuffer(payload[16:24], "<i2").tolist() == [3, 3, 1, 0]
    serial, usec, sec = struct.unpack("<III", payload[28:40])
    assert (serial, usec, sec) == (9, 500000, 1234)
    assert struct.unpack("<I", payload[72:76])[0] == sm130.GRANULARITY
    assert struct.unpack("<H", payload[50:52])[0] == 88
    peaks = np.frombuffer(payload[88:], "<i4") / sm130.GRANULARITY
    assert np.allclose(peaks, np.r_[BASE[0], BASE[1], BASE[2][:1]], atol=1e-6)
    back = sm130.decode_data(payload)
    assert back.timestamp_s == pytest.approx(1234.5)
    assert np.allclose(back.channel(3), BASE[2][:1], atol=1e-6)
    reply = sm130.encode_reply(payload)
    assert reply[:10] == b"%010d" % len(payload)


def test_sm130_decode_rejects_bad_payloads():
    payload = sm130.encode_data(PeakFrame.from_channels(list(BASE), 1.0), 1)
    with pytest.raises(InterrogatorProtocolError):
        sm130.decode_data(payload[:50])
    with pytest.raises(InterrogatorProtocolError):
        sm130.decode_data(payload[:-4])
    flagged = bytearray(payload)
    flagged[46] = 2
    with pytest.raises(sm130.SM130Error):
        sm130.decode_data(bytes(flagged))


def test_sm130_commands_and_buffered_stream():
    async def main():
        async with SM130Simulator(DriftSource(), rate_hz=1000, serial=31) as sim:
            async with SM130Client("127.0.0.1", sim.port) as client:
                idn = await client.idn()
                sn = await client.serial_number()
                err = (await client.command("#BOGUS")).decode()
                latest = await client.peaks()
                frames = []
                async for frame in client.stream():
                    frames.append(frame)
                    if len(frames) == 100:
                        break
                return idn, sn, err, latest, frames

    idn, sn, err, latest, frames = run(main())
    assert "sm130" in idn and sn == "31" and err.startswith("ERROR")
    assert latest.counts.tolist()[:3] in ([3, 3, 3], [3, 2, 3])
    t = np.array([f.timestamp_s for f in frames])
    assert np.allclose(np.diff(t), 1e-3, atol=2e-6)  # buffered: every sample once
    grid = assign_peaks(frames[0], BASE, 2.5)
    assert np.allclose(grid[0], BASE[0] + 0.01 * (t[0] - t[0]), atol=0.01)


def test_sm130_client_survives_bad_reply_and_reports_broken_prefix():
    good = sm130.encode_reply(sm130.encode_data(PeakFrame.from_channels(list(BASE), 5.0), 1))
    short = sm130.encode_reply(sm130.encode_data(PeakFrame.from_channels(list(BASE), 6.0), 1)[:-4])
    replies = [good, short, sm130.encode_reply(sm130.encode_data(PeakFrame.from_channels(list(BASE), 7.0), 1)), b"garbage!!!"]

    async def serve(reader, writer):
        for reply in replies:
            await reader.readline()
            writer.write(reply)
            await writer.drain()
        await reader.readline()

    async def main():
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        client = SM130Client("127.0.0.1", server.sockets[0].getsockname()[1])
        got = []
        with pytest.raises(InterrogatorProtocolError, match="not a number"):
            async for frame in client.stream():
                got.append(frame.timestamp_s)
        await client.close()
        server.close()
        return got, client.bad_frames

    got, bad = run(main())
    assert got == [5.0, 7.0] and bad == 1


def test_sm130_refuses_more_than_four_channels():
    class Wide:
        n_channels = 7

        def peaks(self, t):
            return [np.array([1550.0])] * 7

    with pytest.raises(ValueError, match="4 channels"):
        SM130Simulator(Wide())


# -- mapping peaks onto gratings -----------------------------------------------------------------------
def test_assign_peaks_places_lost_peak_at_its_grating():
    frame = PeakFrame.from_channels([BASE[0] + 0.3, BASE[1][[0, 2]] - 0.2, BASE[2][[1]]], 0.0)
    grid = assign_peaks(frame, BASE, window_nm=2.5)
    assert np.allclose(grid[0], BASE[0] + 0.3)
    assert np.isnan(grid[1, 1]) and np.allclose(grid[1, [0, 2]], BASE[1, [0, 2]] - 0.2)
    assert np.isnan(grid[2, [0, 2]]).all() and grid[2, 1] == BASE[2, 1]
    # a peak outside every window (a ghost reflection) is ignored
    ghost = PeakFrame.from_channels([np.r_[BASE[0], 1600.0], BASE[1], BASE[2]], 0.0)
    assert np.allclose(assign_peaks(ghost, BASE), BASE)
    # without references, only complete channels can be placed
    g2 = frame_to_grid(frame, 3, 3)
    assert np.allclose(g2[0], BASE[0] + 0.3) and np.isnan(g2[1:]).all()


def test_parse_url():
    assert parse_url("hyperion://10.0.0.55") == ("hyperion", "10.0.0.55", 51971)
    assert parse_url("sm130://localhost:2000") == ("sm130", "localhost", 2000)
    assert isinstance(open_client("sm130://127.0.0.1:1"), SM130Client)
    for bad in ("ftp://x", "hyperion://", "hyperion://h:notaport", "hyperion://[::1", "hyperion://h:99999",
                "hyperion://h:0", "sm130://h/path", "hyperion://user@h", "hyperion://h?x=1"):
        with pytest.raises(NeedleShapeError):
            parse_url(bad)


# -- the scripted insertion ------------------------------------------------------------------------------
def test_scenario_source_peaks_decode_to_the_rod_curvatures(tmp_path):
    from needleshape import fbg
    from needleshape.interrogators.scenario import Scenario, ScenarioSource
    from needleshape.needle import example_needle

    needle = example_needle()
    scen = Scenario(keyframes=((0.0, 40.0), (2.0, 100.0)), temperature_drift_nm_per_s=0.05, noise_nm=0.0)
    src = ScenarioSource(needle, scen)
    assert src.depth_mm(1.0) == pytest.approx(70.0) and src.depth_mm(9.0) == 100.0
    for t in (0.0, 1.3, 5.0):
        wl = np.array(src.peaks(t))
        depth = src.depth_mm(t)
        # drift moves every grating together; compensation removes it: the curvatures are the rod's
        assert np.allclose(wl - src.clean_wavelengths(t), 0.0)
        got = fbg.curvatures(needle, wl, src.reference_nm)
        truth = src.aa_curvatures(depth)
        assert np.allclose(got, truth, atol=2e-6)  # 0.5 mm depth table, linear in between
    # free tip: no moment at s = L
    _, sol = src.solve(80.0)
    assert np.allclose(sol.curvature[-1], 0.0, atol=1e-9)
    lossy = ScenarioSource(needle, Scenario.steady(90.0, lost_peak_probability=0.2, seed=4))
    counts = np.array([[len(p) for p in lossy.peaks(i * 1e-3)] for i in range(2000)])
    assert abs(1 - counts.sum() / (2000 * 9) - 0.2) < 0.02
    path = tmp_path / "s.json"
    path.write_text('{"keyframes": [[0, 30], [1, 60]], "noise_nm": 0.001, "disconnects": [[0.5, 0.2]]}')
    loaded = Scenario.from_file(path)
    assert loaded.keyframes == ((0.0, 30.0), (1.0, 60.0)) and loaded.disconnects == ((0.5, 0.2),)
    path.write_text('{"keyframes": [[1, 30], [0, 60]]}')
    with pytest.raises(NeedleShapeError, match="must not decrease"):
        Scenario.from_file(path)


def test_simulator_commands_move_the_needle_and_hang_up():
    from needleshape.interrogators.scenario import Scenario, ScenarioSource
    from needleshape.needle import example_needle

    needle = example_needle()

    async def main():
        src = ScenarioSource(needle, Scenario.steady(60.0, disconnects=((0.4, 0.0),)))
        async with HyperionSimulator(src, rate_hz=1000) as sim:
            async with HyperionClient("127.0.0.1", sim.port) as c:
                before = (await c.peaks()).wavelengths_nm
                await c.command("#SimSetDepth", "120")
                with pytest.raises(hyperion.HyperionError, match="Cannot set depth"):
                    await c.command("#SimSetDepth", "-5")
                await asyncio.sleep(0.01)
                after = (await c.peaks()).wavelengths_nm
            n = 0
            async for _ in HyperionClient("127.0.0.1", sim.port).stream():
                n += 1  # ends by itself at the scripted disconnect (t = 0.4 s)
        async with SM130Simulator(ScenarioSource(needle, Scenario.steady(60.0)), rate_hz=1000) as sim:
            async with SM130Client("127.0.0.1", sim.port) as c:
                assert (await c.command("#SIM_SET_DEPTH 110")) == b"Depth set"
                assert src.depth_mm(0) == 120.0
                await c._writer.drain()
                c._writer.write(b"#SIM_DISCONNECT 0\n")
                with pytest.raises(asyncio.IncompleteReadError):
                    await c._reader.readexactly(1)
        return before, after, n

    before, after, n = run(main())
    assert not np.allclose(before, after)  # deeper: more AAs bent, peaks moved
    assert 100 < n < 600


# -- fuzz: frames off the wire --------------------------------------------------------------------------
def _fuzz_examples(default: int) -> int:
    import os

    return int(os.environ.get("NEEDLESHAPE_FUZZ_EXAMPLES", default))


@pytest.mark.parametrize("protocol", ["hyperion", "sm130"])
def test_fuzzed_frames_decode_or_are_refused_and_never_give_an_unflagged_bad_shape(protocol):
    """Mutated and random frames: the decoder returns a consistent frame or raises the protocol's own
    error, and the pipeline turns whatever decodes into a finite shape or a flagged failure."""
    import json
    import math

    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from needleshape.interrogators.scenario import Scenario, ScenarioSource
    from needleshape.live import DepthReading, ShapePipeline
    from needleshape.live.server import encode_shape
    from needleshape.needle import example_needle

    needle = example_needle()
    src = ScenarioSource(needle, Scenario.steady(90.0))
    pipe = ShapePipeline(needle, reference_nm=src.reference_nm)
    good = PeakFrame.from_channels(list(src.clean_wavelengths(0.0)), 1000.5)
    valid = hyperion.encode_peaks(good, 7) if protocol == "hyperion" else sm130.encode_data(good, 7)
    decode = hyperion.decode_peaks if protocol == "hyperion" else sm130.decode_data
    refused = (InterrogatorProtocolError,) if protocol == "hyperion" else (InterrogatorProtocolError, sm130.SM130Error)
    tally = {"tried": 0, "decoded": 0, "refused": 0}

    flips = st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), min_size=1, max_size=8)
    cases = st.one_of(
        flips.map(lambda fl: bytes(_apply(valid, fl))),
        st.integers(0, len(valid)).map(lambda n: valid[:n]),
        st.binary(max_size=64).map(lambda tail: valid + tail),
        st.binary(max_size=300),
    )

    def no_constant(name):
        raise AssertionError(name)

    @settings(max_examples=_fuzz_examples(400), deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(cases)
    def check(data):
        tally["tried"] += 1
        try:
            frame = decode(data)
        except refused:
            tally["refused"] += 1
            return
        tally["decoded"] += 1
        assert np.all(frame.counts >= 0) and int(frame.counts.sum()) == frame.wavelengths_nm.size
        assert math.isfinite(frame.timestamp_s)
        shape = pipe.process(frame, DepthReading(90.0))
        if shape.result is not None:
            assert np.isfinite(shape.tip_mm).all()
        else:
            assert "estimation_failed" in shape.flags
        json.loads(encode_shape(shape), parse_constant=no_constant)
        pipe.process(good, DepthReading(90.0))  # and it goes on with good frames

    check()
    print(f"{protocol} frames: {tally['tried']} tried, {tally['decoded']} decoded, {tally['refused']} refused, all held")
    assert tally["tried"] == tally["decoded"] + tally["refused"] and tally["refused"] > 0


def _apply(data: bytes, flips) -> bytearray:
    out = bytearray(data)
    for i, v in flips:
        out[i] = v
    return out


def test_clients_share_the_tcp_link():
    from needleshape.interrogators.link import TcpLink

    assert issubclass(HyperionClient, TcpLink) and issubclass(SM130Client, TcpLink)
    for cls in (HyperionClient, SM130Client):
        for name in ("connect", "close", "abort", "__aenter__", "__aexit__", "_exchange"):
            assert getattr(cls, name) is getattr(TcpLink, name) or name == "_writers", (cls, name)
    with pytest.raises(NeedleShapeError, match="port"):
        SM130Client("127.0.0.1", 0)
    with pytest.raises(NeedleShapeError, match="timeout"):
        HyperionClient("127.0.0.1", 51971, timeout_s=float("nan"))

    async def main():  # close and abort of a client that never connected are no errors
        for client in (HyperionClient("127.0.0.1", 9), SM130Client("127.0.0.1", 9)):
            client.abort()
            await client.close()
        with pytest.raises(OSError):  # refused (nothing listens on the discard port)
            await SM130Client("127.0.0.1", 9, timeout_s=1.0).connect()

    run(main())


def test_sub_second_time_stamps_out_of_range_are_refused():
    content = bytearray(hyperion.encode_peaks(PeakFrame.from_channels(list(BASE), 1.5), 1))
    struct.pack_into("<I", content, 20, 1_000_000_000)
    with pytest.raises(InterrogatorProtocolError, match="ns"):
        hyperion.decode_peaks(bytes(content))
    payload = bytearray(sm130.encode_data(PeakFrame.from_channels(list(BASE), 1.5), 1))
    struct.pack_into("<I", payload, 32, 1_000_000)
    with pytest.raises(InterrogatorProtocolError):
        sm130.decode_data(bytes(payload))
