"""Fuzzing the needle-file reader (both formats): only needleshape errors escape, and a needle that
loads is usable (its compensation, decoder and both JSON forms work)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given

from _fuzz import BUNDLED, assert_held, fuzz_settings, input_case, shared_data
from needleshape import fbg
from needleshape.errors import NeedleFileError
from needleshape.needle import Needle


def originals() -> dict[str, bytes]:
    """The real needle files (lab format), the bundled ones, and the real ones in needleshape's format."""
    files = [BUNDLED / "example_needle.json", BUNDLED / "beam_example" / "true_needle.json"]
    data = shared_data()
    if data is not None:
        files += sorted((data / "needles").glob("*.json")) + sorted((data / "jig-calibration").glob("*/*.json"))
    out = {f.name: f.read_bytes() for f in files}
    for f in files[2:4]:
        out[f"own-{f.name}"] = json.dumps(Needle.from_file(f).to_dict(), indent=1).encode()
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
    Needle.from_dict(json.loads(json.dumps(needle.to_dict())), source="round trip")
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
    for change, message in cases:
        f = tmp_path / "n.json"
        f.write_text(json.dumps(good | change))
        with pytest.raises(NeedleFileError) as info:
            Needle.from_file(f)
        assert message in str(info.value), (change, str(info.value))
