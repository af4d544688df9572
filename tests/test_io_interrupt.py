"""A Ctrl-C that was swallowed on the way (a KeyboardInterrupt inside a ctypes callback, as numba's
LLVM object cache runs while it compiles) still keeps every atomic output from being committed."""

import signal

import pytest

from needleshape import _io


@pytest.fixture
def guard():
    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _io.install_interrupt_guard()
    yield
    _io._interrupted.clear()
    signal.signal(signal.SIGINT, previous)


def _swallowed_ctrl_c():
    try:
        signal.raise_signal(signal.SIGINT)  # the guard's handler runs here and raises
    except KeyboardInterrupt:
        pass  # what a ctypes callback does with it


def test_swallowed_interrupt_keeps_the_previous_folder(tmp_path, guard):
    out = tmp_path / "record"
    with _io.atomic_folder(out) as staging:
        (staging / "a.txt").write_text("first\n")
    with pytest.raises(KeyboardInterrupt):
        with _io.atomic_folder(out) as staging:
            (staging / "a.txt").write_text("second\n")
            _swallowed_ctrl_c()
    assert (out / "a.txt").read_text() == "first\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record"]  # no staging folder left


def test_swallowed_interrupt_keeps_the_previous_file(tmp_path, guard):
    out = tmp_path / "shape.csv"
    _io.atomic_write_text(out, "old\n")
    with pytest.raises(KeyboardInterrupt):
        with _io.atomic_writer(out) as fh:
            fh.write("new\n")
            _swallowed_ctrl_c()
    assert out.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shape.csv"]


def test_without_an_interrupt_outputs_commit(tmp_path, guard):
    out = tmp_path / "shape.csv"
    _io.atomic_write_text(out, "new\n")
    assert out.read_text() == "new\n"
