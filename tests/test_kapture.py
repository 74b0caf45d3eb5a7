"""kapture datasets: the real sample's twin, and a kapture written by kapture itself."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import kapture  # the [kapture] extra; dev installs it
import kapture.io.csv
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.cli.index import cli as index_cli
from nightloc.runtime.cli.run import cli as run_cli
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.imaging.images import header_size
from nightloc.runtime.readers import detect_kind, find_layout, open_dataset
from nightloc.runtime.readers.robotcar import read_intrinsics


@pytest.fixture()
def sample():
    return data_dir("aachen-day-night-sample")


def test_same_poses_and_covisibility_as_the_nvm_reader(sample):
    kdir = sample / "kapture"
    assert detect_kind(kdir) == "kapture"
    k = open_dataset(kdir, images=sample / "images_upright")
    nvm = open_dataset(sample)  # the Aachen reader: NVM model of the same sample
    assert [r.name for r in k.database] == [r.name for r in nvm.database]
    for a, b in zip(k.database, nvm.database, strict=True):
        np.testing.assert_allclose(a.pose.t, b.pose.t, atol=1e-9)
        np.testing.assert_allclose(a.pose.q, b.pose.q, atol=1e-12)
        assert a.path == b.path and len(a.points) == len(b.points) > 0
    assert sorted(q.name for q in k.queries) == sorted(q.name for q in nvm.queries)
    assert {q.condition for q in k.queries} == {"day"} and all(q.pose is None for q in k.queries)


def test_missing_images_are_named(sample, tmp_path):
    with pytest.raises(FormatError, match=r"image db/1045.jpg of .*records_camera.txt not found"):
        open_dataset(sample / "kapture")  # the twin ships no records_data/
    with pytest.raises(FormatError, match="no image of the kapture records exists"):
        open_dataset(sample / "kapture", missing="skip")
    (tmp_path / "x").mkdir()
    with pytest.raises(FormatError, match="not a known dataset"):
        open_dataset(tmp_path / "x")


def _write_kapture(world, out):
    """A kapture dataset (mapping/ + query/) of the synthetic world, written by kapture."""
    from nightloc.runtime.readers.robotcar import load_robotcar

    ds = load_robotcar(world, with_points=False, test_poses=True)
    for part, recs in (
        ("mapping", ds.database),
        ("query", [q for q in ds.queries if q.condition == "night"]),
    ):
        sensors, records, traj = kapture.Sensors(), kapture.RecordsCamera(), kapture.Trajectories()
        for ts, r in enumerate(recs):
            cam = r.camera  # kapture's RobotCar Seasons import names its sensors left/rear/right
            sensors[cam] = kapture.Camera(kapture.CameraType.SIMPLE_PINHOLE, [96, 96, 37.5, 48, 48])
            records[ts, cam] = r.name
            if r.pose is not None:
                traj[ts, cam] = kapture.PoseTransform(r=r.pose.q.tolist(), t=r.pose.t.tolist())
            dst = out / part / "sensors" / "records_data" / r.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(r.path, dst)
        kd = kapture.Kapture(sensors=sensors, records_camera=records, trajectories=traj)
        kapture.io.csv.kapture_to_dir(str(out / part), kd)
    return ds


def test_a_kapture_of_the_synthetic_world_is_indexed_and_run(tmp_path):
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from nightloc.synth import synthesize
    from tiny_model import make_tiny_model

    world = synthesize(tmp_path / "world", seed=2, quick=True)
    kroot = tmp_path / "kapture"
    src = _write_kapture(world, kroot)
    k = open_dataset(kroot)
    assert len(k.database) == len(src.database) and {q.condition for q in k.queries} == {"night"}
    by_name = {r.name: r for r in src.all_records()}
    for r in k.database[:5] + k.queries[:5]:
        np.testing.assert_allclose(r.pose.center, by_name[r.name].pose.center, atol=1e-6)
    model = make_tiny_model(tmp_path / "m")
    r = CliRunner().invoke(
        index_cli, ["--model", str(model), "--db", str(kroot), "-o", str(tmp_path / "i"), "-q"]
    )
    assert r.exit_code == 0 and f"indexed {len(k.database)} images (0 skipped" in r.output, r.output
    q = kroot / "query" / "sensors" / "records_data" / "night" / "rear"
    assert find_layout(next(q.iterdir())) == (kroot, "kapture")
    res = tmp_path / "r.txt"
    args = ["--model", str(model), "--index", str(tmp_path / "i"), "-o", str(res), "--threads", "1", "-q"]
    r = CliRunner().invoke(run_cli, [str(q), "--condition", "night", *args])
    assert r.exit_code == 0, r.output
    names = [line.split()[0] for line in res.read_text().splitlines()]
    # file names repeat across the cameras: kapture's LTVL export names them <sensor>/<file> (-p)
    assert names and all(n.startswith("rear/") for n in names)
    import tools.kapture_export_LTVL2020 as ltvl  # kapture's own export (shipped by the kapture wheel)

    ltvl.export_ltvl(str(kroot / "query"), str(tmp_path / "ltvl.txt"), prepend_camera_name=True)
    exported = {line.split()[0] for line in (tmp_path / "ltvl.txt").read_text().splitlines()}
    assert set(names) <= exported and len(exported) == len(k.queries)
    from nightloc.runtime.evaluation.evaluate import evaluate

    rep = evaluate(res, kroot)
    assert rep["poses"]["results_not_in_gt"] == 0 and rep["poses"]["gt_with_result"] == len(names)


# -- --images and kapture's LTVL names (issue 33) --------------------------------------------------------
@pytest.fixture(scope="module")
def aachen_kapture(tmp_path_factory):
    """The sample's kapture twin indexed and run with --images (its images lie in images_upright/)."""
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from tiny_model import make_tiny_model

    sample = data_dir("aachen-day-night-sample")
    tmp = tmp_path_factory.mktemp("aachen_kapture")
    model = make_tiny_model(tmp / "m")
    kdir, imgs = sample / "kapture", sample / "images_upright"
    idx = ["--model", str(model), "--db", str(kdir), "-o", str(tmp / "i"), "-q"]
    r = CliRunner().invoke(index_cli, [*idx, "--images", str(imgs), "--kapture", str(tmp / "map")])
    assert r.exit_code == 0 and "indexed 3 images" in r.output, r.output
    run = [str(imgs / "query"), "--condition", "sun", "--model", str(model), "--index", str(tmp / "i"), "-q"]
    run += ["--dataset", str(kdir), "--images", str(imgs), "-o", str(tmp / "r.txt"), "--top-k", "2"]
    r = CliRunner().invoke(run_cli, [*run, "--kapture", str(tmp / "q")])
    assert r.exit_code == 0, r.output
    return {"tmp": tmp, "sample": sample, "model": model, "index": idx, "run": run, "output": r.output}


def test_index_and_run_take_the_images_folder(aachen_kapture):
    a = aachen_kapture
    rows = [json.loads(x) for x in (a["tmp"] / "r.jsonl").read_text().splitlines()]
    kq = kapture.io.csv.kapture_from_dir(str(a["sample"] / "kapture" / "query"))
    assert sorted(r["name"] for r in rows) == sorted(kq.records_camera.data_list())  # the record names
    # without --images the database is not found, and the error says which image
    r = CliRunner().invoke(index_cli, [*a["index"][:-2], str(a["tmp"] / "i2"), "-q"])
    assert r.exit_code == 2 and "image db/1045.jpg of" in r.output and not (a["tmp"] / "i2").exists()


def test_result_names_are_kapture_ltvl_exports(aachen_kapture, tmp_path):
    """The result file of a kapture input is what kapture's kapture_export_LTVL2020 writes for it:
    the sample's own query records with nightloc's poses as trajectories, exported by kapture."""
    import tools.kapture_export_LTVL2020 as ltvl  # kapture's own export (shipped by the kapture wheel)

    a = aachen_kapture
    ours = {ln.split()[0]: [float(v) for v in ln.split()[1:]] for ln in (a["tmp"] / "r.txt").open()}
    by_name = {json.loads(x)["name"]: json.loads(x) for x in (a["tmp"] / "r.jsonl").open()}
    kq = kapture.io.csv.kapture_from_dir(str(a["sample"] / "kapture" / "query"))
    traj = kapture.Trajectories()
    for ts, sensor, name in kapture.flatten(kq.records_camera):
        p = by_name[name]["pose"]
        traj[ts, sensor] = kapture.PoseTransform(r=p[:4], t=p[4:])
    kres = tmp_path / "kres"
    kapture.io.csv.kapture_to_dir(
        str(kres), kapture.Kapture(kq.sensors, records_camera=kq.records_camera, trajectories=traj)
    )
    ltvl.export_ltvl(str(kres), str(tmp_path / "ltvl.txt"))  # the default, as for Aachen Day-Night
    theirs = {ln.split()[0]: [float(v) for v in ln.split()[1:]] for ln in (tmp_path / "ltvl.txt").open()}
    assert sorted(ours) == sorted(theirs) and len(ours) == 4  # IMG_20140520_182846.jpg, ...
    for n, v in ours.items():
        np.testing.assert_allclose(v, theirs[n], atol=1e-12)
    # and the same names as the Aachen layout of the same images gives them
    assert "result names: the kapture layout" in a["output"]
    assert all("/" not in n for n in ours)


def test_images_option_errors(aachen_kapture):
    a = aachen_kapture
    s = a["sample"]
    r = CliRunner().invoke(
        index_cli, [*a["index"][:3], str(s), "-o", str(a["tmp"] / "x"), "--images", str(s)]
    )
    assert r.exit_code == 2 and "--images goes with a kapture dataset" in r.output and "aachen" in r.output
    run = [x if x != str(s / "kapture") else str(s) for x in a["run"]]
    r = CliRunner().invoke(run_cli, [*run[:-4], "-o", str(a["tmp"] / "x.txt")])
    assert r.exit_code == 2 and "--images goes with a kapture dataset" in r.output
    r = CliRunner().invoke(index_cli, [*a["index"][:-2], str(a["tmp"] / "x"), "--images", str(s / "nope")])
    assert r.exit_code == 2 and "nope" in r.output and "not a folder" in r.output
    assert not (a["tmp"] / "x").exists() and not (a["tmp"] / "x.txt").exists()


# -- --kapture: what kapture-localization reads ----------------------------------------------------------
def _gfeats(kdir):
    """{image name: descriptor} of a kapture's nightloc global features, read with kapture's io."""
    import kapture.io.features as kf

    kd = kapture.io.csv.kapture_from_dir(str(kdir))
    g = kd.global_features["nightloc"]
    paths = kf.global_features_to_filepaths(g, "nightloc", str(kdir))
    return kd, g, {n: kf.image_global_features_from_file(p, g.dtype, g.dsize)[0] for n, p in paths.items()}


def _script(name):
    """A kapture-localization script of the venv (the dev extra installs it), or skip."""
    pytest.importorskip("kapture_localization", reason="kapture-localization (dev extra) is not installed")
    path = Path(sys.executable).parent / name
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


@pytest.fixture(scope="module")
def kapture_run(tmp_path_factory):
    """The synthetic world indexed and its night queries run with --kapture (and --h5 to compare)."""
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from nightloc.synth import synthesize
    from tiny_model import make_tiny_model

    tmp = tmp_path_factory.mktemp("kapture_out")
    world = synthesize(tmp / "world", seed=4, quick=True)
    model = make_tiny_model(tmp / "m")
    r = CliRunner().invoke(
        index_cli,
        [
            "--model",
            str(model),
            "--db",
            str(world),
            "-o",
            str(tmp / "i"),
            "--kapture",
            str(tmp / "map"),
            "-q",
        ],
    )
    assert r.exit_code == 0 and "wrote the kapture of 48 database images" in r.output, r.output
    args = [
        str(world / "images" / "night"),
        "--condition",
        "night",
        "--model",
        str(model),
        "--index",
        str(tmp / "i"),
    ]
    args += ["-o", str(tmp / "r.txt"), "--top-k", "3", "--kapture", str(tmp / "q"), "--threads", "1", "-q"]
    r = CliRunner().invoke(run_cli, args)
    assert r.exit_code == 0 and "wrote the kapture queries, results and pairs" in r.output, r.output
    return {"tmp": tmp, "world": world, "model": model, "args": args}


def test_kapture_reads_back_the_database_and_the_queries(kapture_run):
    from nightloc.runtime.index import load_index

    tmp = kapture_run["tmp"]
    ix = load_index(tmp / "i")
    kd, g, feats = _gfeats(tmp / "map")
    assert g.dsize == ix.dim and g.dtype == np.float32 and g.type_name.startswith("nightloc_")
    assert [n for _, _, n in kapture.flatten(kd.records_camera, is_sorted=True)] == [
        r.name for r in ix.records
    ]
    vecs = ix.vectors()
    for i, (ts, sensor, name) in enumerate(kapture.flatten(kd.records_camera, is_sorted=True)):
        rec = ix.records[i]
        assert ts == i and sensor == rec.camera
        np.testing.assert_array_equal(feats[name], vecs[i])
        np.testing.assert_allclose(kd.trajectories[ts, sensor].r_raw, rec.pose.q, atol=1e-12)
        np.testing.assert_allclose(kd.trajectories[ts, sensor].t_raw, rec.pose.t, atol=1e-12)
    rows = [json.loads(x) for x in (tmp / "r.jsonl").read_text().splitlines()]
    kq, gq, qfeats = _gfeats(tmp / "q")
    assert gq.type_name == g.type_name and sorted(qfeats) == sorted(r["name"] for r in rows)
    names = {n: (ts, s) for ts, s, n in kapture.flatten(kq.records_camera)}
    for r in rows:
        pose = kq.trajectories[names[r["name"]]]
        np.testing.assert_allclose([*pose.r_raw, *pose.t_raw], r["pose"], atol=1e-12)
        w, h = header_size(Path(r["path"]).read_bytes())
        cam = Path(r["path"]).parent.name  # images/night/<camera>/<ts>.png: the world's intrinsics
        k = read_intrinsics(kapture_run["world"] / "intrinsics" / f"{cam}_intrinsics.txt")
        sensor = kq.sensors[names[r["name"]][1]]
        assert names[r["name"]][1] == cam and sensor.camera_type == kapture.CameraType.PINHOLE
        assert sensor.camera_params == [w, h, k.fx, k.fy, k.cx, k.cy]
    for sensor_id, sensor in kd.sensors.items():  # the database's cameras too
        k = read_intrinsics(kapture_run["world"] / "intrinsics" / f"{sensor_id}_intrinsics.txt")
        assert sensor.camera_type == kapture.CameraType.PINHOLE
        assert sensor.camera_params[2:] == [k.fx, k.fy, k.cx, k.cy]
    # the pairs file as kapture-localization reads it: nightloc's top-k, best first, with the scores
    pf = pytest.importorskip("kapture_localization.utils.pairsfile")
    got = pf.get_ordered_pairs_from_file(str(tmp / "q" / "pairs.txt"), kq.records_camera, kd.records_camera)
    assert {q: [m for m, _ in v] for q, v in got.items()} == {r["name"]: r["topk_names"] for r in rows}
    for r in rows:
        np.testing.assert_allclose([s for _, s in got[r["name"]]], r["topk_scores"], atol=1e-6)


def test_kapture_localization_runs_on_the_written_kapture(kapture_run):
    """kapture-localization's own steps on nightloc's two kaptures: image pairs from the global
    features are nightloc's pairs, and pose approximation from the pairs file gives, with the
    top-1, nightloc's poses."""
    tmp = kapture_run["tmp"]
    rows = [json.loads(x) for x in (tmp / "r.jsonl").read_text().splitlines()]
    pairs = tmp / "kl_pairs.txt"
    cmd = [sys.executable, str(_script("kapture_compute_image_pairs.py")), "-q"]
    cmd += ["--mapping", str(tmp / "map"), "--query", str(tmp / "q"), "-o", str(pairs), "--topk", "3"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    kl = {}
    for q, m, _ in (ln.split(", ") for ln in pairs.read_text().splitlines() if not ln.startswith("#")):
        kl.setdefault(q, []).append(m)
    assert kl == {r["name"]: r["topk_names"] for r in rows}
    out = tmp / "approx"
    cmd = [sys.executable, str(_script("kapture_pose_approximation_from_pairsfile.py")), "-q"]
    cmd += ["--mapping", str(tmp / "map"), "--query", str(tmp / "q"), "-o", str(out)]
    cmd += ["--pairsfile-path", str(tmp / "q" / "pairs.txt"), "--topk", "1", "equal_weighted_barycenter"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    ka = kapture.io.csv.kapture_from_dir(str(out))
    poses = {n: ka.trajectories[ts, s] for ts, s, n in kapture.flatten(ka.records_camera)}
    assert sorted(poses) == sorted(r["name"] for r in rows)
    for r in rows:  # nightloc's pose is its top-1 database pose (--fuse-topk 1)
        p = poses[r["name"]]
        ours = Pose.from_list(r["pose"])
        np.testing.assert_allclose(p.inverse().t_raw, ours.center, atol=1e-6)  # the camera centre
        np.testing.assert_allclose(Pose.from_list([*p.r_raw, *p.t_raw]).R, ours.R, atol=1e-6)


def test_kapture_outputs_are_checked_before_any_work(kapture_run, monkeypatch):
    from nightloc.runtime.cli.run import cli as run_cli

    tmp = kapture_run["tmp"]
    args = [a if a != str(tmp / "r.txt") else str(tmp / "r2.txt") for a in kapture_run["args"]]
    before = (tmp / "q" / "pairs.txt").read_bytes()
    r = CliRunner().invoke(run_cli, args)  # --kapture q exists
    assert r.exit_code == 2 and "--kapture" in r.output and "--overwrite" in r.output
    assert (tmp / "q" / "pairs.txt").read_bytes() == before and not (tmp / "r2.txt").exists()
    inside = [a if a != str(tmp / "q") else str(tmp / "i" / "k") for a in args]
    r = CliRunner().invoke(run_cli, inside)
    assert r.exit_code == 2 and "inside the input" in r.output and not (tmp / "r2.txt").exists()
    monkeypatch.setitem(sys.modules, "kapture", None)  # kapture not installed
    fresh = [a if a != str(tmp / "q") else str(tmp / "q2") for a in args]
    r = CliRunner().invoke(run_cli, fresh)
    assert (
        r.exit_code == 2
        and r.output.strip() == "Error: --kapture needs the kapture package: pip install 'nightloc[kapture]'"
    )
    assert not (tmp / "r2.txt").exists() and not (tmp / "q2").exists()


def test_dataset_cameras_of_the_layouts_with_intrinsics(tmp_path):
    from nightloc.runtime.formats.kapture_out import _camera_name, dataset_cameras

    (tmp_path / "intrinsics.txt").write_text(
        "# CMU\nc0 OPENCV 1024 768 868.99 866.06 525.94 420.04 -0.4 0.1 0 0\n"
    )
    assert dataset_cameras(tmp_path, "cmu") == {
        "c0": ("OPENCV", [868.99, 866.06, 525.94, 420.04, -0.4, 0.1, 0.0, 0.0])
    }
    assert _camera_name(tmp_path / "img_00122_c0_1303398474779439us.jpg", "cmu") == "c0"
    assert _camera_name(tmp_path / "images" / "night" / "rear" / "1.jpg", "robotcar") == "rear"
    assert dataset_cameras(tmp_path, "folder") == {}
