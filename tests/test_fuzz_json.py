"""_io.read_json, the one JSON loader: hostile files give InputFileError naming the file and key."""

from __future__ import annotations

import json
import os
import threading

import pytest
from hypothesis import given, strategies as st

from _fuzz import ALL_ERRORS, fuzz_settings, guard, hostile_json, json_values
from needleshape import _io
from needleshape.errors import InputFileError, NeedleFileError


def _read(tmp_path, content, **kw):
    f = tmp_path / "x.json"
    f.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    return _io.read_json(f, "test file", **kw)


def test_reads_an_object(tmp_path):
    assert _read(tmp_path, '{"a": [1, 2.5, "x", null, true]}') == {"a": [1, 2.5, "x", None, True]}
    assert _read(tmp_path, '\ufeff{"bom": 1}') == {"bom": 1}  # Windows editors write a BOM


@pytest.mark.parametrize("content, message", [
    ('{"a": [1, 1e400]}', "key 'a' > [1]: 1e400 is beyond the range of a float"),
    ('{"a": {"b": -1e400}}', "key 'a' > 'b': -1e400 is beyond"),
    ('{"a": %s}' % ("9" * 400), "key 'a': 99"),
    ('{"a": %s}' % ("9" * 5000), "key 'a': 99"),  # past Python's int-string limit (a ValueError before)
    ('{"m": {"65.0": [[1, NaN]]}}', "key 'm' > '65.0' > [0] > [1]: NaN is not a finite number"),
    ('{"a": Infinity}', "key 'a': Infinity is not a finite number"),
    ('[' * 100_000 + ']' * 100_000, "nests arrays/objects 100000 deep"),  # RecursionError before
    ('{"a": ' + '{"b": ' * 40 + '1' + '}' * 41, "41 deep"),
    ('{"a": 1, "a": 2}', "key 'a' appears more than once"),
    ('{"x": {"a": 1, "a": 2}}', "key 'x': key 'a' appears more than once"),
    ("[1, 2]", "must be a JSON object {...}, not an array"),
    ('"text"', "not a string"),
    ("", "not valid JSON (line 1, column 1"),
    ('{"a": 1', "not valid JSON"),
    (b"\xff\xfe{}", "not UTF-8 text"),
])
def test_hostile_json(tmp_path, content, message):
    with pytest.raises(InputFileError) as info:
        _read(tmp_path, content)
    msg = str(info.value)
    assert msg.startswith(str(tmp_path / "x.json")) and message in msg and "\n" not in msg and len(msg) < 700


def test_brackets_in_strings_do_not_count_as_nesting(tmp_path):
    assert _read(tmp_path, json.dumps({"a": "[" * 1000, "b": 'x\\"[{'}))["a"] == "[" * 1000


def test_nonfinite_when_allowed(tmp_path):
    d = _read(tmp_path, '{"a": NaN, "b": -Infinity}', allow_nonfinite=True)
    assert d["a"] != d["a"] and d["b"] == float("-inf")
    with pytest.raises(InputFileError, match="1e400"):  # an overflowing literal is never allowed
        _read(tmp_path, '{"a": 1e400}', allow_nonfinite=True)


def test_error_class_and_hint(tmp_path):
    with pytest.raises(NeedleFileError, match=r"no such needle file \(try this\)"):
        _io.read_json(tmp_path / "none.json", "needle file", error=NeedleFileError, hint="try this")


def test_size_bound(tmp_path):
    with pytest.raises(InputFileError, match="larger than the 100 bytes accepted"):
        _read(tmp_path, json.dumps({"a": "x" * 200}), max_bytes=100)


def test_special_files_are_refused_without_hanging(tmp_path):
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)  # no writer: a plain open() would block forever
    result: list = []
    t = threading.Thread(target=lambda: result.append(pytest.raises(InputFileError, _io.read_json, fifo, "test file")),
                         daemon=True)
    t.start()
    t.join(10)
    assert not t.is_alive(), "reading a FIFO hung"
    assert "not a regular file" in str(result[0].value)
    with pytest.raises(InputFileError, match="not a regular file"):
        _io.read_json("/dev/zero", "test file")
    with pytest.raises(InputFileError, match="is a folder"):
        _io.read_json(tmp_path, "test file")


def test_os_errors_name_the_file(tmp_path):
    if os.path.exists("/proc/self/mem"):
        with pytest.raises(InputFileError, match=r"^/proc/self/mem: cannot read test file \(Input/output error\)"):
            _io.read_json("/proc/self/mem", "test file")  # reading offset 0 of one's own memory is EIO
    long = tmp_path / ("x" * 5000)
    with pytest.raises(InputFileError, match=r"\(5\d{3} chars\): cannot open test file \(File name too long\)"):
        _io.read_json(long, "test file")
    with pytest.raises(InputFileError, match="not a valid file name"):
        _io.read_json("a\0b", "test file")
    with pytest.raises(InputFileError) as info:
        _io.read_json(tmp_path / "new\nline.json", "test file")
    assert "\n" not in str(info.value)


@fuzz_settings(200)
@given(hostile_json())
def test_fuzz_read_json(tmp_path_factory, text):
    f = tmp_path_factory.mktemp("j") / "x.json"
    f.write_text(text, encoding="utf-8", errors="surrogatepass")
    with guard("read_json"):
        try:
            d = _io.read_json(f, "test file")
        except ALL_ERRORS:
            return
    assert isinstance(d, dict)


@fuzz_settings(100)
@given(json_values(), st.booleans())
def test_parse_json_round_trips_what_json_writes(value, wrap):
    doc = {"v": value} if wrap or not isinstance(value, dict) else value
    assert _io.parse_json(json.dumps(doc), "<test>", "test") == doc
