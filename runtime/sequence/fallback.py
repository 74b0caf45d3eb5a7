"""Which answer a frame gets: the sequence's, or (where the sequence's evidence is weak) the
single-image top-1 (:class:`Decider`), and the facts of that choice for the JSONL."""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .hmm import Chart, Observation, StepResult, smooth
from .pace import Fall, PaceWatch
from .params import SequenceParams


@dataclass(frozen=True)
class Decision:
    """One frame's answer: the database id, its posterior, and where it came from."""

    db_id: int
    posterior: float
    #: share of the window's frames whose sequence answer retrieval confirmed
    support: float
    #: None: the sequence's answer; "single": the single-image top-1 (the sequence was weak)
    fallback: str | None
    speed: float | None
    #: the frame repeated the one before (the camera waited): the answer carried over
    wait: bool = False
    #: offline: how much better (in spreads) the sequence's answer matches this frame than the
    #: sequence's frames further away (:func:`contrasts`; None: not measured)
    contrast: float | None = None
    #: online, a slow track: the stream's fall over the fall the database shows at the track's
    #: speed (:mod:`.pace`; None: not measured)
    pace: float | None = None


def confirmed(chart: Chart, db_id: int, candidates: np.ndarray, spacings: float) -> bool:
    """Whether ``db_id`` lies within ``spacings`` of one of the retrieved ``candidates``."""
    return bool(np.any(chart.close(np.full(len(candidates), db_id), candidates, spacings)))


class Decider:
    """Which answer to trust, frame by frame: the sequence's most likely position while
    retrieval keeps confirming the sequence's answers (a share ``confirm_online`` of the last
    ``window`` frames online; ``confirm_offline`` of the ``window`` frames on either side
    offline) and it scores at most ``max_deficit`` spreads below the top-1 (``rig_max_deficit``
    with a rig; a posed database also needs ``min_posterior``), else the single-image top-1.
    Where both agree (within ``agree`` spacings), a posed database answers with the single
    image's match (the best pose of that place), a place set with the sequence's place. Online,
    an answer that stays on one image for over ``held_frames`` times the frames the track's
    speed needs per spacing is a hub holding the track: the single-image top-1 stands; and with
    the database's ``fall`` (:mod:`.pace`), so does it where a slow track (at most
    ``pace_speed`` spacings per frame) has a stream that falls under ``pace_ratio`` of what the
    database shows at that speed: a camera that creeps sees much the same in consecutive
    frames, one that sees a new place in every frame does not. Offline,
    the answer must also stand out in its own frame (:func:`contrasts`, ``contrast``). A wait
    (a repeated frame) keeps the answer of the frame before it."""

    def __init__(self, chart: Chart, params: SequenceParams, fall: Fall | None = None) -> None:
        self.chart, self.params, self.fall = chart, params, fall
        self.recent: deque[bool] = deque(maxlen=params.window)
        self.last, self.run = -1, 0  # the latest sequence answer and for how many frames
        self.previous: Decision | None = None
        self.watch = PaceWatch(params.window)

    def reset(self) -> None:
        self.recent.clear()
        self.last, self.run = -1, 0
        self.previous = None
        self.watch.reset()

    def best(
        self, res: StepResult, obs: Observation, post: np.ndarray | None = None
    ) -> tuple[int, float, float, bool]:
        """(sequence answer, its posterior, its score, whether retrieval confirms it)."""
        j, m, score = res.best(post)
        return j, m, score, confirmed(self.chart, j, obs.ids[: self.confirming(j)], self.params.agree)

    def confirming(self, j: int) -> int:
        """Retrieved candidates that may confirm an answer at ``j``: ``confirm_top``, fewer in a
        small database, where they would cover half of it by chance."""
        p = self.params
        return max(1, min(p.confirm_top, int(0.5 * self.chart.same_way(j) / (2 * p.agree + 1))))

    def online(self, res: StepResult, obs: Observation) -> Decision:
        """The answer of the newest frame, from the frames so far (a wait keeps the last one)."""
        if res.repeat and self.previous is not None:
            return dataclasses.replace(self.previous, wait=True)
        j, m, score, ok = self.best(res, obs)
        self.recent.append(ok)
        self.run = self.run + 1 if j == self.last else 1
        self.last = j
        support = sum(self.recent) / len(self.recent)
        if obs.descriptor is not None and self.fall is not None:
            self.watch.push(obs.descriptor)
        self.previous = self._choose(
            res, obs, j, m, score, support, self.params.confirm_online, run=self.run, online=True
        )
        return self.previous

    def offline(self, results: Sequence[StepResult], observations: Sequence[Observation]) -> list[Decision]:
        """Every frame's answer given the whole sequence (forward-backward posteriors); a wait
        takes the answer of the frame it repeats, and the windows count the other frames."""
        posts = smooth(list(results))
        moved = [t for t, r in enumerate(results) if not r.repeat]  # the first frame never is
        best = [self.best(results[t], observations[t], posts[t]) for t in moved]
        ok = np.array([b[3] for b in best], float)
        w = self.params.window
        contrast = contrasts([observations[t] for t in moved], moved, [b[0] for b in best], self.params)
        own = [
            self._choose(
                results[t],
                observations[t],
                j,
                m,
                score,
                float(ok[max(0, i - w + 1) : i + w].mean()),
                self.params.confirm_offline,
                posts[t],
                contrast=contrast[i],
            )
            for i, (t, (j, m, score, _)) in enumerate(zip(moved, best, strict=True))
        ]
        mine = dict(zip(moved, own, strict=True))
        out: list[Decision] = []
        for t in range(len(results)):
            out.append(mine[t] if t in mine else dataclasses.replace(out[-1], wait=True))
        return out

    def _choose(
        self,
        res: StepResult,
        obs: Observation,
        j: int,
        m: float,
        score: float,
        support: float,
        need: float,
        post: np.ndarray | None = None,
        run: int = 1,
        contrast: float | None = None,
        online: bool = False,
    ) -> Decision:
        """The decision (``run``: online, the frames the sequence's answer has stayed on ``j``;
        ``contrast``: offline, how much the answer stands out in this frame; ``online``: the
        stream's recent frames are in ``self.watch``)."""
        single = int(obs.ids[0])
        p = self.params
        speed = res.speed(j, p.velocities, post)
        agrees = confirmed(self.chart, j, obs.ids[:1], p.agree)
        if agrees and self.chart.metric:  # a posed database: the best-matching image of that place
            return Decision(single, m, support, None, speed, contrast=contrast)
        deficit = (float(obs.scores[0]) - score) / obs.spread  # in spreads below the top-1
        diffuse = self.chart.metric and m < p.min_posterior  # posed: spread over many images
        # online: a moving track whose answer stays on one image far longer than its speed allows
        # is held by a hub (an image that matches many frames a little), not following the route
        moving = speed is not None and speed != 0.0
        held = moving and p.held_frames > 0 and run > max(3.0, p.held_frames / abs(speed))  # type: ignore[arg-type]
        # online: a slow track whose stream changes as if it saw a new place in every frame
        pace = self._pace(speed) if moving and online else None
        creeps = p.pace_ratio > 0 and pace is not None and pace < p.pace_ratio
        # offline: an image that matches this frame no better than the sequence's other frames is
        # a hub (it matches every frame a little), not the place this frame saw
        common = contrast is not None and contrast < p.contrast
        weak = diffuse or common or creeps or support < need or deficit > p.max_deficit
        if not held and (agrees or not weak):
            # at the sequence's place, the best-scoring retrieved image (within ``snap``)
            near = obs.ids[self.chart.close(np.full(len(obs.ids), j), obs.ids, p.snap)] if p.snap else []
            return Decision(
                int(near[0]) if len(near) else j, m, support, None, speed, contrast=contrast, pace=pace
            )
        ids, mass = res.marginal(post)
        at = np.flatnonzero(ids == single)
        mass_at = float(mass[at[0]]) if len(at) else 0.0
        return Decision(single, mass_at, support, "single", None, contrast=contrast, pace=pace)

    def _pace(self, speed: float | None) -> float | None:
        """A slow track's stream fall over the database's at its speed (None: not slow, or
        either unknown)."""
        if self.fall is None or speed is None or abs(speed) > self.params.pace_speed:
            return None
        return self.watch.ratio(self.fall, speed)


def contrasts(
    observations: Sequence[Observation], frames: Sequence[int], answers: Sequence[int], params: SequenceParams
) -> list[float | None]:
    """How much each frame's answer stands out in that frame: its score there minus its median
    score in the frames more than ``contrast_gap`` frames away (in the sequence's positions,
    waits counted) and at most ``contrast_horizon`` observations away (waits not counted), each
    score in its frame's own units (minus the mean of the frame's candidates, over their spread,
    so a frame that matches everything a little more counts the same). A place is seen for a
    few frames; an image that matches every frame a little (a hub) scores no better in its
    frame than elsewhere. None where the scores cannot be read back or fewer than
    ``contrast_min`` frames lie that far away. ``frames``: each observation's position in the
    sequence. The scores are read for a block of ``contrast_horizon`` observations' answers at a
    time, from the observations within reach of the block: the cost per frame is bounded."""
    out: list[float | None] = [None] * len(observations)
    if not observations or any(o.score_of is None for o in observations):
        return out
    at = np.asarray(frames)
    wanted = np.asarray(answers, np.int64)
    h = params.contrast_horizon
    for start in range(0, len(at), h):
        block = slice(start, min(start + h, len(at)))
        lo, hi = max(0, block.start - h), min(len(at), block.stop + h)
        ids = np.unique(wanted[block])
        z = np.array(
            [
                (np.asarray(o.score_of(ids), np.float64) - o.scores.mean()) / o.spread  # type: ignore[misc]
                for o in observations[lo:hi]
            ]
        )
        reach, rank = at[lo:hi], np.arange(lo, hi)
        for i in range(block.start, block.stop):
            far = (np.abs(reach - at[i]) > params.contrast_gap) & (np.abs(rank - i) <= h)
            if far.sum() >= params.contrast_min:
                c = int(np.searchsorted(ids, wanted[i]))
                out[i] = float(z[i - lo, c] - np.median(z[far, c]))
    return out


def decide(
    chart: Chart,
    params: SequenceParams,
    results: Sequence[StepResult],
    observations: Sequence[Observation],
    mode: str,
    fall: Fall | None = None,
) -> list[Decision]:
    """Every frame's answer of one sequence (see :class:`Decider`)."""
    d = Decider(chart, params, fall)
    if mode == "offline":
        return d.offline(results, observations)
    return [d.online(r, o) for r, o in zip(results, observations, strict=True)]


def decision_json(d: Decision) -> dict[str, Any]:
    """A decision's facts for the JSONL's ``sequence`` object."""
    return {
        "posterior": d.posterior,
        "support": d.support,
        "fallback": d.fallback,
        "speed": d.speed,
        "wait": d.wait,
        "contrast": d.contrast,
        "pace": d.pace,
    }
