"""Pooling / normalisation layers: GeM with learnable p, L2N."""

from __future__ import annotations

import torch
from torch import nn

from . import functional as LF


class GeM(nn.Module):
    """Generalised-mean pooling with a learnable exponent (init 3, eps 1e-6)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return LF.gem(x, self.p, self.eps)

    def extra_repr(self) -> str:
        return f"p={float(self.p.detach()):.4f}, eps={self.eps}"


class L2N(nn.Module):
    """L2-normalise the last axis."""

    def __init__(self, eps: float = 1e-6):
        super().__init__()
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return LF.l2n(x, self.eps)
