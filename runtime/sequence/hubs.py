"""Retrieval's hubs: database images that match many frames a little, wherever the walk is.

A place the walk passes is retrieved strongly for a few frames; a hub in many. Each frame adds
its candidates' scores above its floor (the K-th score), in that frame's spreads; an image's
sum over the frames, decayed by ``hub_decay`` per frame, beyond ``hub_free`` lowers its score in
the emission (:mod:`.hmm`). Online, the frames so far count (:class:`Hubs`); offline, the frames
on both sides that lie more than ``hub_gap`` frames away (:class:`FarHubs`): the frames near it
are the ones in which a place the walk passes is seen, so only a hub sums much there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from .ranges import expand_ranges


class Observation(Protocol):
    """What the hubs read of a frame (:class:`~.hmm.Observation`, which imports this module)."""

    ids: np.ndarray
    scores: np.ndarray

    @property
    def floor(self) -> float: ...

    @property
    def spread(self) -> float: ...


#: offline: frames whose weight (``hub_decay`` to the power of their distance) is below this
#: are left out of a frame's sum, so a frame costs the same however long the sequence
TAIL = 1e-3


def contribution(obs: Observation) -> tuple[np.ndarray, np.ndarray]:
    """One frame's (image ids, scores above its floor in its spreads); an image listed twice
    counts its best score."""
    ids, first = np.unique(obs.ids, return_index=True)  # best first: the first is the best
    return ids, (obs.scores[first] - obs.floor) / obs.spread


class Hubs:
    """Online: how strongly each image was retrieved in the frames so far, decayed per frame.
    Sums are decayed lazily, when an image is read or added to, so a frame costs the same
    whatever the database size."""

    def __init__(self, decay: float, n: int) -> None:
        self.decay, self.n = decay, n
        self.frame = 0
        self.sums: np.ndarray | None = None  # per database image, as of ``seen``
        self.seen = np.zeros(0, np.int64)

    def add(self, obs: Observation) -> None:
        """Add one frame's candidates (after its emission: a frame does not discount itself)."""
        if self.sums is None:
            self.sums, self.seen = np.zeros(self.n), np.zeros(self.n, np.int64)
        self.frame += 1
        ids, value = contribution(obs)
        self.sums[ids] = self.now(ids) + value
        self.seen[ids] = self.frame

    def now(self, ids: np.ndarray) -> np.ndarray:
        """The sums of ``ids`` at the latest frame."""
        if self.sums is None:
            return np.zeros(len(ids))
        return self.sums[ids] * self.decay ** (self.frame - self.seen[ids])

    def excess(self, positions: np.ndarray, free: float) -> np.ndarray:
        """Each position's sum beyond ``free`` (0 where it is no hub)."""
        return np.maximum(self.now(positions) - free, 0.0)


class FarHubs:
    """Offline: how strongly each image was retrieved in the sequence's frames more than
    ``gap`` frames before or after the current one, each weighted by ``decay`` to the power of
    its distance beyond the gap (frames whose weight falls under :data:`TAIL` left out). Built
    from the whole sequence's moving observations (waits are no frames); :meth:`add` steps to
    the next frame, as the filter calls it after each frame's emission. The frames' candidates
    are kept sorted by (image, frame), so a frame's sums read only the positions' own
    retrievals within reach: the cost does not grow with the database or the sequence."""

    def __init__(self, observations: Sequence[Observation], decay: float, gap: int) -> None:
        self.gap = gap
        self.reach = max(1, math.ceil(math.log(TAIL) / math.log(decay)))
        #: weight by distance in frames: none within the gap, then 1, decay, decay^2, ...
        self.weight = np.concatenate([np.zeros(gap + 1), decay ** np.arange(self.reach)])
        self.frames = len(observations)
        self.stride = max(self.frames, 1)  # an image's keys: id * stride + frame
        parts = [contribution(o) for o in observations]
        ids = np.concatenate([i for i, _ in parts]) if parts else np.zeros(0, np.int64)
        value = np.concatenate([v for _, v in parts]) if parts else np.zeros(0)
        frame = np.repeat(np.arange(len(parts)), [len(i) for i, _ in parts])
        self.key = ids * self.stride + frame  # sorted: by image, then frame
        order = np.argsort(self.key, kind="stable")
        self.key, self.value, self.frame_of = self.key[order], value[order], frame[order]
        self.frame = 0

    def add(self, obs: Observation) -> None:
        """The filter has taken one more frame."""
        self.frame += 1

    def sums(self, positions: np.ndarray) -> np.ndarray:
        """Each position's far sum at the current frame."""
        keys, inverse = np.unique(positions, return_inverse=True)
        t, span = self.frame, self.gap + self.reach
        lo = np.searchsorted(self.key, keys * self.stride + max(t - span, 0), "left")
        hi = np.searchsorted(self.key, keys * self.stride + min(t + span, self.frames - 1), "right")
        owner, at = expand_ranges(lo, hi - lo)
        if len(at) == 0:
            return np.zeros(len(positions))
        w = self.weight[np.abs(self.frame_of[at] - t)] * self.value[at]
        return np.bincount(owner, w, minlength=len(keys))[inverse]

    def excess(self, positions: np.ndarray, free: float) -> np.ndarray:
        """Each position's far sum beyond ``free`` (0 where it is no hub)."""
        return np.maximum(self.sums(positions) - free, 0.0)
