"""Atomic writes: an output appears whole or not at all."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import pytest

from nightloc.runtime.core.io_utils import (
    atomic_dir,
    atomic_open,
    clean_stale_temps,
    sha256_file,
    write_json_atomic,
    write_text_atomic,
)


def _listing(d):
    return sorted(p.name for p in d.iterdir())


def test_write_text_and_json(tmp_path):
    write_text_atomic(tmp_path / "sub" / "a.txt", "hello\n")
    assert (tmp_path / "sub" / "a.txt").read_text() == "hello\n"
    write_json_atomic(tmp_path / "b.json", {"x": [1, 2]})
    assert json.loads((tmp_path / "b.json").read_text()) == {"x": [1, 2]}
    assert _listing(tmp_path) == ["b.json", "sub"]


def test_exception_leaves_no_file(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            f.write("half")
            raise RuntimeError("boom")
    assert _listing(tmp_path) == []


def test_exception_keeps_the_old_file(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(target) as f:
            f.write("new")
            raise KeyboardInterrupt
    assert target.read_text() == "old" and _listing(tmp_path) == ["out.txt"]


def test_atomic_dir(tmp_path):
    out = tmp_path / "world"
    with pytest.raises(ValueError):
        with atomic_dir(out) as d:
            (d / "x").write_text("1")
            raise ValueError("fail")
    assert _listing(tmp_path) == []
    with atomic_dir(out) as d:
        (d / "x").write_text("1")
    assert (out / "x").read_text() == "1"
    with pytest.raises(FileExistsError, match="overwrite"):
        with atomic_dir(out):
            pass
    with pytest.raises(ValueError):  # a failed overwrite keeps the old directory
        with atomic_dir(out, overwrite=True) as d:
            (d / "y").write_text("2")
            raise ValueError("fail")
    assert _listing(out) == ["x"]
    with atomic_dir(out, overwrite=True) as d:
        (d / "y").write_text("2")
    assert _listing(out) == ["y"] and _listing(tmp_path) == ["world"]


def test_sha256_file(tmp_path):
    p = tmp_path / "f.bin"
    data = bytes(range(256)) * 1000
    p.write_bytes(data)
    assert sha256_file(p, chunk=1000) == hashlib.sha256(data).hexdigest()


def _dead_pid() -> int:
    """The id of a process that has exited."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temps_of_killed_writers_are_removed(tmp_path):
    target = tmp_path / "out.txt"
    dead = _dead_pid()
    stale_file = tmp_path / f".out.txt.pid{dead}.abc123.tmp"
    stale_file.write_text("half")
    stale_dir = tmp_path / f".out.txt.pid{dead}.old.tmp"
    stale_dir.mkdir()
    (stale_dir / "x").write_text("1")
    live = tmp_path / f".out.txt.pid{os.getppid()}.zzz.tmp"  # a writer that still runs
    live.write_text("busy")
    other = tmp_path / f".other.txt.pid{dead}.abc.tmp"  # another output's temporary
    other.write_text("not mine")
    write_text_atomic(target, "new\n")
    assert target.read_text() == "new\n"
    assert _listing(tmp_path) == sorted([other.name, live.name, "out.txt"])
    assert clean_stale_temps(tmp_path / "other.txt") == [other] and not other.exists()


def test_atomic_dir_refuses_a_file_and_repeated_overwrites_leave_nothing(tmp_path):
    f = tmp_path / "F"
    f.write_text("keep")
    with pytest.raises(FileExistsError, match="is a file, not a folder"):
        with atomic_dir(f, overwrite=True):
            pytest.fail("no work for a file in the way")
    assert f.read_text() == "keep"
    out = tmp_path / "d"
    for i in range(3):
        with atomic_dir(out, overwrite=True) as d:
            (d / "n").write_text(str(i))
    assert (out / "n").read_text() == "2" and _listing(tmp_path) == ["F", "d"]
