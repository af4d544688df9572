import numpy as np
import pytest

from needleshape import fbg
from needleshape.errors import RecordingError
from needleshape.needle import Needle, example_needle

REF_0 = "calibration/0_deg/03-20-21_15-19/fbgdata_2021-03-20_15-20-44.txt"
K40_0 = "calibration/0_deg/03-20-21_16-00/fbgdata_2021-03-20_16-00-03.txt"
REF_90 = "calibration/90_deg/03-20-21_16-03/fbgdata_2021-03-20_16-03-25.txt"
K40_90 = "calibration/90_deg/03-20-21_16-17/fbgdata_2021-03-20_16-18-10.txt"


def test_reads_the_labs_log(jig_dir):
    rec = fbg.read_recording(jig_dir / REF_0, 3, 4)
    assert rec.wavelengths_nm.shape == (30, 3, 4)
    # channel-major: the first four values of a line are CH1 AA1..AA4
    first = (jig_dir / REF_0).read_text().splitlines()[0].split(": ")[1].split(",")
    np.testing.assert_allclose(rec.wavelengths_nm[0, 0], [float(v) for v in first[:4]])
    np.testing.assert_allclose(rec.wavelengths_nm[0, 1], [float(v) for v in first[4:8]])
    assert np.all(np.diff(rec.time_s) > 0)


def test_real_groove_decodes_to_the_labs_convention(jig_dir):
    # the lab's own matrices: 0 deg bends to (0, -k), 90 deg to (+k, 0); groove 4.0 1/m
    n = Needle.from_file(jig_dir / "needle_params_3CH-4AA-0002.json")
    k0 = fbg.curvatures(n, fbg.read_recording(jig_dir / K40_0, 3, 4).mean(), fbg.read_recording(jig_dir / REF_0, 3, 4).mean())
    k90 = fbg.curvatures(n, fbg.read_recording(jig_dir / K40_90, 3, 4).mean(), fbg.read_recording(jig_dir / REF_90, 3, 4).mean())
    k0, k90 = k0 * 1e3, k90 * 1e3  # 1/m
    assert np.all(np.abs(k0[:3, 0]) < 0.5) and np.all(np.abs(k0[:3, 1] + 4.0) < 0.7)
    assert np.all(np.abs(k90[:3, 1]) < 0.5) and np.all(np.abs(k90[:3, 0] - 4.0) < 0.8)


@pytest.mark.parametrize("name", ["needle_params_3CH-4AA-0004.json", "needle_params_2022-10-10_Jig-Calibration_all_weights.json",
                                  "needle_params_7CH-4AA-0001-MCF-even_2023-03-29_Jig-Calibration_clinically-relevant-2_weighted.json"])
def test_inverse_and_temperature_invariance(shared_data, name):
    n = Needle.from_file(shared_data / "needles" / name)
    rng = np.random.default_rng(1)
    ref = 1530 + 10 * rng.random((n.n_channels, n.n_aa))
    k = 1e-3 * rng.standard_normal((n.n_aa, 2))
    w = fbg.wavelengths_for_curvatures(n, k, ref)
    np.testing.assert_allclose(fbg.curvatures(n, w, ref), k, atol=1e-12)
    if fbg.temperature_mode(n.n_channels, n.central_core_channel) != "none":
        # a temperature change shifts every grating of an AA alike: compensation removes it
        hot = fbg.wavelengths_for_curvatures(n, k, ref, temperature_shift_nm=rng.random(n.n_aa))
        np.testing.assert_allclose(fbg.curvatures(n, hot, ref), k, atol=1e-12)


def test_lost_peaks_leave_only_their_aa_out():
    n = example_needle()
    ref = np.full((3, 3), 1550.0)
    k = np.array([[1e-3, 0], [5e-4, 1e-4], [1e-4, 0]])
    w = fbg.wavelengths_for_curvatures(n, k, ref)
    w[2, 1] = 0.0  # CH3 AA2 lost
    out = fbg.curvatures(n, w, ref)
    assert np.isnan(out[1]).all()
    np.testing.assert_allclose(out[[0, 2]], k[[0, 2]], atol=1e-12)
    samples = np.stack([w, w, w])
    samples[0, 2, 1] = 1550.0
    assert np.isfinite(fbg.average(samples)).all()  # averaging ignores the lost samples
    assert fbg.average(samples)[2, 1] == 1550.0


def test_csv_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    w = 1550 + rng.random((5, 3, 3))
    w[3, 1, 2] = np.nan
    rec = fbg.Recording(w, np.arange(5) * 1e-3, np.linspace(10, 20, 5))
    fbg.write_csv(tmp_path / "r.csv", rec)
    back = fbg.read_recording(tmp_path / "r.csv", 3, 3)
    np.testing.assert_allclose(back.wavelengths_nm, w, equal_nan=True)
    np.testing.assert_allclose(back.depth_mm, rec.depth_mm)
    fbg.write_interrogator_log(tmp_path / "r.txt", w)
    np.testing.assert_allclose(fbg.read_recording(tmp_path / "r.txt", 3, 3).wavelengths_nm, w, equal_nan=True, atol=1e-9)


@pytest.mark.parametrize("content, message", [
    ("", "empty"),
    ("hello world\n", "neither an interrogator log"),
    ("12-00-00.000000: 1550.0, 1551.0\n", "2 wavelengths, expected 9"),
    ("12-00-00.000000: 1550.0, 1551.0, x, 1, 2, 3, 4, 5, 6\n", "not a number"),
    ("12-00-00.000000: " + ", ".join(["1550"] * 9) + "\ngarbage\n", ":2: not a log line"),
    ("CH1_AA1,CH1_AA2\n1,2\n", "no column CH1_AA3"),
])
def test_bad_recordings(tmp_path, content, message):
    f = tmp_path / "bad.txt"
    f.write_text(content)
    with pytest.raises(RecordingError, match=message):
        fbg.read_recording(f, 3, 3)


def test_binary_and_missing(tmp_path):
    f = tmp_path / "b.txt"
    f.write_bytes(b"\x00\xff\xfe\x00" * 10)
    with pytest.raises(RecordingError, match="binary"):
        fbg.read_recording(f, 3, 3)
    with pytest.raises(RecordingError, match="no such recording"):
        fbg.read_recording(tmp_path / "none.txt", 3, 3)


def test_reference_with_lost_peak_is_an_error():
    n = example_needle()
    ref = np.full((3, 3), 1550.0)
    ref[0, 0] = 0.0
    with pytest.raises(RecordingError, match="CH1_AA1"):
        fbg.curvatures(n, np.full((3, 3), 1550.0), ref)
