"""Sequence localization: a hidden Markov model over (database image, motion) states.

A state is a database image *and* how the camera moves along the database: a signed speed in
database spacings per frame (forward or backward along the route, from ``max_step / 16`` to
``max_step``, bins a factor sqrt(2) apart) and whether the camera is stopped (it keeps its speed
while it waits). The motion is estimated from the frames themselves:

* **transitions** move a state ``speed x frames`` spacings along its route direction (the
  chart, :mod:`.graph`, knows the database's geometry), with Gaussian position noise
  ``sigma`` per frame; the speed persists (a neighbouring bin with ``speed_change`` per frame,
  the other direction with ``reverse``), a moving camera stops with ``stop`` and a stopped one
  waits with ``stay``; a step jumps anywhere with ``jump``;
* **newborn states** (position known, motion not yet) are born at the frame's top-K and at the
  predicted positions, from the jump and "elsewhere" mass; a jump keeps the pace the sequence
  has shown (a robot that skipped frames still drives at its speed);
* **emission** ``exp((score - top) / (temperature x spread))`` over the index's top-K and the
  predicted states (their true similarity), a floor for every other state; an image retrieved
  strongly in many frames (a hub, :mod:`.hubs`: online the frames so far, offline the frames
  away from this one) scores lower;
* a **wait** (an observation that repeats the frame before) moves nothing and adds no
  evidence: the belief carries over.

The belief lives on a small support (at most ``max_states`` tracked and ``newborn`` newborn
states) plus one lumped "elsewhere" state, so a step costs the same whatever the database size.
:class:`SequenceFilter` is the online form (forward filtering), :func:`smooth` the offline one
(forward-backward posteriors). Which answer to trust (the sequence's or the single image's) is
decided by :mod:`.runner`.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .hubs import FarHubs, Hubs
from .params import SequenceParams
from .ranges import expand_ranges


@dataclass(frozen=True)
class Step:
    """How far a frame is from the one before: sequence positions (counting frames that
    failed) and, when both carry timestamps, the time gap in seconds."""

    frames: int = 1
    seconds: float | None = None


@dataclass
class Observation:
    """One frame's evidence: candidate database ids and their scores (best first)."""

    ids: np.ndarray
    scores: np.ndarray
    #: scores of other states when the index can compute them (the query descriptor's
    #: similarity); None gives them the floor
    score_of: Callable[[np.ndarray], np.ndarray] | None = None
    #: the scale of a meaningful score difference (None: the candidates' standard deviation;
    #: a rig gives its cameras' own, since its supports mix agreeing and missing cameras)
    scale: float | None = None
    #: the frame shows what the one before showed (a camera that waits): no motion and no new
    #: evidence, the belief stays as it was
    repeat: bool = False
    #: the query's own descriptor (None: unknown): how fast the stream changes (:mod:`.pace`)
    descriptor: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, np.int64).reshape(-1)
        self.scores = np.asarray(self.scores, np.float64).reshape(-1)
        if len(self.ids) == 0 or len(self.ids) != len(self.scores):
            raise ValueError("an observation needs one score per candidate and at least one candidate")
        if not np.all(np.isfinite(self.scores)):
            raise ValueError("an observation's scores must be finite")
        # read several times per frame by the filter and the fallback: computed once
        self._spread = max(float(self.scores.std()) if self.scale is None else self.scale, 1e-3)
        self._floor = float(self.scores.min())

    @property
    def spread(self) -> float:
        """How far apart the candidates' scores are (their standard deviation, or ``scale``;
        1e-3 at least)."""
        return self._spread

    @property
    def floor(self) -> float:
        """The score every state outside the candidates is given (at most the K-th)."""
        return self._floor


@dataclass
class Neighbours:
    """Database states near sources (pairs): ``owner`` indexes the sources, ``dst`` the
    database; ``along`` is the offset along the source's route direction and ``lateral2`` the
    squared offset across it (spacings); ``flip``: the destination's direction is opposite."""

    owner: np.ndarray
    dst: np.ndarray
    along: np.ndarray
    lateral2: np.ndarray
    flip: np.ndarray


class Chart:
    """The database's geometry for the motion model (see :mod:`.graph`)."""

    #: database states
    n: int
    #: the length of one database spacing in the chart's own unit (place numbers, metres)
    unit: float
    #: whether states are metric poses (the answer is a pose: where sequence and retrieval
    #: agree on the place, the best-matching image gives it) or places in an order
    metric: bool = False

    def neighbours(self, src: np.ndarray, reach: float) -> Neighbours:
        """Every state within ``reach`` spacings of each source (itself included)."""
        raise NotImplementedError

    def near(self, src: np.ndarray, reach: float) -> Neighbours:
        """As :meth:`neighbours`, for a one-off question (nothing kept for later steps)."""
        return self.neighbours(src, reach)

    def close(self, a: np.ndarray, b: np.ndarray, spacings: float) -> np.ndarray:
        """Whether states ``a[i]`` and ``b[i]`` are within ``spacings`` of each other (and, for
        posed states, look the same way)."""
        raise NotImplementedError

    def same_way(self, state: int) -> int:
        """How many states a sequence through ``state`` can be at (posed: those looking about
        the same way; else all)."""
        return self.n


@dataclass
class StepResult:
    """The support of one frame and what the model made of it."""

    pos: np.ndarray  # (n,) database ids of the support states, ascending
    code: np.ndarray  # (n,) motion code: speed bin (+ bins when stopped), -1 = newborn
    posterior: np.ndarray  # (n + 1,) filtered posterior, last = elsewhere
    emission: np.ndarray  # (n + 1,) relative emission, last = elsewhere
    scores: np.ndarray  # (n,) the score each support state was given
    #: transitions from the previous frame's support (COO): source row, destination row, weight
    src: np.ndarray
    dst: np.ndarray
    weight: np.ndarray
    jump: float  # the step's jump probability
    n_all: int  # database size
    #: a wait (a repeated frame): the belief carried over unchanged
    repeat: bool = False

    def marginal(self, posterior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(database ids, probability) of each position in the support, summed over motion."""
        post = self.posterior if posterior is None else posterior
        ids, inv = _runs(self.pos)  # the support is sorted by position
        return ids, np.bincount(inv, post[:-1], minlength=len(ids))

    def best(self, posterior: np.ndarray | None = None) -> tuple[int, float, float]:
        """(database id, probability, score) of the most likely position."""
        ids, m = self.marginal(posterior)
        j = int(np.argmax(m))
        score = float(self.scores[np.searchsorted(self.pos, ids[j])])  # the support is sorted
        return int(ids[j]), float(m[j]), score

    def speed(self, db_id: int, velocities: np.ndarray, posterior: np.ndarray | None = None) -> float | None:
        """The most likely signed speed (spacings per frame; 0 when stopped) at ``db_id``, or
        None when its states are all newborn."""
        post = self.posterior if posterior is None else posterior
        lo, hi = np.searchsorted(self.pos, [db_id, db_id + 1])  # the support is sorted
        mine = lo + np.flatnonzero(self.code[lo:hi] >= 0)
        if len(mine) == 0:
            return None
        c = int(self.code[mine[np.argmax(post[mine])]])
        return 0.0 if c >= len(velocities) else float(velocities[c])


class Motion:
    """The motion codes' Markov chain: moving bins ``0..B-1``, stopped ``B..2B-1`` (same speed)."""

    def __init__(self, params: SequenceParams) -> None:
        self.params = params
        self.v = params.velocities
        self.bins = len(self.v)
        self.codes = 2 * self.bins
        #: newborn motion with no pace to keep: any speed, moving
        self.base_born = np.concatenate([np.full(self.bins, 1.0 / self.bins), np.zeros(self.bins)])

    def matrix(self, frames: int) -> np.ndarray:
        """``(codes, codes)`` transition probabilities over ``frames`` frames."""
        return _code_matrix(self.params, max(1, int(frames)))

    def transitions(
        self, codes: np.ndarray, frames: int, born: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(state row, next code, probability) of every likely transition of states with
        ``codes`` (-1: newborn, moving as ``born`` says) over ``frames`` frames."""
        start, count, to, prob = _code_rows(self.params, max(1, int(frames)))
        rows = np.where(codes < 0, self.codes, codes)
        born_to = np.flatnonzero(born >= min(max(self.params.born_min, 1e-4), float(born.max())))
        count = np.append(count, len(born_to))
        start = np.append(start, len(to))
        to, prob = np.concatenate([to, born_to]), np.concatenate([prob, born[born_to]])
        row, at = expand_ranges(start[rows], count[rows])
        return row, to[at], prob[at]

    def column(self, codes: np.ndarray) -> np.ndarray:
        """The displacement column of each code: its speed bin, or ``bins`` (none) when stopped."""
        return np.where(codes < self.bins, codes, self.bins)

    def mirror(self, codes: np.ndarray) -> np.ndarray:
        """The same motion seen from a state whose route direction is the other way."""
        b = self.bins
        return np.where(codes < b, b - 1 - codes, 3 * b - 1 - codes)


@lru_cache(maxsize=64)
def _code_rows(p: SequenceParams, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The code matrix's likely entries (> 1e-4) as rows: start, count, next code, probability."""
    m = _code_matrix(p, frames)
    row, to = np.nonzero(m > 1e-4)
    count = np.bincount(row, minlength=len(m))
    return np.cumsum(count) - count, count, to, m[row, to]


@lru_cache(maxsize=64)
def _code_matrix(p: SequenceParams, frames: int) -> np.ndarray:
    b = len(p.velocities)
    half = b // 2
    m = np.zeros((b, b))
    for i in range(b):
        side = [j for j in (i - 1, i + 1) if 0 <= j < b and (j < half) == (i < half)]
        m[i, i] = 1.0 - p.speed_change - p.reverse
        for j in side:
            m[i, j] += p.speed_change / len(side)
        if len(side) < 2:
            m[i, i] += p.speed_change / 2
        m[i, b - 1 - i] += p.reverse
    c = np.zeros((2 * b, 2 * b))
    c[:b, :b] = (1 - p.stop) * m
    idx = np.arange(b)
    c[idx, b + idx] = p.stop
    c[b + idx, b + idx] = p.stay
    c[b + idx, idx] = 1 - p.stay
    c /= c.sum(axis=1, keepdims=True)
    out = np.linalg.matrix_power(c, frames)
    out.setflags(write=False)
    return out


@dataclass
class SequenceFilter:
    """Forward filtering over one sequence (online: feed frames in order with :meth:`step`)."""

    chart: Chart
    params: SequenceParams = field(default_factory=SequenceParams)
    #: the answers are read as the frames come; False for the forward pass of smoothing
    #: (its hubs are read from the whole sequence: :meth:`see`)
    online: bool = True

    def __post_init__(self) -> None:
        self.motion = Motion(self.params)
        self.reset()

    def reset(self) -> None:
        """Start a new sequence (uniform prior)."""
        self.last: StepResult | None = None  # the latest frame's support and posterior
        self.born = self.motion.base_born
        self.pace: np.ndarray | None = None  # the tracked motion when last on the database
        self._gaps: deque[float] = deque(maxlen=64)  # the latest time gaps (seconds)
        #: retrieval's hubs (:mod:`.hubs`; None while they are not discounted): online the
        #: frames so far, offline the sequence's other frames once :meth:`see` has them
        self.hubs: Hubs | FarHubs | None = (
            Hubs(self.params.hub_decay, self.chart.n) if self.online and self.params.hub_weight > 0 else None
        )

    def see(self, observations: Sequence[Observation]) -> None:
        """Offline, before the first :meth:`step`: the whole sequence's frames (in the order
        they will be stepped), whose hubs the emission discounts (:class:`~.hubs.FarHubs`)."""
        if self.online or self.params.hub_weight <= 0:
            return
        moving = [o for i, o in enumerate(observations) if i == 0 or not o.repeat]  # as :meth:`step`
        self.hubs = FarHubs(moving, self.params.hub_decay, self.params.hub_gap)

    def forward_pass(
        self, observations: Sequence[Observation], steps: Sequence[Step | None] | None = None
    ) -> list[StepResult]:
        """Offline: smoothing's forward pass over a whole sequence (:meth:`see` it, then
        :meth:`step` each frame; ``steps``: each frame's step from the one before)."""
        self.see(observations)
        steps = steps or [None] * len(observations)
        return [self.step(o, s) for o, s in zip(observations, steps, strict=True)]

    @property
    def pos(self) -> np.ndarray:
        """The support's database ids (none before the first frame)."""
        return self.last.pos if self.last is not None else np.zeros(0, np.int64)

    @property
    def code(self) -> np.ndarray:
        """The support's motion codes."""
        return self.last.code if self.last is not None else np.zeros(0, np.int64)

    @property
    def belief(self) -> np.ndarray:
        """The posterior over the support, last = elsewhere (all of it before the first frame:
        the uniform prior)."""
        return self.last.posterior if self.last is not None else np.ones(1)

    def frames_of(self, step: Step) -> float:
        """The step in frames: its positions, or with timestamps its gap over the sequence's
        typical frame interval (the median of the gaps so far)."""
        if step.seconds is None or not math.isfinite(step.seconds) or step.seconds <= 0:
            return float(max(1, step.frames))
        self._gaps.append(float(step.seconds))
        tau = statistics.median(self._gaps)  # plain Python: a numpy call costs more on 64 values
        return min(max(step.seconds / tau, 0.25), 64.0)

    def step(self, obs: Observation, step: Step | None = None) -> StepResult:
        """Fold one frame into the belief; returns the frame's support and posterior."""
        k = self.frames_of(step or Step())
        if obs.repeat and self.last is not None:
            self.last = _wait(self.last)
            return self.last
        res = forward_step(self, obs, k)
        if self.hubs is not None:
            self.hubs.add(obs)
        self.last = res
        self.born, pace = _born_distribution(self.motion, res, self.pace, self.params.pace_memory)
        if res.posterior[-1] < 0.5 and pace is not None:
            self.pace = pace
        return res


def _wait(res: StepResult) -> StepResult:
    """A repeated frame's step: every state stays where it is, with its motion (identity
    transitions, no jump, a flat emission), so the belief and the answer carry over."""
    n = len(res.pos)
    same = np.arange(n)
    return dataclasses.replace(
        res, emission=np.ones(n + 1), src=same, dst=same, weight=np.ones(n), jump=0.0, repeat=True
    )


def _born_distribution(
    motion: Motion, res: StepResult, pace: np.ndarray | None = None, memory: float = 0.0
) -> tuple[np.ndarray, np.ndarray | None]:
    """Motion of the next newborn states: a jump keeps the sequence's pace (the tracked speeds,
    a stopped state's too, as moving), mass from elsewhere starts with any motion."""
    tracked = res.code >= 0
    post = res.posterior
    vm = np.bincount(res.code[tracked], post[:-1][tracked], minlength=motion.codes)
    vm[: motion.bins] += vm[motion.bins :]
    vm[motion.bins :] = 0.0
    jumped = res.jump * (1.0 - post[-1])
    now = vm / vm.sum() if vm.sum() > 0 else None
    fresh = motion.base_born if pace is None else memory * pace + (1 - memory) * motion.base_born
    if now is None or jumped <= 0:
        return fresh, now
    mix = jumped * now + post[-1] * fresh
    return mix / mix.sum(), now


def forward_step(filt: SequenceFilter, obs: Observation, k: float) -> StepResult:
    """One step of the lumped forward recursion over ``k`` frames (see the module docstring).

    The destination support is laid out densely over (position, code) for the positions the
    moves reach and the frame's candidates: a newborn state at each of those positions, and
    every (position, code) that a move reaches."""
    p, chart, motion = filt.params, filt.chart, filt.motion
    n_all = chart.n
    eps = 1.0 - (1.0 - p.jump) ** k
    elsewhere = float(filt.belief[-1])
    src_row, dst_local, dst_code, w, positions = _moves(filt, k, obs.ids)
    nc1 = motion.codes + 1
    flat = dst_local * nc1 + dst_code
    weights = (1 - eps) * w * filt.belief[:-1][src_row]
    mass = np.bincount(flat, weights, minlength=len(positions) * nc1).astype(np.float64, copy=False)
    reached = np.zeros(len(positions) * nc1, bool)
    reached[flat] = True
    born_flat = np.arange(len(positions)) * nc1 + motion.codes
    reached[born_flat] = True
    mass[born_flat] += (eps * (1 - elsewhere) + elsewhere) / n_all
    states = np.flatnonzero(reached)  # sorted by position, newborn last within a position
    n = len(states)
    pos_local, code = np.divmod(states, nc1)
    newborn = code == motion.codes
    code[newborn] = -1
    prior = mass[states]
    prior_else = max(1.0 - float(prior.sum()), 0.0)
    sc_pos, e_pos, e_else = _emission(p, obs, positions, filt.hubs)
    e_state = e_pos[pos_local]
    post = np.append(prior * e_state, prior_else * e_else)
    total = float(post.sum())
    post = post / total if total > 0 and math.isfinite(total) else np.append(np.zeros(n), 1.0)
    keep = _prune(p, post[:-1], newborn)
    lost = float(post[:-1].sum() - post[:-1][keep].sum())
    index = np.full(len(positions) * nc1, -1)
    index[states[keep]] = np.arange(len(keep))
    moved = index[flat]
    kept = moved >= 0
    return StepResult(
        pos=positions[pos_local[keep]],
        code=code[keep],
        posterior=np.append(post[:-1][keep], post[-1] + lost),
        emission=np.append(e_state[keep], e_else),
        scores=sc_pos[pos_local[keep]],
        src=src_row[kept],
        dst=moved[kept],
        weight=(1 - eps) * w[kept],
        jump=eps,
        n_all=n_all,
    )


def _runs(sorted_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct values, index of each element's value) of a sorted array."""
    first = np.empty(len(sorted_ids), bool)
    first[:1] = True
    np.not_equal(sorted_ids[1:], sorted_ids[:-1], out=first[1:])
    return sorted_ids[first], np.cumsum(first) - 1


def _moves(
    filt: SequenceFilter, k: float, extra: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every move of the support's states over ``k`` frames (code transitions joined with the
    chart's kernel): source row, destination (an index into the returned positions),
    destination code, probability; and the positions: every destination the chart offered,
    and ``extra``, sorted."""
    empty = np.zeros(0, np.int64)
    if len(filt.pos) == 0:
        return empty, empty, empty, np.zeros(0), np.unique(extra)
    p, motion = filt.params, filt.motion
    sig = p.sigma * math.sqrt(k)
    upos, src_u = _runs(filt.pos)  # the support is sorted by position
    disp = np.append(motion.v * k, 0.0)  # per column: moving bins, then stopped
    # per column; posed databases: speeds between the bins, in proportion to the speed
    q = p.speed_noise if filt.chart.metric else 0.0
    sigc = np.sqrt(sig * sig + (q * disp) ** 2)
    reach = float(np.max(np.abs(disp) + 3 * sigc))
    nb = filt.chart.neighbours(upos, reach)
    positions, inverse = _distinct(nb.dst, extra)
    local = inverse[: len(nb.dst)]
    ncol, nsrc = len(disp), len(upos)
    # code transitions of each support state (newborn: the born distribution), and the
    # (column, source) kernels they need: once a pace is known, a small share of all of them
    s_idx, c2, prob = motion.transitions(filt.code, int(round(k)), filt.born)
    want = motion.column(c2) * nsrc + src_u[s_idx]
    needed = np.zeros(ncol * nsrc, bool)
    needed[want] = True
    combo = np.flatnonzero(needed)  # sorted by (column, source)
    rank = np.cumsum(needed) - 1  # a needed kernel's row among them
    ccol, csrc = np.divmod(combo, nsrc)
    # each needed kernel over its source's neighbours (they come sorted by source) within 3
    # sigma, normalised over the whole database
    pcount = np.bincount(nb.owner, minlength=nsrc)
    crow, pr = expand_ranges((np.cumsum(pcount) - pcount)[csrc], pcount[csrc])
    col = ccol[crow]
    kern = disp[col] - nb.along[pr]
    hit = np.flatnonzero(np.abs(kern) <= (3 * sigc)[col])
    crow, pr, col, kern = crow[hit], pr[hit], col[hit], kern[hit]
    kern *= kern
    if filt.chart.metric:  # a place order has no offset across the route
        kern += nb.lateral2[pr]
    kern *= (-0.5 / (sigc * sigc))[col]
    np.exp(kern, out=kern)
    count = np.bincount(crow, minlength=len(combo))
    # normalised over the states reached, but never by less than a route with a state every
    # spacing would give: a move off the database's end (or into a gap) is mostly lost to
    # "elsewhere" instead of piling up on the last state
    floor = (0.9 * math.sqrt(2 * math.pi) * sigc)[ccol]
    z = np.maximum(np.bincount(crow, kern, minlength=len(combo)), floor)
    kern /= z[crow]
    start = np.cumsum(count) - count
    mine = rank[want]
    rep, at = expand_ranges(start[mine], count[mine])
    pair = pr[at]
    c2 = c2[rep]
    flip = nb.flip[pair]
    dcode = np.where(flip, motion.mirror(c2), c2) if flip.any() else c2
    return s_idx[rep], local[pair], dcode, prob[rep] * kern[at], positions


def _distinct(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the sorted distinct values of ``a`` and ``b``, the index of each of ``a`` then ``b``
    in them). A stable argsort: the chart's neighbours come in sorted runs, where it costs a
    tenth of ``np.unique``'s hashing."""
    values = np.concatenate([a, b])
    order = np.argsort(values, kind="stable")
    distinct, at = _runs(values[order])
    inverse = np.empty(len(values), np.int64)
    inverse[order] = at
    return distinct, inverse


def _emission(
    p: SequenceParams, obs: Observation, positions: np.ndarray, hubs: Hubs | FarHubs | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """(score, relative emission) of each of the sorted ``positions`` (which hold the frame's
    candidates) and the emission of elsewhere; with ``hubs``, a hub's emission as if its score
    were ``hub_weight`` spreads lower per unit of its sum beyond ``hub_free``."""
    sc = np.full(len(positions), obs.floor)
    at = np.searchsorted(positions, obs.ids)
    sc[at] = obs.scores
    missing = np.ones(len(positions), bool)
    missing[at] = False
    top = float(obs.scores.max())
    if obs.score_of is not None and missing.any():
        sc[missing] = np.minimum(np.asarray(obs.score_of(positions[missing]), np.float64), top)
    temp = p.temperature * obs.spread
    e = np.exp((sc - top) / temp)
    if hubs is not None:
        e = e * np.exp(-p.hub_weight / p.temperature * hubs.excess(positions, p.hub_free))
    return sc, e, math.exp((obs.floor - top) / temp)


def _prune(p: SequenceParams, post: np.ndarray, newborn: np.ndarray) -> np.ndarray:
    """Rows kept: the ``max_states`` most likely tracked states and ``newborn`` newborn ones."""
    if len(post) <= min(p.max_states, p.newborn):
        return np.arange(len(post))
    keep = np.ones(len(post), bool)
    for rows, cap in ((np.flatnonzero(~newborn), p.max_states), (np.flatnonzero(newborn), p.newborn)):
        if len(rows) > cap:
            keep[rows[np.argpartition(-post[rows], cap - 1)[cap:]]] = False
    return np.flatnonzero(keep)


def smooth(steps: list[StepResult]) -> list[np.ndarray]:
    """Forward-backward smoothing: each frame's posterior over its support (+ elsewhere) given
    the whole sequence.

    (A Viterbi path localized fewer Gardens Point night frames than these marginals: its single
    best path sticks to a wrong stretch where the similarities are flat; docs/sequences.md.)
    """
    out: list[np.ndarray] = [np.zeros(0)] * len(steps)
    if not steps:
        return out
    beta = np.ones(len(steps[-1].pos) + 1)
    for t in range(len(steps) - 1, -1, -1):
        s = steps[t]
        g = s.posterior * beta
        out[t] = g / g.sum() if g.sum() > 0 else s.posterior
        if t == 0:
            break
        if s.repeat:  # a wait: the same states, the same message
            continue
        eb = s.emission * beta
        newborn = s.code < 0
        # a jump (or elsewhere) lands on any of the N positions: newborn here, else elsewhere
        uniform = (eb[:-1][newborn].sum() + eb[-1] * (s.n_all - newborn.sum())) / s.n_all
        m = len(steps[t - 1].pos)
        moved = np.bincount(s.src, s.weight * eb[:-1][s.dst], minlength=m)
        wsum = np.bincount(s.src, s.weight, minlength=m)
        b = moved + np.maximum((1 - s.jump) - wsum, 0.0) * eb[-1] + s.jump * uniform
        beta = np.append(b, uniform)
        beta = beta / beta.max() if beta.max() > 0 else np.ones_like(beta)
    return out
