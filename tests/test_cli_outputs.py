"""Output safety (needleshape._io): outputs against inputs and each other, special files, atomic writes."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from needleshape import _io
from needleshape.errors import NeedleShapeError, OutputError


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture
def files(tmp_path):
    a = tmp_path / "a.txt"
    a.write_text("input\n")
    return tmp_path, a


def test_output_is_an_input_by_path_symlink_or_hard_link(files):
    tmp, a = files
    with pytest.raises(OutputError, match="refusing to overwrite an input"):
        _io.check_outputs([a], [a])
    (tmp / "x").mkdir()
    with pytest.raises(OutputError, match="refusing to overwrite an input"):
        _io.check_outputs([a], [tmp / "." / "x" / ".." / "a.txt"])
    link_dir = tmp / "via"
    link_dir.symlink_to(tmp)
    with pytest.raises(OutputError, match="refusing to overwrite an input"):
        _io.check_outputs([a], [link_dir / "a.txt"])
    hard = tmp / "hard.txt"
    os.link(a, hard)
    with pytest.raises(OutputError, match="refusing to overwrite an input"):
        _io.check_outputs([a], [hard])
    # an input given through a symlink is still the same file
    alias = tmp / "alias.txt"
    alias.symlink_to(a)
    with pytest.raises(OutputError):
        _io.check_outputs([alias], [a])
    assert issubclass(OutputError, NeedleShapeError)


def test_two_outputs_that_coincide(files):
    tmp, _ = files
    (tmp / "sub").mkdir()
    with pytest.raises(OutputError, match="two different outputs"):
        _io.check_outputs([], [tmp / "o.csv", tmp / "sub" / ".." / "o.csv"])
    with pytest.raises(OutputError, match="two different outputs"):
        _io.check_outputs([], [], folders=[tmp / "d", tmp / "d"])
    with pytest.raises(OutputError, match="two different outputs"):
        _io.check_outputs([], [tmp / "d"], folders=[tmp / "d"])
    with pytest.raises(OutputError, match="replaced whole"):
        _io.check_outputs([], [tmp / "rec" / "x.csv"], records=[tmp / "rec"])


@pytest.mark.parametrize("kind", ["symlink", "fifo", "chardev", "dangling"])
def test_special_files_are_refused_and_left_alone(files, kind):
    tmp, a = files
    if kind == "symlink":
        out = tmp / "link.csv"
        out.symlink_to(a)
    elif kind == "dangling":
        out = tmp / "dangling.csv"
        out.symlink_to(tmp / "nowhere")
    elif kind == "fifo":
        out = tmp / "pipe"
        os.mkfifo(out)
    else:
        out = "/dev/null"
    with pytest.raises(OutputError, match="special file"):
        _io.check_outputs([], [out])
    with pytest.raises(OutputError, match="special file"):
        _io.atomic_write_text(out, "x")
    if kind == "symlink":
        assert os.path.islink(out) and a.read_text() == "input\n"
    elif kind == "fifo":
        assert os.path.exists(out) and not os.path.isfile(out)
    elif kind == "chardev":
        import stat

        assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_missing_unwritable_and_procfs_folders(tmp_path):
    with pytest.raises(OutputError, match="output folder .* does not exist"):
        _io.check_outputs([], [tmp_path / "missing" / "x.csv"])
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(OutputError, match="is not a folder"):
        _io.check_outputs([], [tmp_path / "file.txt" / "x.csv"])
    (tmp_path / "file.txt").unlink()
    with pytest.raises(OutputError, match="not writable|does not exist|not a folder"):
        _io.check_outputs([], ["/proc/shape.csv"])
    with pytest.raises(OutputError, match="not writable|does not exist"):
        _io.check_outputs([], [], folders=["/proc/self/plots"])
    # one level of a folder output is created, not a tree
    _io.check_outputs([], [tmp_path / "new" / "x.png"], folders=[tmp_path / "new"])
    with pytest.raises(OutputError, match="does not exist"):
        _io.check_outputs([], [], folders=[tmp_path / "a" / "b"])
    assert not (tmp_path / "new").exists()  # checking creates nothing
    assert [p.name for p in tmp_path.iterdir()] == []  # and leaves no probe behind


def test_record_folder_rules(files):
    tmp, a = files
    with pytest.raises(OutputError, match="holds the input"):
        _io.check_outputs([a], [], records=[tmp])
    (tmp / "mine").mkdir()
    (tmp / "mine" / "notes.txt").write_text("x")
    with pytest.raises(OutputError, match="not written by needleshape"):
        _io.check_outputs([], [], records=[tmp / "mine"])
    (tmp / "empty").mkdir()
    _io.check_outputs([], [], records=[tmp / "empty", tmp / "new"])
    with pytest.raises(OutputError, match="not a folder"):
        _io.check_outputs([], [], records=[a])


def test_nonexistent_inputs_and_non_paths_are_skipped(tmp_path):
    _io.check_outputs([None, "soft-hard-jig", "60:180", tmp_path / "nope.txt", "x" * 5000], [tmp_path / "o.csv"])


def test_atomic_write_replaces_and_cleans_stale_leftovers(tmp_path):
    target = tmp_path / "shape.csv"
    target.write_text("old\n")
    stale = tmp_path / f".shape.csv.{dead_pid()}.tmp"
    stale.write_text("half")
    mine = tmp_path / f".shape.csv.{os.getpid()}-7.tmp"  # a live process's (ours): kept
    mine.write_text("busy")
    other = tmp_path / f".other.csv.{dead_pid()}.tmp"  # another target's: not ours to judge now
    other.write_text("x")
    _io.atomic_write_text(target, "new\n")
    assert target.read_text() == "new\n"
    assert not stale.exists() and mine.exists() and other.exists()
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_atomic_write_interrupted_leaves_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "shape.csv"
    target.write_text("old\n")

    def boom(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        _io.atomic_write_text(target, "new\n")
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shape.csv"]


def test_atomic_folder_is_old_or_new(tmp_path):
    out = tmp_path / "record"
    with _io.atomic_folder(out, what="test") as d:
        (d / "a.txt").write_text("1")
        (d / "sub").mkdir()
        (d / "sub" / "b.txt").write_text("2")
        assert not out.exists()
    assert (out / "a.txt").read_text() == "1" and (out / _io.MARKER).exists()
    with pytest.raises(RuntimeError):
        with _io.atomic_folder(out) as d:
            (d / "c.txt").write_text("3")
            raise RuntimeError("cut short")
    assert sorted(p.name for p in out.iterdir()) == sorted([_io.MARKER, "a.txt", "sub"])
    with _io.atomic_folder(out) as d:
        (d / "c.txt").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == sorted([_io.MARKER, "c.txt"])  # no stale files of the old run
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record"]


def test_atomic_folder_refuses_a_users_folder_and_repairs_a_cut_swap(tmp_path):
    users = tmp_path / "photos"
    users.mkdir()
    (users / "cat.png").write_bytes(b"\x89PNG")
    with pytest.raises(OutputError, match="not written by needleshape"):
        with _io.atomic_folder(users):
            pass
    assert (users / "cat.png").exists()
    # a swap cut between its two renames (fallback path): the next run puts the old record back
    old = tmp_path / f".rec.{dead_pid()}.old"
    old.mkdir()
    (old / _io.MARKER).write_text("")
    (old / "kept.txt").write_text("k")
    stale = tmp_path / f".rec.{dead_pid()}.tmp"
    stale.mkdir()
    _io.clean_stale(tmp_path, "rec")
    assert (tmp_path / "rec" / "kept.txt").exists() and not old.exists() and not stale.exists()


def test_atomic_folder_without_an_atomic_exchange(tmp_path, monkeypatch):
    monkeypatch.setattr(_io, "_exchange", lambda a, b: False)  # e.g. not Linux: two renames
    out = tmp_path / "record"
    for text in ("1", "2"):
        with _io.atomic_folder(out) as d:
            (d / "a.txt").write_text(text)
    assert (out / "a.txt").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record"]


def test_atomic_folder_given_as_dot_or_with_a_trailing_slash(tmp_path, monkeypatch):
    out = tmp_path / "rec"
    out.mkdir()
    monkeypatch.chdir(out)
    with _io.atomic_folder(".") as d:  # the (empty) current folder
        (d / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1"
    assert Path("a.txt").read_text() == "1"  # relative paths still work: we stand in the new folder
    monkeypatch.chdir(tmp_path)
    with _io.atomic_folder("rec/") as d:
        (d / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [_io.MARKER, "b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]
