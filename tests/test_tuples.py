"""Tuple mining on a route world with known geometry, and on the real Nordland place set."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from conftest import data_dir
from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.core.records import Dataset, ImageRecord
from nightloc.train.config import TupleConfig
from nightloc.train.tuples import (
    TupleMiner,
    recall_at_k,
    retrieval_ground_truth,
    split_dataset,
)

STEP = 2.0  # metres between reference images
VIEW = 20.0  # a camera sees the 3D points 2..22 m ahead of it
POINT_STEP = 0.5


def cam_pose(x: float, yaw_deg: float = 0.0, y: float = 0.0) -> Pose:
    """A camera at (x, y, 0) looking along +x rotated by ``yaw`` about the vertical (z)."""
    a = np.radians(yaw_deg)
    fwd = np.array([np.cos(a), np.sin(a), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, fwd)
    R = np.stack([right, down, fwd])  # world -> camera rows: x right, y down, z forward
    return Pose.from_Rt(R, -R @ np.array([x, y, 0.0]))


def visible_points(x: float) -> frozenset[int]:
    lo, hi = int(np.ceil((x + 2) / POINT_STEP)), int(np.floor((x + 2 + VIEW) / POINT_STEP))
    return frozenset(range(lo, hi))


def route_world(n_ref: int = 100) -> tuple[list[ImageRecord], list[ImageRecord]]:
    refs = [
        ImageRecord(
            f"overcast-reference/rear/{1000 + i}.jpg",
            Path(f"/nonexistent/{i}.jpg"),
            "overcast-reference",
            "rear",
            cam_pose(i * STEP),
            None,
            visible_points(i * STEP),
        )
        for i in range(n_ref)
    ]
    rng = np.random.default_rng(1)
    queries = []
    for cond, n in (("night", 30), ("dawn", 10), ("snow", 5)):
        for k in range(n):
            x = float(rng.uniform(0, (n_ref - 1) * STEP))
            yaw = float(rng.choice([0.0, 4.0, 25.0]))
            queries.append(
                ImageRecord(
                    f"{cond}/rear/{k}.jpg", Path(f"/none/{cond}{k}.jpg"), cond, "rear", cam_pose(x, yaw)
                )
            )
    # a query without a pose (not in robotcar_v2_train.txt) is no anchor
    queries.append(ImageRecord("night/rear/nopose.jpg", Path("/nonexistent/np.jpg"), "night", "rear"))
    return refs, queries


def test_relaxed_inlier_positives_follow_covisibility():
    refs, queries = route_world()
    miner = TupleMiner(refs, queries, TupleConfig())
    assert miner.mode == "pose"
    i = 50
    pos = set(miner.positives[i].tolist())
    # overlap with a camera s metres ahead is (20 - s) / 20 of the points: > 0.6 iff s < 8 m
    expected = {j for j in range(len(refs)) if j != i and abs(j - i) * STEP < 8.0}
    assert {j for j in pos if j < len(refs)} == expected
    for j in expected:
        ratio = len(refs[i].points & refs[j].points) / len(refs[i].points)
        assert ratio > 0.6
    assert i not in pos
    # mixed-condition positives: the query images posed near the reference anchor join them
    near = {j for j in range(len(refs), len(miner.records)) if _pose_close(miner.records[j], refs[i])}
    assert near and {j for j in pos if j >= len(refs)} == near
    assert set(miner.positive_groups[i]) == {"overcast-reference"} | {
        miner.records[j].condition for j in near
    }


def _pose_close(a: ImageRecord, b: ImageRecord, max_m: float = 8.0, max_deg: float = 10.0) -> bool:
    if a.pose is None or b.pose is None:
        return False
    dist = np.linalg.norm(a.pose.center - b.pose.center)
    ang = np.degrees(np.arccos(np.clip((np.trace(a.pose.R.T @ b.pose.R) - 1) / 2, -1, 1)))
    return bool(dist < max_m and ang < max_deg)


def test_pose_positives_for_query_images():
    refs, queries = route_world()
    cfg = TupleConfig()
    miner = TupleMiner(refs, queries, cfg)
    n_checked = 0
    for qi, q in enumerate(queries):
        i = len(refs) + qi
        if q.pose is None:
            assert i not in miner.positives
            continue
        got = set(miner.positives.get(i, np.zeros(0)).tolist())
        want = {j for j, r in enumerate(miner.records) if j != i and _pose_close(r, q)}
        assert got == want
        n_checked += bool(want)
        # positives of every condition that has them (night anchors: night and dawn ones too)
        conds = {miner.records[j].condition for j in want}
        assert set(miner.positive_groups.get(i, {})) == conds
    assert n_checked > 10
    night = [len(refs) + k for k, q in enumerate(queries) if q.condition == "night" and q.pose is not None]
    assert any("night" in miner.positive_groups.get(i, {}) for i in night)
    assert any("dawn" in miner.positive_groups.get(i, {}) for i in night)


def test_positives_are_sampled_equally_per_condition():
    refs, queries = route_world()
    miner = TupleMiner(refs, queries, TupleConfig(n_pos=4))
    rng = np.random.default_rng(0)
    checked = 0
    for a, groups in miner.positive_groups.items():
        if len(groups) < 2 or sum(len(g) for g in groups.values()) < 4:
            continue
        pos = miner.sample_positives(a, rng)
        assert len(pos) == 4 and len(set(pos)) == 4
        per = {c: sum(miner.records[j].condition == c for j in pos) for c in groups}
        # one from each condition in turn: counts differ by at most one unless a group ran out
        for c, n in per.items():
            assert n == min(len(groups[c]), max(per.values())) or n >= max(per.values()) - 1
        if all(len(g) >= 2 for g in groups.values()) and len(groups) == 2:
            assert sorted(per.values()) == [2, 2]
        checked += 1
    assert checked > 10


def test_rotated_query_has_no_pose_positive():
    refs, _ = route_world()
    q = ImageRecord("night/rear/x.jpg", Path("/x.jpg"), "night", "rear", cam_pose(100.0, 25.0))
    q_ok = ImageRecord("night/rear/y.jpg", Path("/y.jpg"), "night", "rear", cam_pose(100.0, 8.0))
    miner = TupleMiner(refs, [q, q_ok], TupleConfig())
    assert len(refs) not in miner.positives
    assert len(miner.positives[len(refs) + 1]) > 0


def test_epoch_sampling_caps_and_balances_conditions():
    refs, queries = route_world()
    cfg = TupleConfig(n_ref_per_epoch=2000, n_query_per_epoch=12)
    miner = TupleMiner(refs, queries, cfg)
    anchors = miner.sample_anchors(np.random.default_rng(0))
    ref_a = [a for a in anchors if a < len(refs)]
    assert len(ref_a) == len(refs)  # 2000 capped to the 100 that exist
    by = {}
    for a in anchors:
        if a >= len(refs):
            by.setdefault(miner.records[a].condition, []).append(a)
    avail = {c: len(v) for c, v in miner.query_anchors.items()}
    assert set(by) == set(avail)
    for c, v in by.items():
        assert len(v) == min(12 // len(avail), avail[c])  # equal share per condition
        assert len(set(v)) == len(v)
    # deterministic for a seed, different for another
    assert miner.sample_anchors(np.random.default_rng(0)) == anchors
    # shuffled: consecutive anchors mix conditions instead of running one condition after another
    qpos = [k for k, a in enumerate(anchors) if a >= len(refs)]
    assert len(anchors) / 4 < np.mean(qpos) < 3 * len(anchors) / 4  # not all at the end
    bal = TupleMiner(refs, queries, TupleConfig(n_ref_per_epoch=15, n_query_per_epoch=45))
    conds = [bal.records[a].condition for a in bal.sample_anchors(np.random.default_rng(0))]
    runs = [len(list(g)) for _, g in itertools.groupby(conds)]
    assert len(conds) > 30 and max(runs) <= 5 and len(runs) > len(conds) / 2
    cfg2 = TupleConfig(n_ref_per_epoch=10, n_query_per_epoch=0)
    m2 = TupleMiner(refs, queries, cfg2)
    a1, a2 = m2.sample_anchors(np.random.default_rng(0)), m2.sample_anchors(np.random.default_rng(1))
    assert len(a1) == 10 and a1 != a2
    pos = m2.sample_positives(a1[0], np.random.default_rng(0))
    assert 1 <= len(pos) <= cfg2.n_pos and len(set(pos)) == len(pos)


def test_hard_negatives_are_valid_hardest_and_one_per_place():
    refs, queries = route_world()
    cfg = TupleConfig(n_neg=5, neg_min_m=25.0, neg_place_m=25.0)
    miner = TupleMiner(refs, queries, cfg)
    rng = np.random.default_rng(0)
    # descriptors that make images close in x *look* similar, plus a confuser 60 m away
    xs = np.array([r.pose.center[0] if r.pose else -1e3 for r in miner.records])
    desc = np.stack([np.cos(xs / 30.0), np.sin(xs / 30.0), np.zeros_like(xs)], 1)
    anchor = 20  # x = 40 m
    confuser = 50  # x = 100 m
    desc[confuser] = desc[anchor] + 1e-3
    pool = np.arange(len(refs))
    neg = miner.mine_negatives(anchor, desc[anchor], pool, desc[pool], rng)
    assert len(neg) == 5
    assert neg[0] == confuser  # the hardest valid negative comes first
    a = refs[anchor]
    for j in neg:
        assert not (a.points & miner.records[j].points)
        assert np.linalg.norm(miner.records[j].pose.center - a.pose.center) > 25.0
    cs = np.array([miner.records[j].pose.center for j in neg])
    d = np.linalg.norm(cs[:, None] - cs[None], axis=-1)
    assert np.all(d[np.triu_indices(len(neg), 1)] >= 25.0)  # at most one per place
    # random negatives obey the same rules
    rneg = miner.random_negatives(anchor, 4, rng)
    assert len(rneg) == 4
    assert all(miner.far_mask(anchor, np.array(rneg)))


def test_query_negatives_share_no_point_with_its_positives():
    refs, queries = route_world()
    cfg = TupleConfig(neg_min_m=10.0)
    miner = TupleMiner(refs, queries, cfg)
    q = next(
        i
        for i, g in miner.positive_groups.items()
        if i >= len(refs) and len(g.get("overcast-reference", [])) >= 3
    )
    pos_points = set().union(*(miner.records[j].points or frozenset() for j in miner.positives[q]))
    ok = miner.far_mask(q, np.arange(len(refs)))
    far = (
        np.linalg.norm(np.array([r.pose.center for r in refs]) - miner.records[q].pose.center, axis=1) > 10.0
    )
    overlapping = [j for j in range(len(refs)) if far[j] and refs[j].points & pos_points]
    assert overlapping  # far enough by distance alone, yet they see what the positives see
    assert not ok[overlapping].any()
    assert all(not (refs[j].points & pos_points) for j in np.flatnonzero(ok))
    assert ok.sum() > 20


def test_whitening_pairs_are_balanced_across_conditions():
    refs, queries = route_world()
    miner = TupleMiner(refs, queries, TupleConfig())
    pairs = miner.pairs(np.random.default_rng(0), 40)
    assert len(pairs) == 40 and len(set(pairs)) == 40
    for a, p in pairs:
        assert p in set(miner.positives[a].tolist())
    anchor_conds = [miner.records[a].condition for a, _ in pairs]
    counts = {c: anchor_conds.count(c) for c in set(anchor_conds)}
    avail = {c: sum(miner.records[a].condition == c for a in miner.positives) for c in counts}
    assert set(counts) == {"overcast-reference", "night", "dawn", "snow"}
    for c, n in counts.items():  # equal shares, capped by what a condition has
        assert n >= min(avail[c], 40 // 4) - 1
    assert counts["overcast-reference"] < 0.5 * len(pairs)  # not mostly day-day
    # more pairs than anchors: several per anchor (nearly every anchor gives one), no pair twice
    many = miner.pairs(np.random.default_rng(0), 10 * len(miner.positives))
    keys = {(min(a, b), max(a, b)) for a, b in many}
    assert len(keys) == len(many) > 2 * len(miner.positives)
    per_anchor = np.bincount([a for a, _ in many], minlength=len(miner.records))
    assert np.mean(per_anchor[list(miner.positives)] >= 1) > 0.9
    none = miner.pairs(np.random.default_rng(0), 40, exclude_conditions=["night"])
    assert all(
        miner.records[a].condition != "night" and miner.records[p].condition != "night" for a, p in none
    )


def test_tuples_fall_back_to_random_negatives_without_descriptors():
    refs, queries = route_world()
    miner = TupleMiner(refs, queries, TupleConfig(n_neg=3))
    rng = np.random.default_rng(0)
    anchors = miner.sample_anchors(rng)[:5]
    pos = [miner.sample_positives(a, rng) for a in anchors]
    tuples = miner.tuples(anchors, pos, None, None, None, rng)
    assert len(tuples) == 5
    for t in tuples:
        assert len(t.negatives) == 3 and set(t.positives) <= set(miner.positives[t.anchor].tolist())
        assert t.indices[0] == t.anchor


def test_no_ground_truth_is_a_clear_error():
    recs = [ImageRecord(f"a/{i}.jpg", Path(f"/{i}.jpg"), "night") for i in range(3)]
    with pytest.raises(NightlocError, match="no training anchor has a positive"):
        TupleMiner(recs, [], TupleConfig())


def test_pose_split_holds_out_a_disjoint_route_segment():
    refs, queries = route_world()
    ds = Dataset("route", Path("/"), refs, queries)
    s = split_dataset(ds, 0.2, "tail", gap_m=25.0)
    assert len(s.val_db) == 20
    val_x = np.array([r.pose.center[0] for r in s.val_db])
    tr_x = np.array([r.pose.center[0] for r in s.train_db])
    assert val_x.min() > tr_x.max() + 25.0  # the last 20 % of the route, with a gap
    assert {r.name for r in s.val_db}.isdisjoint({r.name for r in s.train_db})
    for q in s.val_queries:
        assert q.pose.center[0] > tr_x.max()
    assert len(s.train_queries) + len(s.val_queries) == len(queries)
    gt = retrieval_ground_truth(s.val_queries, s.val_db, TupleConfig())
    assert any(len(g) for g in gt)


def test_recall_at_k():
    gt = [np.array([0]), np.array([3, 4]), np.array([], dtype=np.int64)]
    ranks = np.array([[0, 1, 2], [1, 2, 4], [0, 1, 2]])
    r = recall_at_k(ranks, gt, (1, 3))
    assert r["n"] == 2 and r["R@1"] == 0.5 and r["R@3"] == 1.0
    assert r["MRR"] == pytest.approx((1 / 1 + 1 / 3) / 2)  # first correct at ranks 1 and 3


def test_nordland_place_positives_and_negatives():
    from nightloc.runtime.readers import open_dataset

    ds = open_dataset(data_dir("nordland-64x32"), places=(0, 300))
    cfg = TupleConfig(n_neg=4, neg_min_places=10)
    miner = TupleMiner(ds.database, ds.queries, cfg, ds.place_tolerance)
    assert miner.mode == "place" and miner.tolerance == 1
    i = 100  # a summer image
    rec = miner.records[i]
    groups = miner.positive_groups[i]
    # winter images of places p-1, p, p+1 and the summer neighbours p-1, p+1
    assert sorted(abs(miner.records[j].place - rec.place) for j in groups["winter"]) == [0, 1, 1]
    assert sorted(abs(miner.records[j].place - rec.place) for j in groups["summer"]) == [1, 1]
    assert i not in miner.positives[i]
    rng = np.random.default_rng(0)
    neg = miner.random_negatives(i, 4, rng)
    places = np.array([miner.records[j].place for j in neg])
    assert np.all(np.abs(places - rec.place) > 10)
    assert np.all(np.abs(places[:, None] - places[None])[np.triu_indices(4, 1)] > 10)
    # anchors come from both seasons: summer as references, winter as queries
    anchors = miner.sample_anchors(rng)
    conds = {miner.records[a].condition for a in anchors}
    assert conds == {"summer", "winter"}


def test_nordland_place_split_is_disjoint():
    from nightloc.runtime.readers import open_dataset

    ds = open_dataset(data_dir("nordland-64x32"), places=(0, 400))
    s = split_dataset(ds, 0.5, "tail")
    tr = {r.place for r in s.train_db + s.train_queries}
    va = {r.place for r in s.val_db + s.val_queries}
    assert tr and va and max(tr) < min(va)
    assert len(va) == 200
    gt = retrieval_ground_truth(s.val_queries, s.val_db, TupleConfig(), ds.place_tolerance)
    for q, g in zip(s.val_queries, gt, strict=True):
        assert all(abs(s.val_db[j].place - q.place) <= 1 for j in g) and len(g) >= 2


def _cell(r: ImageRecord) -> int:
    """The 25 m cell of a route image (the route runs along x)."""
    return int(np.floor(r.pose.center[0] / 25.0))


def test_random_pose_split_holds_out_whole_cells_with_a_gap():
    refs, queries = route_world()
    ds = Dataset("route", Path("/"), refs, queries)
    vals = []
    for seed in range(5):
        s = split_dataset(ds, 0.25, "random", seed=seed, gap_m=25.0)
        val, train = {r.name for r in s.val_db}, {r.name for r in s.train_db}
        assert val and train and val.isdisjoint(train)
        # two of the route's eight 25 m cells, each held out whole
        picked = {_cell(r) for r in s.val_db}
        assert len(picked) == 2 and val == {r.name for r in refs if _cell(r) in picked}
        # no training image within the gap of a validation one; only those are dropped
        vc = np.array([r.pose.center for r in s.val_db])
        near = {r.name for r in refs if np.linalg.norm(vc - r.pose.center, axis=1).min() <= 25.0}
        assert train == {r.name for r in refs} - near
        # each query follows its nearest reference image (one without a pose trains)
        assert len(s.train_queries) + len(s.val_queries) == len(queries)
        val_q = {q.name for q in s.val_queries}
        for q in queries:
            if q.pose is None:
                assert q.name not in val_q
                continue
            nearest = min(refs, key=lambda r: np.linalg.norm(r.pose.center - q.pose.center))
            assert (nearest.name in val) == (q.name in val_q)
        # seeded: the same seed gives the same split
        again = split_dataset(ds, 0.25, "random", seed=seed, gap_m=25.0)
        assert [r.name for r in again.val_db] == [r.name for r in s.val_db]
        vals.append(frozenset(picked))
    assert len(set(vals)) > 1  # other seeds hold out other cells
    tail = {_cell(r) for r in split_dataset(ds, 0.25, "tail", gap_m=25.0).val_db}
    assert any(v != tail for v in vals)  # not the tail split


def test_random_place_split_is_disjoint_and_seeded():
    db = [ImageRecord(f"summer/{p:04d}.png", Path(f"/s/{p}.png"), "summer", place=p) for p in range(50)]
    db.append(ImageRecord("summer/unplaced.png", Path("/s/u.png"), "summer"))
    qs = [ImageRecord(f"winter/{p:04d}.png", Path(f"/w/{p}.png"), "winter", place=p) for p in range(50)]
    ds = Dataset("places", Path("/"), db, qs, place_tolerance=1)
    picked = []
    for seed in range(4):
        s = split_dataset(ds, 0.2, "random", seed=seed)
        val = {r.place for r in s.val_db}
        assert len(val) == 10 and {r.place for r in s.val_queries} == val
        train = {r.place for r in s.train_db + s.train_queries}
        assert train.isdisjoint(val) and train | val == set(range(50))
        assert all(r.place is not None for r in s.train_db + s.val_db)  # an unplaced image goes nowhere
        assert split_dataset(ds, 0.2, "random", seed=seed).val_db == s.val_db
        picked.append(frozenset(val))
    assert len(set(picked)) == 4 and frozenset(range(40, 50)) not in picked  # random, not the tail


def test_pool_has_only_located_records_capped_and_seeded():
    refs, queries = route_world()
    unposed = [ImageRecord(f"night/rear/u{k}.jpg", Path(f"/u{k}.jpg"), "night", "rear") for k in range(20)]
    miner = TupleMiner(refs, [*queries, *unposed], TupleConfig(neg_pool_size=30))
    located = set(np.flatnonzero(miner.has_loc).tolist())
    assert len(located) == len(refs) + len(queries) - 1  # every record with a pose, nothing else
    pool = miner.sample_pool(np.random.default_rng(0))
    assert len(pool) == 30 and len(set(pool.tolist())) == 30 and np.all(np.diff(pool) > 0)
    assert set(pool.tolist()) <= located
    assert np.array_equal(miner.sample_pool(np.random.default_rng(0)), pool)
    assert not np.array_equal(miner.sample_pool(np.random.default_rng(1)), pool)
    big = TupleMiner(refs, [*queries, *unposed], TupleConfig(neg_pool_size=10_000))
    assert set(big.sample_pool(np.random.default_rng(0)).tolist()) == located  # capped by the data


def test_small_pool_is_topped_up_with_random_valid_negatives():
    refs, queries = route_world()
    miner = TupleMiner(refs, queries, TupleConfig(n_neg=5, neg_min_m=25.0, neg_place_m=25.0))
    anchor = 20  # x = 40 m
    # a pool with one place of valid negatives (x = 150..156 m) and two images beside the anchor
    pool = np.array([21, 22, 75, 76, 77, 78])
    rng = np.random.default_rng(3)
    desc = rng.normal(size=(len(miner.records), 8))
    neg = miner.mine_negatives(anchor, desc[anchor], pool, desc[pool], np.random.default_rng(0))
    assert len(neg) == 5 and len(set(neg)) == 5
    ok_pool = [int(j) for j in pool if miner.far_mask(anchor, np.array([j]))[0]]
    assert ok_pool == [75, 76, 77, 78]
    hardest = min(ok_pool, key=lambda j: ((desc[j] - desc[anchor]) ** 2).sum())
    assert neg[0] == hardest and not set(neg[1:]) & set(pool.tolist())  # the rest come from outside
    assert all(miner.far_mask(anchor, np.array(neg)))  # all valid: far, no shared point
    cs = np.array([miner.records[j].pose.center for j in neg])
    d = np.linalg.norm(cs[:, None] - cs[None], axis=-1)
    assert np.all(d[np.triu_indices(5, 1)] >= 25.0)  # one per place, pool and top-up together
    again = miner.mine_negatives(anchor, desc[anchor], pool, desc[pool], np.random.default_rng(0))
    assert again == neg  # seeded
    # a pool without any valid negative: all five are random valid ones
    none = miner.mine_negatives(anchor, desc[anchor], pool[:2], desc[pool[:2]], np.random.default_rng(0))
    assert len(none) == 5 and all(miner.far_mask(anchor, np.array(none)))
