"""Learned whitening on realistic descriptors: matching pairs get closer relative to non-matching."""

from __future__ import annotations

import numpy as np
import pytest

from nightloc.runtime.imaging.preprocess import l2n
from nightloc.train.whitening import apply_whitening, check_whitening, learn_whitening


def world(n_places: int, D: int = 96, seed: int = 0, n_views: int = 2, k: int = 8):
    """GeM-like descriptors: non-negative, L2-normalised. Each place has a sparse signature;
    each view adds a condition component (lighting, weather) from a few directions shared by
    every place of the world (fixed across seeds), plus isotropic noise."""
    cond_dirs = np.random.default_rng(1234).normal(size=(k, D))
    rng = np.random.default_rng(seed)
    place = np.abs(rng.normal(size=(n_places, D))) * (rng.random((n_places, D)) < 0.3)
    X = []
    for _ in range(n_views):
        w = rng.normal(size=(n_places, k))
        X.append(np.clip(place + 0.3 * (w @ cond_dirs) + 0.1 * rng.normal(size=(n_places, D)), 0, None))
    return l2n(np.concatenate(X)).astype(np.float32), np.tile(np.arange(n_places), n_views)


def recall1(X: np.ndarray, pid: np.ndarray, n: int) -> float:
    q, db = X[n:], X[:n]
    return float(np.mean(np.argmax(q @ db.T, 1) == pid[n:]))


def recall1_of(X: np.ndarray, pid: np.ndarray, n: int, places: np.ndarray) -> float:
    """Recall@1 of the queries (second view) of ``places`` against the whole database."""
    q, db = X[n:][places], X[:n]
    return float(np.mean(np.argmax(q @ db.T, 1) == pid[n:][places]))


def pos_neg_ratio(X: np.ndarray, n: int) -> float:
    q, db = X[n:], X[:n]
    d = np.linalg.norm(q[:, None] - db[None], axis=-1)
    pos = np.diag(d).mean()
    neg = d[~np.eye(n, dtype=bool)].mean()
    return float(pos / neg)


def test_whitening_brings_matches_closer_than_non_matches():
    n_train, n_test = 1500, 300
    X, _ = world(n_train, seed=0)
    white = learn_whitening(X, np.arange(n_train), np.arange(n_train) + n_train)
    check_whitening(white)
    assert white["mean"].shape == (96,) and white["proj"].shape == (96, 96)
    assert white["mean"].dtype == np.float32 and white["proj"].dtype == np.float32
    Xt, pt = world(n_test, seed=1)  # unseen places
    Y = apply_whitening(Xt, white)
    assert np.allclose(np.linalg.norm(Y, axis=1), 1, atol=1e-4)
    assert pos_neg_ratio(Y, n_test) < 0.85 * pos_neg_ratio(Xt, n_test)
    assert recall1(Y, pt, n_test) > recall1(Xt, pt, n_test) + 0.3
    # a reduced dimension keeps the most discriminative directions
    w32 = learn_whitening(X, np.arange(n_train), np.arange(n_train) + n_train, dim=32)
    Y32 = apply_whitening(Xt, w32)
    assert Y32.shape == (2 * n_test, 32)
    assert recall1(Y32, pt, n_test) > recall1(Xt, pt, n_test) + 0.3


def test_equals_cirtorch_whitenlearn_when_well_conditioned():
    n = 800
    X, _ = world(n, D=32, seed=2)
    qidx, pidx = np.arange(n), np.arange(n) + n
    # cirtorch.utils.whiten.whitenlearn, on (D, N) columns
    Xc = X.T.astype(np.float64)
    m = Xc[:, qidx].mean(axis=1, keepdims=True)
    df = Xc[:, qidx] - Xc[:, pidx]
    S = df @ df.T / df.shape[1]
    P = np.linalg.inv(np.linalg.cholesky(S))
    dfw = P @ (Xc - m)
    evals, evecs = np.linalg.eig(dfw @ dfw.T)
    order = evals.argsort()[::-1]
    P_ref = evecs[:, order].T @ P
    ref = l2n((P_ref[:16] @ (Xc - m)).T)
    ours = apply_whitening(X, learn_whitening(X, qidx, pidx, dim=16, shrinkage=0.0))
    # same subspace and scaling: identical up to the sign of each output dimension
    assert np.allclose(np.abs(ours), np.abs(ref), atol=2e-3)


def test_near_singular_covariance_is_regularised():
    D = 128
    X, pid = world(40, D=D, seed=3)
    # fewer pairs (20) than dimensions: S_w has rank <= 20
    q, p = np.arange(20), np.arange(20) + 40
    for shrink in (0.0, 0.1, 1.0):
        w = learn_whitening(X, q, p, shrinkage=shrink)
        check_whitening(w)
        Y = apply_whitening(X, w)
        assert np.all(np.isfinite(Y))
    # regularised, whitening from these few pairs still does not lower recall: neither on the
    # pairs' own places nor on the 20 places no pair came from (raw descriptors: R@1 0.5 / 0.3)
    pairs_places, other_places = np.arange(20), np.arange(20, 40)
    for shrink in (0.1, "auto"):
        Y = apply_whitening(X, learn_whitening(X, q, p, shrinkage=shrink, dim=16))
        for places in (pairs_places, other_places):
            assert recall1_of(Y, pid, 40, places) >= recall1_of(X, pid, 40, places)
        assert recall1(Y, pid, 40) >= recall1(X, pid, 40) + 0.2  # and it helps: not a no-op
    # identical pairs (S_w = 0) fall back to plain PCA, no division by zero
    w0 = learn_whitening(X, q, q)
    assert np.all(np.isfinite(w0["proj"]))


def test_bad_inputs():
    X, _ = world(10, D=8)
    with pytest.raises(ValueError, match="positive pair"):
        learn_whitening(X, np.array([], int), np.array([], int))
    with pytest.raises(ValueError, match="dimension"):
        learn_whitening(X, np.arange(5), np.arange(5) + 10, dim=9)
    bad = X.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        learn_whitening(bad, np.arange(5), np.arange(5) + 10)
    w = learn_whitening(X, np.arange(10), np.arange(10) + 10)
    with pytest.raises(ValueError, match="does not match"):
        apply_whitening(np.ones((2, 9), np.float32), w)


def test_ledoit_wolf_shrinkage_vanishes_with_many_pairs_and_rescues_few():
    D = 96
    X, pid = world(3000, D=D, seed=5)
    many = learn_whitening(X, np.arange(3000), np.arange(3000) + 3000, shrinkage="auto")
    assert many["shrinkage"] < 0.05  # plenty of pairs: close to the exact Lw
    exact = learn_whitening(X, np.arange(3000), np.arange(3000) + 3000, shrinkage=0.0)
    Xt, pt = world(300, D=D, seed=6)
    r_auto, r_exact = (
        recall1(apply_whitening(Xt, many), pt, 300),
        recall1(apply_whitening(Xt, exact), pt, 300),
    )
    assert abs(r_auto - r_exact) < 0.03
    # fewer pairs than dimensions: a large intensity, still better than no whitening
    q, p = np.arange(40), np.arange(40) + 3000
    few = learn_whitening(X, q, p, shrinkage="auto")
    assert 0.2 < few["shrinkage"] <= 1.0
    assert recall1(apply_whitening(Xt, few), pt, 300) > recall1(Xt, pt, 300)
    with pytest.raises(ValueError, match="auto"):
        learn_whitening(X, q, p, shrinkage="lots")


def test_torch_whiten_equals_apply_whitening():
    """train.functional.whiten (the loss's whitening, in torch) is apply_whitening exactly."""
    import torch

    from nightloc.train.functional import whiten

    rng = np.random.default_rng(3)
    x = l2n(rng.random((40, 16)).astype(np.float32))
    pairs = np.arange(20)
    w = learn_whitening(x, pairs, pairs + 20, dim=8)
    mean, proj = (torch.as_tensor(np.asarray(w[k], np.float32)) for k in ("mean", "proj"))
    got = whiten(torch.from_numpy(x), mean, proj)
    assert got.shape == (40, 8)
    np.testing.assert_allclose(got.numpy(), apply_whitening(x, w), atol=1e-5)


def test_one_numpy_whitening_for_runtime_training_and_benchmarks(tmp_path):
    """train.whitening, the runtime's Describer and the benchmarks apply the same function,
    and a whitening.npz with NaN is refused on loading, naming the file."""
    import nightloc.runtime.describe.describer as describe
    import nightloc.train.extract as extract
    import nightloc.train.whitening as tw
    from nightloc.runtime.core.errors import FormatError
    from nightloc.runtime.describe import whitening as rw

    assert tw.apply_whitening is rw.apply_whitening is extract.apply_whitening is describe.apply_whitening
    rng = np.random.default_rng(0)
    w = {"mean": rng.random(6).astype(np.float32), "proj": rng.random((4, 6)).astype(np.float32)}
    x = rng.random(6).astype(np.float32)
    # bit-identical to the inline form the runtime used (proj @ (x - mean), then L2)
    np.testing.assert_array_equal(
        rw.apply_whitening(x, w), l2n(w["proj"] @ (x - w["mean"])).astype(np.float32)
    )
    np.savez(tmp_path / "w.npz", **w)
    assert rw.load_whitening(tmp_path / "w.npz", 6, 4)["proj"].shape == (4, 6)
    w["proj"][1, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **w)
    with pytest.raises(FormatError, match=r"nan\.npz: whitening contains NaN"):
        rw.load_whitening(tmp_path / "nan.npz", 6, 4)
