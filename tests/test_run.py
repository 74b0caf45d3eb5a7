"""nightloc-run / Localizer: retrieval, result files, bad images, atomic outputs."""

from __future__ import annotations

import hashlib
import json
import re
import signal
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.cli import run as run_mod
from nightloc.runtime.cli.run import cli
from nightloc.runtime.core.errors import ImageError, MismatchError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.index import build_index
from nightloc.runtime.localize.localizer import Localizer
from nightloc.runtime.localize.queries import QueryItem, list_line_path, resolve_inputs
from nightloc.runtime.localize.run import run_queries
from tiny_model import make_db_folder, make_images, make_pose, make_tiny_model, noisy, write_rgb

N = 16


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("w")
    images = make_images(N, seed=21)
    model = make_tiny_model(root / "model")
    db = make_db_folder(root / "data", images)
    build_index(model, db, root / "idx", threads=1)
    q = root / "q" / "night" / "rear"
    for i in range(6):
        write_rgb(q / f"{i:03d}.png", noisy(images[i], seed=i))
    return {"root": root, "images": images, "model": model, "idx": root / "idx", "q": root / "q"}


def _run(world, *args):
    base = ["--model", str(world["model"]), "--index", str(world["idx"]), "--threads", "1", "-q"]
    return CliRunner().invoke(cli, [*base, *map(str, args)])


def test_localizer_api(world):
    loc = Localizer(world["model"], world["idx"], threads=1, k=5)
    assert loc.describer.sessions.loaded == ()
    r = loc.localize(noisy(world["images"][3], seed=9), "night-rain", name="x.png")
    assert r.topk_names[0] == "db/003.png" and len(r.topk_names) == 5
    assert r.topk_scores == sorted(r.topk_scores, reverse=True)
    np.testing.assert_allclose(r.pose.to_list(), Pose.from_list(make_pose(3)).to_list())
    assert set(r.timings) == {"decode", "describe", "search", "pose"}
    assert loc.describer.sessions.loaded == ("night",)
    r2 = loc.localize(world["q"] / "night" / "rear" / "004.png", "night")
    assert r2.topk_names[0] == "db/004.png" and r2.name == "004.png"
    assert loc.index.ef == 64 and Localizer(world["model"], world["idx"], ef=300).index.hnsw.ef == 300


def test_result_file_format_exactly(world, tmp_path):
    out = tmp_path / "res.txt"
    r = _run(world, world["q"], "--condition-from-path", "-o", out)
    assert r.exit_code == 0, r.output
    assert "localized 6/6 images (0 failed" in r.output
    expect = "".join(
        f"rear/{i:03d}.png " + " ".join(repr(v) for v in Pose.from_list(make_pose(i)).to_list()) + "\n"
        for i in range(6)
    )
    assert out.read_text() == expect
    rows = [json.loads(x) for x in (tmp_path / "res.jsonl").read_text().splitlines()]
    assert [x["name"] for x in rows] == [f"night/rear/{i:03d}.png" for i in range(6)]
    assert all(x["topk_names"][0] == f"db/{i:03d}.png" for i, x in enumerate(rows))
    assert all(len(x["topk_names"]) == len(x["topk_scores"]) == 10 for x in rows)
    assert set(rows[0]["timings_ms"]) == {"decode", "describe", "search", "pose"}
    assert rows[0]["condition"] == "night" and rows[0]["bin"] == "night"


def _rot_y(a: float) -> np.ndarray:
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _expected_fused(ids: list[int], scores: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """(q, t) of the score-weighted mean of make_pose(i), computed without runtime.pose.

    make_pose(i) is a rotation of 0.1 i about y with t = (2i, 0.5i, -1): the weighted mean
    rotation about one axis is the circular mean of the angles, the centre the weighted mean.
    """
    w = np.clip(np.asarray(scores, dtype=np.float64), 0, None)
    w = w / w.sum()
    angles = 0.1 * np.asarray(ids, dtype=np.float64)
    centres = [-_rot_y(a).T @ np.array([2.0 * i, 0.5 * i, -1.0]) for a, i in zip(angles, ids, strict=True)]
    a = np.arctan2((w * np.sin(angles)).sum(), (w * np.cos(angles)).sum())
    c = (np.stack(centres) * w[:, None]).sum(0)
    return np.array([np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]), -_rot_y(a) @ c


def test_fuse_topk_is_score_weighted_mean(world, tmp_path):
    out = tmp_path / "res.txt"
    r = _run(world, world["q"], "--condition", "night", "--fuse-topk", "3", "-o", out)
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (tmp_path / "res.jsonl").read_text().splitlines()]
    loc = Localizer(world["model"], world["idx"], threads=1, fuse_topk=3)
    moved = 0
    for row in rows:
        exact = loc.localize(row["path"], "night")  # the same search, scores not rounded
        assert exact.topk_names == row["topk_names"]
        np.testing.assert_allclose(exact.topk_scores, row["topk_scores"], atol=1e-6)
        ids = [int(n.split("/")[-1][:3]) for n in exact.topk_names[:3]]
        q, t = _expected_fused(ids, exact.topk_scores[:3])
        np.testing.assert_allclose(row["pose"][:4], q, atol=1e-9)
        np.testing.assert_allclose(row["pose"][4:], t, atol=1e-9)
        moved += not np.allclose(t, make_pose(ids[0])[4:], atol=1e-3)
    assert moved == len(rows)  # the fused pose is not the top-1 pose


def _png_with_size(path, w, h):
    """A real PNG whose IHDR claims w x h (a decompression-bomb shaped header)."""
    ok, buf = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    b = bytearray(buf.tobytes())
    b[16:20], b[20:24] = w.to_bytes(4, "big"), h.to_bytes(4, "big")
    b[29:33] = zlib.crc32(bytes(b[12:29])).to_bytes(4, "big")
    path.write_bytes(bytes(b))


@pytest.fixture()
def mixed(world, tmp_path):
    """Good queries, every kind of bad file, and gray / RGBA / 16-bit images."""
    d = tmp_path / "mixed" / "night" / "rear"
    imgs = world["images"]
    write_rgb(d / "000.png", noisy(imgs[0]))
    (d / "001.png").write_bytes(b"")
    data = (world["q"] / "night" / "rear" / "001.png").read_bytes()
    (d / "002.png").write_bytes(data[: len(data) // 3])
    (d / "003.jpg").write_text("hello, not a jpeg")
    _png_with_size(d / "004.png", 100_000, 100_000)
    cv2.imwrite(str(d / "005.png"), cv2.cvtColor(imgs[5], cv2.COLOR_RGB2GRAY))
    cv2.imwrite(str(d / "006.png"), cv2.cvtColor(imgs[6], cv2.COLOR_RGB2BGRA))
    cv2.imwrite(str(d / "007.png"), cv2.cvtColor(imgs[7], cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    lst = tmp_path / "list.txt"
    lst.write_text("# queries\nnight/rear/000.png\nnight/rear/missing.png\n")
    return tmp_path


def test_bad_images_reported_and_skipped(world, mixed):
    out = mixed / "res.txt"
    r = _run(world, mixed / "mixed", "--condition-from-path", "-o", out)
    assert r.exit_code == 0, r.output
    assert "localized 4/8 images (4 failed" in r.output
    for name, why in (
        ("001.png", "zero-byte"),
        ("002.png", "not a readable image"),
        ("003.jpg", "not a readable image"),
        ("004.png", "exceeds"),
    ):
        assert any(
            name in line and why in line for line in r.output.splitlines() if line.startswith("skipped")
        ), name
    names = [x.split()[0] for x in out.read_text().splitlines()]
    assert names == ["rear/000.png", "rear/005.png", "rear/006.png", "rear/007.png"]
    rows = {json.loads(x)["name"]: json.loads(x) for x in (mixed / "res.jsonl").read_text().splitlines()}
    assert rows["night/rear/006.png"]["topk_names"][0] == "db/006.png"  # RGBA
    assert rows["night/rear/007.png"]["topk_names"][0] == "db/007.png"  # 16-bit
    assert "error" in rows["night/rear/001.png"]
    # unreadable (missing) file named by a list file
    r = _run(world, mixed / "list.txt", "--root", mixed / "mixed", "--condition", "night", "-o", out)
    assert r.exit_code == 2 and f"{out} (-o/--out): already exists (pass --overwrite" in r.output
    r = _run(
        world, mixed / "list.txt", "--root", mixed / "mixed", "--condition", "night", "-o", out, "--overwrite"
    )
    assert r.exit_code == 0 and "missing.png: file not found" in r.output


@pytest.mark.parametrize("bad", ["001.png", "002.png", "003.jpg", "004.png"])
def test_strict_makes_each_bad_image_fatal(world, mixed, bad):
    keep = {"000.png", bad}
    for f in (mixed / "mixed" / "night" / "rear").iterdir():
        if f.name not in keep:
            f.unlink()
    out = mixed / "res.txt"
    r = _run(world, mixed / "mixed", "--condition", "night", "--strict", "-o", out)
    assert r.exit_code == 2 and bad in r.output and "--strict" in r.output
    assert not out.exists() and not (mixed / "res.jsonl").exists()
    assert not [p for p in mixed.iterdir() if p.name.startswith(".")]


def test_interrupted_run_leaves_no_partial_outputs(world, tmp_path, monkeypatch):
    loc = Localizer(world["model"], world["idx"], threads=1)
    real, calls = Localizer._localize, {"n": 0}

    def boom(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(Localizer, "_localize", boom)
    items = resolve_inputs([world["q"]])
    with pytest.raises(KeyboardInterrupt):
        run_queries(loc, items, ["night"] * len(items), tmp_path / "r.txt")
    assert list(tmp_path.iterdir()) == []


def test_condition_errors_list_valid_names(world, tmp_path):
    r = _run(world, world["q"], "--condition", "twilight", "-o", tmp_path / "r.txt")
    assert r.exit_code == 2 and "unknown condition 'twilight'" in r.output and "night-rain" in r.output
    assert "or auto" in r.output
    write_rgb(tmp_path / "flat" / "a" / "x.png", world["images"][0])
    r = _run(world, tmp_path / "flat", "--condition-from-path", "-o", tmp_path / "r.txt")
    assert r.exit_code == 2 and "no known condition in the path" in r.output and "overcast-summer" in r.output
    r = _run(world, world["q"], "-o", tmp_path / "r.txt")
    assert r.exit_code == 2 and "exactly one of" in r.output
    assert not (tmp_path / "r.txt").exists()


def test_index_model_mismatch_is_an_error_before_work(world, tmp_path):
    other = make_tiny_model(tmp_path / "other", seed=3)
    with pytest.raises(MismatchError):
        Localizer(other, world["idx"])
    r = CliRunner().invoke(
        cli,
        [
            str(world["q"]),
            "--condition",
            "night",
            "--model",
            str(other),
            "--index",
            str(world["idx"]),
            "-o",
            str(tmp_path / "r.txt"),
        ],
    )
    assert r.exit_code == 2 and "rebuild the index" in r.output


def test_inputs_folder_glob_list_and_duplicates(world, tmp_path):
    q = world["q"]
    assert [i.name for i in resolve_inputs([q])][:2] == ["night/rear/000.png", "night/rear/001.png"]
    g = resolve_inputs([str(q / "night" / "*" / "00[12].png")])
    assert [i.name for i in g] == ["rear/001.png", "rear/002.png"]
    lst = tmp_path / "l.txt"
    lst.write_text("night/rear/002.png SIMPLE_RADIAL 1024 1024 400 512 512 0\n\n")
    items = resolve_inputs([lst], root=q)
    assert items == [QueryItem(q / "night" / "rear" / "002.png", "night/rear/002.png", source=f"{lst}:1")]
    r = _run(world, q, lst, "--root", q, "--condition", "night", "-o", tmp_path / "r.txt")
    assert r.exit_code == 2 and "both give the result name 'night/rear/002.png'" in r.output


def test_strict_api_raises_image_error(world, tmp_path):
    (tmp_path / "night" / "rear").mkdir(parents=True)
    (tmp_path / "night" / "rear" / "z.png").write_bytes(b"")
    loc = Localizer(world["model"], world["idx"], threads=1)
    with pytest.raises(ImageError, match="zero-byte"):
        run_queries(loc, resolve_inputs([tmp_path]), ["night"], tmp_path / "o.txt", strict=True)


def test_robotcar_demo_smoke(tmp_path):
    demo = data_dir("robotcar-night-demo")
    model = make_tiny_model(tmp_path / "m")
    from nightloc.runtime.cli.index import cli as index_cli

    r = CliRunner().invoke(
        index_cli,
        [
            "--model",
            str(model),
            "--db",
            str(demo / "db"),
            "-o",
            str(tmp_path / "i"),
            "--condition",
            "overcast-reference",
            "--threads",
            "1",
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "indexed 5 images" in r.output
    r = CliRunner().invoke(
        cli,
        [
            str(demo / "query"),
            "--condition",
            "night",
            "--model",
            str(model),
            "--index",
            str(tmp_path / "i"),
            "-o",
            str(tmp_path / "r.txt"),
            "--threads",
            "1",
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    # the demo folder is a SPED-style set (query/ + db/ + pairs.csv): it names the queries
    assert f"result names: the SPED-style place set layout of {demo}" in r.output
    assert [x["name"] for x in rows] == ["query/query1.jpg", "query/query2.jpg", "query/query3.jpg"]
    assert all(len(x["topk_names"]) == 5 and x["pose"] is None for x in rows)  # demo db has no poses
    assert "3 without pose" in r.output and (tmp_path / "r.txt").read_text() == ""


# -- outputs never destroy inputs; the rest of the bad-input sweep -----------------------
def _hashes(*roots) -> dict[str, str]:
    """sha256 of every file under the given folders / files."""
    files = [f for r in roots for f in ([r] if r.is_file() else sorted(r.rglob("*"))) if f.is_file()]
    return {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


@pytest.fixture()
def no_work(monkeypatch):
    """Fail the test if nightloc-run gets as far as loading the model and index."""

    def refuse(*a, **k):
        raise AssertionError("the run started work before refusing its outputs")

    monkeypatch.setattr(run_mod, "Localizer", refuse)


@pytest.mark.parametrize(
    "flag,target",
    [
        ("-o", "idx/hnsw.bin"),
        ("--jsonl", "idx/records.jsonl"),
        ("-o", "idx/new.txt"),
        ("-o", "model/manifest.json"),
        ("-o", "q/night/rear/000.png"),
        ("-o", "q/results.txt"),
    ],
)
def test_outputs_that_are_or_lie_inside_inputs_are_refused_before_work(
    world, tmp_path, no_work, flag, target
):
    before = _hashes(world["idx"], world["model"], world["q"])
    target = world["root"] / target
    args = [world["q"], "--condition", "night", "--overwrite"]
    args += ["-o", target] if flag == "-o" else ["-o", tmp_path / "r.txt", "--jsonl", target]
    r = _run(world, *args)
    assert r.exit_code == 2, r.output
    assert str(target) in r.output and "the input" in r.output and "choose another path" in r.output
    assert _hashes(world["idx"], world["model"], world["q"]) == before
    assert not list(tmp_path.iterdir())


def test_output_through_a_symlink_to_an_input_is_refused(world, tmp_path, no_work):
    before = _hashes(world["idx"])
    link = tmp_path / "looks_new.txt"
    link.symlink_to(world["idx"] / "hnsw.bin")
    r = _run(world, world["q"], "--condition", "night", "-o", link, "--overwrite")
    assert r.exit_code == 2 and f"lies inside the input {world['idx']} (--index)" in r.output
    assert _hashes(world["idx"]) == before


def test_existing_outputs_need_overwrite_and_bad_paths_fail_before_work(world, tmp_path):
    out = tmp_path / "r.txt"
    assert _run(world, world["q"], "--condition", "night", "-o", out).exit_code == 0
    first = out.read_bytes()
    for extra in ([], ["--jsonl", tmp_path / "r.jsonl"]):
        r = _run(world, world["q"], "--condition", "night", "-o", out, *extra)
        assert r.exit_code == 2 and f"{out} (-o/--out): already exists (pass --overwrite" in r.output
    out.unlink()  # only the JSON-lines file is left: it still needs --overwrite
    r = _run(world, world["q"], "--condition", "night", "-o", out)
    assert r.exit_code == 2 and "r.jsonl (--jsonl): already exists" in r.output and not out.exists()
    r = _run(world, world["q"], "--condition", "night", "-o", out, "--overwrite")
    assert r.exit_code == 0 and out.read_bytes() == first
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    for bad, why in (
        (tmp_path / "adir", "is a folder; give a file path"),
        (tmp_path / "afile" / "r.txt", "is not a folder"),
    ):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(run_mod, "Localizer", lambda *a, **k: pytest.fail("work started"))
            r = _run(world, world["q"], "--condition", "night", "-o", bad, "--overwrite")
        assert r.exit_code == 2 and why in r.output and str(bad) in r.output, r.output


def test_names_with_spaces_skipped_at_the_start_and_good_results_kept(world, tmp_path):
    d = tmp_path / "q"
    for i in range(3):
        write_rgb(d / f"{i:03d}.png", noisy(world["images"][i], seed=i))
    write_rgb(d / "with space.png", noisy(world["images"][3]))
    out = tmp_path / "r.txt"
    r = _run(world, d, "--condition", "night", "-o", out)
    assert r.exit_code == 0, r.output
    skipped = [ln for ln in r.output.splitlines() if ln.startswith("skipped")]
    assert len(skipped) == 1 and "with space.png" in skipped[0] and "whitespace" in skipped[0]
    assert r.output.index("skipped") < r.output.index("localized 3/4 images (1 failed")
    assert [ln.split()[0] for ln in out.read_text().splitlines()] == ["000.png", "001.png", "002.png"]
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [x["name"] for x in rows if "error" in x] == ["with space.png"]


def test_list_files_allow_names_with_spaces(world, tmp_path):
    write_rgb(tmp_path / "night" / "rear" / "a b.png", world["images"][0])
    write_rgb(tmp_path / "night" / "rear" / "c.png", world["images"][1])
    lst = tmp_path / "l.txt"
    lst.write_text("night/rear/a b.png\nnight/rear/c.png SIMPLE_RADIAL 1024 1024 400 512 512 0\n")
    items = resolve_inputs([lst])
    assert [i.name for i in items] == ["night/rear/a b.png", "night/rear/c.png"]
    assert all(i.path.is_file() for i in items)
    assert list_line_path("x/a b.jpg SIMPLE_RADIAL 1 1 1 1 1 0") == "x/a b.jpg"
    assert list_line_path("readme") is None


def test_list_naming_a_missing_image_reports_file_and_line(world, tmp_path):
    write_rgb(tmp_path / "night" / "rear" / "c.png", world["images"][1])
    lst = tmp_path / "l.txt"
    lst.write_text("night/rear/c.png\n# a comment\nnight/rear/gone.png\n")
    out = tmp_path / "r.txt"
    r = _run(world, lst, "--condition", "night", "-o", out)
    assert r.exit_code == 0, r.output
    skipped = [ln for ln in r.output.splitlines() if ln.startswith("skipped")]
    assert len(skipped) == 1 and "gone.png" in skipped[0] and f"named by {lst}:3" in skipped[0]
    assert len(out.read_text().splitlines()) == 1


def test_every_image_failing_exits_1_with_a_summary(world, tmp_path):
    d = tmp_path / "q"
    d.mkdir()
    (d / "a.png").write_bytes(b"")
    (d / "b.jpg").write_text("not an image")
    r = _run(world, d, "--condition", "night", "-o", tmp_path / "r.txt")
    assert r.exit_code == 1, r.output
    assert "localized 0/2 images (2 failed" in r.output
    assert "no query image could be localized: all 2 failed" in r.output


def test_killed_run_leaves_a_temp_that_the_next_run_removes(world, tmp_path):
    out = tmp_path / "r.txt"
    script = (
        "import os, signal, sys\n"
        "from nightloc.runtime.core.io_utils import atomic_open\n"
        "with atomic_open(sys.argv[1]) as f:\n"
        "    f.write('half a line'); f.flush(); os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = subprocess.run([sys.executable, "-c", script, str(tmp_path / "r.jsonl")], timeout=60)
    assert p.returncode == -signal.SIGKILL
    stale = [f.name for f in tmp_path.iterdir() if f.name.startswith(".r.jsonl.") and f.name.endswith(".tmp")]
    assert len(stale) == 1
    r = _run(world, world["q"], "--condition", "night", "-o", out)
    assert r.exit_code == 0, r.output
    assert sorted(f.name for f in tmp_path.iterdir()) == ["r.jsonl", "r.txt"]


def test_database_without_poses_says_retrieval_worked(world, tmp_path):
    db = make_db_folder(tmp_path / "data", world["images"][:6], poses=False)
    build_index(world["model"], db, tmp_path / "idx", threads=1)
    out = tmp_path / "r.txt"
    base = ["--model", str(world["model"]), "--index", str(tmp_path / "idx"), "--threads", "1", "-q"]
    r = CliRunner().invoke(cli, [*base, str(world["q"]), "--condition", "night", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "localized 0/6 images (0 failed, 6 without pose)" in r.output
    assert (
        "retrieval worked for 6 queries" in r.output
        and f"top-k database names and scores are in {tmp_path / 'r.jsonl'}" in r.output
    )
    assert out.read_text() == ""
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [x["topk_names"][0] for x in rows] == [f"db/{i:03d}.png" for i in range(6)]


@pytest.mark.parametrize(
    "arr,problem",
    [
        (np.zeros((0, 0, 3), np.uint8), "empty image array"),
        (np.zeros((0, 5), np.uint8), "empty image array"),
        (np.zeros((4, 4, 3), np.float32), "uint8 or uint16"),
        (np.zeros((4, 4, 2), np.uint8), "got shape (4, 4, 2)"),
        (np.zeros((2, 4, 4, 3), np.uint8), "got shape (2, 4, 4, 3)"),
        (np.broadcast_to(np.zeros(1, np.uint8), (9000, 9000)), "9000x9000 exceeds"),  # no 81 MB allocated
    ],
)
def test_localize_validates_arrays(world, arr, problem):
    loc = Localizer(world["model"], world["idx"], threads=1)
    with pytest.raises(ImageError, match=re.escape(problem)) as e:
        loc.localize(arr, "night", name="frame.png")
    assert isinstance(e.value, ValueError) and "frame.png" in str(e.value)
    assert loc.describer.sessions.loaded == ()  # refused before any inference


def test_precision_mismatch_between_index_and_localizer(world, tmp_path):
    model = make_tiny_model(tmp_path / "m8", int8=True)
    build_index(
        model,
        make_db_folder(tmp_path / "d", world["images"][:4]),
        tmp_path / "i8",
        precision="int8",
        threads=1,
    )
    with pytest.raises(MismatchError, match="holds int8 descriptors .* fp32 graphs: pass --precision int8"):
        Localizer(model, tmp_path / "i8", threads=1)
    assert Localizer(model, tmp_path / "i8", precision="int8", threads=1).index.meta["precision"] == "int8"
    base = ["--model", str(model), "--index", str(tmp_path / "i8"), "--threads", "1", "-q"]
    r = CliRunner().invoke(
        cli, [*base, str(world["q"]), "--condition", "night", "-o", str(tmp_path / "r.txt")]
    )
    assert r.exit_code == 2 and "pass --precision int8" in r.output and not (tmp_path / "r.txt").exists()


# -- --condition auto ----------------------------------------------------------------------
def _real_day_night(dest):
    """Links to real day and night photos no part of the built-in classifier's training saw."""
    gp, rc = data_dir("gardens-point-100-199"), data_dir("robotcar-day-night-unpaired")
    pairs = [
        (p, "night" in p.parent.name)
        for f in ("day_left", "night_right")
        for p in sorted((gp / f).glob("Image1[7-9]?.jpg"))
    ]
    pairs += [(p, s == "night") for s in ("day", "night") for p in sorted((rc / s).glob("*.jpg"))]
    for p, night in pairs:
        link = dest / ("night" if night else "day") / f"{p.parent.name}-{p.name}"
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(p)
    return dest / "day", dest / "night"


def test_condition_auto_puts_night_photos_in_the_night_bin(world, tmp_path):
    """Acceptance: a model with no classifier of its own, real photos, the built-in classifier."""
    day, night = _real_day_night(tmp_path / "photos")
    out = tmp_path / "r.txt"
    r = _run(world, day, night, "--condition", "auto", "-o", out, "--jsonl", tmp_path / "r.jsonl")
    assert r.exit_code == 0, r.output
    assert "built-in day/night classifier" in r.output and "auto bins: " in r.output
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert len(rows) == 2 * 30 + 16
    right = [(x["bin"] == "night") == ("/night/" in x["path"]) for x in rows]
    assert np.mean(right) >= 0.9
    for x in rows:
        assert x["condition"] == "auto" and x["bins_searched"] == [x["bin"]]
        assert set(x["bin_probabilities"]) == {"night", "overcast"}
        assert x["bin_probability"] == max(x["bin_probabilities"].values()) >= 0.5
        assert x["timings_ms"]["classify"] > 0


def _counting_branch_runs(loc: Localizer) -> list[str]:
    """The bins ``loc`` describes with, one entry per branch run (describe_bin call), in order."""
    runs: list[str] = []
    real = loc.describer.describe_bin

    def describe_bin(img, b):
        runs.append(b)
        return real(img, b)

    loc.describer.describe_bin = describe_bin
    return runs


def test_auto_fallback_searches_two_bins_and_keeps_the_better_match(world, tmp_path):
    loc = Localizer(world["model"], world["idx"], threads=1, auto_fallback=1.0)
    runs = _counting_branch_runs(loc)
    img = noisy(world["images"][2], seed=9)
    got = loc.localize(img, condition="auto")
    assert got.searched == got.choice.ranked[:2] and got.bin in got.searched
    assert runs == got.searched  # two branch runs, one per bin searched
    scores = {b: loc.localize(img, condition=b).topk_scores[0] for b in got.searched}
    assert got.topk_scores[0] == pytest.approx(max(scores.values()))
    assert got.bin == max(scores, key=scores.get)
    plain_loc = Localizer(world["model"], world["idx"], threads=1)
    plain_runs = _counting_branch_runs(plain_loc)
    plain = plain_loc.localize(img, condition="auto")
    assert plain.searched == [plain.choice.top] and plain_runs == [plain.choice.top]  # one branch run


def test_condition_auto_errors(world, tmp_path):
    q = world["q"]
    r = _run(world, q, "--condition", "night", "--auto-fallback", "0.8", "-o", tmp_path / "a.txt")
    assert r.exit_code == 2 and "--auto-fallback goes with --condition auto" in r.output
    r = _run(world, q, "--condition", "auto", "--auto-fallback", "1.5", "-o", tmp_path / "b.txt")
    assert r.exit_code == 2 and "(0, 1]" in r.output
    seasons = make_tiny_model(tmp_path / "seasons", bins={"summer": ["summer"], "winter": ["winter"]})
    db = make_db_folder(tmp_path / "db", world["images"][:4])
    build_index(seasons, db, tmp_path / "si", condition="summer", threads=1)
    args = ["--model", seasons, "--index", tmp_path / "si", "-o", tmp_path / "c.txt", "-q"]
    r = CliRunner().invoke(cli, [str(q), "--condition", "auto", *map(str, args)])
    assert r.exit_code == 2, r.output
    line = r.output.strip()
    assert line.count("\n") == 0 and "summer" in line and "nightloc-train classifier" in line
    assert not (tmp_path / "c.txt").exists()
