"""The synthetic world: exact RobotCar layout, deterministic, geometry that co-visibility can use."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from nightloc.runtime.core.conditions import NIGHT_CONDITIONS, REFERENCE_CONDITION, ROBOTCAR_CONDITIONS
from nightloc.runtime.core.io_utils import sha256_file
from nightloc.runtime.readers import open_dataset
from nightloc.runtime.readers.nvm import read_nvm
from nightloc.runtime.readers.robotcar import read_calibration, read_query_locations, rig_poses
from nightloc.synth import (
    CAMERAS,
    QUERY_CONDITIONS,
    SynthConfig,
    build_world,
    cli,
    make_frames,
    synthesize,
)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return synthesize(tmp_path_factory.mktemp("synth") / "world", seed=0, quick=True)


def _hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_counts(world):
    info = json.loads((world / "synth.json").read_text())
    cfg = SynthConfig.quick()
    assert set(QUERY_CONDITIONS) == set(ROBOTCAR_CONDITIONS) - {REFERENCE_CONDITION}
    for cond in ROBOTCAR_CONDITIONS:
        for cam in ("left", "rear", "right"):
            files = sorted((world / "images" / cond / cam).iterdir())
            n = cfg.n_reference if cond == REFERENCE_CONDITION else cfg.n_queries
            assert len(files) == n and all(re.fullmatch(r"\d{16}\.jpg", f.name) for f in files)
            img = cv2.imread(str(files[0]))
            assert img.shape == (cfg.image_size, cfg.image_size, 3)
    rear = [p.stem for p in (world / "images").glob("*/rear/*.jpg")]
    assert len(rear) == len(set(rear))  # a timestamp is in one condition only
    for cam in ("left", "rear", "right"):
        assert {p.stem for p in (world / "images" / REFERENCE_CONDITION / cam).iterdir()} == {
            p.stem for p in (world / "images" / REFERENCE_CONDITION / "rear").iterdir()
        }
    cal = read_calibration(world)
    k = cal["rear"][0]
    s = cfg.image_size / 1024
    assert (k.fx, k.cx, k.cy) == pytest.approx((400 * s, 508.222931 * s, 498.187378 * s), abs=1e-5)
    assert cal["left"][1].shape == (4, 4)
    assert info["reference_images"] == 3 * cfg.n_reference and info["query_images"] == 27 * cfg.n_queries
    test = (world / "robotcar_v2_test.txt").read_text().split()
    assert test and all(re.fullmatch(r"rear/\d{16}\.png", n) for n in test)
    locs = read_query_locations(world)
    assert sum(len(v) for v in locs.values()) == info["query_images"]


def test_reads_back_through_the_robotcar_reader(world):
    cfg = SynthConfig.quick()
    ds = open_dataset(world)
    assert len(ds.database) == 3 * cfg.n_reference and all(r.points for r in ds.database)
    assert len(ds.queries) == 27 * cfg.n_queries
    assert Counter(q.condition for q in ds.queries) == {c: 3 * cfg.n_queries for c in QUERY_CONDITIONS}
    posed = [q for q in ds.queries if q.pose is not None]
    # rear poses from robotcar_v2_train.txt, left and right ones through the rig
    assert Counter(q.camera for q in posed) == {c: 9 * cfg.n_queries // 2 for c in ("left", "rear", "right")}
    full = open_dataset(world, test_poses=True)
    assert sum(q.pose is not None for q in full.queries) == 3 * 9 * cfg.n_queries
    raw = [c.raw_name for c in read_nvm(world / "3D-models/all-merged/all.nvm", with_points=False).cameras]
    assert all(re.fullmatch(r"\./overcast-reference/(left|rear|right)/\d{16}\.png", n) for n in raw)
    # every query has a reference image of its camera within a few metres (it can be localized)
    db = np.stack([r.pose.center for r in ds.database if r.camera == "rear"])
    for q in full.queries:
        if q.pose is not None:
            assert np.linalg.norm(db - q.pose.center, axis=1).min() < cfg.spacing


def test_derived_left_right_poses_equal_the_renderers(world):
    cfg = SynthConfig.quick()
    frames = make_frames(cfg, build_world(cfg))
    truth = {f"{f.condition}/{cam}/{f.ts}.jpg": f.cam_to_world(cam) for f in frames for cam in CAMERAS}
    ds = open_dataset(world, test_poses=True)
    side = [q for q in ds.queries if q.camera != "rear"]
    assert len(side) == 2 * 9 * cfg.n_queries and all(q.pose is not None for q in side)
    for q in side:
        T = truth[q.name]
        np.testing.assert_allclose(q.pose.cam_to_world(), T, atol=1e-6)
    # the same rig maps the reference model's rear cameras onto its left and right ones
    db = {r.name: r.pose for r in ds.database}
    rig = {cam: E for cam, (_, E) in read_calibration(world).items()}
    rear = {n: p for n, p in db.items() if "/rear/" in n}
    derived = rig_poses(rear, rig, set(db))
    assert len(derived) == 2 * len(rear)
    for n, p in derived.items():
        np.testing.assert_allclose(p.cam_to_world(), db[n].cam_to_world(), atol=1e-4)


def test_nearby_poses_share_more_points_than_far_ones(world):
    ds = open_dataset(world, cameras=["rear"])
    recs = sorted(ds.database, key=lambda r: r.pose.center[0])

    def jaccard(a, b):
        return len(a.points & b.points) / len(a.points | b.points)

    near = [jaccard(a, b) for a, b in zip(recs, recs[1:], strict=False)]
    far = [jaccard(a, b) for a in recs for b in recs if np.linalg.norm(a.pose.center - b.pose.center) > 25]
    assert far and min(near) > 0.3 and np.mean(far) < 0.5 * np.mean(near)


def test_points_project_onto_their_colours(world):
    """NVM poses, points and rendered pixels agree (the world->camera convention is right)."""
    nvm = world / "3D-models/all-merged/all.nvm"
    m = read_nvm(nvm, keep_xyz=True)
    lines = [ln.split() for ln in nvm.read_text().splitlines()]
    start = next(i for i, t in enumerate(lines) if t == [str(m.n_points)] and i > len(m.cameras))
    rgb = np.array([[float(v) for v in t[3:6]] for t in lines[start + 1 : start + 1 + m.n_points]])
    cal = read_calibration(world)
    seen, colours = [], []
    for cam, pts in zip(m.cameras, m.points, strict=True):
        k = cal[cam.name.split("/")[1]][0]
        img = cv2.imread(str(world / "images" / cam.name))[:, :, ::-1]
        for p in sorted(pts)[:20]:
            x = cam.pose.R @ m.xyz[p] + cam.pose.t
            u, v = k.fx * x[0] / x[2] + k.cx, k.fy * x[1] / x[2] + k.cy
            seen.append(img[int(v), int(u)])
            colours.append(rgb[p])
    seen, colours = np.array(seen, float), np.array(colours)
    assert len(seen) > 200
    assert min(np.corrcoef(seen[:, c], colours[:, c])[0, 1] for c in range(3)) > 0.6


def test_night_is_darker_and_different(world):
    def mean(cond):
        return np.mean([cv2.imread(str(p)).mean() for p in (world / "images" / cond).glob("*/*.jpg")])

    day = mean(REFERENCE_CONDITION)
    for cond in NIGHT_CONDITIONS:
        assert mean(cond) < 0.6 * day
    assert mean("snow") > day  # snow whitens the ground


def test_deterministic_by_seed(world, tmp_path):
    again = synthesize(tmp_path / "again", seed=0, quick=True)
    assert _hashes(again) == _hashes(world)
    cfg = SynthConfig.quick(seed=1)
    cfg.conditions = ("night",)
    other = synthesize(tmp_path / "other", config=cfg)
    assert _hashes(other)["synth.json"] != _hashes(world)["synth.json"]
    ds = open_dataset(other)
    assert {q.condition for q in ds.queries} == {"night"}


def test_extra_night_test_frames_add_held_out_night_queries_and_keep_every_other_image(world, tmp_path):
    """nightloc-synth --extra-night-test N (the demo's denser night score): N more test frames per
    night condition, unposed in the queries, posed in the test ground truth; every image of the
    world without them is byte-identical, and synth.json of that world does not name the setting."""
    r = CliRunner().invoke(cli, [str(tmp_path / "x"), "--quick", "--extra-night-test", "3"])
    assert r.exit_code == 0, r.output
    x, base = _hashes(tmp_path / "x"), _hashes(world)
    cfg = SynthConfig.quick()
    assert "extra_night_test" not in json.loads((world / "synth.json").read_text())
    assert json.loads((tmp_path / "x" / "synth.json").read_text())["extra_night_test"] == 3
    images = {n for n in base if n.startswith("images/")}
    assert {n: x[n] for n in images} == {n: base[n] for n in images}
    added = {n for n in x if n.startswith("images/")} - images
    assert Counter(n.split("/")[1] for n in added) == {c: 3 * 3 for c in NIGHT_CONDITIONS}
    old_test = (world / "robotcar_v2_test.txt").read_text().splitlines()
    new_test = (tmp_path / "x" / "robotcar_v2_test.txt").read_text().splitlines()
    assert new_test[: len(old_test)] == old_test and len(new_test) == len(old_test) + 3 * len(
        NIGHT_CONDITIONS
    )
    ds = open_dataset(tmp_path / "x", test_poses=True)
    rear = {q.name: q for q in ds.queries if q.camera == "rear"}
    for n in sorted(added):
        if "/rear/" in n:
            assert f"rear/{Path(n).stem}.png" in new_test and rear[n[len("images/") :]].pose is not None
    train = open_dataset(tmp_path / "x")  # not in the training split: no pose without the test truth
    assert sum(q.pose is not None for q in train.queries) == 3 * 9 * cfg.n_queries // 2
    r = CliRunner().invoke(cli, [str(tmp_path / "y"), "--quick", "--extra-night-test", "-1"])
    assert r.exit_code == 2 and "0<=x<=10000" in r.output and not (tmp_path / "y").exists()


def test_cli(tmp_path):
    out = tmp_path / "w"
    r = CliRunner().invoke(cli, [str(out), "--quick", "--image-size", "64", "--seed", "3"])
    assert r.exit_code == 0, r.output
    assert "reference" in r.output
    assert cv2.imread(str(next(out.glob("images/night/rear/*.jpg")))).shape[0] == 64
    r = CliRunner().invoke(cli, [str(out), "--quick"])
    assert r.exit_code == 2 and "already exists" in r.output
    for size in ("8", "4096"):  # bounded both ways
        r = CliRunner().invoke(cli, [str(tmp_path / "x"), "--image-size", size])
        assert r.exit_code == 2 and "32<=x<=2048" in r.output and not (tmp_path / "x").exists()


def test_disk_full_names_the_image_and_leaves_nothing(tmp_path, monkeypatch):
    import errno

    real = Path.write_bytes
    calls = {"n": 0}

    def full(self, data):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    out = tmp_path / "w"
    r = CliRunner().invoke(cli, [str(out), "--quick"])
    assert r.exit_code != 0
    line = r.output.strip().splitlines()[-1]
    assert "cannot write (No space left on device)" in line and str(out) in line
    assert not out.exists() and list(tmp_path.iterdir()) == []
