"""Learned discriminative whitening (Radenovic et al., cirtorch ``whitenlearn``).

From descriptors of matching image pairs: ``m`` is the mean of the query-side descriptors,
``S_w`` the covariance of the positive-pair differences. ``S_w^{-1/2}`` whitens the
intra-class (matching) variation; a PCA rotation of the whitened data then orders the
dimensions by inter-class variance, so keeping the first ``d`` rows is a discriminative
reduction. ``S_w`` is shrunk towards its mean eigenvalue and its eigenvalues are floored,
so too few pairs (a near-singular ``S_w``, e.g. fewer pairs than dimensions) still give a
finite projection. ``shrinkage=0`` is the exact Lw (cirtorch ``whitenlearn``); ``"auto"``
takes the Ledoit-Wolf intensity estimated from the pair differences: close to 0 with many
more pairs than dimensions (the exact method), large when the pairs are few.

The result is the checkpoint/export dict ``{"mean": (D,), "proj": (d, D)}`` (float32);
apply it with ``y = l2n(proj @ (x - mean))``: :func:`nightloc.runtime.describe.whitening.apply_whitening`.
"""

from __future__ import annotations

import numpy as np

from nightloc.runtime.describe.whitening import apply_whitening, check_whitening

#: apply_whitening and check_whitening are the runtime's (one numpy form for every caller)
__all__ = ["apply_whitening", "check_whitening", "learn_whitening", "ledoit_wolf_shrinkage"]


def learn_whitening(
    X: np.ndarray,
    qidx: np.ndarray,
    pidx: np.ndarray,
    dim: int | None = None,
    shrinkage: float | str = 0.0,
    eig_floor: float = 1e-6,
) -> dict[str, np.ndarray]:
    """Fit whitening on descriptors ``X`` (N, D) and positive pairs ``(X[qidx[k]], X[pidx[k]])``.

    ``dim`` keeps the first ``dim`` output dimensions (None: all ``D``), ``shrinkage`` in
    [0, 1] (or ``"auto"``: :func:`ledoit_wolf_shrinkage`) blends ``S_w`` with ``mean_eig * I``;
    eigenvalues below ``eig_floor * max_eig`` are raised to it. The intensity used is
    returned as ``"shrinkage"`` (a float) beside ``mean`` and ``proj``.
    """
    X = np.asarray(X, dtype=np.float64)
    qidx = np.asarray(qidx, dtype=np.int64)
    pidx = np.asarray(pidx, dtype=np.int64)
    if X.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got shape {X.shape}")
    if qidx.shape != pidx.shape or qidx.ndim != 1 or len(qidx) == 0:
        raise ValueError("whitening needs at least one positive pair (qidx and pidx of equal length)")
    if not np.all(np.isfinite(X)):
        raise ValueError("descriptors contain NaN or inf")
    if shrinkage != "auto" and not (isinstance(shrinkage, (int, float)) and 0.0 <= shrinkage <= 1.0):
        raise ValueError(f"shrinkage must be in [0, 1] or 'auto', got {shrinkage!r}")
    n, D = X.shape
    d = D if dim is None else int(dim)
    if not 1 <= d <= D:
        raise ValueError(f"whitening dimension must be in 1..{D}, got {dim}")

    m = X[qidx].mean(axis=0)
    df = X[qidx] - X[pidx]
    Sw = df.T @ df / len(df)
    alpha = ledoit_wolf_shrinkage(df) if shrinkage == "auto" else float(shrinkage)
    P = _inv_sqrt(_shrink(Sw, alpha), eig_floor)  # (D, D), P Sw P^T ~ I

    Xw = (X - m) @ P.T
    Sb = Xw.T @ Xw / n
    evals, evecs = np.linalg.eigh((Sb + Sb.T) / 2)
    order = np.argsort(evals)[::-1]
    P = evecs[:, order].T @ P
    return {
        "mean": m.astype(np.float32),
        "proj": np.ascontiguousarray(P[:d]).astype(np.float32),
        "shrinkage": alpha,
    }


def ledoit_wolf_shrinkage(X: np.ndarray) -> float:
    """Ledoit-Wolf (2004) intensity for shrinking ``S = X^T X / n`` towards ``mean_eig * I``.

    ``X`` (n, D) holds the samples (here positive-pair differences, not centred, as in
    ``S_w``). With ``||.||`` the Frobenius norm divided by D: ``delta = ||S - mu I||^2``,
    ``beta = sum_k ||x_k x_k^T - S||^2 / n^2`` (capped at delta); the intensity is ``beta / delta``.
    """
    X = np.asarray(X, dtype=np.float64)
    n, D = X.shape
    S = X.T @ X / n
    mu = np.trace(S) / D
    fro2 = float((S * S).sum())
    delta = (fro2 - D * mu * mu) / D
    if delta <= 0:
        return 1.0
    beta = (float((np.einsum("ij,ij->i", X, X) ** 2).sum()) - n * fro2) / (n * n * D)
    return float(min(max(beta, 0.0), delta) / delta)


def _shrink(S: np.ndarray, alpha: float) -> np.ndarray:
    S = (S + S.T) / 2
    mu = np.trace(S) / S.shape[0]
    if mu <= 0:  # all pairs identical: fall back to the identity
        return np.eye(S.shape[0])
    return (1 - alpha) * S + alpha * mu * np.eye(S.shape[0])


def _inv_sqrt(S: np.ndarray, floor: float) -> np.ndarray:
    evals, evecs = np.linalg.eigh(S)
    evals = np.maximum(evals, max(floor * float(evals.max()), 1e-12))
    return (evecs / np.sqrt(evals)).T
