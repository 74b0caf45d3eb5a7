"""The database's geometry for the sequence model: where a state moves to.

* :class:`OrderChart`: a database in order (a place set such as Gardens Point or Nordland, or
  a folder of one traversal in name order): a state moves along the order; one spacing is the
  median gap between consecutive places.
* :class:`PoseChart`: a posed database (RobotCar Seasons, CMU, Aachen, poses.csv): a state
  moves along its local route direction (the principal axis of the camera centres around it),
  to states whose viewing direction turns by at most ``max_turn``; one spacing is the median
  distance between a state and its nearest neighbour looking the same way.

Both give, for source states and a reach, their neighbours with the offset along the source's
direction and across it (:class:`~.sequence.Neighbours`), which the motion model turns into
transition kernels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import PurePosixPath

import numpy as np

from ..core.records import ImageRecord
from .frames import natural_key
from .hmm import Chart, Neighbours
from .params import SequenceParams
from .ranges import expand_ranges


class OrderChart(Chart):
    """States at positions ``order`` (place numbers, or ranks in a traversal)."""

    def __init__(self, order: Sequence[float] | np.ndarray) -> None:
        self.order = np.asarray(order, np.float64)
        self.n = len(self.order)
        self._sort = np.argsort(self.order, kind="stable")
        self._sorted = self.order[self._sort]
        gaps = np.diff(self._sorted)
        gaps = gaps[gaps > 0]
        self.unit = float(np.median(gaps)) if len(gaps) else 1.0

    def neighbours(self, src: np.ndarray, reach: float) -> Neighbours:
        o = self.order[src]
        r = reach * self.unit
        lo = np.searchsorted(self._sorted, o - r, side="left")
        hi = np.searchsorted(self._sorted, o + r, side="right")
        owner, at = expand_ranges(lo, hi - lo)
        along = (self._sorted[at] - o[owner]) / self.unit
        return Neighbours(owner, self._sort[at], along, np.zeros(len(at)), np.zeros(len(at), bool))

    def close(self, a: np.ndarray, b: np.ndarray, spacings: float) -> np.ndarray:
        return np.abs(self.order[a] - self.order[b]) <= spacings * self.unit


class PoseChart(Chart):
    """States at camera centres ``centres`` (N, 3) looking along ``axes`` (N, 3)."""

    metric = True

    def __init__(self, centres: np.ndarray, axes: np.ndarray, max_turn: float = 45.0) -> None:
        c = np.asarray(centres, np.float64)
        self.centres = c - c.mean(axis=0) if len(c) else c
        axes = np.asarray(axes, np.float64)
        self.axes = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
        self.n = len(self.centres)
        self.cos_turn = math.cos(math.radians(max_turn))
        self._grids: dict[float, _Grid] = {}
        self._tables: dict[float, _Table] = {}
        self.unit = self._spacing()
        #: every state's route direction, in batches
        self._tangent = (
            np.concatenate(
                [
                    self._route_direction(np.arange(lo, min(lo + 8192, self.n)))
                    for lo in range(0, self.n, 8192)
                ]
            )
            if self.n
            else np.zeros((0, 3))
        )
        # states per heading bin (45 degrees of azimuth, looking up or not): :meth:`same_way`
        az = np.degrees(np.arctan2(self.axes[:, 1], self.axes[:, 0]))
        self._heading_bin = (np.floor((az + 180) / 45).astype(np.int64) % 8) * 2 + (self.axes[:, 2] > 0.7)
        self._heading_count = np.bincount(self._heading_bin, minlength=16)

    def _spacing(self) -> float:
        """Median distance to the nearest state looking the same way (over up to 2,000 states):
        searched in grids of growing cells, each built for the search only."""
        if self.n < 2:
            return 1.0
        todo = np.random.default_rng(0).choice(self.n, min(self.n, 2000), replace=False)
        cell = max(float(np.ptp(self.centres, axis=0).max()) * 4 / self.n, 1e-3)
        found: list[np.ndarray] = []
        for _ in range(12):
            if not len(todo):
                break
            owner, cand = _Grid(self.centres, 2.0 ** math.ceil(math.log2(cell))).blocks(todo)
            dist = np.linalg.norm(self.centres[cand] - self.centres[todo][owner], axis=1)
            same = np.einsum("ij,ij->i", self.axes[cand], self.axes[todo][owner]) >= self.cos_turn
            ok = same & (dist > 1e-2) & (dist <= cell)
            nearest = np.full(len(todo), np.inf)
            np.minimum.at(nearest, owner[ok], dist[ok])
            found.append(nearest[np.isfinite(nearest)])
            todo = todo[~np.isfinite(nearest)]
            cell *= 4
        d = np.concatenate(found) if found else np.zeros(0)
        return float(np.median(d)) if len(d) else 1.0

    def _grid(self, radius: float) -> _Grid:
        cell = 2.0 ** math.ceil(math.log2(max(radius, 1e-3)))
        if cell not in self._grids:
            self._grids[cell] = _Grid(self.centres, cell)
        return self._grids[cell]

    def tangent(self, ids: np.ndarray) -> np.ndarray:
        """Route direction of each state (see :meth:`_route_direction`)."""
        return self._tangent[ids]

    def _route_direction(self, todo: np.ndarray) -> np.ndarray:
        """The principal axis of the centres within 3 spacings that look the same way; the
        viewing direction for a state alone. Oriented along the view where the view is not
        across the route."""
        r = 3 * self.unit
        grid = self._grid(r)
        owner, cand = grid.blocks(todo)
        diff = self.centres[cand] - self.centres[todo][owner]
        ok = (np.einsum("ij,ij->i", diff, diff) <= r * r) & (
            np.einsum("ij,ij->i", self.axes[cand], self.axes[todo][owner]) >= self.cos_turn
        )
        owner, diff = owner[ok], diff[ok]
        count = np.bincount(owner, minlength=len(todo)).astype(np.float64)
        mean = np.stack([np.bincount(owner, diff[:, a], minlength=len(todo)) for a in range(3)], 1)
        mean /= np.maximum(count, 1)[:, None]
        d = diff - mean[owner]
        cov = np.zeros((len(todo), 3, 3))
        for a in range(3):
            for b in range(a, 3):
                cov[:, a, b] = cov[:, b, a] = np.bincount(owner, d[:, a] * d[:, b], minlength=len(todo))
        vals, vecs = np.linalg.eigh(cov)
        u = vecs[:, :, 2]  # the largest eigenvalue's vector
        alone = (count < 2) | (vals[:, 2] <= 1e-12)
        view = self.axes[todo]
        u[alone] = view[alone]
        along_view = np.abs(np.einsum("ij,ij->i", u, view)) > 0.1
        ref = np.where(along_view[:, None], view, np.array([1.0, 1e-3, 1e-6]))
        sign = np.where(np.einsum("ij,ij->i", u, ref) >= 0, 1.0, -1.0)
        return u * sign[:, None]

    def neighbours(self, src: np.ndarray, reach: float) -> Neighbours:
        if self.n > PRECOMPUTE_MAX:
            return self._near(src, reach)
        # every state's neighbours at a reach of the ladder at or above this one, once: a run's
        # steps share it, also when timestamps make every step's reach a little different
        key = table_reach(reach)
        table = self._tables.get(key)
        if table is None:
            starts = list(range(0, self.n, 8192))
            parts = [self._near(np.arange(lo, min(lo + 8192, self.n)), key) for lo in starts]
            table = _Table(parts, starts, self.n)
            if len(self._tables) >= 4:
                self._tables.pop(next(iter(self._tables)))
            self._tables[key] = table
        return table.gather(src, None if key == reach else reach)

    def near(self, src: np.ndarray, reach: float) -> Neighbours:
        return self._near(src, reach)

    def _near(self, src: np.ndarray, reach: float) -> Neighbours:
        """Neighbours of ``src`` computed from the grid."""
        r = reach * self.unit
        grid = self._grid(r)
        owner, cand = grid.blocks(src)
        s = src[owner]
        diff = self.centres[cand] - self.centres[s]
        d2 = np.einsum("ij,ij->i", diff, diff)
        ok = (d2 <= r * r) & (np.einsum("ij,ij->i", self.axes[cand], self.axes[s]) >= self.cos_turn)
        owner, cand, diff, d2 = owner[ok], cand[ok], diff[ok], d2[ok]
        tan = self.tangent(src)
        along = np.einsum("ij,ij->i", diff, tan[owner])
        lateral2 = np.maximum(d2 - along * along, 0.0) / (self.unit * self.unit)
        flip = np.einsum("ij,ij->i", self.tangent(cand), tan[owner]) < 0
        return Neighbours(owner, cand, along / self.unit, lateral2, flip)

    def same_way(self, state: int) -> int:
        return int(self._heading_count[self._heading_bin[state]])

    def close(self, a: np.ndarray, b: np.ndarray, spacings: float) -> np.ndarray:
        d = np.linalg.norm(self.centres[a] - self.centres[b], axis=1)
        same_way = np.einsum("ij,ij->i", self.axes[a], self.axes[b]) >= self.cos_turn
        return (d <= spacings * self.unit) & same_way


#: posed databases up to this size keep every state's neighbours (about 40 bytes per pair)
PRECOMPUTE_MAX = 200_000
#: the reaches those tables are kept at: steps of 2^(1/8) (9 %), in spacings
REACH_STEPS_PER_DOUBLING = 8


def table_reach(reach: float) -> float:
    """The smallest reach of the ladder (powers of 2^(1/8) spacings) at or above ``reach``."""
    if reach <= 0:
        return reach
    step = math.ceil(math.log2(reach) * REACH_STEPS_PER_DOUBLING - 1e-9)
    return 2.0 ** (step / REACH_STEPS_PER_DOUBLING)


class _Table:
    """Every state's neighbours (:class:`Neighbours` of sources ``0..n-1``), gathered by source."""

    def __init__(self, parts: list[Neighbours], starts: list[int], n: int) -> None:
        """``parts[i]``: the neighbours of sources ``starts[i]``, ``starts[i] + 1``, ..."""
        owner = np.concatenate([part.owner + b for part, b in zip(parts, starts, strict=True)])
        self.dst = np.concatenate([part.dst for part in parts])
        self.along = np.concatenate([part.along for part in parts])
        self.lateral2 = np.concatenate([part.lateral2 for part in parts])
        self.flip = np.concatenate([part.flip for part in parts])
        self.d2 = self.along * self.along + self.lateral2
        self.count = np.bincount(owner, minlength=n)
        self.start = np.cumsum(self.count) - self.count

    def gather(self, src: np.ndarray, reach: float | None = None) -> Neighbours:
        """The neighbours of ``src``; with ``reach``, those within it (spacings)."""
        owner, at = expand_ranges(self.start[src], self.count[src])
        if reach is not None:
            keep = np.flatnonzero(self.d2[at] <= reach * reach)
            owner, at = owner[keep], at[keep]
        return Neighbours(owner, self.dst[at], self.along[at], self.lateral2[at], self.flip[at])


class _Grid:
    """Camera centres bucketed in cubes of side ``cell``; a state's block is the states of its
    cube and the 26 around it (every state within ``cell`` of it), kept as one flat array."""

    def __init__(self, centres: np.ndarray, cell: float) -> None:
        self.cell = cell
        keys = np.floor(centres / cell).astype(np.int64)
        cell_keys, cell_of = np.unique(keys, axis=0, return_inverse=True)
        self.cell_of = cell_of.reshape(-1)
        index = {tuple(int(v) for v in k): c for c, k in enumerate(cell_keys)}
        order = np.argsort(self.cell_of, kind="stable")
        bounds = np.searchsorted(self.cell_of[order], np.arange(len(cell_keys) + 1))
        members = [order[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        offsets = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
        blocks = [
            np.concatenate(
                [
                    members[j]
                    for d in offsets
                    if (j := index.get((int(k[0]) + d[0], int(k[1]) + d[1], int(k[2]) + d[2]))) is not None
                ]
            )
            for k in cell_keys
        ]
        self._len = np.array([len(b) for b in blocks], np.int64)
        self._off = np.cumsum(self._len) - self._len
        self._flat = np.concatenate(blocks) if blocks else np.zeros(0, np.int64)

    def blocks(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(owner, candidate) pairs: every state of each of ``states``'s blocks."""
        cells = self.cell_of[states]
        owner, at = expand_ranges(self._off[cells], self._len[cells])
        return owner, self._flat[at]


def camera_poses(records: Sequence[ImageRecord]) -> np.ndarray | None:
    """(N, 4, 4) camera-to-world of every record, or None when one has no pose."""
    if not records or any(r.pose is None for r in records):
        return None
    return np.stack([r.pose.cam_to_world() for r in records])  # type: ignore[union-attr]


def database_chart(
    records: Sequence[ImageRecord],
    params: SequenceParams,
    rig: dict[str, np.ndarray] | None = None,
    c2w: np.ndarray | None = None,
) -> tuple[Chart, str]:
    """The chart of an indexed database and how its geometry was found: poses where every
    image has one, else the place order of a place set, else the images' name order (a folder
    of one traversal per subfolder).

    With a ``rig`` (camera-to-vehicle by camera name) a state is where its image's *vehicle*
    was, heading along the vehicle's x axis: a step may go from a left-camera image to a
    rear-camera one of the next place, which the cameras' own headings would forbid.
    ``c2w``: the records' :func:`camera_poses`, when the caller has them."""
    c2w = camera_poses(records) if c2w is None else c2w
    if c2w is not None:
        if rig:
            inv = {cam: np.linalg.inv(E) for cam, E in rig.items()}
            c2w = np.stack(
                [T @ inv[r.camera] if r.camera in inv else T for T, r in zip(c2w, records, strict=True)]
            )
            return PoseChart(c2w[:, :3, 3], c2w[:, :3, 0], params.max_turn), "poses (vehicle)"
        return PoseChart(c2w[:, :3, 3], c2w[:, :3, 2], params.max_turn), "poses"
    if records and all(r.place is not None for r in records):
        return OrderChart([float(r.place) for r in records]), "place order"  # type: ignore[arg-type]
    return OrderChart(name_order(records)), "name order"


def name_order(records: Sequence[ImageRecord]) -> np.ndarray:
    """Positions of a database without poses or places: each folder is one traversal in
    natural name order, folders far apart (no step goes from one to another)."""
    folders: dict[str, list[int]] = {}
    for i, r in enumerate(records):
        folders.setdefault(str(PurePosixPath(r.name).parent), []).append(i)
    out = np.zeros(len(records))
    base = 0.0
    for _, idx in sorted(folders.items()):
        ranked = sorted(idx, key=lambda i: natural_key(records[i].name))
        out[ranked] = base + np.arange(len(ranked))
        base += len(ranked) + 1000.0
    return out
