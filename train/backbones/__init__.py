"""Backbones written in plain torch.nn with pretrained-weight loaders.

Each backbone exposes ``blocks()`` (4 modules ending at strides 4, 8, 16, 32), ``out_dim``,
``forward`` (ImageNet logits) and a matching input ``normalization()``.
"""

from __future__ import annotations

import os

from torch import nn

from . import efficientnet, resnet
from .resnet import Normalize

ARCHS = ("resnet50", "efficientnet_lite0")


def create_backbone(arch: str, pretrained: bool | str | os.PathLike = True) -> nn.Module:
    """A backbone by name. ``pretrained``: True = offline default (EfficientNet ImageNet weights;
    random init for resnet50, which has no offline weights), False = random, a path = that file."""
    if arch == "resnet50":
        return resnet.resnet50(None if pretrained in (True, False, None) else pretrained)
    if arch == "efficientnet_lite0":
        return efficientnet.efficientnet_lite0(pretrained)
    raise ValueError(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")


def normalization(arch: str) -> Normalize:
    """The input normalisation of a backbone (RGB [0, 1] in)."""
    if arch == "resnet50":
        return resnet.normalization()
    if arch == "efficientnet_lite0":
        return efficientnet.normalization()
    raise ValueError(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")


__all__ = ["ARCHS", "Normalize", "create_backbone", "efficientnet", "normalization", "resnet"]
