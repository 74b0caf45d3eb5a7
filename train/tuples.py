"""Training-tuple mining: (anchor, positives, hard negatives), as in the paper and cirtorch.

Two kinds of ground truth, chosen from what the records carry:

* **pose** (RobotCar Seasons layout, a folder with poses): reference images (the
  database) get *relaxed-inlier* positives, other reference images that see more than
  ``pos_covis`` of the anchor's 3D points (``|P_i & P_j| / |P_i|``; pose positives when no
  point sets are known); images with a pose get *pose positives*, images within
  ``pos_max_deg`` and ``pos_max_m``. As in the paper (P_q^j, Fig. 4) every anchor takes
  positives from every condition that has them: a night anchor has
  night, dusk or overcast-reference positives, a reference anchor night ones. Negatives are
  more than ``neg_min_m`` away and share no 3D point with the anchor or any of its
  positives (no visual overlap).
* **place** (Nordland / SPED / Gardens Point style, ``ImageRecord.place`` and no poses):
  positives are images of the same place (within ``place_tolerance``) in every condition,
  negatives are more than
  ``neg_min_places`` places away.

Positives are sampled the same number per condition. Each epoch resamples
``n_ref_per_epoch`` reference anchors and ``n_query_per_epoch`` query anchors (equally per
condition) in a shuffled order, then mines hard negatives for every anchor from a freshly
sampled pool embedded with the current network: the pool images closest to the anchor
that are valid negatives, at most one per place (negatives closer than ``neg_place_m`` /
``neg_min_places`` to a chosen one are skipped).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.records import Dataset, ImageRecord

from .config import TupleConfig


@dataclass
class TrainTuple:
    """Indices into ``TupleMiner.records``."""

    anchor: int
    positives: list[int]
    negatives: list[int]

    @property
    def indices(self) -> list[int]:
        return [self.anchor, *self.positives, *self.negatives]


class TupleMiner:
    """Positives of every usable anchor, epoch sampling and hard-negative mining."""

    def __init__(
        self,
        references: Sequence[ImageRecord],
        queries: Sequence[ImageRecord],
        cfg: TupleConfig,
        place_tolerance: int = 0,
    ) -> None:
        self.cfg = cfg
        self.records: list[ImageRecord] = [*references, *queries]
        self.n_ref = len(references)
        if not self.records:
            raise NightlocError("no training images")
        self.mode = _mode(self.records)
        self.tolerance = cfg.place_tolerance if cfg.place_tolerance is not None else place_tolerance
        n = len(self.records)
        if self.mode == "pose":
            self.centers = np.full((n, 3), np.nan)
            self.rots = np.full((n, 9), np.nan)
            for i, r in enumerate(self.records):
                if r.pose is not None:
                    self.centers[i] = r.pose.center
                    self.rots[i] = r.pose.R.reshape(9)
            self.has_loc = np.isfinite(self.centers[:, 0])
            self._build_point_index()
        else:
            self.places = np.array([np.nan if r.place is None else r.place for r in self.records], float)
            self.has_loc = np.isfinite(self.places)
        self.conditions = np.array([r.condition for r in self.records])
        #: record -> its positives, all conditions together (sorted)
        self.positives: dict[int, np.ndarray] = {}
        #: record -> {condition: its positives in that condition}
        self.positive_groups: dict[int, dict[str, np.ndarray]] = {}
        for i in range(n):
            pos = self._find_positives(i)
            if len(pos):
                self.positives[i] = pos
                conds = self.conditions[pos]
                self.positive_groups[i] = {str(c): pos[conds == c] for c in np.unique(conds)}
        if not self.positives:
            raise NightlocError(
                "no training anchor has a positive: the data needs poses, NVM point sets or places "
                "shared by several conditions"
            )

    # -- ground truth ------------------------------------------------------------------------
    def _build_point_index(self) -> None:
        """Point sets as arrays of compact point ids, and the inverse (point -> records) as CSR."""
        ids = [np.fromiter(r.points, np.int64, len(r.points)) if r.points else None for r in self.records]
        have = [p for p in ids if p is not None]
        if not have:
            self.point_sets = [None] * len(self.records)
            self._pt_ptr = np.zeros(1, np.int64)
            self._pt_rec = np.zeros(0, np.int64)
            return
        uniq, inv = np.unique(np.concatenate(have), return_inverse=True)
        self.point_sets: list[np.ndarray | None] = []
        recs, k = [], 0
        for i, p in enumerate(ids):
            if p is None:
                self.point_sets.append(None)
                continue
            self.point_sets.append(inv[k : k + len(p)])
            recs.append(np.full(len(p), i, np.int64))
            k += len(p)
        order = np.argsort(inv, kind="stable")
        self._pt_rec = np.concatenate(recs)[order]
        self._pt_ptr = np.concatenate([[0], np.cumsum(np.bincount(inv, minlength=len(uniq)))])

    def shared_points(self, i: int) -> np.ndarray:
        """Number of 3D points each record shares with record ``i`` (N,)."""
        pts = self.point_sets[i] if self.mode == "pose" else None
        return self._count_shared(pts)

    def _count_shared(self, pts: np.ndarray | None) -> np.ndarray:
        """For each record, how many of the (compact, distinct) points ``pts`` it sees."""
        if pts is None or not len(pts):
            return np.zeros(len(self.records), dtype=np.int64)
        starts, ends = self._pt_ptr[pts], self._pt_ptr[pts + 1]
        lens = ends - starts
        offs = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(int(lens.sum()))
        return np.bincount(self._pt_rec[offs], minlength=len(self.records))

    def overlap(self, i: int) -> np.ndarray:
        """Mask (N,): records sharing a 3D point with record ``i`` or with any of its positives."""
        sets = [self.point_sets[j] for j in [i, *self.positives.get(i, [])]]
        sets = [p for p in sets if p is not None]
        return self._count_shared(np.unique(np.concatenate(sets)) if sets else None) > 0

    def pose_close(self, i: int, idx: np.ndarray, max_m: float, max_deg: float) -> np.ndarray:
        """Mask over ``idx``: within ``max_m`` metres and ``max_deg`` degrees of record ``i``."""
        dist = np.linalg.norm(self.centers[idx] - self.centers[i], axis=1)
        cos = np.clip((self.rots[idx] @ self.rots[i] - 1.0) / 2.0, -1.0, 1.0)
        ang = np.degrees(np.arccos(cos))
        return (dist < max_m) & (ang < max_deg)

    def _find_positives(self, i: int) -> np.ndarray:
        cfg = self.cfg
        if not self.has_loc[i] and (self.mode == "place" or self.point_sets[i] is None):
            return np.zeros(0, dtype=np.int64)
        if self.mode == "place":
            cand = np.flatnonzero(self.has_loc)
            cand = cand[cand != i]
            return cand[np.abs(self.places[cand] - self.places[i]) <= self.tolerance]
        refs = np.arange(self.n_ref)
        refs = refs[refs != i]
        if i < self.n_ref and self.point_sets[i] is not None:
            ratio = self.shared_points(i)[refs] / len(self.point_sets[i])
            pos = refs[ratio > cfg.pos_covis]
        else:
            located = refs[self.has_loc[refs]]
            pos = (
                located[self.pose_close(i, located, cfg.pos_max_m, cfg.pos_max_deg)]
                if self.has_loc[i]
                else refs[:0]
            )
        if self.has_loc[i]:
            others = np.arange(self.n_ref, len(self.records))
            others = others[(others != i) & self.has_loc[others]]
            pos = np.concatenate([pos, others[self.pose_close(i, others, cfg.pos_max_m, cfg.pos_max_deg)]])
        return np.sort(pos)

    def far_mask(self, i: int, idx: np.ndarray) -> np.ndarray:
        """Mask over ``idx``: valid negatives of record ``i`` (no overlap with it or its positives)."""
        idx = np.asarray(idx, dtype=np.int64)
        if self.mode == "place":
            return self.has_loc[idx] & (np.abs(self.places[idx] - self.places[i]) > self.cfg.neg_min_places)
        ok = self.has_loc[idx].copy()
        if self.has_loc[i]:
            ok &= np.linalg.norm(self.centers[idx] - self.centers[i], axis=1) > self.cfg.neg_min_m
        elif self.point_sets[i] is None:
            return np.zeros(len(idx), dtype=bool)
        ok &= ~self.overlap(i)[idx]
        return ok

    def _same_place(self, j: int, chosen: list[int]) -> bool:
        if not chosen:
            return False
        if self.mode == "place":
            return bool(np.any(np.abs(self.places[chosen] - self.places[j]) <= self.cfg.neg_min_places))
        d = np.linalg.norm(self.centers[chosen] - self.centers[j], axis=1)
        return bool(np.any(d < self.cfg.neg_place_m))

    # -- epoch sampling ----------------------------------------------------------------------
    @property
    def reference_anchors(self) -> np.ndarray:
        return np.array(sorted(i for i in self.positives if i < self.n_ref), dtype=np.int64)

    @property
    def query_anchors(self) -> dict[str, np.ndarray]:
        """Query anchors with a positive, by condition."""
        by: dict[str, list[int]] = defaultdict(list)
        for i in sorted(self.positives):
            if i >= self.n_ref:
                by[self.records[i].condition].append(i)
        return {c: np.asarray(v, dtype=np.int64) for c, v in sorted(by.items())}

    def sample_anchors(self, rng: np.random.Generator) -> list[int]:
        """This epoch's anchors, shuffled: reference images and queries equally per condition."""
        refs = self.reference_anchors
        n_ref = min(self.cfg.n_ref_per_epoch, len(refs))
        out = list(rng.choice(refs, n_ref, replace=False)) if n_ref else []
        by_cond = self.query_anchors
        if by_cond and self.cfg.n_query_per_epoch > 0:
            per = max(1, self.cfg.n_query_per_epoch // len(by_cond))
            for _, idx in by_cond.items():
                out.extend(rng.choice(idx, min(per, len(idx)), replace=False))
        return [int(out[k]) for k in rng.permutation(len(out))]

    def sample_positives(self, anchor: int, rng: np.random.Generator) -> list[int]:
        """Up to ``n_pos`` positives, the same number from each condition that has them."""
        return _round_robin(self.positive_groups[anchor], self.cfg.n_pos, rng)

    def sample_pool(self, rng: np.random.Generator) -> np.ndarray:
        """Candidate negatives to embed this epoch (images with a known location)."""
        cand = np.flatnonzero(self.has_loc)
        k = min(self.cfg.neg_pool_size, len(cand))
        return np.sort(rng.choice(cand, k, replace=False))

    def mine_negatives(
        self,
        anchor: int,
        anchor_desc: np.ndarray,
        pool: np.ndarray,
        pool_desc: np.ndarray,
        rng: np.random.Generator,
    ) -> list[int]:
        """The ``n_neg`` hardest valid negatives of ``anchor`` in the embedded pool.

        Pool images are taken by descriptor distance; at most one per place. When the pool
        holds too few, random valid negatives from all records fill the tuple.
        """
        n_neg = self.cfg.n_neg
        valid = self.far_mask(anchor, pool)
        cand, cand_desc = pool[valid], pool_desc[valid]
        order = np.argsort(((cand_desc - anchor_desc) ** 2).sum(1), kind="stable")
        chosen: list[int] = []
        for j in cand[order]:
            if len(chosen) == n_neg:
                break
            if not self._same_place(int(j), chosen):
                chosen.append(int(j))
        if len(chosen) < n_neg:
            chosen += self.random_negatives(anchor, n_neg - len(chosen), rng, exclude=chosen)
        return chosen

    def random_negatives(
        self, anchor: int, k: int, rng: np.random.Generator, exclude: Sequence[int] = ()
    ) -> list[int]:
        """``k`` random valid negatives (one per place where possible)."""
        cand = np.flatnonzero(self.far_mask(anchor, np.arange(len(self.records))))
        cand = cand[~np.isin(cand, np.asarray(exclude, dtype=np.int64))]
        chosen = list(exclude)
        out: list[int] = []
        for j in rng.permutation(cand):
            if len(out) == k:
                break
            if not self._same_place(int(j), chosen):
                chosen.append(int(j))
                out.append(int(j))
        return out

    def tuples(
        self,
        anchors: Sequence[int],
        positives: Sequence[Sequence[int]],
        anchor_desc: np.ndarray | None,
        pool: np.ndarray | None,
        pool_desc: np.ndarray | None,
        rng: np.random.Generator,
    ) -> list[TrainTuple]:
        """Tuples for ``anchors``: hard negatives when descriptors are given, else random."""
        out = []
        for k, a in enumerate(anchors):
            if anchor_desc is not None and pool is not None and pool_desc is not None:
                neg = self.mine_negatives(a, anchor_desc[k], pool, pool_desc, rng)
            else:
                neg = self.random_negatives(a, self.cfg.n_neg, rng)
            if neg:
                out.append(TrainTuple(int(a), [int(p) for p in positives[k]], neg))
        return out

    def pairs(
        self, rng: np.random.Generator, n: int, exclude_conditions: Sequence[str] = ()
    ) -> list[tuple[int, int]]:
        """Up to ``n`` distinct (anchor, positive) pairs for learning whitening, balanced across
        conditions: the same number of pairs per anchor condition, taken one per anchor in
        turn (an anchor gives a second pair only once every anchor of its condition gave one),
        each positive from the anchor's positive conditions in turn. A pair is never drawn in
        both directions. Records of ``exclude_conditions`` take no part."""
        skip = set(exclude_conditions)
        cand: dict[str, list[list[int]]] = defaultdict(list)  # condition -> per anchor, positives in order
        for a in sorted(self.positives):
            if self.records[a].condition in skip:
                continue
            groups = {c: g for c, g in self.positive_groups[a].items() if c not in skip}
            if groups:
                cand[self.records[a].condition].append([a, *_round_robin(groups, 10**9, rng)])
        if not cand:
            return []
        conds = sorted(cand)
        quota = _equal_shares([sum(len(x) - 1 for x in cand[c]) for c in conds], n)
        seen: set[tuple[int, int]] = set()
        out: list[tuple[int, int]] = []
        for c, k in zip(conds, quota, strict=True):
            queues = [cand[c][j] for j in rng.permutation(len(cand[c]))]
            taken = 0
            while taken < k and any(len(q) > 1 for q in queues):
                for q in queues:
                    if taken == k:
                        break
                    while len(q) > 1:
                        b = q.pop(1)
                        key = (min(q[0], b), max(q[0], b))
                        if key not in seen:
                            seen.add(key)
                            out.append((q[0], b))
                            taken += 1
                            break
        return out

    def summary(self) -> str:
        nq = sum(len(v) for v in self.query_anchors.values())
        return (
            f"{len(self.records)} images ({self.mode} ground truth): {len(self.reference_anchors)} reference "
            f"and {nq} query anchors with positives in {len(self.query_anchors)} query condition(s)"
        )


def _equal_shares(sizes: Sequence[int], n: int) -> list[int]:
    """Split ``n`` as equally as possible over groups of these sizes (a group gives at most its size)."""
    quota = [0] * len(sizes)
    left = n
    open_ = [k for k, sz in enumerate(sizes) if sz > 0]
    while left > 0 and open_:
        share = max(1, left // len(open_))
        for k in list(open_):
            take = min(share, sizes[k] - quota[k], left)
            quota[k] += take
            left -= take
            if quota[k] == sizes[k]:
                open_.remove(k)
            if left == 0:
                break
    return quota


def _round_robin(groups: dict[str, np.ndarray], k: int, rng: np.random.Generator) -> list[int]:
    """``k`` items drawn without replacement, taking one from each group in turn (random order)."""
    pools = [list(rng.permutation(groups[c])) for c in sorted(groups)]
    pools = [pools[j] for j in rng.permutation(len(pools))]
    out: list[int] = []
    while len(out) < k and any(pools):
        for pool in pools:
            if pool and len(out) < k:
                out.append(int(pool.pop()))
    return out


def _mode(records: Sequence[ImageRecord]) -> str:
    has_pose = any(r.pose is not None or r.points for r in records)
    has_place = any(r.place is not None for r in records)
    if has_place and not has_pose:
        return "place"
    return "pose"


# -- validation split and ground truth --------------------------------------------------------
@dataclass
class Split:
    """Training and validation parts of a dataset (validation may be empty)."""

    train_db: list[ImageRecord]
    train_queries: list[ImageRecord]
    val_db: list[ImageRecord]
    val_queries: list[ImageRecord]


def split_dataset(
    dataset: Dataset, fraction: float, how: str = "tail", seed: int = 0, gap_m: float = 25.0
) -> Split:
    """Hold out ``fraction`` of the places for validation.

    Place-aligned sets split their place ids; pose sets split the database along the route
    (``tail``: the last reference images in time order) or by random 25 m cells, and each
    query follows its nearest reference image. Training reference images closer than
    ``gap_m`` to a validation one are dropped, so the parts do not overlap.
    """
    db, qs = list(dataset.database), list(dataset.queries)
    if fraction <= 0:
        return Split(db, qs, [], [])
    rng = np.random.default_rng(seed)
    if _mode([*db, *qs]) == "place":
        places = sorted({r.place for r in [*db, *qs] if r.place is not None})
        n_val = max(1, int(round(len(places) * fraction)))
        if how == "tail":
            val = set(places[len(places) - n_val :])
        else:
            val = {places[i] for i in rng.choice(len(places), n_val, replace=False)}
        return Split(
            [r for r in db if r.place is not None and r.place not in val],
            [r for r in qs if r.place is not None and r.place not in val],
            [r for r in db if r.place in val],
            [r for r in qs if r.place in val],
        )
    located = [r for r in db if r.pose is not None]
    if not located:
        raise NightlocError("a validation split needs reference images with poses or place ids")
    if how == "tail":
        located.sort(key=lambda r: (_stem_key(r.name), r.name))
        n_val = max(1, int(round(len(located) * fraction)))
        val_db, rest = located[len(located) - n_val :], located[: len(located) - n_val]
    else:
        cells = defaultdict(list)
        for r in located:
            cells[tuple(np.floor(r.pose.center / gap_m).astype(int))].append(r)
        keys = sorted(cells)
        n_val = max(1, int(round(len(keys) * fraction)))
        pick = {keys[i] for i in rng.choice(len(keys), n_val, replace=False)}
        val_db = [r for k in keys if k in pick for r in cells[k]]
        rest = [r for k in keys if k not in pick for r in cells[k]]
    vc = np.array([r.pose.center for r in val_db])
    train_db = [r for r in rest if np.min(np.linalg.norm(vc - r.pose.center, axis=1)) > gap_m]
    train_db += [r for r in db if r.pose is None]
    allc = np.array([r.pose.center for r in located])
    is_val = np.zeros(len(located), bool)
    val_names = {r.name for r in val_db}
    is_val[[i for i, r in enumerate(located) if r.name in val_names]] = True
    train_q, val_q = [], []
    for q in qs:
        if q.pose is None:
            train_q.append(q)
            continue
        near = int(np.argmin(np.linalg.norm(allc - q.pose.center, axis=1)))
        (val_q if is_val[near] else train_q).append(q)
    return Split(train_db, train_q, val_db, val_q)


def _stem_key(name: str) -> str:
    stem = name.rsplit("/", 1)[-1].rsplit(".", 1)[0]
    return stem.zfill(24) if stem.isdigit() else stem


def retrieval_ground_truth(
    queries: Sequence[ImageRecord],
    database: Sequence[ImageRecord],
    cfg: TupleConfig,
    place_tolerance: int = 0,
) -> list[np.ndarray]:
    """For each query the database indices that count as a correct retrieval.

    Place-aligned sets: ``|place_q - place_db| <= tolerance``; pose sets: within
    ``pos_max_m`` and ``pos_max_deg`` of the query's pose (empty when it has none).
    """
    if _mode([*queries, *database]) == "place":
        tol = cfg.place_tolerance if cfg.place_tolerance is not None else place_tolerance
        dbp = np.array([np.nan if r.place is None else r.place for r in database], float)
        return [
            np.zeros(0, np.int64) if q.place is None else np.flatnonzero(np.abs(dbp - q.place) <= tol)
            for q in queries
        ]
    located = [i for i, r in enumerate(database) if r.pose is not None]
    if not located:
        return [np.zeros(0, np.int64) for _ in queries]
    idx = np.asarray(located)
    C = np.array([database[i].pose.center for i in located])
    R = np.array([database[i].pose.R.reshape(9) for i in located])
    out = []
    for q in queries:
        if q.pose is None:
            out.append(np.zeros(0, np.int64))
            continue
        dist = np.linalg.norm(C - q.pose.center, axis=1)
        ang = np.degrees(np.arccos(np.clip((R @ q.pose.R.reshape(9) - 1) / 2, -1, 1)))
        out.append(idx[(dist < cfg.pos_max_m) & (ang < cfg.pos_max_deg)])
    return out


def recall_at_k(ranks: np.ndarray, ground_truth: Sequence[np.ndarray], ks: Sequence[int] = (1, 5)) -> dict:
    """Recall@k over queries that have any ground truth; ``ranks`` (Q, >=max k) database indices.

    ``MRR`` is the mean reciprocal rank of the first correct match within ``ranks`` (0 when
    none is there): a finer signal than R@1 on a small validation set, where R@1 often ties.
    """
    keep = [i for i, g in enumerate(ground_truth) if len(g)]
    out: dict[str, float] = {"n": float(len(keep))}
    for k in ks:
        hits = [bool(np.isin(ranks[i, :k], ground_truth[i]).any()) for i in keep]
        out[f"R@{k}"] = float(np.mean(hits)) if hits else float("nan")
    rr = []
    for i in keep:
        where = np.flatnonzero(np.isin(ranks[i], ground_truth[i]))
        rr.append(1.0 / (where[0] + 1) if len(where) else 0.0)
    out["MRR"] = float(np.mean(rr)) if rr else float("nan")
    return out
