"""Fuzzing the simulated interrogator's scenario file: only needleshape errors escape, and a
scenario that loads has finite, bounded values (a usable seed, depths a needle can reach)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given

from _fuzz import assert_held, fuzz_settings, input_case
from needleshape.errors import InputFileError
from needleshape.interrogators.scenario import Scenario, ScenarioSource
from needleshape.needle import example_needle

ORIGINALS = {
    "docstring.json": json.dumps({"keyframes": [[0, 40], [2, 90], [3, 90], [5, 120]], "kappa_c_per_mm": 0.002,
                                  "theta0_deg": 0, "temperature_drift_nm_per_s": 0.002, "noise_nm": 0.0005,
                                  "lost_peak_probability": 0.001, "disconnects": [[4.0, 0.5]], "seed": 0}).encode(),
    "steady.json": b'{"keyframes": [[0, 90]], "seed": 7}',
}


def run(case, folder) -> None:
    name, content = case
    path = folder / name
    path.write_bytes(content)
    sc = Scenario.from_file(path)
    np.random.default_rng(sc.seed)
    for value in (sc.kappa_c_per_mm, sc.theta0_deg, sc.temperature_drift_nm_per_s, sc.noise_nm,
                  sc.lost_peak_probability, *(x for k in sc.keyframes for x in k), *(x for k in sc.disconnects for x in k)):
        assert isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value), value
    assert math.isfinite(sc.depth_mm(1.0))


def test_originals_load(tmp_path):
    for item in ORIGINALS.items():
        run(item, tmp_path)


@fuzz_settings(200)
@given(case=input_case(ORIGINALS))
def test_fuzz_scenario_files(tmp_path_factory, case):
    assert_held(lambda: run(case, tmp_path_factory.mktemp("scenario")))


@pytest.mark.parametrize("content, message", [
    ('{"seed": -1}', "seed must be an integer from 0"),  # a ValueError of numpy's when the simulator started
    ('{"seed": 1.5}', "seed must be an integer"),
    ('{"seed": true}', "seed must be an integer"),
    ('{"noise_nm": "big"}', "noise_nm must be a number"),
    ('{"kappa_c_per_mm": 1e400}', "key 'kappa_c_per_mm': 1e400 is beyond the range of a float"),
    ('{"keyframes": ' + "[" * 5000 + "]" * 5000 + "}", "5001 deep"),
    ('{"keyframes": [[0, 1e300]]}', "keyframes > [0]: depth must be in (0, 1000] mm"),
    ('{"keyframes": [[0, 30, 1]]}', "keyframes > [0] must be a [time_s, depth_mm] pair"),
    ('{"keyframes": 5}', "keyframes must be a list"),
    ('{"keyframes": [[0, "x"]]}', "keyframes > [0] > [1] must be a number"),
    ('{"disconnects": [[1, -2]]}', "disconnects > [0]: down_s must be >= 0"),
    ('{"lost_peak_probability": 1}', "lost_peak_probability must be in [0, 1)"),
    ('{"warp": 9}', "unknown scenario keys ['warp']"),
])
def test_bad_scenarios(tmp_path, content, message):
    f = tmp_path / "s.json"
    f.write_text(content)
    with pytest.raises(InputFileError) as info:
        Scenario.from_file(f)
    msg = str(info.value)
    assert msg.startswith(f"{f}: ") and message in msg and "\n" not in msg


def test_a_scenario_deeper_than_the_needle_is_refused():
    needle = example_needle()
    with pytest.raises(InputFileError, match="deeper than the needle"):
        ScenarioSource(needle, Scenario.steady(needle.length_mm + 10))
