"""tissue.read_theta0_fit (fit-theta0's theta0.json, read by `--theta0 FILE`): any file gives the fit or one
InputFileError naming the file."""

from __future__ import annotations

import json
import math

from hypothesis import given, strategies as st

from _fuzz import fuzz_settings, guard, hostile_json, json_values
from needleshape import bayesian, tissue
from needleshape.errors import InputFileError


def _check(path):
    try:
        with guard("read_theta0_fit"):
            mean, sd = tissue.read_theta0_fit(path)
    except InputFileError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc) and len(str(exc)) < len(str(path)) + 200
        return None
    assert math.isfinite(mean) and -180 <= mean <= 180
    assert sd is None or (math.isfinite(sd) and 0 <= sd <= bayesian.THETA0_SD_MAX_DEG)
    return mean, sd


@fuzz_settings(60)
@given(st.one_of(json_values(), st.fixed_dictionaries({"theta0_deg": st.fixed_dictionaries(
    {"mean": json_values(2), "prediction_sd": json_values(2)})})))
def test_any_json_document(tmp_path_factory, doc):
    path = tmp_path_factory.mktemp("t") / "theta0.json"
    path.write_text(json.dumps(doc))
    _check(path)


@fuzz_settings(60)
@given(st.one_of(hostile_json(), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
def test_hostile_text(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("t") / "theta0.json"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    _check(path)


def test_what_fit_theta0_writes_is_read_back(tmp_path):
    path = tmp_path / "theta0.json"
    path.write_text(json.dumps({"trials": [], "theta0_deg": {"mean": 1.25, "std": 0.3, "n": 6, "prediction_sd": 0.42}}))
    assert tissue.read_theta0_fit(path) == (1.25, 0.42)
    path.write_text(json.dumps({"theta0_deg": {"mean": 1.25, "std": None, "n": 1, "prediction_sd": None}}))
    assert tissue.read_theta0_fit(path) == (1.25, None)
    for bad in ({"mean": "1"}, {"mean": "x" * 10_000}, {"mean": 1e6}, {"mean": 1.0, "prediction_sd": -1}, {"mean": 1.0, "prediction_sd": 25},
                {"mean": True}, {}):
        path.write_text(json.dumps({"theta0_deg": bad}))
        try:
            tissue.read_theta0_fit(path)
        except InputFileError as exc:
            assert "theta0_deg." in str(exc) and len(str(exc)) < len(str(path)) + 200
        else:
            raise AssertionError(f"accepted {bad}")
