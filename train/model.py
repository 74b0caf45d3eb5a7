"""The condition-expert descriptor network (paper: condition-specific first N_S blocks).

The first ``n_specific`` of the backbone's 4 blocks exist once per condition bin (copies of
the same pretrained weights); the remaining blocks, GeM pooling and L2 normalisation are shared.
A mixed-condition batch is grouped by bin: each group runs through its own bin's copy, the
results are scattered back into batch order, and the shared part runs once on the whole batch.
"""

from __future__ import annotations

import copy
import os
from collections import OrderedDict
from collections.abc import Sequence

import torch
from torch import nn

from nightloc.runtime.core.conditions import BinTable

from .backbones import ARCHS, create_backbone, normalization
from .layers import L2N, GeM

N_BLOCKS = 4


class Branch(nn.Module):
    """One bin's descriptor path, ``x (B, 3, H, W) RGB [0, 1] -> (B, D)``; shares the model's weights."""

    def __init__(self, norm: nn.Module, specific: nn.Module | None, shared: nn.Module, gem: GeM, l2n: L2N):
        super().__init__()
        self.norm = norm
        self.specific = specific if specific is not None else nn.Identity()
        self.shared = shared
        self.gem = gem
        self.l2n = l2n

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The stride-32 feature map before pooling."""
        return self.shared(self.specific(self.norm(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.l2n(self.gem(self.features(x)))


class ConditionExpertNet(nn.Module):
    """Condition-specific first ``n_specific`` blocks, shared rest, GeM + L2."""

    def __init__(self, arch: str, n_specific: int, bins: BinTable, backbone: nn.Module):
        super().__init__()
        if not 0 <= n_specific <= N_BLOCKS:
            raise ValueError(f"n_specific must be in 0..{N_BLOCKS}, got {n_specific}")
        self.arch = arch
        self.n_specific = n_specific
        self.bins = bins
        self.out_dim = int(backbone.out_dim)
        self.bn_frozen = False
        blocks = backbone.blocks()
        self.norm = normalization(arch)
        head = nn.Sequential(OrderedDict((f"block{i}", blocks[i]) for i in range(n_specific)))
        # every bin starts from the same pretrained weights
        self.specific = nn.ModuleList([copy.deepcopy(head) for _ in bins.names] if n_specific else [])
        rest = range(n_specific, N_BLOCKS)
        self.shared = nn.Sequential(OrderedDict((f"block{i}", blocks[i]) for i in rest))
        self.gem = GeM(p=3.0, eps=1e-6)
        self.l2n = L2N()

    # -- routing -----------------------------------------------------------------------
    def bin_index(self, conditions: Sequence[str]) -> torch.Tensor:
        """LongTensor of bin positions for condition (or bin) names."""
        return torch.tensor([self.bins.index_of(c) for c in conditions], dtype=torch.long)

    def route(self, x: torch.Tensor, bin_idx: torch.Tensor) -> torch.Tensor:
        """Normalised input -> output of the condition-specific blocks, grouped by bin."""
        if not self.n_specific:
            return x
        bin_idx = torch.as_tensor(bin_idx, dtype=torch.long, device=x.device).reshape(-1)
        if bin_idx.numel() != x.shape[0]:
            raise ValueError(f"bin_idx has {bin_idx.numel()} entries for a batch of {x.shape[0]}")
        present = torch.unique(bin_idx).tolist()
        if present and not (0 <= present[0] and present[-1] < len(self.specific)):
            raise ValueError(f"bin_idx values {present} outside 0..{len(self.specific) - 1}")
        if len(present) == 1:
            return self.specific[present[0]](x)
        out: torch.Tensor | None = None
        for b in present:
            idx = torch.nonzero(bin_idx == b, as_tuple=True)[0]
            y = self.specific[b](x.index_select(0, idx))
            if out is None:
                out = y.new_zeros((x.shape[0], *y.shape[1:]))
            out = out.index_copy(0, idx, y)
        assert out is not None
        return out

    def forward(self, x: torch.Tensor, bin_idx: torch.Tensor) -> torch.Tensor:
        """``x`` (B, 3, H, W) RGB in [0, 1], ``bin_idx`` (B,) -> (B, D) GeM + L2 descriptors."""
        return self.l2n(self.gem(self.shared(self.route(self.norm(x), bin_idx))))

    def branch(self, bin_name: str) -> Branch:
        """The single-bin network of a bin (or condition) name; shares this model's weights."""
        b = self.bins.index_of(bin_name)
        specific = self.specific[b] if self.n_specific else None
        return Branch(self.norm, specific, self.shared, self.gem, self.l2n)

    # -- training helpers --------------------------------------------------------------
    def train(self, mode: bool = True) -> ConditionExpertNet:
        super().train(mode)
        if mode and self.bn_frozen:
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self


def freeze_batchnorm(model: nn.Module, train_specific_affine: bool = False) -> nn.Module:
    """Put every BatchNorm in eval mode (running statistics fixed) and stop its parameters' gradients.

    ``train_specific_affine``: the affine weight and bias of the BatchNorms inside the
    condition-specific copies (``model.specific``) keep their gradients, so each bin can
    re-scale its own features while the statistics stay those of the pretrained network.
    On a :class:`ConditionExpertNet` it stays frozen across later ``model.train()`` calls.
    """
    specific: set[int] = set()
    if train_specific_affine and isinstance(model, ConditionExpertNet):
        specific = {id(m) for m in model.specific.modules()}
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()
            for p in m.parameters():
                p.requires_grad_(id(m) in specific)
    if isinstance(model, ConditionExpertNet):
        model.bn_frozen = True
    return model


def build_model(
    arch: str, n_specific: int, bins: BinTable, pretrained: bool | str | os.PathLike = True
) -> ConditionExpertNet:
    """A condition-expert network. ``pretrained``: True = offline default weights (EfficientNet-Lite0
    ImageNet; random init for resnet50), False = random init, a path = a local backbone weights file
    (torchvision layout for resnet50, the package layout for efficientnet_lite0)."""
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")
    if not isinstance(bins, BinTable):
        bins = BinTable.from_dict(bins)
    return ConditionExpertNet(arch, int(n_specific), bins, create_backbone(arch, pretrained))


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_counts(model: ConditionExpertNet) -> dict[str, int]:
    """Backbone parameters shared by all bins and those of one bin's copy (GeM p excluded)."""
    return {
        "agnostic": _count(model.shared),
        "specific_per_condition": _count(model.specific[0]) if model.n_specific else 0,
    }
