"""ResNet-50 in plain torch.nn with torchvision-compatible state_dict keys.

A torchvision ``resnet50`` checkpoint (``conv1``, ``bn1``, ``layer1..4.N.conv1/bn1/...``,
``downsample.0/1``, ``fc``) loads by key name with :func:`load_torchvision_weights`.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

from nightloc.runtime.core.errors import FormatError

#: torchvision's ImageNet normalisation (RGB in [0, 1])
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Bottleneck(nn.Module):
    """torchvision's ResNet v1.5 bottleneck (stride on the 3x3 conv)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet50(nn.Module):
    """ResNet-50 classifier; :meth:`blocks` splits it into 4 blocks (strides 4, 8, 16, 32)."""

    out_dim = 2048
    arch = "resnet50"

    def __init__(self, num_classes: int = 1000):
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, 3)
        self.layer2 = self._make_layer(128, 4, stride=2)
        self.layer3 = self._make_layer(256, 6, stride=2)
        self.layer4 = self._make_layer(512, 3, stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(2048, num_classes)
        self._init_weights()

    def _make_layer(self, planes: int, n: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * 4:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * 4, 1, stride=stride, bias=False), nn.BatchNorm2d(planes * 4)
            )
        layers = [Bottleneck(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * 4
        layers += [Bottleneck(self.inplanes, planes) for _ in range(1, n)]
        return nn.Sequential(*layers)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def blocks(self) -> list[nn.Module]:
        """The 4 blocks (sharing this model's modules): stem+layer1, layer2, layer3, layer4."""
        stem = nn.Sequential(
            OrderedDict(
                conv1=self.conv1, bn1=self.bn1, relu=self.relu, maxpool=self.maxpool, layer1=self.layer1
            )
        )
        return [stem, self.layer2, self.layer3, self.layer4]

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised input -> stride-32 feature map (B, 2048, H/32, W/32)."""
        for b in self.blocks():
            x = b(x)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised input -> ImageNet logits."""
        return self.fc(torch.flatten(self.avgpool(self.features(x)), 1))


class Normalize(nn.Module):
    """RGB [0, 1] -> ``(x - mean) / std`` (kept inside the model and the exported graph)."""

    def __init__(self, mean: tuple[float, ...], std: tuple[float, ...]):
        super().__init__()
        as4d = lambda v: torch.tensor(v, dtype=torch.float32).view(1, 3, 1, 1)  # noqa: E731
        self.register_buffer("mean", as4d(mean), persistent=False)
        self.register_buffer("std", as4d(std), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def normalization() -> Normalize:
    """ResNet-50's input normalisation (ImageNet mean/std)."""
    return Normalize(IMAGENET_MEAN, IMAGENET_STD)


def load_state_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a plain state_dict file safely (``weights_only=True``); unwraps ``{"state_dict": ...}``."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "weights file not found")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure is a bad file for the user
        raise FormatError(path, f"cannot read weights safely ({str(e).splitlines()[0][:160]})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise FormatError(path, "not a state_dict of tensors")
    return {k.removeprefix("module."): v for k, v in sd.items()}


def load_matching(model: nn.Module, path: str | os.PathLike, what: str) -> nn.Module:
    """Load a state_dict file whose key names and shapes must match ``model`` exactly."""
    sd = load_state_file(path)
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    if missing or unexpected:
        raise FormatError(
            path,
            f"not {what} state_dict ({len(missing)} missing keys e.g. {missing[:2]}, "
            f"{len(unexpected)} unexpected e.g. {unexpected[:2]})",
        )
    bad = [k for k in own if own[k].shape != sd[k].shape]
    if bad:
        k = bad[0]
        raise FormatError(path, f"shape mismatch for {k}: {tuple(sd[k].shape)} vs {tuple(own[k].shape)}")
    model.load_state_dict(sd, strict=True)
    return model


def load_torchvision_weights(model: ResNet50, path: str | os.PathLike) -> ResNet50:
    """Load a local torchvision-format ResNet-50 file by key name (strict, shapes checked)."""
    return load_matching(model, path, "a torchvision resnet50")


def resnet50(weights: str | os.PathLike | None = None) -> ResNet50:
    """ResNet-50, random init or loaded from a local torchvision-format file."""
    model = ResNet50()
    if weights is not None:
        load_torchvision_weights(model, weights)
    return model
