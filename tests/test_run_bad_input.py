"""nightloc-run on bad input, round two (issue 33): list files with a byte-order mark, the
--condition error, and outputs that a failure must not leave behind."""

from __future__ import annotations

import errno
import os

import pytest
from click.testing import CliRunner

from nightloc.runtime.cli.run import cli
from nightloc.runtime.formats import hloc as hloc_mod
from nightloc.runtime.index import build_index
from nightloc.runtime.localize.queries import resolve_inputs
from tiny_model import make_db_folder, make_images, make_tiny_model, noisy, write_rgb

N = 8


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("w")
    images = make_images(N, seed=33)
    model = make_tiny_model(root / "model")
    db = make_db_folder(root / "data", images)
    build_index(model, db, root / "idx", threads=1)
    q = root / "q"
    for i in range(3):
        write_rgb(q / f"{i:03d}.png", noisy(images[i], seed=i))
    return {"root": root, "model": model, "idx": root / "idx", "q": q}


def _run(world, *args):
    base = ["--model", str(world["model"]), "--index", str(world["idx"]), "--threads", "1", "-q"]
    return CliRunner().invoke(cli, [*base, *map(str, args)])


def test_byte_order_mark_at_the_start_of_a_list_file(world, tmp_path):
    lst = tmp_path / "list.txt"
    lst.write_bytes("\ufeff000.png\n001.png\n".encode())
    items = resolve_inputs([lst], root=world["q"])
    assert [it.name for it in items] == ["000.png", "001.png"]
    assert items[0].path == world["q"] / "000.png"


def test_unknown_condition_lists_each_name_once(world, tmp_path):
    r = _run(world, world["q"], "--condition", "twilight", "-o", tmp_path / "r.txt")
    assert r.exit_code == 2
    line = r.output.strip()
    assert line.startswith("Error: unknown condition 'twilight'; valid names:"), line
    names = line.split("valid names: ", 1)[1].removesuffix(", or auto").split(", ")
    assert len(names) == len(set(names)) and {"night", "sun", "overcast", "night-rain"} <= set(names)


def test_a_failure_after_the_work_leaves_no_output_behind(world, tmp_path, monkeypatch):
    out, pairs = tmp_path / "r.txt", tmp_path / "pairs.txt"

    def fail(*a, **k):
        raise ValueError("pair name 'a b.png' is empty or has whitespace")

    monkeypatch.setattr(hloc_mod, "write_pairs", fail)
    r = _run(world, world["q"], "--condition", "night", "-o", out, "--pairs", pairs)
    assert r.exit_code == 2 and "has whitespace" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no result file, no JSONL, no pairs
    monkeypatch.undo()
    r = _run(world, world["q"], "--condition", "night", "-o", out, "--pairs", pairs)  # no --overwrite needed
    assert r.exit_code == 0, r.output
    assert len(out.read_text().splitlines()) == 3 and pairs.stat().st_size > 0


def test_disk_full_names_the_result_file(world, tmp_path, monkeypatch):
    out = tmp_path / "r.txt"
    real = os.fsync

    def fsync(fd):
        if ".r.txt.pid" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    r = _run(world, world["q"], "--condition", "night", "-o", out)
    assert r.exit_code == 2
    assert (
        r.output.strip()
        == f"Error: {out}: cannot write (No space left on device); nothing was left half-written"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_looping_symlink_among_the_queries_is_a_skip_line(world, tmp_path):
    q = tmp_path / "q"
    q.mkdir()
    for f in sorted(world["q"].iterdir()):
        os.symlink(f, q / f.name)
    os.symlink(q / "loop.png", q / "loop.png")
    out = tmp_path / "r.txt"
    r = _run(world, q, "--condition", "night", "-o", out)
    assert r.exit_code == 0, r.output
    assert f"skipped {q / 'loop.png'}: cannot read (Too many levels of symbolic links)" in r.output
    assert "localized 3/4 images (1 failed" in r.output and "Traceback" not in r.output
    r = _run(world, q, "--condition", "night", "-o", tmp_path / "s.txt", "--strict")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert (
        r.output.startswith(f"Error: {q / 'loop.png'}: cannot read (Too many levels")
        and "--strict" in r.output
    )
    assert not (tmp_path / "s.txt").exists() and not (tmp_path / "s.jsonl").exists()


def test_a_run_that_localizes_nothing_leaves_none_of_its_outputs(world, tmp_path):
    d = tmp_path / "q"
    d.mkdir()
    (d / "a.png").write_bytes(b"")
    (d / "b.jpg").write_text("not an image")
    out, pairs = tmp_path / "out" / "r.txt", tmp_path / "out" / "pairs.txt"
    r = _run(world, d, "--condition", "night", "-o", out, "--pairs", pairs)
    assert r.exit_code == 1, r.output
    assert "localized 0/2 images (2 failed" in r.output and "nothing written" in r.output
    assert "no query image could be localized: all 2 failed" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["q"]  # no result file, JSONL, pairs or folder
    os.symlink(world["q"] / "000.png", d / "c.png")
    r = _run(world, d, "--condition", "night", "-o", out, "--pairs", pairs)  # the same command reruns
    assert r.exit_code == 0, r.output
    assert (
        len(out.read_text().splitlines()) == 1
        and len(out.with_suffix(".jsonl").read_text().splitlines()) == 3
    )


@pytest.mark.parametrize(
    "flag, value",
    [("--threads", "-1"), ("--threads", "0"), ("--queue", "-1"), ("--queue", "0"), ("--topk", "0"),
     ("--fuse-topk", "0"), ("--ef", "0")],
)  # fmt: skip
def test_non_positive_counts_are_refused_before_any_work(world, tmp_path, flag, value):
    out = tmp_path / "r.txt"
    args = ["--model", str(world["model"]), "--index", str(world["idx"]), "-q", str(world["q"])]
    r = CliRunner().invoke(cli, [*args, "--condition", "night", "-o", str(out), flag, value])
    assert r.exit_code == 2, r.output
    assert f"Error: Invalid value for '{flag}'" in r.output and "x>=1" in r.output, r.output
    assert "Traceback" not in r.output and not out.exists()
