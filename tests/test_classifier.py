"""train/classifier.py + export/classifier_export.py: the model's own condition classifier."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nightloc.export.onnx_export import export_model
from nightloc.runtime.cli.run import cli as run_cli
from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError, MismatchError, NightlocError
from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.describe.classifier import ModelClassifier, load_classifier
from nightloc.runtime.describe.manifest import load_manifest
from nightloc.runtime.imaging.images import read_image
from nightloc.runtime.index import build_index
from nightloc.runtime.readers import open_dataset
from nightloc.synth import SynthConfig, synthesize
from nightloc.train.checkpoint import read_checkpoint, replace_classifier, save_checkpoint
from nightloc.train.classifier import fit_head, labelled_records, train_classifier
from nightloc.train.cli import main as train_cli
from nightloc.train.model import build_model
from tiny_model import make_db_folder

BINS = BinTable.from_mapping({"day": ["overcast-reference", "sun"], "night": ["night"], "snow": ["snow"]})


def _world(root, seed):
    cfg = SynthConfig(seed=seed, image_size=96, n_reference=24, n_queries=12, conditions=("night", "sun"))
    return synthesize(root, config=cfg)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """A training world and an unseen test world (another seed: other places and lights)."""
    root = tmp_path_factory.mktemp("cls")
    return _world(root / "train", 0), _world(root / "test", 1)


@pytest.fixture(scope="module")
def exported(worlds, tmp_path_factory):
    """An untrained 3-bin EfficientNet-Lite0 with a classifier from the training world, exported."""
    root = tmp_path_factory.mktemp("exp")
    torch.manual_seed(0)
    model = build_model("efficientnet_lite0", 1, BINS, True)
    ckpt = save_checkpoint(root / "m.pt", model, {"max_side": 64, "scales": [1.0]})
    recs = open_dataset(worlds[0]).all_records()
    entry = train_classifier(recs, BINS, per_bin=200, seed=0, show_progress=False)
    with_clf = replace_classifier(ckpt, root / "mc.pt", entry)
    manifest = export_model(with_clf, root / "onnx")
    return {"root": root, "ckpt": ckpt, "ckpt_clf": with_clf, "onnx": root / "onnx", "manifest": manifest}


def test_labelled_records_map_conditions_to_bins_and_sample_per_bin():
    recs = [
        ImageRecord(f"{c}/{i}.jpg", Path(f"{c}/{i}.jpg"), c)
        for c in ("sun", "night", "rain")
        for i in range(5)
    ]
    recs += [ImageRecord(f"ref/{i}.jpg", Path(f"ref/{i}.jpg"), "overcast-reference") for i in range(9)]
    chosen, labels, unknown = labelled_records(recs, BINS, per_bin=6, seed=0)
    assert unknown == {"rain": 5}
    assert labels.count(BINS.index_of("day")) == 6 and labels.count(BINS.index_of("night")) == 5
    assert chosen == labelled_records(recs, BINS, per_bin=6, seed=0)[0]  # seeded
    only_day = [r for r in recs if r.condition == "sun"]
    with pytest.raises(NightlocError, match="at least two of the model's bins"):
        labelled_records(only_day, BINS, per_bin=6, seed=0)


def test_fit_head_separates_classes_and_balances_them():
    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(0, 1, (200, 5)), rng.normal(2.5, 1, (20, 5))])
    y = np.array([0] * 200 + [1] * 20)
    head = fit_head(X, y, 3)
    z = (X - head["mean"].numpy()) / head["scale"].numpy()
    pred = np.argmax(z @ head["weight"].numpy().T + head["bias"].numpy(), axis=1)
    assert np.mean(pred[y == 1] == 1) >= 0.9 and np.mean(pred[y == 0] == 0) >= 0.9  # the rare class too
    assert not (pred == 2).any()  # a bin without images is never predicted


def test_classifier_learns_the_bins_of_an_unseen_world(exported, worlds):
    m = exported["manifest"]
    assert m.classifier["file"] == "condition.onnx" and m.classifier["bins"] == ["day", "night", "snow"]
    assert m.classifier["held_out"]["accuracy"] >= 0.9
    assert set(m.classifier["trained_on"]["per_bin"]) == {"day", "night"}
    clf = load_classifier(exported["onnx"], load_manifest(exported["onnx"]))
    assert isinstance(clf, ModelClassifier)
    test = open_dataset(worlds[1]).queries
    said = [max((p := clf.classify(read_image(r.path))), key=p.get) for r in test]
    truth = [BINS.bin_of(r.condition) for r in test]
    assert np.mean([a == b for a, b in zip(said, truth, strict=True)]) >= 0.9
    p = clf.classify(read_image(test[0].path))
    assert set(p) == {"day", "night", "snow"} and abs(sum(p.values()) - 1) < 1e-5


def test_run_with_condition_auto_uses_the_model_classifier(exported, worlds, tmp_path):
    idx = tmp_path / "idx"
    build_index(exported["onnx"], worlds[0], idx, threads=1)
    night = worlds[1] / "images" / "night" / "rear"
    r = CliRunner().invoke(
        run_cli,
        [str(night), "--condition", "auto", "--model", str(exported["onnx"]), "--index", str(idx)]
        + ["-o", str(tmp_path / "r.txt"), "--threads", "1", "-q"],
    )
    assert r.exit_code == 0, r.output
    assert "the model's condition classifier (condition.onnx)" in r.output
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert rows and np.mean([x["bin"] == "night" for x in rows]) >= 0.9
    assert all(set(x["bin_probabilities"]) == {"day", "night", "snow"} for x in rows)


def test_a_tampered_classifier_graph_is_refused(exported, tmp_path):
    import shutil

    bad = tmp_path / "onnx"
    shutil.copytree(exported["onnx"], bad)
    with open(bad / "condition.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(MismatchError, match="condition classifier: sha256"):
        load_manifest(bad)
    edited = tmp_path / "edited"
    shutil.copytree(exported["onnx"], edited)
    raw = json.loads((edited / "manifest.json").read_text())
    raw["classifier"]["bins"] = ["day", "night", "rain"]
    (edited / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(FormatError, match="classifier's bins"):
        load_classifier(edited, load_manifest(edited))


def test_classifier_command_adds_one_and_refuses_data_of_one_bin(exported, worlds, tmp_path):
    out = tmp_path / "with.pt"
    args = ["classifier", str(exported["ckpt"]), "--data", str(worlds[1]), "-o", str(out), "--quiet"]
    args += ["--per-bin", "20"]
    r = CliRunner().invoke(train_cli, args)
    assert r.exit_code == 0, r.output
    assert "condition classifier over day, night, snow" in r.output
    raw = read_checkpoint(out)
    assert json.loads(raw["classifier"]["config"])["images"] <= 40
    assert set(raw["state_dict"]) == set(read_checkpoint(exported["ckpt"])["state_dict"])
    imgs = [read_image(p) for p in sorted((worlds[1] / "images" / "sun" / "rear").glob("*"))[:3]]
    one = make_db_folder(tmp_path / "one", imgs, condition="sun")
    r = CliRunner().invoke(
        train_cli, ["classifier", str(exported["ckpt"]), "--data", str(one), "-o", str(out), "--overwrite"]
    )
    assert r.exit_code == 2 and "at least two of the model's bins" in r.output
