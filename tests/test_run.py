"""nightloc-run / Localizer: retrieval, result files, bad images, atomic outputs."""

from __future__ import annotations

import json
import zlib

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.errors import ImageError, MismatchError
from nightloc.runtime.index import build_index
from nightloc.runtime.pose import Pose, average_poses
from nightloc.runtime.run import Localizer, QueryItem, cli, resolve_inputs, run_queries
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


def test_fuse_topk_is_score_weighted_mean(world, tmp_path):
    out = tmp_path / "res.txt"
    r = _run(world, world["q"], "--condition", "night", "--fuse-topk", "3", "-o", out)
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (tmp_path / "res.jsonl").read_text().splitlines()]
    by = {
        int(n.split("/")[-1][:3]): Pose.from_list(make_pose(int(n.split("/")[-1][:3])))
        for row in rows
        for n in row["topk_names"]
    }
    for row in rows:
        ids = [int(n.split("/")[-1][:3]) for n in row["topk_names"][:3]]
        exp = average_poses([by[i] for i in ids], row["topk_scores"][:3])
        np.testing.assert_allclose(row["pose"][4:], exp.t, atol=1e-3)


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
    assert items == [QueryItem(q / "night" / "rear" / "002.png", "night/rear/002.png")]
    r = _run(world, q, lst, "--root", q, "--condition", "night", "-o", tmp_path / "r.txt")
    assert r.exit_code == 2 and "both give the result name 'rear/002.png'" in r.output


def test_strict_api_raises_image_error(world, tmp_path):
    (tmp_path / "night" / "rear").mkdir(parents=True)
    (tmp_path / "night" / "rear" / "z.png").write_bytes(b"")
    loc = Localizer(world["model"], world["idx"], threads=1)
    with pytest.raises(ImageError, match="zero-byte"):
        run_queries(loc, resolve_inputs([tmp_path]), ["night"], tmp_path / "o.txt", strict=True)


def test_robotcar_demo_smoke(tmp_path):
    demo = data_dir("robotcar-night-demo")
    model = make_tiny_model(tmp_path / "m")
    from nightloc.runtime.index import cli as index_cli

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
    assert [x["name"] for x in rows] == ["query1.jpg", "query2.jpg", "query3.jpg"]
    assert all(len(x["topk_names"]) == 5 and x["pose"] is None for x in rows)  # demo db has no poses
    assert "3 without pose" in r.output and (tmp_path / "r.txt").read_text() == ""
