"""benchmarks/gardens_point_whitening_pairs.py: the augmented pairs it adds, and that more
pairs of a nuisance direction make the learned whitening suppress it (no model run here)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.gardens_point_whitening_pairs import SETS, extra_pairs  # noqa: E402
from nightloc.train.whitening import apply_whitening, learn_whitening  # noqa: E402


def test_each_copy_pairs_with_every_real_image_of_its_place() -> None:
    places = np.array([100, 100, 101, 101, 101])  # 5 real rows
    src = np.array([0, 0, 3, 3])  # two copies of row 0 (place 100), two of row 3 (place 101)
    kind = np.array(["night", "crop", "night", "crop"])
    q, p = extra_pairs(places, src, kind, ("night",), len(places))
    assert sorted(zip(q.tolist(), p.tolist(), strict=True)) == [(5, 0), (5, 1), (7, 2), (7, 3), (7, 4)]
    q, p = extra_pairs(places, src, kind, SETS["+both"], len(places))
    assert len(q) == 2 * 2 + 2 * 3 and set(q.tolist()) == {5, 6, 7, 8}
    q, p = extra_pairs(places, src, kind, SETS["base"], len(places))
    assert len(q) == 0 and q.dtype == np.int64


def test_pairs_along_a_nuisance_direction_teach_the_whitening_to_ignore_it() -> None:
    """Copies that differ from their source along one axis (as a synthetic night differs
    from its day image) make that axis intra-class: after whitening, a query moved along it
    still finds its own place."""
    rng = np.random.default_rng(0)
    n, D = 40, 16
    real = rng.standard_normal((n, D))
    views = real + 0.3 * rng.standard_normal((n, D))  # a second real view of each place
    nuisance = np.zeros(D)
    nuisance[0] = 1.0
    twins = real + 4.0 * rng.standard_normal((n, 1)) * nuisance
    places = np.concatenate([np.arange(n), np.arange(n)])  # real rows: images, then views
    X = np.concatenate([real, views, twins])
    base = (np.arange(n), np.arange(n) + n)
    eq, ep = extra_pairs(places, np.arange(n), np.array(["night"] * n), ("night",), 2 * n)
    queries = real + 8.0 * nuisance  # every query shifted along the nuisance axis
    hits = {}
    for name, (q, p) in {
        "base": base,
        "+night twins": (np.concatenate([base[0], eq]), np.concatenate([base[1], ep])),
    }.items():
        w = learn_whitening(X, q, p, None, 0.0)
        Q, Dd = apply_whitening(queries, w), apply_whitening(real, w)
        hits[name] = float(np.mean(np.argmax(Q @ Dd.T, axis=1) == np.arange(n)))
    assert hits["+night twins"] >= 0.95
    assert hits["+night twins"] > hits["base"] + 0.2, hits
