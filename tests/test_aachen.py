"""Aachen Day-Night reader: the real sample's layout, the synthetic twin, and the pipeline on it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.readers import detect_kind, find_layout, open_dataset, read_nvm
from nightloc.runtime.readers.aachen import POSES_FILE, TEST_GT_FILE, submission_name
from nightloc.synth import SynthConfig, synthesize


@pytest.fixture()
def sample():
    return data_dir("aachen-day-night-sample")


def test_real_sample_database_and_day_queries(sample):
    assert detect_kind(sample) == "aachen"
    ds = open_dataset(sample)
    assert [r.name for r in ds.database] == ["db/1045.jpg", "db/4446.jpg", "db/1135.jpg"]
    db = ds.by_name()["db/1045.jpg"]
    # the spec's example camera line: centre 738.038 -6.17486 -41.8371, q = -0.0305504 ...
    np.testing.assert_allclose(db.pose.center, [738.038, -6.17486, -41.8371], atol=1e-6)
    np.testing.assert_allclose(
        np.abs(db.pose.q), np.abs([-0.0305504, -0.212047, 0.12058, 0.969311]), atol=1e-6
    )
    assert db.path == sample / "images_upright" / "db" / "1045.jpg" and db.points
    assert db.condition == "overcast-reference"
    assert len(ds.queries) == 4 and {q.condition for q in ds.queries} == {"day"}
    q = ds.by_name()["query/day/nexus4/IMG_20140520_182846.jpg"]
    assert q.camera == "nexus4" and q.pose is None and q.path.is_file()
    assert q.submission_name == "IMG_20140520_182846.jpg"  # the result file wants the file name
    assert find_layout(q.path) == (sample, "aachen")


def test_missing_query_image_names_list_and_line(sample, tmp_path):
    root = tmp_path / "aachen"
    shutil.copytree(sample, root)
    lst = root / "queries" / "day_time_queries_with_intrinsics.txt"
    lines = lst.read_text().splitlines()  # the sample's list has no final newline
    lst.write_text("\n".join([*lines, "query/day/nexus4/GONE.jpg SIMPLE_RADIAL 1600 1200 1469.2 800 600 0"]))
    with pytest.raises(FormatError) as e:
        open_dataset(root)
    assert str(lst) in str(e.value) and ":5:" in str(e.value) and "GONE.jpg not found" in str(e.value)
    assert len(open_dataset(root, missing="skip").queries) == 4
    (root / "3D-models" / "aachen_cvpr2018_db.nvm").unlink()
    with pytest.raises(FormatError, match="aachen_v_1_1.nvm or 3D-models/aachen_cvpr2018_db.nvm"):
        open_dataset(root)


def test_index_the_real_sample(sample, tmp_path):
    from nightloc.runtime.cli.index import cli as index_cli
    from tiny_model import make_tiny_model

    model = make_tiny_model(tmp_path / "m")
    out = tmp_path / "idx"
    r = CliRunner().invoke(index_cli, ["--model", str(model), "--db", str(sample), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert "indexed 3 images (0 skipped" in r.output


@pytest.fixture(scope="module")
def aachen_world(tmp_path_factory):
    cfg = SynthConfig(seed=1, image_size=64, n_reference=24, n_queries=8, conditions=("night", "sun"))
    root = tmp_path_factory.mktemp("aw")
    return {
        "aachen": synthesize(root / "aachen", config=cfg, layout="aachen"),
        "robotcar": synthesize(root / "robotcar", config=cfg),
    }


def test_synthetic_aachen_is_the_robotcar_world_relaid(aachen_world):
    aw, rw = aachen_world["aachen"], aachen_world["robotcar"]
    assert detect_kind(aw) == "aachen" and not (aw / ".robotcar").exists()
    a, r = open_dataset(aw), open_dataset(rw, test_poses=True)
    # the database: the same images and poses under db/<k>.jpg, the same co-visibility
    assert len(a.database) == len(r.database)
    centres = sorted(tuple(np.round(x.pose.center, 6)) for x in a.database)
    assert centres == sorted(tuple(np.round(x.pose.center, 6)) for x in r.database)
    assert sum(len(x.points) for x in a.database) == sum(len(x.points) for x in r.database)
    model = read_nvm(aw / "3D-models" / "aachen_cvpr2018_db.nvm")
    assert all(c.raw_name.startswith("db/") for c in model.cameras)
    # the queries: night + sun of all three cameras as night / day, file names unique
    assert {q.condition for q in a.queries} == {"day", "night"}
    assert len(a.queries) == len([q for q in r.queries if q.condition in ("night", "sun")])
    assert len({q.submission_name for q in a.queries}) == len(a.queries)
    # half the query poses are given (training), the other half only with test_poses
    posed = [q for q in a.queries if q.pose is not None]
    full = open_dataset(aw, test_poses=True)
    assert 0 < len(posed) < len(a.queries) == sum(q.pose is not None for q in full.queries)
    assert (aw / POSES_FILE).is_file() and (aw / TEST_GT_FILE).is_file()
    by_ts = {x.name.rsplit("/", 1)[1].removesuffix(".jpg") + "_" + x.camera: x for x in r.queries}
    for q in full.queries[:6]:
        src = by_ts[submission_name(q.name).removesuffix(".jpg")]
        np.testing.assert_allclose(q.pose.center, src.pose.center, atol=1e-6)
        assert (q.condition == "night") == (src.condition == "night")


def test_synthetic_aachen_train_index_run_eval(aachen_world, tmp_path):
    """fit (condition experts, day-night bins) -> export -> index -> run night queries -> eval."""
    from nightloc.export.onnx_export import export_model
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from nightloc.runtime.evaluation.evaluate import evaluate
    from nightloc.train.config import TrainConfig
    from nightloc.train.fit import fit

    aw = aachen_world["aachen"]
    cfg = TrainConfig.from_dict(
        {
            "data": {"path": str(aw)},
            "model": {"arch": "efficientnet_lite0", "n_specific": 1, "max_side": 64},  # bins auto
            "test": {"max_side": 64, "scales": [1.0]},
            "tuples": {
                "n_pos": 2,
                "n_neg": 2,
                "n_ref_per_epoch": 3,
                "n_query_per_epoch": 3,
                "neg_pool_size": 20,
            },
            "optim": {"epochs": 1, "batch_tuples": 2, "seed": 0, "device": "cpu", "threads": 1},
            "whitening": {"dim": 32},
            "output": {"dir": str(tmp_path / "train")},
        }
    )
    ckpt = fit(cfg, show_progress=False)
    model = tmp_path / "model"
    export_model(ckpt, model)
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["bins"] == {"day": ["overcast-reference", "day"], "night": ["night"]}
    r = CliRunner().invoke(
        index_cli,
        ["--model", str(model), "--db", str(aw), "-o", str(tmp_path / "idx"), "--threads", "1", "-q"],
    )
    assert r.exit_code == 0, r.output
    res = tmp_path / "night.txt"
    night = aw / "images_upright" / "query" / "night"
    args = ["--model", str(model), "--index", str(tmp_path / "idx"), "-o", str(res), "--threads", "1", "-q"]
    r = CliRunner().invoke(run_cli, [str(night), "--condition", "night", *args])
    assert r.exit_code == 0, r.output
    assert "result names: the Aachen Day-Night layout" in r.output
    names = [line.split()[0] for line in res.read_text().splitlines()]
    assert names and all("/" not in n and n.endswith(".jpg") for n in names)  # file names only
    rep = evaluate(res, aw)
    assert rep["poses"]["results_not_in_gt"] == 0
    assert set(rep["poses"]["conditions"]) == {"night"} and rep["poses"]["not_run"] == {"day": 8 * 3}
    assert rep["poses"]["summary"]["night-all"]["estimated"] == len(names)


def test_v1_1_model_path_is_read_first(sample, tmp_path):
    root = tmp_path / "aachen"
    shutil.copytree(sample, root)
    v11 = root / "3D-models" / "aachen_v_1_1" / "aachen_v_1_1.nvm"
    v11.parent.mkdir()
    v1 = root / "3D-models" / "aachen_cvpr2018_db.nvm"
    lines = v1.read_text().splitlines(keepends=True)
    v11.write_text("".join(lines[:3] + lines[4:5]).replace("\n3\n", "\n1\n", 1) + "\n0\n")  # db/4446.jpg only
    assert [r.name for r in open_dataset(root).database] == ["db/4446.jpg"]
    v11.unlink()
    assert len(open_dataset(root).database) == 3  # v1 when there is no v1.1 model
