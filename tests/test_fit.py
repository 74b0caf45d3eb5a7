"""End-to-end training on the synthetic world: the loss falls, validation Recall@1 rises,
``--resume`` continues exactly, checkpoints reload with ``weights_only=True``."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nightloc.runtime.core.errors import FormatError, NightlocError, UnknownConditionError
from nightloc.runtime.readers import open_dataset
from nightloc.synth import SynthConfig, synthesize
from nightloc.train import fit as fit_module
from nightloc.train.augment import SYNTHETIC_NIGHT
from nightloc.train.checkpoint import load_checkpoint
from nightloc.train.cli import main
from nightloc.train.config import TrainConfig
from nightloc.train.extract import ImageLoader, extract_descriptors
from nightloc.train.fit import STATE_NAME, Trainer, best_epoch, fit, resolve_bins, tuple_loss
from nightloc.train.model import build_model, freeze_batchnorm
from nightloc.train.tuples import TupleMiner, split_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 150 m street, 64 px images, night and sun queries (60 posed rear queries)."""
    cfg = SynthConfig(
        seed=0,
        image_size=64,
        n_reference=60,
        n_queries=60,
        conditions=("night", "sun"),
        n_wall_points=1500,
        n_ground_points=600,
    )
    return synthesize(tmp_path_factory.mktemp("synth") / "world", config=cfg)


def train_config(world, out, **optim) -> TrainConfig:
    return TrainConfig.from_dict(
        {
            "data": {"path": str(world), "val_fraction": 0.5},
            "model": {"arch": "efficientnet_lite0", "n_specific": 1, "max_side": 64},
            "test": {"max_side": 64, "scales": [1.0, 0.7071]},
            "tuples": {
                "n_pos": 2,
                "n_neg": 3,
                "n_ref_per_epoch": 12,
                "n_query_per_epoch": 12,
                "neg_pool_size": 80,
                "neg_min_m": 12.0,
                "neg_place_m": 5.0,
            },
            "optim": {
                "lr": 1e-4,
                "epochs": 3,
                "batch_tuples": 1,
                "seed": 0,
                "device": "cpu",
                "threads": 1,
                **optim,
            },
            "whitening": {"dim": 64},
            "output": {"dir": str(out)},
        }
    )


@pytest.fixture(scope="module")
def trained(world, tmp_path_factory):
    cfg = train_config(world, tmp_path_factory.mktemp("run") / "out")
    return cfg, fit(cfg, show_progress=False)


def fixed_tuple_loss(model, cfg: TrainConfig, world) -> float:
    """Mean contrastive loss (eval mode) of the same 30 training tuples, random negatives."""
    ds = open_dataset(world)
    split = split_dataset(ds, cfg.data.val_fraction, gap_m=cfg.tuples.neg_min_m)
    miner = TupleMiner(split.train_db, split.train_queries, cfg.tuples)
    rng = np.random.default_rng(123)
    anchors = miner.sample_anchors(rng)[:30]
    tuples = miner.tuples(anchors, [miner.sample_positives(a, rng) for a in anchors], None, None, None, rng)
    loader = ImageLoader()
    model.eval()
    losses = []
    with torch.no_grad():
        for t in tuples:
            recs = [miner.records[i] for i in t.indices]
            imgs = [loader.load(r, cfg.model.max_side) for r in recs]
            bidx = [model.bins.index_of(r.condition) for r in recs]
            loss, _, _ = tuple_loss(model, imgs, bidx, len(t.positives), cfg.optim.margin, "cpu")
            losses.append(float(loss))
    return float(np.mean(losses))


def test_fit_lowers_loss_and_raises_validation_recall(trained, world):
    cfg, path = trained
    log = json.loads((path.parent / "train_log.json").read_text())
    hist = log["history"]
    assert [h["epoch"] for h in hist] == [0, 1, 2, 3]
    assert all(h["val"]["n"] > 20 and "raw R@1" in h["val"] for h in hist)  # whitened and raw
    best = best_epoch(hist)
    # training ranks the true places higher than the untrained net. R@1 alone moves by one query
    # of ~90 with the CPU's kernels (AVX2 tied the untrained 0.382 where AVX-512 gave 0.393), so
    # the margins are on the rank-aware measures: measured MRR 0.502 -> 0.568 (avx2, avx512) /
    # 0.596 (default kernels), R@5 0.607 -> 0.81 / 0.76
    trained = hist[1:]
    assert max(h["val"]["MRR"] for h in trained) >= hist[0]["val"]["MRR"] + 0.03
    assert max(h["val"]["R@5"] for h in trained) >= hist[0]["val"]["R@5"] + 0.05
    assert best[0] > 0  # so a trained epoch is the kept model (ties go to R@5 and MRR)
    assert hist[-1]["loss"] < hist[1]["loss"]
    assert all(h["tuples"] == 24 for h in hist[1:])

    model, ck_cfg, white = load_checkpoint(path)
    assert ck_cfg["epoch"] == best[0]  # the best validation epoch is the final model
    last, _, _ = load_checkpoint(path.parent / "last.pt")
    init = build_model("efficientnet_lite0", 1, model.bins, True)
    freeze_batchnorm(init)
    assert fixed_tuple_loss(last, cfg, world) < fixed_tuple_loss(init, cfg, world)


def test_checkpoint_reloads_weights_only_with_config_and_whitening(trained):
    cfg, path = trained
    raw = torch.load(path, weights_only=True, map_location="cpu")
    assert raw["format"] == "nightloc-checkpoint" and raw["format_version"] == 1
    ck = json.loads(raw["config"])
    assert ck["train"] == cfg.to_dict()
    assert ck["max_side"] == 64 and ck["scales"] == [1.0, 0.7071] and ck["n_specific"] == 1
    assert ck["train_max_side"] == cfg.model.max_side
    assert ck["kept_untrained"] is False and ck["recipe"] is None  # a trained epoch; no named recipe
    assert ck["bins"] == resolve_bins("paper", []).to_dict()
    assert abs(ck["gem_p"] - float(raw["state_dict"]["gem.p"])) < 1e-6
    assert raw["whitening"]["proj"].shape == (64, 1280) and raw["whitening"]["mean"].shape == (1280,)
    # the condition classifier, fitted on the training images' bins (overcast, night, sun here)
    clf = json.loads(raw["classifier"]["config"])
    assert clf["bins"] == list(resolve_bins("paper", []).names)
    assert set(clf["per_bin"]) == {"overcast", "night", "sun"}
    assert clf["held_out"]["accuracy"] >= 0.9
    assert raw["classifier"]["head"]["weight"].shape == (6, 224 + 60)
    model, _, white = load_checkpoint(path)
    # whitened multi-scale descriptors of real training images: unit length, 64-D
    ds = open_dataset(cfg.data.path)
    ex = extract_descriptors(model, ds.database[:4], 64, [1.0, 0.7071], whitening=white, show_progress=False)
    assert ex.descriptors.shape == (4, 64)
    assert np.allclose(np.linalg.norm(ex.descriptors, axis=1), 1, atol=1e-4)
    # the per-epoch checkpoint and the training state also load with weights_only: the last
    # epoch's network (epoch 3, the parameter names of model.pt) and the state after it
    last = torch.load(path.parent / "last.pt", weights_only=True)
    assert last["format"] == "nightloc-checkpoint" and json.loads(last["config"])["epoch"] == 3
    assert last["state_dict"].keys() == raw["state_dict"].keys()
    state = torch.load(path.parent / STATE_NAME, weights_only=True)
    assert state["epoch"] == 3
    assert [h["epoch"] for h in json.loads(state["history"])] == [0, 1, 2, 3]
    for k, v in last["state_dict"].items():  # the state resumes from the last epoch's weights
        assert torch.equal(state["model"][k], v), k


def small_config(world, out, epochs: int) -> TrainConfig:
    cfg = train_config(world, out, epochs=epochs, lr=1e-4, batch_tuples=2)
    return cfg.override(
        {
            "data.val_fraction": 0.0,
            "tuples.n_ref_per_epoch": 3,
            "tuples.n_query_per_epoch": 2,
            "tuples.neg_pool_size": 20,
            "whitening.enable": False,
            "classifier.enable": False,  # fitted after training, never resumed: the trained fixture tests it
        }
    )


def test_resume_continues_exactly(world, tmp_path):
    straight = fit(small_config(world, tmp_path / "a", 2), show_progress=False)
    fit(small_config(world, tmp_path / "b0", 1), show_progress=False)
    (tmp_path / "b0").rename(tmp_path / "b")  # a moved run folder is still the run
    resumed = fit(small_config(world, tmp_path / "b", 2), resume=True, show_progress=False)
    a = torch.load(straight, weights_only=True)["state_dict"]
    b = torch.load(resumed, weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6), k
    hist_a = json.loads((straight.parent / "train_log.json").read_text())["history"]
    hist_b = json.loads((resumed.parent / "train_log.json").read_text())["history"]
    assert [h["epoch"] for h in hist_b] == [0, 1, 2]
    assert abs(hist_a[-1]["loss"] - hist_b[-1]["loss"]) < 1e-5
    # a changed config is refused, naming the key
    with pytest.raises(FormatError, match="optim.lr"):
        fit(small_config(world, tmp_path / "b", 3).override({"optim.lr": 1e-3}), resume=True)
    # an existing run is not overwritten by accident
    with pytest.raises(NightlocError, match="already holds a training run"):
        fit(small_config(world, tmp_path / "b", 1))


def test_cli_fit_and_errors(world, tmp_path):
    cfg = small_config(world, tmp_path / "cli", 1)
    toml = tmp_path / "train.toml"
    toml.write_text(cfg.to_toml())
    runner = CliRunner()
    res = runner.invoke(main, ["fit", "--config", str(toml), "-o", str(tmp_path / "cli"), "--quiet"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "cli" / "model.pt").is_file()
    assert "epoch 1" in res.output
    res = runner.invoke(main, ["fit", "--config", str(toml), "-o", str(tmp_path / "other"), "--resume"])
    assert res.exit_code == 2 and "nothing to resume" in res.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[optim]\nepoch = 3\n")
    res = runner.invoke(main, ["fit", "--config", str(bad)])
    assert res.exit_code == 2 and "unknown key" in res.output and str(bad) in res.output
    res = runner.invoke(main, ["fit", "--data", str(tmp_path / "missing"), "-o", str(tmp_path / "x")])
    assert res.exit_code == 2 and "not found" in res.output


def test_resnet50_without_weights_is_refused(world, tmp_path):
    toml = tmp_path / "r50.toml"
    toml.write_text(f'[data]\npath = "{world}"\n[model]\narch = "resnet50"\n')
    res = CliRunner().invoke(main, ["fit", "--config", str(toml), "-o", str(tmp_path / "r50")])
    assert res.exit_code == 2 and "weights" in res.output and "pretrained = false" in res.output
    assert not (tmp_path / "r50").exists()


def test_trainer_recipe(world, tmp_path, monkeypatch):
    """GeM p in its own group, specific BN affine trains, tuples mix conditions, synthetic night
    twins go to the night bin, validation describes with the deployed recipe."""
    cfg = train_config(world, tmp_path / "t").override(
        {
            "test.max_side": 80,
            "test.val_max_side": 56,
            "test.scales": [1.0, 0.5],
            "augment.synthetic_night": "on",
        }
    )
    tr = Trainer(cfg, open_dataset(world), tmp_path / "t", lambda s: None, False)
    g0, g1 = tr.opt.param_groups
    assert [id(p) for p in g1["params"]] == [id(tr.model.gem.p)]
    assert g1["lr"] == pytest.approx(10 * cfg.optim.lr) and g1["weight_decay"] == 0.0
    assert g0["weight_decay"] == cfg.optim.weight_decay
    # on a CPU the weights are channels-last (NHWC: oneDNN trains it faster)
    convs = [m for m in tr.model.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(m.weight.is_contiguous(memory_format=torch.channels_last) for m in convs)
    spec_bn = [m for m in tr.model.specific.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert all(m.weight.requires_grad for m in spec_bn)
    assert not any(
        m.weight.requires_grad for m in tr.model.shared.modules() if isinstance(m, torch.nn.BatchNorm2d)
    )
    twins = [i for i, r in enumerate(tr.miner.records) if r.condition == SYNTHETIC_NIGHT]
    assert twins and all(tr.bin_of(tr.miner.records[i]) == tr.bins.index_of("night") for i in twins)
    tuples = tr.mine(np.random.default_rng(0))
    conds = [tr.miner.records[t.anchor].condition for t in tuples]
    assert SYNTHETIC_NIGHT in conds and len({*conds}) >= 3
    assert sum(a != b for a, b in zip(conds, conds[1:], strict=False)) > len(conds) / 3  # shuffled
    # positives of one tuple come from several conditions (mixed-condition positives)
    assert any(len({tr.miner.records[p].condition for p in t.positives}) > 1 for t in tuples)
    calls = []
    real = fit_module.extract_descriptors

    def spy(model, records, max_side, scales=(1.0,), **kw):
        calls.append((kw.get("label"), max_side, list(scales)))
        return real(model, records, max_side, scales, **kw)

    monkeypatch.setattr(fit_module, "extract_descriptors", spy)
    val = tr.validate()
    assert {"R@1", "R@5", "raw R@1", "n"} <= set(val)
    assert {(c[1], tuple(c[2])) for c in calls} == {(56, (1.0, 0.5))}  # val_max_side, the test scales
    assert {c[0] for c in calls} == {"validation queries", "validation database", "whitening"}
    calls.clear()
    tr.fit_whitening()
    assert {(c[1], tuple(c[2])) for c in calls} == {(80, (1.0, 0.5))}  # whitening at the deployed size


def test_best_epoch_and_early_stop(world, tmp_path):
    hist = [
        {"epoch": 0, "val": {"R@1": 0.5, "R@5": 0.8, "MRR": 0.6}},
        {"epoch": 1, "val": {"R@1": 0.6, "R@5": 0.7, "MRR": 0.7}},
        {"epoch": 2, "val": {"R@1": 0.6, "R@5": 0.9, "MRR": 0.7}},
        {"epoch": 3, "val": {"R@1": 0.6, "R@5": 0.9, "MRR": 0.7}},
        {"epoch": 4, "val": {"R@1": 0.6, "R@5": 0.9, "MRR": 0.75}},
    ]
    assert best_epoch(hist)[0] == 4  # R@1 and R@5 tie: the finer MRR decides
    assert best_epoch(hist[:4])[0] == 2  # a full tie keeps the earlier epoch
    assert best_epoch([{"epoch": 0, "val": None}]) is None
    # a learning rate that wrecks the network: validation never beats epoch 0, training stops
    # after `patience` epochs and the untrained network is kept
    cfg = train_config(world, tmp_path / "es", lr=0.05, epochs=6, patience=2)
    cfg = cfg.override(
        {"tuples.n_ref_per_epoch": 6, "tuples.n_query_per_epoch": 6, "classifier.enable": False}
    )
    lines = []
    path = fit(cfg, show_progress=False, log=lines.append)
    hist = json.loads((path.parent / "train_log.json").read_text())["history"]
    assert len(hist) == 3 and any("early stop" in s for s in lines)
    ck = json.loads(torch.load(path, weights_only=True)["config"])
    assert ck["epoch"] == 0 and ck["kept_untrained"] is True
    # the summary says that the network shipped is the untrained one
    untrained = "kept the untrained network (no epoch beat it on validation)"
    assert lines[-1] == f"wrote {path} (epoch 0 of 2: {untrained})"
    assert json.loads((path.parent / "train_log.json").read_text())["kept_untrained"] is True


def test_day_night_bins_from_condition_names():
    bins = resolve_bins("day-night", ["day_left", "day_right", "night_right"])
    assert bins.to_dict() == {"day": ["day_left", "day_right"], "night": ["night_right"]}
    rc = resolve_bins("day-night", ["overcast-reference", "night", "night-rain", "dusk"])
    assert rc.members("night") == ("night", "night-rain") and rc.bin_of("dusk") == "day"
    with pytest.raises(NightlocError, match="day-night"):
        resolve_bins("day-night", ["summer", "winter"])


class _Payload:
    """Pickles to a call of os.system: loading it with weights_only=False would run it."""

    def __reduce__(self):
        return (os.system, ("touch PWNED_BY_TRAIN_STATE",))


def test_bad_setup_writes_nothing_and_a_pickled_state_is_refused(world, tmp_path, monkeypatch):
    bins = tmp_path / "bins.toml"
    bins.write_text('[bins]\nday = ["sun"]\n')
    cfg = small_config(world, tmp_path / "nobins", 1).override({"model.bins": str(bins)})
    with pytest.raises(UnknownConditionError, match="night"):
        fit(cfg, show_progress=False)
    assert not (tmp_path / "nobins").exists()  # no empty output folder left behind
    res = CliRunner().invoke(
        main, ["fit", "--data", str(world), "--device", "tpu", "-o", str(tmp_path / "tpu")]
    )
    assert res.exit_code == 2 and "optim.device = 'tpu'" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "tpu").exists()
    # a training state carrying pickled code: nightloc's one-line refusal, nothing executed
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "evil"
    run.mkdir()
    torch.save({"format": "nightloc-train-state", "x": _Payload()}, run / STATE_NAME)
    toml = tmp_path / "evil.toml"
    toml.write_text(small_config(world, run, 1).to_toml())
    res = CliRunner().invoke(main, ["fit", "--config", str(toml), "--resume", "--quiet"])
    assert res.exit_code == 2, res.output
    assert "train_state.pt: refusing to load: it carries pickled code" in res.output
    assert not (tmp_path / "PWNED_BY_TRAIN_STATE").exists()


def test_validation_never_enlarges_the_images(world, tmp_path):
    """Without ``test.val_max_side``, validation (and the whitening it learns) describes the 64-px
    images at 64 px, not at a ``test.max_side`` of 1024 (a tiny fit peaked at 5-10 GB per process
    doing that); ``val_max_side`` still decides when given, and the deployed recipe is unchanged."""
    logs: list[str] = []
    cfg = train_config(world, tmp_path / "t").override({"test.max_side": 1024})
    tr = Trainer(cfg, open_dataset(world), tmp_path / "t", logs.append, False)
    assert tr.validation_side() == 64
    assert any("validation at 64 px" in s and "1024" in s for s in logs)
    tr.cfg.test.val_max_side = 200
    assert tr.validation_side() == 200
    assert tr.cfg.test.max_side == 1024
