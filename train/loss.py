"""Contrastive loss with a margin, as in cirtorch (Radenovic et al.)."""

from __future__ import annotations

import torch
from torch import nn


def contrastive_loss(
    anchor: torch.Tensor,
    positives: torch.Tensor,
    negatives: torch.Tensor,
    margin: float = 0.7,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Loss of one tuple: sum of ``d^2 / 2`` over positives and ``max(0, m - d)^2 / 2`` over negatives.

    ``anchor`` (D,), ``positives`` (P, D), ``negatives`` (N, D); ``d`` is the Euclidean
    distance of each to the anchor (``eps`` keeps the gradient finite at d = 0).
    """
    if anchor.dim() != 1:
        raise ValueError(f"anchor must be (D,), got {tuple(anchor.shape)}")
    d_pos = pair_distances(anchor, positives, eps)
    d_neg = pair_distances(anchor, negatives, eps)
    loss_pos = 0.5 * d_pos.pow(2).sum()
    loss_neg = 0.5 * torch.clamp(margin - d_neg, min=0).pow(2).sum()
    return loss_pos + loss_neg


def pair_distances(anchor: torch.Tensor, others: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Euclidean distance of each row of ``others`` (K, D) to ``anchor`` (D,) -> (K,)."""
    if others.numel() == 0:
        return others.new_zeros((0,))
    diff = others - anchor.unsqueeze(0)
    return torch.sqrt(diff.pow(2).sum(-1) + eps)


class ContrastiveLoss(nn.Module):
    """Module form of :func:`contrastive_loss` (cirtorch's ``ContrastiveLoss``)."""

    def __init__(self, margin: float = 0.7, eps: float = 1e-6) -> None:
        super().__init__()
        self.margin = margin
        self.eps = eps

    def forward(self, anchor: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor) -> torch.Tensor:
        return contrastive_loss(anchor, positives, negatives, self.margin, self.eps)

    def extra_repr(self) -> str:
        return f"margin={self.margin}"
