"""Training config: TOML in, defaults for everything, round trips, clear errors."""

from __future__ import annotations

import json

import pytest

from nightloc.runtime.core.errors import FormatError
from nightloc.train.config import TrainConfig, load_config


def test_defaults_are_the_papers(tmp_path):
    cfg = load_config(None)
    t = cfg.tuples
    got = (t.n_pos, t.n_neg, t.pos_covis, t.pos_max_deg, t.pos_max_m, t.n_ref_per_epoch)
    assert got == (8, 8, 0.6, 10.0, 8.0, 2000)
    # the deployed descriptor is the paper's test recipe, apart from the training size
    assert (cfg.test.max_side, cfg.test.scales) == (1024, [1.0, 0.7071, 0.5])
    assert cfg.model.max_side == 362
    assert cfg.whitening.shrinkage == "auto"  # Ledoit-Wolf: the exact Lw when pairs are plenty
    assert cfg.tuples.neg_pool_size == 20000
    assert (cfg.optim.gem_lr_mult, cfg.optim.train_bn_affine) == (10.0, True)
    assert cfg.optim.device == "auto"
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert TrainConfig.from_toml(empty) == cfg


@pytest.mark.parametrize(
    "section, key, value",
    [
        ("model", "train_sides", [256, 512]),
        ("tuples", "mixed_positives", False),
        ("optim", "train_shared", False),
        ("optim", "frozen_bins", ["day"]),
        ("optim", "loss_whitening", True),
        ("whitening", "holdout", 0.2),
        ("whitening", "holdout_min_pairs", 1),
    ],
)
def test_a_retired_option_is_an_error_that_says_so(tmp_path, section, key, value):
    """Options measured as no gain left the code: a config naming one fails, pointing at the finding."""
    with pytest.raises(
        FormatError, match=rf"\[{section}\]: {key}: retired, measured as no gain \(docs/findings.md\)"
    ):
        TrainConfig.from_dict({section: {key: value}}, "x.toml")
    assert key not in TrainConfig().to_dict()[section]


def test_partial_toml_keeps_other_defaults(tmp_path):
    p = tmp_path / "train.toml"
    p.write_text(
        '[data]\npath = "world"\nval_fraction = 0.2\n'
        "[model]\nn_specific = 2\n[test]\nscales = [1, 0.5]\n"
        "[optim]\nlr = 1e-4\nepochs = 3\n"
        "[whitening]\ndim = 512\n"
    )
    cfg = TrainConfig.from_toml(p)
    assert cfg.data.path == "world" and cfg.data.val_fraction == 0.2
    assert cfg.model.n_specific == 2 and cfg.test.scales == [1.0, 0.5]
    assert cfg.optim.lr == 1e-4 and cfg.optim.epochs == 3 and isinstance(cfg.optim.lr, float)
    assert cfg.whitening.dim == 512
    assert cfg.tuples.n_pos == 8 and cfg.model.arch == "efficientnet_lite0"


def test_round_trips_through_json_and_toml(tmp_path):
    cfg = TrainConfig().override({"optim.epochs": 2, "model.pretrained": "/w/r50.pth", "whitening.dim": 64})
    again = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    p = tmp_path / "c.toml"
    p.write_text(cfg.to_toml())
    assert TrainConfig.from_toml(p) == cfg


@pytest.mark.parametrize(
    "text, match",
    [
        ("[optim]\nepoch = 3\n", r"\[optim\]: unknown key\(s\) \['epoch'\]"),
        ("[optimizer]\n", r"unknown section"),
        ('[optim]\nepochs = "3"\n', r"\[optim\] epochs = '3': expected int"),
        ("[optim]\nlr = true\n", r"expected float"),
        ("[model]\nn_specific = 5\n", r"n_specific must be 0..4"),
        ("[data]\nval_fraction = 1.0\n", r"val_fraction"),
        ("[test]\nscales = [1, 'a']\n", r"expected list\[float\]"),
        ("[optim\n", r"not valid TOML"),
        ("[model]\nscales = [1, 0.5]\n", r"\[model\]: unknown key\(s\) \['scales'\]"),
        ('[model]\narch = "resnet50"\n', r"resnet50.*weights = \"PATH\".*pretrained = false"),
        ('[optim]\nkeep = "first"\n', r"optim.keep"),
        ('[augment]\nsynthetic_night = "yes"\n', r"augment.synthetic_night"),
        ("[model]\ngem_p = 0\n", r"model.gem_p must be > 0"),
        ('[model]\ngem_learnable = "no"\n', r"gem_learnable = 'no': expected bool"),
        ("[recipe]\nname = 3\n", r"\[recipe\] name = 3: expected str"),
    ],
)
def test_bad_configs_name_file_and_problem(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(FormatError, match=match) as e:
        TrainConfig.from_toml(p)
    assert str(p) in str(e.value)


def test_resnet50_needs_weights_or_an_explicit_random_init(tmp_path):
    cfg = TrainConfig().override({"model.arch": "resnet50", "model.pretrained": False})
    assert cfg.backbone_weights is False
    cfg = TrainConfig().override({"model.arch": "resnet50", "model.weights": "/w/r50.pth"})
    assert cfg.backbone_weights == "/w/r50.pth"
    assert TrainConfig().backbone_weights is True  # EfficientNet-Lite0: the offline ImageNet weights


def test_missing_file_and_bad_override(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        TrainConfig.from_toml(tmp_path / "nope.toml")
    with pytest.raises(ValueError, match="unknown config key"):
        TrainConfig().override({"optim.nope": 1})
    assert TrainConfig().override({"optim.epochs": None}) == TrainConfig()


def test_load_config_applies_overrides_before_validating_and_names_the_recipe(tmp_path):
    """A ResNet-50 file without weights is completed by an override (``fit --weights``); an
    unnamed recipe takes its file's stem; GeM p's start and learnability are read."""
    p = tmp_path / "night-r50.toml"
    p.write_text('[model]\narch = "resnet50"\ngem_p = 2.5\ngem_learnable = false\n')
    with pytest.raises(FormatError, match=r"night-r50.toml: .*--weights PATH"):
        load_config(p)
    cfg = load_config(p, {"model.weights": "/w/r50.pth", "optim.epochs": None})
    assert cfg.backbone_weights == "/w/r50.pth" and cfg.recipe.name == "night-r50"
    assert (cfg.model.gem_p, cfg.model.gem_learnable) == (2.5, False)
    assert (TrainConfig().model.gem_p, TrainConfig().model.gem_learnable) == (3.0, True)
    named = tmp_path / "x.toml"
    named.write_text('[recipe]\nname = "mine"\n')
    assert load_config(named).recipe.name == "mine" and load_config(None).recipe.name == ""
    with pytest.raises(ValueError, match="unknown config key 'model.nope'"):
        load_config(p, {"model.nope": 1})
    with pytest.raises(FormatError, match=r"expected int"):
        load_config(named, {"optim.epochs": "3"})
