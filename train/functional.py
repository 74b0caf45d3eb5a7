"""Pooling and normalisation maths (cirtorch style), written to export with dynamic sizes."""

from __future__ import annotations

import torch


def gem(x: torch.Tensor, p: torch.Tensor | float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """Generalised-mean pooling: ``(B, C, H, W) -> (B, C)``, a mean over H and W."""
    return x.clamp(min=eps).pow(p).mean((-2, -1)).pow(1.0 / p)


def l2n(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """L2-normalise the last axis (``x / (||x|| + eps)``, as runtime.preprocess.l2n)."""
    return x / (torch.linalg.vector_norm(x, dim=-1, keepdim=True) + eps)


def whiten(x: torch.Tensor, mean: torch.Tensor, proj: torch.Tensor) -> torch.Tensor:
    """Learned whitening of descriptors ``(..., D) -> (..., d)``: ``l2n((x - mean) @ proj^T)``
    (the torch form of train.whitening.apply_whitening)."""
    return l2n((x - mean) @ proj.T)


def power_mean(descs: list[torch.Tensor], p: torch.Tensor | float) -> torch.Tensor:
    """Combine L2-normalised non-negative descriptors of several scales, then L2 again."""
    stacked = torch.stack([d.clamp(min=0).pow(p) for d in descs]).mean(0)
    return l2n(stacked.pow(1.0 / p))
