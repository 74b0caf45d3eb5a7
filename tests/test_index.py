"""nightloc-index: HNSW over database descriptors, resumable build, integrity checks."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import fail_fsync_of
from nightloc.runtime.cli.index import cli
from nightloc.runtime.core.errors import (
    FormatError,
    ImageError,
    MismatchError,
    NightlocError,
    UnknownConditionError,
)
from nightloc.runtime.describe.describer import Describer
from nightloc.runtime.index import build as index_mod
from nightloc.runtime.index import build_index, load_index
from nightloc.runtime.index import hnsw as index_hnsw
from nightloc.runtime.index.shards import work_dir_of
from tiny_model import make_db_folder, make_images, make_pose, make_tiny_model, noisy, write_rgb

N = 24


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("w")
    images = make_images(N, seed=11)
    model = make_tiny_model(root / "model")
    db = make_db_folder(root / "data", images)
    idx = root / "idx"
    s = build_index(model, db, idx, threads=1, shard_size=10)
    return {"root": root, "images": images, "model": model, "db": db, "idx": idx, "summary": s}


def test_retrieves_right_image_for_noisy_copies(world):
    assert world["summary"].indexed == N and not world["summary"].skipped
    d = Describer(world["model"], threads=1)
    ix = load_index(world["idx"], d.manifest, d.manifest_hash)
    assert len(ix) == N
    for i, img in enumerate(world["images"]):
        ids, scores = ix.search(d.describe(noisy(img, seed=100 + i), "night"), k=3)
        assert ix.records[ids[0, 0]].name == f"db/{i:03d}.png"
        assert scores[0, 0] > scores[0, 1]


def test_records_and_metadata(world):
    ix = load_index(world["idx"], world["model"])
    r = ix.records[5]
    assert (r.name, r.condition, r.camera, r.place) == ("db/005.png", "overcast-reference", "rear", 5)
    np.testing.assert_allclose(r.pose.to_list(), make_pose(5), atol=1e-12)
    meta = json.loads((world["idx"] / "index.json").read_text())
    assert meta["space"] == "ip" and meta["ef"] == 64 and meta["M"] == 16 and meta["descriptor_dim"] == 48
    assert meta["model_manifest_sha256"] == Describer(world["model"]).manifest_hash
    assert sorted(p.name for p in world["idx"].iterdir()) == ["hnsw.bin", "index.json", "records.jsonl"]
    assert not work_dir_of(world["idx"]).exists()


def test_database_uses_its_own_conditions_bin(world, tmp_path):
    d = Describer(world["model"], threads=1)
    build_index(world["model"], world["db"], tmp_path / "i", describer=d)
    assert d.sessions.loaded == ("overcast",)  # overcast-reference -> overcast, no other branch


def test_model_mismatch_before_any_work(world, tmp_path):
    other = make_tiny_model(tmp_path / "other", dim=32, seed=1)
    with pytest.raises(MismatchError, match="dim 48, the model gives 32"):
        load_index(world["idx"], other)
    same_dim = make_tiny_model(tmp_path / "same", seed=2)
    with pytest.raises(MismatchError, match="rebuild the index"):
        load_index(world["idx"], same_dim)


def test_truncated_and_garbage_index_are_clear_errors(world, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(world["idx"], bad)
    h = bad / "hnsw.bin"
    data = h.read_bytes()
    h.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="truncated HNSW index"):
        load_index(bad)
    # a file shorter than hnswlib's header, with index.json agreeing on its size: the header read fails
    meta = json.loads((bad / "index.json").read_text())
    (bad / "index.json").write_text(json.dumps({**meta, "hnsw_size": 40}))
    h.write_bytes(data[:40])
    with pytest.raises(FormatError, match=r"truncated HNSW index \(40 bytes, header needs 96\)"):
        load_index(bad, verify=False)
    (bad / "index.json").write_text(json.dumps(meta))
    h.write_bytes(bytes(len(data)))  # right size, garbage header
    with pytest.raises(FormatError, match="header does not match"):
        load_index(bad)
    flipped = bytearray(data)
    flipped[-5] ^= 0xFF  # header fine, body corrupt
    h.write_bytes(bytes(flipped))
    with pytest.raises(FormatError, match="sha256"):
        load_index(bad)
    (bad / "index.json").write_text("{not json")
    with pytest.raises(FormatError, match="index.json:1: not valid JSON"):
        load_index(bad)


def test_interrupted_build_resumes_from_shards(world, tmp_path, monkeypatch):
    out = tmp_path / "idx"
    calls = {"n": 0}
    real = Describer.describe_bin

    def flaky(self, img, b):
        calls["n"] += 1
        if calls["n"] == 15:
            raise KeyboardInterrupt
        return real(self, img, b)

    monkeypatch.setattr(Describer, "describe_bin", flaky)
    with pytest.raises(KeyboardInterrupt):
        build_index(world["model"], world["db"], out, threads=1, shard_size=10)
    assert not out.exists()  # nothing final half-written
    shards = sorted(p.name for p in work_dir_of(out).iterdir())
    assert shards == ["plan.json", "shard_00000.npz"]
    monkeypatch.setattr(Describer, "describe_bin", real)
    s = build_index(world["model"], world["db"], out, threads=1, shard_size=10)
    assert s.resumed_shards == 1 and s.indexed == N
    assert (out / "hnsw.bin").read_bytes() == (world["idx"] / "hnsw.bin").read_bytes()
    assert not work_dir_of(out).exists()


def test_stale_work_dir_needs_restart(world, tmp_path, monkeypatch):
    out = tmp_path / "idx"
    work = work_dir_of(out)
    work.mkdir()
    (work / "plan.json").write_text(json.dumps({"model_manifest_sha256": "other"}))
    with pytest.raises(MismatchError, match="--restart"):
        build_index(world["model"], world["db"], out, threads=1)
    assert build_index(world["model"], world["db"], out, threads=1, restart=True).indexed == N


def test_bad_images_skipped_or_fatal_with_strict(world, tmp_path):
    db = make_db_folder(tmp_path / "d", world["images"][:6])
    (db / "db" / "001.png").write_bytes(b"")  # zero-byte
    data = (db / "db" / "002.png").read_bytes()
    (db / "db" / "002.png").write_bytes(data[: len(data) // 3])  # truncated
    (db / "db" / "003.png").write_text("not an image at all")  # non-image
    s = build_index(world["model"], db, tmp_path / "i", threads=1)
    assert s.indexed == 3
    assert sorted(p.rsplit("/", 1)[-1] for p, _ in s.skipped) == ["001.png", "002.png", "003.png"]
    assert any("zero-byte" in e for _, e in s.skipped)
    meta = json.loads((tmp_path / "i" / "index.json").read_text())
    assert len(meta["skipped"]) == 3
    with pytest.raises(ImageError, match="001.png: zero-byte"):
        build_index(world["model"], db, tmp_path / "j", threads=1, strict=True)
    assert not (tmp_path / "j").exists()


def test_plain_folder_needs_known_condition(world, tmp_path):
    for i, img in enumerate(world["images"][:4]):
        write_rgb(tmp_path / "plain" / f"{i}.jpg", img)
    with pytest.raises(UnknownConditionError, match="twilight"):
        build_index(world["model"], tmp_path / "plain", tmp_path / "i", condition="twilight")
    s = build_index(world["model"], tmp_path / "plain", tmp_path / "i", condition="sun", threads=1)
    ix = load_index(tmp_path / "i", world["model"])
    assert s.indexed == 4 and {r.condition for r in ix.records} == {"sun"} and ix.records[0].pose is None


def test_cli(world, tmp_path):
    out = tmp_path / "idx"
    args = [
        "--model",
        str(world["model"]),
        "--db",
        str(world["db"]),
        "-o",
        str(out),
        "--threads",
        "1",
        "--ef",
        "40",
        "--hnsw-m",
        "8",
        "-q",
    ]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert f"indexed {N} images (0 skipped" in r.output
    meta = json.loads((out / "index.json").read_text())
    assert (meta["ef"], meta["M"]) == (40, 8)
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2 and "already exists" in r.output
    r = CliRunner().invoke(cli, [*args, "--overwrite"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(
        cli, ["--model", str(tmp_path / "nope"), "--db", str(world["db"]), "-o", str(tmp_path / "x")]
    )
    assert r.exit_code == 2 and "Error:" in r.output and "model directory not found" in r.output


def test_header_layout_matches_hnswlib(world):
    """The struct we parse is hnswlib's: count and M read back as written."""
    h = index_hnsw.read_header(world["idx"] / "hnsw.bin")
    assert (h[2], h[10], h[12]) == (N, 16, 200)


def test_default_ef_steps_at_every_ef_by_size_boundary():
    """Up to and including each limit the step's ef, one image more the next step's (or EF_LARGE)."""
    steps = index_hnsw.EF_BY_SIZE
    efs = [ef for _, ef in steps] + [index_hnsw.EF_LARGE]
    assert efs == sorted(set(efs)) and [lim for lim, _ in steps] == sorted({lim for lim, _ in steps})
    assert index_hnsw.default_ef(1) == efs[0]
    for j, (limit, ef) in enumerate(steps):
        assert index_hnsw.default_ef(limit) == ef
        assert index_hnsw.default_ef(limit + 1) == efs[j + 1]


@pytest.mark.parametrize(
    "table,expect",
    [
        (((N - 1, 16), (N, 32)), 32),  # N images: exactly at the second limit
        (((N, 16), (N + 1, 32)), 16),  # exactly at the first limit
        (((N - 1, 16),), None),  # one image past the last limit: EF_LARGE
    ],
)
def test_build_stores_the_ef_of_its_size_step(world, tmp_path, monkeypatch, table, expect):
    monkeypatch.setattr(index_hnsw, "EF_BY_SIZE", table)
    build_index(world["model"], world["db"], tmp_path / "i", threads=1)
    stored = json.loads((tmp_path / "i" / "index.json").read_text())["ef"]
    assert stored == (index_hnsw.EF_LARGE if expect is None else expect)
    assert load_index(tmp_path / "i", world["model"]).hnsw.ef == stored


def test_build_picks_ef_from_size_and_run_can_override(world, tmp_path, monkeypatch):
    monkeypatch.setattr(index_hnsw, "EF_BY_SIZE", ((10, 16), (20, 32)))  # N=24 images -> the large ef
    build_index(world["model"], world["db"], tmp_path / "i", threads=1)
    assert json.loads((tmp_path / "i" / "index.json").read_text())["ef"] == index_hnsw.EF_LARGE
    ix = load_index(tmp_path / "i", world["model"], ef=7)
    assert ix.ef == 7 and ix.hnsw.ef == 7
    d = Describer(world["model"], threads=1)
    ids, _ = ix.search(d.describe(noisy(world["images"][2], seed=5), "night"), k=3)
    assert ix.hnsw.ef == 7 and ix.records[ids[0, 0]].name == "db/002.png"  # k=3 < ef: ef kept
    assert load_index(tmp_path / "i", world["model"]).ef == index_hnsw.EF_LARGE
    with pytest.raises(ValueError, match="ef must be >= 1"):
        load_index(tmp_path / "i", world["model"], ef=0)


# -- integrity of records.jsonl, precision, outputs -------------------------------------
def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tree(root) -> dict[str, str]:
    return {str(p.relative_to(root)): _sha(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_edited_or_reordered_records_are_refused(world, tmp_path):
    meta = json.loads((world["idx"] / "index.json").read_text())
    assert meta["records_sha256"] == _sha(world["idx"] / "records.jsonl")
    bad = tmp_path / "bad"
    shutil.copytree(world["idx"], bad)
    lines = (bad / "records.jsonl").read_text().splitlines(keepends=True)
    (bad / "records.jsonl").write_text("".join([lines[1], lines[0], *lines[2:]]))  # same count, swapped
    with pytest.raises(FormatError, match=r"records.jsonl: records do not match index.json \(sha256"):
        load_index(bad, world["model"])
    edited = json.loads(lines[3])
    edited["pose"][4] += 1.0  # a moved database pose
    (bad / "records.jsonl").write_text("".join([*lines[:3], json.dumps(edited) + "\n", *lines[4:]]))
    with pytest.raises(FormatError, match="records do not match"):
        load_index(bad, world["model"])


def test_precision_mismatch_is_refused_with_the_fix(world):
    with pytest.raises(MismatchError, match="holds fp32 descriptors .* int8 graphs: pass --precision fp32"):
        load_index(world["idx"], world["model"], precision="int8")
    assert load_index(world["idx"], world["model"], precision="fp32").meta["precision"] == "fp32"


def _cli_args(world, out, *extra):
    return [
        "--model",
        str(world["model"]),
        "--db",
        str(world["db"]),
        "-o",
        str(out),
        "--threads",
        "1",
        "-q",
        *extra,
    ]


def test_output_that_is_an_input_is_refused_before_work(world, monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(index_mod, "Describer", refuse)
    model_before, db_before = _tree(world["model"]), _tree(world["db"])
    for out in (world["model"], world["db"], world["db"] / "db", world["model"] / "idx"):
        r = CliRunner().invoke(cli, _cli_args(world, out, "--overwrite"))
        assert r.exit_code == 2 and "the input" in r.output and str(out) in r.output, r.output
    assert _tree(world["model"]) == model_before and _tree(world["db"]) == db_before


def test_existing_file_or_foreign_folder_is_never_replaced(world, tmp_path):
    f = tmp_path / "F"
    f.write_text("keep me")
    r = CliRunner().invoke(cli, _cli_args(world, f, "--overwrite"))
    assert r.exit_code == 2 and "is a file, not a folder" in r.output
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["F"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    r = CliRunner().invoke(cli, _cli_args(world, mine, "--overwrite"))
    assert r.exit_code == 2 and "no index.json" in r.output and (mine / "notes.txt").read_text() == "precious"
    r = CliRunner().invoke(cli, _cli_args(world, tmp_path / "ok"))
    assert r.exit_code == 0, r.output
    for _ in range(2):  # repeated --overwrite runs keep working and leave nothing beside the index
        r = CliRunner().invoke(cli, _cli_args(world, tmp_path / "ok", "--overwrite"))
        assert r.exit_code == 0, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["F", "mine", "ok"]


def test_build_where_every_image_is_bad_leaves_no_work_dir(world, tmp_path):
    db = make_db_folder(tmp_path / "d", world["images"][:4])
    for p in (db / "db").iterdir():
        p.write_bytes(b"")
    (db / "db" / "002.png").write_text("not an image")
    with pytest.raises(NightlocError, match="no database image could be described"):
        build_index(world["model"], db, tmp_path / "i", threads=1)
    assert not (tmp_path / "i").exists() and not work_dir_of(tmp_path / "i").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    args = ["--model", str(world["model"]), "--db", str(db), "-o", str(tmp_path / "i"), "-q"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert r.output.startswith(  # the causes, commonest first, with how many share each
        f"Error: {db}: no database image could be described (4 failed: 3 x zero-byte file (e.g. "
        f"{db / 'db' / '000.png'}); 1 x not a readable image ("
    ), r.output
    assert r.output.strip().endswith(f" (e.g. {db / 'db' / '002.png'}))"), r.output


@pytest.mark.parametrize(
    "key, value", [("max_side", 100000), ("scales", []), ("max_side", 0), ("scales", [-1.0])]
)
def test_edited_manifest_values_are_an_error_before_any_work(world, tmp_path, key, value):
    model = tmp_path / "model"
    shutil.copytree(world["model"], model)
    raw = json.loads((model / "manifest.json").read_text())
    raw[key] = value
    (model / "manifest.json").write_text(json.dumps(raw))
    out = tmp_path / "idx"
    r = CliRunner().invoke(cli, ["--model", str(model), "--db", str(world["db"]), "-o", str(out), "-q"])
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert r.output.startswith(f"Error: {model / 'manifest.json'}: '{key}' must be"), r.output
    assert not out.exists() and not work_dir_of(out).exists()


def test_plain_folder_without_condition_says_it_is_the_reference(world, tmp_path):
    for i, img in enumerate(world["images"][:3]):
        write_rgb(tmp_path / "plain" / f"{i}.png", img)
    args = ["--model", str(world["model"]), "--db", str(tmp_path / "plain"), "--threads", "1", "-q"]
    r = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "i")])
    assert r.exit_code == 0, r.output
    assert "plain folder of images (no poses.csv)" in r.output and "'overcast-reference'" in r.output
    assert {x.condition for x in load_index(tmp_path / "i").records} == {"overcast-reference"}
    r = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "j"), "--condition", "sun"])
    assert r.exit_code == 0 and "plain folder" not in r.output
    assert "a plain folder without it is taken as overcast-reference" in " ".join(
        CliRunner().invoke(cli, ["-h"]).output.split()
    )


def test_default_shard_size_keeps_work_of_a_small_interrupted_build(world, tmp_path, monkeypatch):
    assert [index_mod.default_shard_size(n) for n in (5, 24, 1000, 10**6)] == [16, 16, 100, 256]
    out = tmp_path / "idx"
    calls = {"n": 0}
    real = Describer.describe_bin

    def interrupted(self, img, b):
        calls["n"] += 1
        if calls["n"] == 20:  # in the second shard of 16
            raise KeyboardInterrupt
        return real(self, img, b)

    monkeypatch.setattr(Describer, "describe_bin", interrupted)
    r = CliRunner().invoke(
        cli, ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(out), "-q"]
    )
    # the 24-image build kept its first shard, and says how to resume
    assert r.exit_code == 130
    assert "interrupted: 1 finished shard(s) kept in" in r.output and "run the same command again" in r.output
    assert sorted(p.name for p in work_dir_of(out).iterdir()) == ["plan.json", "shard_00000.npz"]
    monkeypatch.setattr(Describer, "describe_bin", real)
    s = build_index(world["model"], world["db"], out, threads=1)
    assert s.resumed_shards == 1 and s.indexed == N


def test_progress_lines_without_a_terminal(world, tmp_path):
    """In a log (no terminal) the build prints progress lines and the HNSW start and end."""
    r = CliRunner().invoke(
        cli, ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(tmp_path / "i")]
    )
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert f"describing database: 0/{N} ..." in lines
    assert any(ln.startswith(f"describing database: {N}/{N} (100 %) done in") for ln in lines)
    assert any("describing database: 16/24 (67 %) after" in ln for ln in lines)  # after the first shard
    assert any(ln.startswith(f"building the HNSW index: {N} descriptors") for ln in lines)
    assert any(ln.startswith("HNSW index built in") for ln in lines)


def test_skip_missing_images_named_by_poses_csv(world, tmp_path):
    db = tmp_path / "db"
    shutil.copytree(world["db"], db)
    (db / "db" / "003.png").unlink()
    args = ["--model", str(world["model"]), "--db", str(db), "-q"]
    r = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "a")])
    assert r.exit_code == 2 and "003.png not found" in r.output and "--skip-missing" in r.output
    r = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "b"), "--skip-missing"])
    assert r.exit_code == 0, r.output
    assert f"indexed {N - 1} images" in r.output


# -- issue 33: bad input, round two -------------------------------------------------------
def _interrupt_after(monkeypatch, n: int) -> None:
    """Make the n-th describe_bin call raise KeyboardInterrupt."""
    calls = {"n": 0}
    real = Describer.describe_bin

    def flaky(self, img, b):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        return real(self, img, b)

    monkeypatch.setattr(Describer, "describe_bin", flaky)


def test_resumed_shard_whose_image_changed_is_described_again(world, tmp_path, monkeypatch):
    from nightloc.runtime.imaging.images import read_image

    db = tmp_path / "d"
    shutil.copytree(world["db"], db)
    out = tmp_path / "idx"
    _interrupt_after(monkeypatch, 15)  # shard 0 (images 0..9) finished, shard 1 not
    with pytest.raises(KeyboardInterrupt):
        build_index(world["model"], db, out, threads=1, shard_size=10)
    monkeypatch.undo()
    changed = db / "db" / "003.png"
    write_rgb(changed, make_images(1, seed=99)[0])  # other bytes, same name
    st = changed.stat()
    os.utime(changed, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    s = build_index(world["model"], db, out, threads=1, shard_size=10)
    assert (s.resumed_shards, s.changed_shards, s.indexed) == (0, 1, N)
    assert "1 redone: their images changed" in s.line()
    d = Describer(world["model"], threads=1)
    ix = load_index(out, world["model"])
    i = [r.name for r in ix.records].index("db/003.png")
    want = d.describe_bin(read_image(changed), "overcast")
    assert float(ix.vectors([i])[0] @ want) > 0.999  # the new image's descriptor, not the old one
    # an untouched interrupted build still resumes its shard
    out2 = tmp_path / "idx2"
    _interrupt_after(monkeypatch, 15)
    with pytest.raises(KeyboardInterrupt):
        build_index(world["model"], db, out2, threads=1, shard_size=10)
    monkeypatch.undo()
    s = build_index(world["model"], db, out2, threads=1, shard_size=10)
    assert (s.resumed_shards, s.changed_shards) == (1, 0)


def test_resumed_shard_whose_image_was_replaced_with_same_size_and_mtime_is_redone(
    world, tmp_path, monkeypatch
):
    import cv2

    from nightloc.runtime.imaging.images import read_image

    db = tmp_path / "d"
    shutil.copytree(world["db"], db)
    img = db / "db" / "003.png"
    stored = [cv2.IMWRITE_PNG_COMPRESSION, 0]  # a stored PNG: its size follows from the image size
    cv2.imwrite(str(img), world["images"][3][:, :, ::-1], stored)
    out = tmp_path / "idx"
    _interrupt_after(monkeypatch, 15)  # shard 0 (images 0..9) finished, shard 1 not
    with pytest.raises(KeyboardInterrupt):
        build_index(world["model"], db, out, threads=1, shard_size=10)
    monkeypatch.undo()
    st = img.stat()
    cv2.imwrite(str(img), make_images(1, seed=99)[0][:, :, ::-1], stored)  # another image, same bytes count
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns))  # and its old mtime (cp -p, rsync -a, tar)
    assert (img.stat().st_size, img.stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)
    s = build_index(world["model"], db, out, threads=1, shard_size=10)
    assert (s.resumed_shards, s.changed_shards, s.indexed) == (0, 1, N)
    ix = load_index(out, world["model"])
    i = [r.name for r in ix.records].index("db/003.png")
    want = Describer(world["model"], threads=1).describe_bin(read_image(img), "overcast")
    assert float(ix.vectors([i])[0] @ want) > 0.999  # the new image's descriptor, not the old one


def test_second_writer_of_one_index_stops_at_once(world, tmp_path, monkeypatch):
    from nightloc.runtime.core.io_utils import exclusive_lock

    out = tmp_path / "idx"
    with exclusive_lock(index_mod.lock_file_of(out), str(out)):  # another build is running
        described = []
        real = Describer.describe_bin
        monkeypatch.setattr(Describer, "describe_bin", lambda s, i, b: described.append(1) or real(s, i, b))
        r = CliRunner().invoke(cli, _cli_args(world, out))
        assert r.exit_code == 2, r.output
        assert f"Error: {out} is being written by process {os.getpid()}" in r.output
        assert len(r.output.strip().splitlines()) == 1 and not described
        assert not out.exists() and not work_dir_of(out).exists()  # no orphan work folder
        with pytest.raises(NightlocError, match="is being written by process"):
            build_index(world["model"], world["db"], out, threads=1)
    r = CliRunner().invoke(cli, _cli_args(world, out))  # the lock is free again
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["idx"]  # the lock file is gone


def test_names_with_whitespace_are_skipped_at_indexing(world, tmp_path):
    plain = tmp_path / "plain"
    for i, name in enumerate(["a.png", "with space.png", "new\nline.png", "b.png"]):
        write_rgb(plain / name, world["images"][i])
    r = CliRunner().invoke(
        cli,
        ["--model", str(world["model"]), "--db", str(plain), "--condition", "sun", "-o", str(tmp_path / "i")],
    )
    assert r.exit_code == 0, r.output
    assert "indexed 2 images (2 skipped" in r.output
    assert (
        f"skipped {plain / 'with space.png'}: its name 'with space.png' is empty or has whitespace"
        in r.output
    )
    assert "its name 'new\\nline.png'" in r.output
    assert [x.name for x in load_index(tmp_path / "i").records] == ["a.png", "b.png"]
    meta = json.loads((tmp_path / "i" / "index.json").read_text())
    assert len(meta["skipped"]) == 2
    with pytest.raises(NightlocError, match="has whitespace.*--strict"):
        build_index(world["model"], plain, tmp_path / "j", condition="sun", strict=True)


def test_non_finite_descriptors_are_never_indexed_nor_searched(world, tmp_path, monkeypatch):
    real = Describer.describe_bin
    bad = {int(world["images"][k].sum()) for k in (2, 7)}

    def nan_for_two(self, img, b):
        d = real(self, img, b)
        return d * np.nan if int(img.sum()) in bad else d

    monkeypatch.setattr(Describer, "describe_bin", nan_for_two)
    s = build_index(world["model"], world["db"], tmp_path / "i", threads=1)
    assert s.indexed == N - 2
    assert sorted(p.rsplit("/", 1)[-1] for p, _ in s.skipped) == ["002.png", "007.png"]
    assert all("non-finite values" in e for _, e in s.skipped)
    ix = load_index(tmp_path / "i", world["model"])
    assert np.isfinite(ix.vectors()).all()
    ids, scores = ix.search(real(Describer(world["model"]), world["images"][3], "overcast"), k=5)
    assert np.isfinite(scores).all()
    with pytest.raises(ImageError, match="non-finite"):
        ix.search(np.full(ix.dim, np.nan, np.float32))


@pytest.mark.parametrize("name", ["shard_00000.npz", "records.jsonl"])
def test_disk_full_names_the_file_and_leaves_nothing_half_written(world, tmp_path, monkeypatch, name):
    out = tmp_path / "idx"
    fail_fsync_of(monkeypatch, name)
    r = CliRunner().invoke(cli, _cli_args(world, out))
    assert r.exit_code == 2
    where = work_dir_of(out) / name if name.startswith("shard") else out / name
    assert (
        r.output.strip()
        == f"Error: {where}: cannot write (No space left on device); nothing was left half-written"
    )
    assert not out.exists() and not list(tmp_path.rglob("*.tmp"))
    monkeypatch.undo()
    r = CliRunner().invoke(cli, _cli_args(world, out))  # room again: the same command finishes
    assert r.exit_code == 0, r.output


# -- backend options live behind the backend ----------------------------------------------
@pytest.mark.parametrize(
    "flags, named",
    [
        (["--nprobe", "4"], "--nprobe is an option of --backend faiss"),
        (["--factory", "Flat"], "--factory is an option of --backend faiss"),
        (["--no-refine"], "--refine/--no-refine is an option of --backend faiss"),
        (["--backend", "faiss", "--hnsw-m", "8"], "--hnsw-m is an option of --backend hnsw"),
    ],
)
def test_another_backends_option_is_a_one_line_error_before_any_work(
    world, tmp_path, monkeypatch, flags, named
):
    import nightloc.runtime.index.build as index_mod

    def no_work(*a, **k):
        raise AssertionError("the database was opened before the options were checked")

    monkeypatch.setattr(index_mod, "Describer", no_work)
    monkeypatch.setattr(index_mod, "load_database", no_work)
    out = tmp_path / "idx"
    args = ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(out), "-q", *flags]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2, r.output
    assert r.output.startswith("Error: ") and named in r.output and r.output.count("\n") == 1, r.output
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit)
    assert not out.exists() and not work_dir_of(out).exists()


def test_build_index_refuses_another_backends_option(world, tmp_path):
    with pytest.raises(NightlocError, match=r"--nprobe is an option of --backend faiss \(the hnsw index"):
        build_index(world["model"], world["db"], tmp_path / "i", threads=1, backend_options={"nprobe": 4})
    with pytest.raises(NightlocError, match="'lists' is not an option of the hnsw index backend"):
        build_index(world["model"], world["db"], tmp_path / "i", threads=1, backend_options={"lists": 4})
    assert not (tmp_path / "i").exists() and not work_dir_of(tmp_path / "i").exists()
    with pytest.raises(ValueError, match="M >= 2"):  # the backend checks its own values before describing
        build_index(world["model"], world["db"], tmp_path / "i", threads=1, backend_options={"M": 1})


def test_links_and_gifs_in_a_folder_get_a_skip_line(world, tmp_path):
    plain = tmp_path / "plain"
    for i in range(2):
        write_rgb(plain / f"{i}.png", world["images"][i])
    (plain / "anim.gif").write_bytes(b"GIF89a" + bytes(40))
    os.symlink(plain / "gone.png", plain / "dangling.png")
    os.symlink(plain / "loop.png", plain / "loop.png")
    r = CliRunner().invoke(
        cli,
        ["--model", str(world["model"]), "--db", str(plain), "--condition", "sun", "-o", str(tmp_path / "i")],
    )
    assert r.exit_code == 0, r.output
    assert "indexed 2 images (3 skipped" in r.output
    for name, why in (
        ("anim.gif", "not a readable image (GIF, an unknown or unsupported format"),
        ("dangling.png", "broken symbolic link"),
        ("loop.png", "cannot read (Too many levels of symbolic links)"),
    ):
        assert f"skipped {plain / name}: {why}" in r.output, r.output


@pytest.mark.parametrize(
    "flag, value, bound",
    [("--threads", "-1", "x>=1"), ("--threads", "0", "x>=1"), ("--hnsw-m", "1", "x>=2"),
     ("--ef-construction", "0", "x>=1"), ("--ef", "-3", "x>=1")],
)  # fmt: skip
def test_non_positive_counts_are_refused_before_any_work(world, tmp_path, flag, value, bound):
    out = tmp_path / "idx"
    r = CliRunner().invoke(cli, [*_cli_args(world, out), flag, value])
    assert r.exit_code == 2, r.output
    assert f"Error: Invalid value for '{flag}'" in r.output and bound in r.output, r.output
    assert not out.exists() and not work_dir_of(out).exists()


def test_hnsw_vectors_are_the_stored_rows_in_any_insertion_order(tmp_path, monkeypatch):
    """vectors() reads hnsw.bin's rows in place: equal to hnswlib's get_items for every id,
    whatever order two threads inserted them in; a file it cannot lay out falls back."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(700, 48)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    meta = index_hnsw.build(tmp_path, [x[:300], x[300:]], len(x), 48, threads=2)
    meta.update(count=len(x), descriptor_dim=48)
    ix = index_hnsw.load(tmp_path, meta, verify=True, threads=2)
    ids = rng.permutation(len(x))[:250]
    got = ix.vectors(ids)
    assert got.dtype == np.float32 and got.shape == (250, 48)
    np.testing.assert_array_equal(got, x[ids])
    np.testing.assert_array_equal(got, np.asarray(ix.hnsw.get_items(ids.tolist()), np.float32))
    assert ix._rows is not None and len(ix._rows[1]) == len(x)  # read in place, not by get_items
    np.testing.assert_array_equal(ix.vectors([5]), x[[5]])
    monkeypatch.setattr(index_hnsw, "stored_vectors", lambda path, index: None)  # an unknown layout
    other = index_hnsw.load(tmp_path, meta, verify=False, threads=1)
    np.testing.assert_array_equal(other.vectors(ids), x[ids])
