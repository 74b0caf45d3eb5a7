"""Contrastive loss: values, margin, gradients, against cirtorch's formulation."""

from __future__ import annotations

import torch

from nightloc.train.loss import ContrastiveLoss, contrastive_loss


def l2n(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def cirtorch_contrastive(x: torch.Tensor, label: torch.Tensor, margin: float, eps: float = 1e-6):
    """cirtorch.layers.functional.contrastive_loss: x (D, N), label -1 query, 1 pos, 0 neg."""
    dim = x.size(0)
    nq = int((label == -1).sum())
    S = x.size(1) // nq
    x1 = x[:, ::S].permute(1, 0).repeat(1, S - 1).view((S - 1) * nq, dim).permute(1, 0)
    idx = [i for i in range(len(label)) if label[i] != -1]
    x2 = x[:, idx]
    lbl = label[label != -1].float()
    dif = x1 - x2
    D = torch.pow(dif + eps, 2).sum(dim=0).sqrt()
    y = 0.5 * lbl * torch.pow(D, 2) + 0.5 * (1 - lbl) * torch.pow(torch.clamp(margin - D, min=0), 2)
    return torch.sum(y)


def test_known_distances():
    a = torch.tensor([1.0, 0.0])
    pos = torch.tensor([[0.6, 0.8]])  # d = sqrt(0.16 + 0.64) = 0.894
    neg = torch.tensor([[0.0, 1.0], [-1.0, 0.0]])  # d = 1.414, 2.0
    d_pos = 0.8**0.5
    want = 0.5 * d_pos**2 + 0.5 * max(0.0, 1.5 - 2**0.5) ** 2 + 0.0
    got = contrastive_loss(a, pos, neg, margin=1.5)
    assert abs(float(got) - want) < 1e-4


def test_matches_cirtorch_on_a_tuple():
    g = torch.Generator().manual_seed(0)
    x = l2n(torch.randn(17, 64, generator=g).abs())
    label = torch.tensor([-1] + [1] * 8 + [0] * 8)
    ours = contrastive_loss(x[0], x[1:9], x[9:], margin=0.7)
    ref = cirtorch_contrastive(x.t(), label, 0.7)
    assert torch.allclose(ours, ref, atol=1e-3)


def test_negatives_beyond_margin_cost_nothing_and_gradients_pull_and_push():
    a = torch.tensor([1.0, 0.0, 0.0])
    far = torch.tensor([[-1.0, 0.0, 0.0]])
    p = torch.tensor([[0.9, 0.1, 0.0]], requires_grad=True)
    n_near = torch.tensor([[0.8, 0.2, 0.0]], requires_grad=True)
    assert float(contrastive_loss(a, p[:0], far, margin=0.7)) == 0.0
    loss = contrastive_loss(a, p, n_near, margin=0.7)
    loss.backward()
    step = 0.1
    p2, n2 = p - step * p.grad, n_near - step * n_near.grad
    assert (p2 - a).norm() < (p - a).norm()  # descent pulls the positive in
    assert (n2 - a).norm() > (n_near - a).norm()  # and pushes the close negative out
    # the module form agrees; identical anchor/positive keeps a finite gradient
    a2 = a.clone().requires_grad_(True)
    out = ContrastiveLoss(0.7)(a2, a.unsqueeze(0).clone(), far)
    out.backward()
    assert torch.isfinite(a2.grad).all()
