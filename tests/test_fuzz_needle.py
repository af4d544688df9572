"""Fuzzing the needle-file reader (both formats): only needleshape errors escape, and a needle that
loads is usable (its compensation, decoder and both JSON forms work)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given

from _fuzz import BUNDLED, assert_held, fuzz_settings, input_case, shared_data
from needleshape import fbg
from needleshape.errors import NeedleFileError
from needleshape.needle import CalibrationError, Needle

#: A calibration error as ``needleshape calibrate`` writes it (the own format's ``calibration_error``).
STATED = CalibrationError(scale=0.12, angle_deg=3.9, common_angle_deg=1.5, floor_per_mm=7.1e-5,
                          source="needleshape calibrate jig, manifest.csv: floor_per_m from the fit residuals")


def originals() -> dict[str, bytes]:
    """The real needle files (lab format), the bundled ones, the real ones in needleshape's format,
    and those with a ``calibration_error`` (so that its key is mutated too)."""
    files = [BUNDLED / "example_needle.json", BUNDLED / "beam_example" / "true_needle.json"]
    data = shared_data()
    if data is not None:
        files += sorted((data / "needles").glob("*.json")) + sorted((data / "jig-calibration").glob("*/*.json"))
    out = {f.name: f.read_bytes() for f in files}
    for f in files[2:4]:
        out[f"own-{f.name}"] = json.dumps(Needle.from_file(f).to_dict(), indent=1).encode()
    for f in files[:1] + files[2:3]:
        d = replace(Needle.from_file(f), calibration_error=STATED).to_dict()
        out[f"calerr-{f.name}"] = json.dumps(d, indent=1).encode()
    return out


ORIGINALS = originals()
CASES = input_case(ORIGINALS)


def run(case: tuple[str, bytes], folder) -> None:
    name, content = case
    path = folder / name
    path.write_bytes(content)
    needle = Needle.from_file(path)
    # a needle that loads must work downstream, not fail there with a Python error
    fbg.compensation_matrix(needle.n_channels, needle.central_core_channel)
    if needle.calibrated:
        decode = fbg.CurvatureDecoder(needle, np.full((needle.n_channels, needle.n_aa), 1550.0))
        assert decode(np.full(needle.n_channels * needle.n_aa, 1550.1)).shape == (needle.n_aa, 2)
    again = Needle.from_dict(json.loads(json.dumps(needle.to_dict())), source="round trip")
    assert again.calibration_error == needle.calibration_error  # whatever loads, round-trips
    Needle.from_jhu_dict(json.loads(json.dumps(needle.to_jhu_dict())), source="round trip")


def test_originals_load(tmp_path):
    for name, content in ORIGINALS.items():
        run((name, content), tmp_path)


@fuzz_settings(300)
@given(case=CASES)
def test_fuzz_needle_files(tmp_path_factory, case):
    assert_held(lambda: run(case, tmp_path_factory.mktemp("needle")))


LAB = {"length": 165, "# channels": 3, "# active areas": 1, "Sensor Locations": {"1": 65},
       "Calibration Matrices": {"65": [[1, 2, 3], [3, 4, 5]]}}


@pytest.mark.parametrize("change, message", [
    ({"Calibration Matrices": [[1, 2, 3], [3, 4, 5]]}, "'Calibration Matrices' must be an object keyed by sensor location"),
    ({"Calibration Matrices": {"65": "big"}}, "'Calibration Matrices' must be numbers"),
    ({"Calibration Matrices": {"65": [[1, 2, 3], [3, 4, True]]}}, "'Calibration Matrices' must be numbers"),
    ({"Calibration Matrices": {"65": [[1, 2, 3], [3, 4, 5]], "65.0": [[1, 2, 3], [3, 4, 5]]}}, "two entries for sensor location 65"),
    ({"weights": [1.0]}, "'weights' must be an object keyed by sensor location"),
    ({"weights": {"65": "x"}}, "'weights' must be numbers"),
    ({"weights": {"65": [1, 2]}}, "'weights' has shape (1, 2), expected (1,)"),
    ({"# active areas": "four"}, "'# active areas' must be an integer"),
    ({"# active areas": [1]}, "'# active areas' must be an integer"),
    ({"# active areas": 1.5}, "'# active areas' must be an integer from 1 to 256"),
    ({"Central Core CH": "4"}, "'Central Core CH' must be an integer"),
    ({"Central Core CH": 2.5}, "'Central Core CH' must be an integer from 1 to 3"),
    ({"Central Core CH": 9}, "'Central Core CH' must be an integer from 1 to 3"),
    ({"# channels": 39999999999}, "'# channels' must be an integer from 1 to 64"),  # a MemoryError before
    ({"# channels": True}, "'# channels' must be an integer"),
    ({"length": "165"}, "'length' (mm) must be a number"),
    ({"diameter": [1.27]}, "'diameter' (mm) must be a number"),
    ({"Sensor Locations": {"1": 65, "01": 70}}, "numbers AA 1 twice"),
    ({"Sensor Locations": {"1": 65, "2": 65}}, "two AAs at the same place"),
    ({"Sensor Locations": {str(i): i for i in range(1, 1001)}}, "1000 entries, more than the 256 accepted"),
    ({"serial number": {"a": 1}}, "'serial number' must be a string"),
])
def test_wrongly_typed_lab_fields(tmp_path, change, message):
    f = tmp_path / "n.json"
    f.write_text(json.dumps(LAB | change))
    with pytest.raises(NeedleFileError) as info:
        Needle.from_file(f)
    msg = str(info.value)
    assert msg.startswith(str(f)) and message in msg and "\n" not in msg


@pytest.mark.parametrize("text, message", [
    ('{"length": 1e400, "# channels": 3, "Sensor Locations": {"1": 65}}', "key 'length': 1e400 is beyond the range"),
    ('{"length": 165, "# channels": %s, "Sensor Locations": {"1": 65}}' % ("9" * 400), "key '# channels': 999"),
    ('{"length": 165, "# channels": 3, "Sensor Locations": ' + "[" * 50_000 + "]" * 50_000 + "}", "50001 deep"),
])
def test_overflow_and_recursion(tmp_path, text, message):
    f = tmp_path / "n.json"
    f.write_text(text)
    with pytest.raises(NeedleFileError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Needle.from_file(f)


def test_wrongly_typed_own_fields(tmp_path, needle_0004):
    good = needle_0004.to_dict()
    cases = [
        ({"n_channels": 39999999999}, "'n_channels' must be an integer from 1 to 64"),
        ({"central_core_channel": 1.5}, "'central_core_channel' must be an integer"),
        ({"active_areas": [1, 2]}, "'active_areas' > [0] must be an object"),
        ({"active_areas": [{"distance_from_tip_mm": 10}]}, "has no 'calibration_1_per_m_per_nm'"),
        ({"calibrated": "yes"}, "'calibrated' must be true or false"),
        ({"jhu_extra": {"jhu_zero_weights": 0}}, "'jhu_extra' > 'jhu_zero_weights'"),
        ({"jhu_extra": {"jhu_location_keys": ["65", "x"]}}, "'jhu_extra' > 'jhu_location_keys'"),
    ]
    ok = STATED.to_dict()
    cases += [({"calibration_error": v}, m) for v, m in [
        ([0.03], "'calibration_error' must be an object"),
        ("3 %", "'calibration_error' must be an object"),
        (ok | {"scale": "0.03"}, "'calibration_error' > 'scale' must be a number"),
        (ok | {"scale": True}, "'calibration_error' > 'scale' must be a number"),
        (ok | {"scale": -0.01}, "'calibration_error' > 'scale' must be a number from 0 to 1"),
        (ok | {"scale": 3.0}, "'calibration_error' > 'scale' must be a number from 0 to 1"),
        (ok | {"angle_deg": 1e300}, "'calibration_error' > 'angle_deg' must be a number from 0 to 90"),
        (ok | {"common_angle_deg": None}, "'calibration_error' > 'common_angle_deg' must be a number"),
        (ok | {"floor_per_m": 1e5}, "'calibration_error' > 'floor_per_m' must be a number from 0 to 100"),
        (ok | {"floor_per_m": [0.03]}, "'calibration_error' > 'floor_per_m' must be a number"),
        (ok | {"floor_per_mm": 3e-5}, "'calibration_error' has unknown key(s) ['floor_per_mm']"),
        (ok | {"source": {"a": 1}}, "'calibration_error' > 'source' must be a text"),
        (ok | {"source": "x" * 5000}, "'calibration_error' > 'source' must be a text of at most 2000"),
        ({k: v for k, v in ok.items() if k != "floor_per_m"}, "'calibration_error' has no 'floor_per_m'"),
    ]]
    for change, message in cases:
        f = tmp_path / "n.json"
        f.write_text(json.dumps(good | change))
        with pytest.raises(NeedleFileError) as info:
            Needle.from_file(f)
        msg = str(info.value)
        assert message in msg and msg.startswith(str(f)) and "\n" not in msg, (change, msg)


@pytest.mark.parametrize("text, message", [
    ("NaN", "not a finite number"), ("Infinity", "not a finite number"), ("-Infinity", "not a finite number"),
    ("1e400", "beyond the range"),
])
def test_non_finite_calibration_error(tmp_path, needle_0004, text, message):
    """JSON's non-standard NaN/Infinity and overflowing numbers are refused by the reader, naming the key."""
    d = needle_0004.to_dict() | {"calibration_error": STATED.to_dict() | {"scale": "@"}}
    f = tmp_path / "n.json"
    f.write_text(json.dumps(d).replace('"@"', text))
    with pytest.raises(NeedleFileError) as info:
        Needle.from_file(f)
    msg = str(info.value)
    assert msg.startswith(str(f)) and "\n" not in msg and "'calibration_error' > 'scale'" in msg and message in msg, msg
