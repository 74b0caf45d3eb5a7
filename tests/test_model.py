"""Condition-expert network: the paper's parameter table, per-sample routing, branches."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from nightloc.runtime.core.conditions import BinTable
from nightloc.train.cli import main as train_cli
from nightloc.train.layers import GeM
from nightloc.train.model import build_model, freeze_batchnorm, parameter_counts

torch.set_num_threads(2)

PAPER_TABLE = {  # ResNet-50: (condition-agnostic, condition-specific per condition)
    0: (23_508_032, 0),
    1: (23_282_688, 225_344),
    2: (22_063_104, 1_444_928),
    3: (14_964_736, 8_543_296),
    4: (0, 23_508_032),
}
BINS = BinTable.from_mapping(
    {"day": ["overcast-reference", "sun"], "night": ["night", "night-rain"], "snow": ["snow"]}
)


@pytest.mark.parametrize("n", sorted(PAPER_TABLE))
def test_resnet50_parameter_counts_match_the_paper(n: int) -> None:
    counts = parameter_counts(build_model("resnet50", n, BinTable.paper(), pretrained=False))
    assert (counts["agnostic"], counts["specific_per_condition"]) == PAPER_TABLE[n]


def test_params_cli_prints_the_table_as_json() -> None:
    res = CliRunner().invoke(train_cli, ["params", "--arch", "resnet50", "--n-specific", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output) == {"agnostic": 22_063_104, "specific_per_condition": 1_444_928}


def test_specific_blocks_are_per_bin_copies_of_the_same_weights() -> None:
    model = build_model("efficientnet_lite0", 2, BINS)
    assert len(model.specific) == len(BINS)
    a, b = (dict(m.named_parameters()) for m in model.specific[:2])
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) and a[k].data_ptr() != b[k].data_ptr() for k in a)
    # the copies start from the ImageNet weights
    from nightloc.train.backbones import efficientnet

    ref = torch.load(efficientnet.imagenet_weights_path(), weights_only=True)
    assert torch.equal(a["block0._conv_stem.weight"], ref["_conv_stem.weight"])
    shared = dict(model.shared.named_parameters())
    assert torch.equal(shared["block3._conv_head.weight"], ref["_conv_head.weight"])


def _perturb(module: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("n", [1, 4])
def test_mixed_batch_equals_each_sample_through_its_own_branch(n: int) -> None:
    model = build_model("efficientnet_lite0", n, BINS).eval()
    for i, m in enumerate(model.specific):
        _perturb(m, i)
    x = torch.rand(5, 3, 64, 80)
    idx = torch.tensor([2, 0, 2, 1, 0])
    with torch.no_grad():
        batch = model(x, idx)
        single = torch.cat([model.branch(BINS.names[int(b)])(x[i : i + 1]) for i, b in enumerate(idx)])
    assert batch.shape == (5, model.out_dim)
    torch.testing.assert_close(batch, single, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(batch.norm(dim=1), torch.ones(5), rtol=1e-4, atol=1e-4)


def test_routing_backpropagates_only_into_the_samples_bins() -> None:
    model = build_model("efficientnet_lite0", 1, BINS).eval()
    x = torch.rand(3, 3, 64, 64)
    model(x, torch.tensor([0, 2, 0])).sum().backward()
    grads = [
        any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters()) for m in model.specific
    ]
    assert grads == [True, False, True]


def test_different_bins_differ_once_one_branch_changes() -> None:
    model = build_model("efficientnet_lite0", 2, BINS).eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        before = [model(x, torch.full((2,), b)) for b in range(len(BINS))]
        torch.testing.assert_close(before[0], before[1])  # identical initial copies
        _perturb(model.specific[1], 7)
        after = [model(x, torch.full((2,), b)) for b in range(len(BINS))]
    torch.testing.assert_close(after[0], before[0])
    torch.testing.assert_close(after[2], before[2])
    assert (after[1] - before[1]).abs().max() > 1e-3


def test_n_specific_zero_shares_everything() -> None:
    model = build_model("efficientnet_lite0", 0, BINS).eval()
    assert len(model.specific) == 0
    x = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        out = [model(x, torch.full((3,), b)) for b in range(len(BINS))]
        mixed = model(x, torch.tensor([0, 1, 2]))
    for o in out[1:] + [mixed]:
        assert torch.equal(o, out[0])
    assert model.branch("night").shared is model.branch("day").shared


def test_branch_accepts_condition_names_and_rejects_unknown_ones() -> None:
    model = build_model("efficientnet_lite0", 1, BINS).eval()
    assert model.branch("night-rain").specific is model.specific[1]
    assert model.bin_index(["snow", "night", "sun"]).tolist() == [2, 1, 0]
    from nightloc.runtime.core.errors import UnknownConditionError

    with pytest.raises(UnknownConditionError, match="dusk"):
        model.branch("dusk")
    with pytest.raises(ValueError, match="outside"):
        model(torch.rand(1, 3, 32, 32), torch.tensor([5]))


def test_gem_has_learnable_p_and_equals_the_mean_formula() -> None:
    gem = GeM()
    assert gem.p.requires_grad and float(gem.p.detach()) == 3.0 and gem.eps == 1e-6
    x = torch.rand(2, 4, 5, 7)
    expected = (x.clamp(min=1e-6) ** 3).mean((2, 3)) ** (1 / 3)
    torch.testing.assert_close(gem(x), expected)
    assert (gem(x) <= x.amax((2, 3)) + 1e-6).all() and (gem(x) >= x.mean((2, 3)) - 1e-6).all()


def test_frozen_batchnorm_keeps_statistics_in_training() -> None:
    model = freeze_batchnorm(build_model("efficientnet_lite0", 1, BINS))
    model.train()
    bn = model.shared.block3._bn1
    assert not bn.training and not bn.weight.requires_grad
    before = bn.running_mean.clone()
    model(torch.rand(2, 3, 64, 64), torch.tensor([0, 1]))
    assert torch.equal(bn.running_mean, before)
    conv = model.shared.block3._conv_head
    assert conv.weight.requires_grad


def test_specific_batchnorm_affine_trains_while_statistics_stay_frozen() -> None:
    model = freeze_batchnorm(build_model("efficientnet_lite0", 1, BINS), train_specific_affine=True)
    model.train()
    spec = [m for m in model.specific.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    shared = [m for m in model.shared.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert spec and shared
    assert all(m.weight.requires_grad and m.bias.requires_grad and not m.training for m in spec)
    assert not any(m.weight.requires_grad for m in shared)
    before = [m.running_var.clone() for m in spec]
    weights = [m.weight.detach().clone() for m in spec]
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    model(torch.rand(2, 3, 64, 64), torch.tensor([0, 1])).sum().backward()
    opt.step()
    assert all(torch.equal(m.running_var, b) for m, b in zip(spec, before, strict=True))
    assert any(not torch.equal(m.weight, w) for m, w in zip(spec, weights, strict=True))
