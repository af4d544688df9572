"""Property tests of the command-line argument types: only argparse errors escape, and bounds hold."""

import argparse
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from needleshape.cli import _args

TEXT = st.one_of(st.text(max_size=80), st.from_regex(r"[+-]?\d{0,40}(\.\d{0,5})?(e[+-]?\d{1,4})?", fullmatch=True),
                 st.sampled_from(["nan", "inf", "-inf", "1e400", "0x10", " 12 ", "1_000", "٣"]))


@settings(max_examples=400, deadline=None)
@given(TEXT, st.integers(-10, 10), st.integers(0, 10**6))
def test_integer_gives_a_bounded_int_or_an_argument_error(text, lo, span):
    parse = _args.integer(lo, lo + span)
    try:
        value = parse(text)
    except argparse.ArgumentTypeError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    assert isinstance(value, int) and lo <= value <= lo + span


@settings(max_examples=400, deadline=None)
@given(TEXT, st.floats(-1e6, 1e6), st.floats(0, 1e6), st.booleans(), st.booleans())
def test_real_gives_a_bounded_finite_float_or_an_argument_error(text, lo, span, lo_open, hi_open):
    parse = _args.real(lo, lo + span, lo_open=lo_open, hi_open=hi_open)
    try:
        value = parse(text)
    except argparse.ArgumentTypeError as exc:
        assert str(exc) and "\n" not in str(exc) and len(str(exc)) < 200
        return
    assert math.isfinite(value) and lo <= value <= lo + span
    assert not (lo_open and value == lo) and not (hi_open and value == lo + span)


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.text(max_size=60), st.from_regex(r"\[?[0-9a-f:.]{0,20}\]?(:\d{0,7})?", fullmatch=True)))
def test_host_port_gives_a_valid_pair_or_an_argument_error(text):
    try:
        host, port = _args.host_port()(text)
    except argparse.ArgumentTypeError as exc:
        assert str(exc) and len(str(exc)) < 200
        return
    assert host and 1 <= port <= 65535 and not any(c.isspace() for c in host)


def test_a_short_input_of_escaped_characters_still_gives_a_short_message():
    # found by the property test above: 18 characters outside the BMP escape to 10 each
    text = "000000000000000000\x1f\x1f\x1f\x1f\x1f\x08" + "\U000108b0\U00011af9\U00012544" * 6
    for parse in (_args.host_port(), _args.real(0.0, 1.0), _args.integer(0, 10)):
        try:
            parse(text)
        except argparse.ArgumentTypeError as exc:
            assert len(str(exc)) < 200 and "\n" not in str(exc)
        else:
            raise AssertionError("accepted")
