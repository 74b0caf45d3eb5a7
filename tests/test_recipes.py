"""The named recipes in configs/: each parses, a tiny override of each trains one epoch on a
synthetic world and records its name, and ``nightloc-train fit --check`` prints the plan of a
config against its data without training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from nightloc.runtime.core.errors import FormatError
from nightloc.synth import SynthConfig, synthesize
from nightloc.train.backbones.resnet import ResNet50
from nightloc.train.checkpoint import read_checkpoint
from nightloc.train.cli import main
from nightloc.train.config import TrainConfig, load_config
from nightloc.train.fit import train_run

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PAPER = CONFIGS / "paper-resnet50.toml"
CPU = CONFIGS / "cpu-efficientnet.toml"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A small synthetic RobotCar Seasons world: 64 px, night and sun queries."""
    cfg = SynthConfig(seed=0, image_size=64, n_reference=24, n_queries=12, conditions=("night", "sun"))
    return synthesize(tmp_path_factory.mktemp("recipes") / "world", config=cfg)


@pytest.fixture(scope="module")
def r50_weights(tmp_path_factory) -> Path:
    """A randomly initialised ResNet-50 saved as a torchvision state_dict: a stand-in for ImageNet."""
    path = tmp_path_factory.mktemp("weights") / "resnet50-random.pth"
    torch.manual_seed(0)
    torch.save(ResNet50().state_dict(), path)
    return path


def tiny(world: Path, out: Path, **extra) -> dict:
    """The overrides that make a recipe train one epoch on the synthetic world in seconds."""
    return {
        "data.path": str(world),
        "model.max_side": 64,
        "test.max_side": 64,
        "test.scales": [1.0],
        "tuples.n_pos": 1,
        "tuples.n_neg": 1,
        "tuples.n_ref_per_epoch": 2,
        "tuples.n_query_per_epoch": 0,
        "tuples.neg_pool_size": 12,
        "tuples.neg_min_m": 12.0,
        "tuples.neg_place_m": 5.0,
        "whitening.enable": False,  # 1280-2048-D eigendecompositions: seconds (test_fit.py covers it)
        "optim.epochs": 1,
        "optim.batch_tuples": 2,
        "optim.device": "cpu",
        "optim.threads": 2,
        "classifier.enable": False,
        "output.dir": str(out),
        **extra,
    }


def test_the_recipes_parse_and_say_what_they_are(r50_weights) -> None:
    cpu = load_config(CPU)
    assert cpu.recipe.name == "cpu-efficientnet"
    defaults = TrainConfig()  # the CPU recipe is the measured defaults, written out
    assert (cpu.model, cpu.test, cpu.optim, cpu.whitening) == (
        defaults.model,
        defaults.test,
        defaults.optim,
        defaults.whitening,
    )
    assert cpu.model.arch == "efficientnet_lite0" and cpu.model.gem_learnable
    # the paper's recipe refuses to start without an ImageNet weights file, naming the option
    with pytest.raises(FormatError, match=r"paper-resnet50.toml: .*--weights PATH"):
        load_config(PAPER)
    paper = load_config(PAPER, {"model.weights": str(r50_weights)})
    m = paper.model
    assert paper.recipe.name == "paper-resnet50" and paper.backbone_weights == str(r50_weights)
    assert (m.arch, m.n_specific, m.bins, m.max_side) == ("resnet50", 2, "paper", 512)
    assert (m.gem_p, m.gem_learnable) == (3.0, False)
    assert paper.optim.epochs == 20 and paper.whitening.shrinkage == 0.0
    assert (paper.test.max_side, paper.test.scales) == (1024, [1.0, 0.7071, 0.5])
    for n_s in (0, 2, 3, 4):  # the N_S variants the recipe documents
        assert load_config(PAPER, {"model.weights": "w.pth", "model.n_specific": n_s}).model.n_specific == n_s


@pytest.mark.parametrize("recipe", [CPU, PAPER], ids=lambda p: p.stem)
def test_a_tiny_override_of_each_recipe_trains_one_epoch(recipe, world, r50_weights, tmp_path) -> None:
    extra = {"model.weights": str(r50_weights)} if recipe == PAPER else {}
    cfg = load_config(recipe, tiny(world, tmp_path / "run", **extra))
    tr = train_run(cfg, show_progress=False, log=lambda s: None)
    # the GeM p is learned (in the optimiser) or fixed at 3 as the recipe says
    assert tr.model.gem.p.requires_grad is cfg.model.gem_learnable
    in_opt = any(p is tr.model.gem.p for g in tr.opt.param_groups for p in g["params"])
    assert in_opt is cfg.model.gem_learnable
    raw = read_checkpoint(tmp_path / "run" / "model.pt")
    ck = raw["config"]
    assert ck["recipe"] == recipe.stem and ck["train"]["recipe"]["name"] == recipe.stem
    assert ck["arch"] == cfg.model.arch and ck["n_specific"] == cfg.model.n_specific
    assert [h["epoch"] for h in tr.history] == [0, 1] and tr.history[1]["tuples"] == 2
    if recipe == PAPER:
        assert ck["gem_p"] == 3.0 and ck["pretrained"] == str(r50_weights)
    else:
        assert ck["gem_p"] != 3.0 and ck["pretrained"] is True  # learned: one Adam step moved it


def test_check_prints_the_plan_and_trains_nothing(world, r50_weights, tmp_path) -> None:
    out = tmp_path / "run"
    args = ["fit", "--config", str(CPU), "--data", str(world), "-o", str(out), "--check"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    plan = {line.split()[0]: line for line in res.output.splitlines() if line.strip()}
    assert plan["recipe"].startswith("recipe    cpu-efficientnet")
    assert "all found" in plan["data"] and "night 36" in plan["data"]  # 12 night queries x 3 cameras
    assert "night = night + night-rain" in plan["bins"]
    assert "reference" in plan["anchors"] and "night" in plan["anchors"]
    assert " per epoch (" in plan["tuples"] and "GeM p 3 learned" in plan["model"]
    assert "Ledoit-Wolf" in plan["whitening"] and "1024/724/512 px" in plan["deployed"]
    assert plan["ok:"].startswith("ok: the config fits its data")
    assert not out.exists()  # nothing written
    # the paper recipe without a ResNet-50 weights file: non-zero, naming the option
    res = CliRunner().invoke(main, ["fit", "--config", str(PAPER), "--data", str(world), "--check"])
    assert res.exit_code != 0 and "--weights" in res.output and "Traceback" not in res.output
    args = ["fit", "--config", str(PAPER), "--data", str(world), "--weights", str(r50_weights), "--check"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "resnet50, N_S=2, weights" in res.output and "GeM p 3 fixed" in res.output
    assert "exact Lw (no shrinkage)" in res.output and "20 epochs at 512 px" in res.output
    # the paper's other N_S from the same recipe
    res = CliRunner().invoke(main, [*args, "--n-specific", "3"])
    assert res.exit_code == 0 and "resnet50, N_S=3, weights" in res.output, res.output
    res = CliRunner().invoke(main, [*args, "--n-specific", "5"])
    assert res.exit_code == 2 and "--n-specific" in res.output


def test_check_refuses_data_that_cannot_train(tmp_path) -> None:
    """A weights file that does not exist, or a listed image that is missing: a one-line error."""
    cfg = SynthConfig(seed=1, image_size=48, n_reference=12, n_queries=4, conditions=("night",))
    world = synthesize(tmp_path / "w", config=cfg)
    args = ["fit", "--config", str(PAPER), "--data", str(world), "--weights", str(tmp_path / "no.pth")]
    res = CliRunner().invoke(main, [*args, "--check"])
    assert res.exit_code == 2 and "no.pth: weights file not found" in res.output
    gone = sorted((world / "images" / "overcast-reference" / "rear").glob("*.jpg"))[0]
    gone.unlink()
    res = CliRunner().invoke(main, ["fit", "--config", str(CPU), "--data", str(world), "--check"])
    assert res.exit_code == 2 and "not found" in res.output and gone.stem in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_the_recipe_name_is_the_file_stem_unless_set(tmp_path) -> None:
    p = tmp_path / "my-night-run.toml"
    p.write_text(CPU.read_text().replace('name = "cpu-efficientnet"', 'name = ""'))
    assert load_config(p).recipe.name == "my-night-run"
    assert json.loads(json.dumps(load_config(CPU).to_dict()))["recipe"]["name"] == "cpu-efficientnet"
