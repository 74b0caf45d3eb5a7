"""Atomic writes: an output appears whole or not at all."""

from __future__ import annotations

import hashlib
import json

import pytest

from nightloc.runtime.io_utils import (
    atomic_dir,
    atomic_open,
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
