"""Whether the query stream moves as slowly as a track says (:class:`Fall`, :class:`PaceWatch`).

A camera that creeps along the database sees nearly the same scene in consecutive frames and
a different one a few frames later: the stream's frames are more alike at a lag of one frame
than at lags of 4-10 (its *fall*). A camera that sees a new place in every frame shows no such
fall. Night and day descriptors are not one scale of distance, but the fall is measured within
the stream, and the database says how large it should be at a given speed: its own images'
similarity by offset along the route (:class:`Fall`). A slow track whose stream does not fall
is a hub holding the track (an image that matches many night frames a little), not the camera's
motion. Online only: the fallback (:mod:`.fallback`) reads it.
"""

from __future__ import annotations

import statistics
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .hmm import Chart

#: the stream's far lags (frames): its fall is its similarity at lag 1 minus the median over these
FAR_LAGS = range(4, 11)
#: database image pairs read for the database's fall, at most
MAX_PAIRS = 20_000


@dataclass(frozen=True)
class Fall:
    """The database's median image similarity by offset along the route: ``curve[d]`` at ``d``
    spacings (``d`` = 1, 2, ...; ``curve[0]`` extrapolated from the first two, since two images
    of one place are not one image)."""

    curve: np.ndarray
    #: :meth:`expected` per (speed, lags): a track's speed is one of a few bins
    _memo: dict[tuple[float, int], float] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def of(
        cls, chart: Chart, vectors: Callable[[Sequence[int]], np.ndarray], sources: int = 300, reach: int = 12
    ) -> Fall | None:
        """From ``sources`` states (a fixed sample) and their neighbours within ``reach``
        spacings along the route (looking the same way, at most half a spacing across); None
        where the database is too small or has no such pairs 1 and 2 spacings apart."""
        if chart.n < 3:
            return None
        src = np.random.default_rng(0).choice(chart.n, min(sources, chart.n), replace=False)
        nb = chart.near(src, reach)
        keep = ~nb.flip & (nb.lateral2 <= 0.25) & (nb.dst != src[nb.owner])
        a, b, offset = src[nb.owner][keep], nb.dst[keep], np.rint(np.abs(nb.along[keep])).astype(np.int64)
        if len(a) > MAX_PAIRS:  # a fixed subsample: a dense posed database has many neighbours
            pick = np.random.default_rng(1).choice(len(a), MAX_PAIRS, replace=False)
            a, b, offset = a[pick], b[pick], offset[pick]
        ids, inv = np.unique(np.concatenate([a, b]), return_inverse=True)
        v = np.asarray(vectors(ids), np.float64)
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        cos = np.einsum("ij,ij->i", v[inv[: len(a)]], v[inv[len(a) :]])
        curve = [np.nan]
        for d in range(1, reach + 1):
            at = cos[offset == d]
            curve.append(float(np.median(at)) if len(at) else np.nan)
        c = np.asarray(curve)
        if not np.isfinite(c[1:3]).all():
            return None
        c[1:] = _fill(c[1:])
        c[0] = 2 * c[1] - c[2]
        return cls(c)

    def expected(self, speed: float, lags: int = len(FAR_LAGS)) -> float:
        """The fall a stream moving ``speed`` spacings per frame would show: the similarity at
        one frame's offset minus the median over the offsets of the first ``lags`` far lags
        (beyond the curve: its last value)."""
        key = (abs(speed), lags)
        if key not in self._memo:
            at = np.interp(
                abs(speed) * np.array([1, *FAR_LAGS[:lags]]), np.arange(len(self.curve)), self.curve
            )
            self._memo[key] = float(at[0] - np.median(at[1:]))
        return self._memo[key]


class PaceWatch:
    """The stream's recent fall, frame by frame (online): each frame's similarity to the frame
    before minus its median similarity to the frames :data:`FAR_LAGS` before it (as many as
    there are), over the last ``window`` frames that have any."""

    def __init__(self, window: int) -> None:
        self.ring: np.ndarray | None = None  # the last frames, unit length; row i % len: frame i
        self.count = 0
        self.falls: deque[tuple[float, int]] = deque(maxlen=window)  # (fall, far lags it used)

    def reset(self) -> None:
        self.count = 0
        self.falls.clear()

    def push(self, descriptor: np.ndarray) -> None:
        """The stream's next frame (a wait is not one: the camera did not move)."""
        v = np.asarray(descriptor, np.float32).ravel()
        size = max(FAR_LAGS) + 1
        if self.ring is None or self.ring.shape[1] != len(v):
            self.ring, self.count = np.zeros((size, len(v)), np.float32), 0
        at = self.count % size
        self.ring[at] = v / max(float(np.sqrt(v @ v)), 1e-12)
        self.count += 1
        n = min(self.count, size)
        if n <= min(FAR_LAGS):
            return
        row = (self.ring @ self.ring[at]).tolist()
        sims = [row[(at - k) % size] for k in range(n)]  # sims[k]: lag k
        far = [sims[k] for k in FAR_LAGS if k < n]
        self.falls.append((sims[1] - statistics.median(far), len(far)))  # plain Python on 7 values

    def ratio(self, fall: Fall, speed: float) -> float | None:
        """The recent frames' fall over the fall the database shows at ``speed`` with the same
        lags (None: no frame has far lags yet, or the database shows no fall there)."""
        if not self.falls:
            return None
        expected = sum(fall.expected(speed, n) for _, n in self.falls)
        return sum(f for f, _ in self.falls) / expected if expected > 0 else None


def _fill(values: np.ndarray) -> np.ndarray:
    """Missing offsets take the value before them."""
    out = values.copy()
    for i in range(1, len(out)):
        if not np.isfinite(out[i]):
            out[i] = out[i - 1]
    return out
