"""Training-tuple mining: (anchor, positives, hard negatives), as in the paper and cirtorch.

Two kinds of ground truth, chosen from what the records carry:

* **pose** (RobotCar Seasons layout, a folder with poses): reference images (the
  database) get *relaxed-inlier* positives, other reference images that see more than
  ``pos_covis`` of the anchor's 3D points (``|P_i & P_j| / |P_i|``; pose positives when no
  point sets are known); query-condition images with a pose get *pose positives*,
  reference images within ``pos_max_deg`` and ``pos_max_m``. Negatives share no 3D point
  and are more than ``neg_min_m`` away.
* **place** (Nordland / SPED style, ``ImageRecord.place`` and no poses): positives are
  images of the same place (within ``place_tolerance``) in other conditions, negatives
  are more than ``neg_min_places`` places away.

Each epoch resamples ``n_ref_per_epoch`` reference anchors and ``n_query_per_epoch``
query anchors (equally per condition), then mines hard negatives for every anchor from a
freshly sampled pool embedded with the current network: the pool images closest to the
anchor that are valid negatives, at most one per place (negatives closer than
``neg_place_m`` / ``neg_min_places`` to a chosen one are skipped).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nightloc.runtime.errors import NightlocError
from nightloc.runtime.records import Dataset, ImageRecord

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
        self.positives: dict[int, np.ndarray] = {}
        for i in range(n):
            pos = self._find_positives(i)
            if len(pos):
                self.positives[i] = pos
        if not self.positives:
            raise NightlocError(
                "no training anchor has a positive: the data needs poses, NVM point sets or places "
                "shared by several conditions"
            )

    # -- ground truth ------------------------------------------------------------------------
    def _build_point_index(self) -> None:
        self.point_sets: list[np.ndarray | None] = []
        inv: dict[int, list[int]] = defaultdict(list)
        for i, r in enumerate(self.records):
            if r.points is None or not r.points:
                self.point_sets.append(None)
                continue
            pts = np.fromiter(r.points, dtype=np.int64, count=len(r.points))
            self.point_sets.append(pts)
            for p in pts:
                inv[int(p)].append(i)
        self.point_index = {p: np.asarray(v, dtype=np.int64) for p, v in inv.items()}

    def shared_points(self, i: int) -> np.ndarray:
        """Number of 3D points each record shares with record ``i`` (N,)."""
        out = np.zeros(len(self.records), dtype=np.int64)
        pts = self.point_sets[i] if self.mode == "pose" else None
        if pts is None:
            return out
        seen = [self.point_index[int(p)] for p in pts if int(p) in self.point_index]
        if seen:
            out += np.bincount(np.concatenate(seen), minlength=len(self.records))
        return out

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
            cand = np.flatnonzero(self.has_loc & (self.conditions != self.records[i].condition))
            ok = np.abs(self.places[cand] - self.places[i]) <= self.tolerance
            return cand[ok]
        refs = np.arange(self.n_ref)
        refs = refs[refs != i]
        if i < self.n_ref and self.point_sets[i] is not None:
            ratio = self.shared_points(i)[refs] / len(self.point_sets[i])
            return refs[ratio > cfg.pos_covis]
        refs = refs[self.has_loc[refs]]
        return refs[self.pose_close(i, refs, cfg.pos_max_m, cfg.pos_max_deg)]

    def far_mask(self, i: int, idx: np.ndarray) -> np.ndarray:
        """Mask over ``idx``: valid negatives of record ``i`` (no overlap with it)."""
        idx = np.asarray(idx, dtype=np.int64)
        if self.mode == "place":
            return self.has_loc[idx] & (np.abs(self.places[idx] - self.places[i]) > self.cfg.neg_min_places)
        ok = self.has_loc[idx].copy()
        if self.has_loc[i]:
            ok &= np.linalg.norm(self.centers[idx] - self.centers[i], axis=1) > self.cfg.neg_min_m
        elif self.point_sets[i] is None:
            return np.zeros(len(idx), dtype=bool)
        if self.point_sets[i] is not None:
            ok &= self.shared_points(i)[idx] == 0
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
        """This epoch's anchors: reference images, then queries equally per condition."""
        refs = self.reference_anchors
        n_ref = min(self.cfg.n_ref_per_epoch, len(refs))
        out = list(rng.choice(refs, n_ref, replace=False)) if n_ref else []
        by_cond = self.query_anchors
        if by_cond and self.cfg.n_query_per_epoch > 0:
            per = max(1, self.cfg.n_query_per_epoch // len(by_cond))
            for _, idx in by_cond.items():
                out.extend(rng.choice(idx, min(per, len(idx)), replace=False))
        return [int(i) for i in out]

    def sample_positives(self, anchor: int, rng: np.random.Generator) -> list[int]:
        pos = self.positives[anchor]
        k = min(self.cfg.n_pos, len(pos))
        return [int(j) for j in rng.choice(pos, k, replace=False)]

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

    def pairs(self, rng: np.random.Generator, n: int) -> list[tuple[int, int]]:
        """Up to ``n`` random (anchor, positive) pairs, e.g. for learning whitening."""
        anchors = np.array(sorted(self.positives), dtype=np.int64)
        pick = rng.choice(anchors, min(n, len(anchors)), replace=False)
        return [(int(a), int(rng.choice(self.positives[int(a)]))) for a in pick]

    def summary(self) -> str:
        nq = sum(len(v) for v in self.query_anchors.values())
        return (
            f"{len(self.records)} images ({self.mode} ground truth): {len(self.reference_anchors)} reference "
            f"and {nq} query anchors with positives in {len(self.query_anchors)} query condition(s)"
        )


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
    """Recall@k over queries that have any ground truth; ``ranks`` (Q, >=max k) database indices."""
    keep = [i for i, g in enumerate(ground_truth) if len(g)]
    out: dict[str, float] = {"n": float(len(keep))}
    for k in ks:
        hits = [bool(np.isin(ranks[i, :k], ground_truth[i]).any()) for i in keep]
        out[f"R@{k}"] = float(np.mean(hits)) if hits else float("nan")
    return out
