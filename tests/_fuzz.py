"""Shared pieces of the parser fuzz tests (tests/test_fuzz_*.py) and of tests/fuzz_report.py.

Every parser is a *target*: a hypothesis strategy of cases (mutations of the real files in
../shared/data and of the bundled data, structured hostile JSON, random bytes) and a function that
writes a case into a folder and parses it. A case *holds* when the parser returns or raises a
``needleshape.errors`` type with a one-line message, within :data:`HANG_S` seconds.

The real files are read, never written: mutations go to fresh temporary folders.
``NEEDLESHAPE_FUZZ_EXAMPLES=N`` sets every fuzz test's example count (the CI default is small).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from hypothesis import HealthCheck, settings, strategies as st

from needleshape.errors import NeedleShapeError

ALL_ERRORS = NeedleShapeError
#: An example that runs longer than this is a hang (generous: the CI machine may be busy).
HANG_S = 30.0
BUNDLED = Path(str(resources.files("needleshape") / "data"))


def shared_data() -> Path | None:
    env = os.environ.get("NEEDLESHAPE_SHARED")
    for c in ([Path(env) / "data"] if env else []) + [Path(__file__).resolve().parents[2] / "shared" / "data"]:
        if c.is_dir():
            return c
    return None


def fuzz_settings(default: int):
    """hypothesis settings: ``default`` examples (or NEEDLESHAPE_FUZZ_EXAMPLES), no deadline."""
    n = int(os.environ.get("NEEDLESHAPE_FUZZ_EXAMPLES", default))
    return settings(max_examples=n, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture, HealthCheck.large_base_example])


class Hang(Exception):
    """A parser ran past HANG_S seconds."""


@contextlib.contextmanager
def guard(what: str, seconds: float = HANG_S):
    """Raise :class:`Hang` if the block runs longer than ``seconds`` (SIGALRM; main thread only)."""
    def alarm(signum, frame):
        raise Hang(f"{what}: no answer within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(run: Callable[[], object]) -> str | None:
    """None if ``run`` held (returned, or raised a one-line needleshape error), else a signature."""
    try:
        with guard(getattr(run, "__name__", "parser")):
            run()
    except ALL_ERRORS as exc:
        msg = str(exc)
        if "\n" in msg or not msg.strip() or len(msg) > 2000:
            return f"{type(exc).__name__} with a message that is not one short line"
        return None
    except Hang:
        return "Hang"
    except BaseException as exc:  # noqa: BLE001 (the point is to catch what escapes)
        if isinstance(exc, KeyboardInterrupt):
            raise
        text = str(exc).splitlines()[0][:70] if str(exc) else ""
        return f"{type(exc).__name__}: {text}"
    return None


def assert_held(run: Callable[[], object]) -> None:
    sig = outcome(run)
    assert sig is None, f"a non-needleshape error escaped: {sig}"


# ------------------------------------------------------------------------------------ mutations
#: Byte strings that break parsers: huge and non-finite numbers, deep nesting, line breaks inside
#: fields, a field past the csv module's 131,072-character limit, counts that would allocate TBs.
TOKENS = [
    b"1e400", b"-1e400", b"9" * 400, b"NaN", b"Infinity", b"-Infinity", b"nan", b"inf", b"0", b"-1", b"-0",
    b"39999999999", b"1e20", b"1.5", b"true", b"null", b"[]", b"{}", b'""', b'"x"', b"[" * 3000, b"{" * 3000,
    b"]", b"}", b"[", b"{", b'"', b",", b":", b"\r", b"\n", b"\r\n", b"\x00", b"\xff\xfe", b"\t", b" ",
    b"a\rb", b'"a\rb"', b"x" * 140_000, b"1" * 140_000, b"#", b"\\", b"\\u0000", b"\\ud800", b"1,2,3",
]


@st.composite
def mutated_bytes(draw, original: bytes, max_ops: int = 4) -> bytes:
    """``original`` with 1..max_ops random edits (flips, hostile insertions, deletions, cuts)."""
    data = bytearray(original)
    for _ in range(draw(st.integers(1, max_ops))):
        kind = draw(st.sampled_from(["flip", "insert", "replace", "delete", "duplicate", "truncate"]))
        pos = draw(st.integers(0, len(data)))
        token = draw(st.one_of(st.sampled_from(TOKENS), st.binary(min_size=1, max_size=6)))
        if kind == "flip" and data:
            i = min(pos, len(data) - 1)
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "insert":
            data[pos:pos] = token
        elif kind == "replace":
            data[pos:pos + draw(st.integers(1, 24))] = token
        elif kind == "delete":
            del data[pos:pos + draw(st.integers(1, 64))]
        elif kind == "duplicate":
            n = draw(st.integers(1, 200))
            data[pos:pos] = data[pos:pos + n]
        elif kind == "truncate":
            del data[pos:]
    return bytes(data)


@dataclass(frozen=True)
class Raw:
    """JSON text written verbatim (what json.dumps cannot write: 1e400, 400 digits, NaN, 3000 '[')."""

    text: str


def dumps(value: object) -> str:
    """json.dumps that writes :class:`Raw` verbatim."""
    if isinstance(value, Raw):
        return value.text
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {dumps(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(dumps(v) for v in value) + "]"
    if isinstance(value, float) and not math.isfinite(value):
        return {math.inf: "Infinity", -math.inf: "-Infinity"}.get(value, "NaN")
    return json.dumps(value)


def json_values(max_leaves: int = 12):
    """Arbitrary JSON values (finite numbers, shallow enough for read_json)."""
    scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                        st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=8))
    return st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=6), c, max_size=4)),
                        max_leaves=max_leaves)


def hostile_values():
    """Values a field should never accept quietly: wrong types, huge or non-finite numbers, deep nests."""
    raw = st.sampled_from([Raw("1e400"), Raw("-1e400"), Raw("9" * 400), Raw("NaN"), Raw("Infinity"),
                           Raw("[" * 5000 + "]" * 5000), Raw("{" * 200 + "}" * 200), Raw('{"a": 1, "a": 2}')])
    numbers = st.sampled_from([0, -1, 1, 2, 3, 4, 7, 65, 65.0, 99, 2.5, -0.5, 1e-300, 1e300, 39999999999,
                               2**63, -(2**63), 10**20, 1.7976931348623157e308])
    wrong = st.sampled_from([None, True, False, "", "abc", "65", "1e400", "nan", [], {}, [1, 2], [[1, 2], [3, 4]],
                             {"1": 1}, {"65.0": [1, 2, 3]}, "x" * 5000, [None], [[None, None, None]] * 2])
    return st.one_of(raw, numbers, wrong, json_values(6), st.lists(numbers, min_size=0, max_size=200))


def _paths(value: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, prefix + (i,))
    return out


def _set(doc: object, path: tuple, value: object, delete: bool = False) -> object:
    if not path:
        return value
    head, rest = path[0], path[1:]
    doc = dict(doc) if isinstance(doc, dict) else list(doc)
    if rest:
        doc[head] = _set(doc[head], rest, value, delete)
    elif not delete:
        doc[head] = value
    elif isinstance(doc, dict):
        doc.pop(head, None)
    else:
        del doc[head]
    return doc


@st.composite
def mutated_json(draw, doc: dict, max_ops: int = 3) -> str:
    """``doc`` with 1..max_ops structural edits (replace a value, delete or add a key), as JSON text."""
    for _ in range(draw(st.integers(1, max_ops))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
        if op == "delete" and path:
            doc = _set(doc, path, None, delete=True)
        elif op == "add":
            target = path if isinstance(_get(doc, path), dict) else ()
            key = draw(st.one_of(st.sampled_from(["x", "", "1", "65.0", "# channels", "weights", "seed"]), st.text(max_size=4)))
            doc = _set(doc, target + (key,), draw(hostile_values())) if isinstance(_get(doc, target), dict) else doc
        else:
            doc = _set(doc, path, draw(hostile_values()))
    return dumps(doc)


def _get(doc: object, path: tuple) -> object:
    for p in path:
        doc = doc[p]
    return doc


def hostile_json():
    """Text that is almost JSON: token soup, deep nesting and mutated needle files."""
    soup = st.lists(st.sampled_from(['{', '}', '[', ']', '"a"', ':', ',', '1', '1e400', 'NaN', '-', '"', '\\', 'true',
                                     'null', ' ', '9' * 400, '"\\ud800"', '[' * 100]), max_size=60).map("".join)
    base = (BUNDLED / "example_needle.json").read_bytes()
    return st.one_of(soup, mutated_bytes(base).map(lambda b: b.decode("utf-8", "replace")),
                     mutated_json(json.loads(base)))


def input_case(originals: dict[str, bytes], *, structured: bool = True):
    """A (name, bytes) case: one of ``originals`` mutated byte-wise or (JSON) structurally."""
    names = sorted(originals)
    byte_case = st.sampled_from(names).flatmap(lambda n: mutated_bytes(originals[n]).map(lambda b: (n, b)))
    if not structured:
        return byte_case
    json_case = st.sampled_from(names).flatmap(
        lambda n: mutated_json(json.loads(originals[n])).map(lambda t: (n, t.encode("utf-8", "surrogatepass"))))
    return st.one_of(byte_case, json_case)
