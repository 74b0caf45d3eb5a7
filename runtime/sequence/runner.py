"""Sequence and rig answers for localized queries (``nightloc-run --sequence``, ``--rig``).

The per-image localizations come first (:class:`~nightloc.runtime.localize.localizer.Localizer`, each
keeping its index top-K); this module orders them into sequences (:mod:`.frames`), runs the
sequence model (:mod:`.hmm`) over each and writes its answer into every localization:
``topk_names[0]`` and the pose become the sequence's, and the single-image answer stays in
``single_topk_names`` / ``single_topk_scores``. :class:`StreamLocalizer` is the same model
for a robot that feeds frames one by one.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.errors import NightlocError
from ..core.localization import Localization
from ..core.pose import Pose
from ..core.records import ImageRecord
from .fallback import Decider, decide, decision_json
from .frames import Frame, FrameSequence, split_sequences
from .graph import camera_poses, database_chart
from .hmm import Observation, SequenceFilter, Step, StepResult
from .pace import Fall
from .params import MODES, SequenceParams
from .rig import (
    Coverage,
    Hypotheses,
    Orientation,
    Rig,
    RigParams,
    camera_answers,
    hypotheses,
    support_of,
    vehicle_of,
)

#: a :class:`~nightloc.runtime.localize.localizer.Localizer` (or anything with its ``index`` and ``k``)
Localizer = Any


@dataclass(frozen=True)
class SequenceOptions:
    """What ``--sequence``/``--rig`` ask for: ``mode`` None = each timestamp alone (rig only)."""

    mode: str | None = "online"
    params: SequenceParams = field(default_factory=SequenceParams)
    #: seconds between two frames that start a new sequence (None: never)
    max_gap: float | None = 10.0
    rig: Rig | None = None
    rig_params: RigParams = field(default_factory=RigParams)

    def __post_init__(self) -> None:
        check_sequence_values(self.max_gap, self.params.max_step, self.params.topk)
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"unknown sequence mode {self.mode!r}; expected {' or '.join(MODES)}")
        if self.mode is None and self.rig is None:
            raise ValueError("SequenceOptions needs a mode, a rig or both")

    @property
    def candidates(self) -> int:
        """Database candidates each query must keep for the model."""
        return self.params.topk


def check_sequence_values(max_gap: float | None, max_step: float | None, topk: int | None) -> None:
    """NightlocError for a sequence setting out of range (None: not given), named by its flag:
    the one check of ``--max-gap`` / ``--max-step`` / ``--seq-topk`` and of :class:`SequenceOptions`."""
    given = {"--max-gap": max_gap, "--max-step": max_step, "--seq-topk": topk}
    for flag, value in given.items():
        if value is not None and not (isinstance(value, int) or math.isfinite(value)):
            raise NightlocError(f"{flag} must be a finite number, got {value}")
    if max_gap is not None and max_gap <= 0:
        raise NightlocError(f"--max-gap must be > 0 seconds, got {max_gap}")
    if max_step is not None and not 0 < max_step <= 1000:
        raise NightlocError(f"--max-step must be in (0, 1000] database spacings per frame, got {max_step}")
    if topk is not None and topk < 1:
        raise NightlocError(f"--seq-topk must be >= 1, got {topk}")


@dataclass
class SequenceReport:
    """What the sequence step did, for the run's summary."""

    sequences: int = 0
    frames: int = 0
    changed: int = 0
    #: frames whose sequence evidence was too weak: they kept the single-image answer
    fallbacks: int = 0
    notes: list[str] = field(default_factory=list)

    def line(self, options: SequenceOptions) -> str:
        what = " + ".join(
            x for x in (options.mode and f"sequence {options.mode}", options.rig and "rig") if x
        )
        kept = (
            f"; {self.fallbacks} kept the single-image answer (weak sequence evidence)"
            if options.mode
            else ""
        )
        return (
            f"{what}: {self.frames} frames in {self.sequences} sequences; the answer differs from the "
            f"single-image top-1 for {self.changed}{kept}"
        )


def observation(loc: Localization, vectors: StoredVectors, repeat: bool = False) -> Observation:
    """The sequence model's evidence of one localized query: its top-K and, for predicted
    states outside it, their similarity to the query's descriptor; ``repeat``: a wait."""
    if loc.descriptor is None:
        return Observation(loc.cand_ids, loc.cand_scores, repeat=repeat)
    return Observation(
        loc.cand_ids,
        loc.cand_scores,
        lambda ids: similarity(loc, ids, vectors),
        repeat=repeat,
        descriptor=np.asarray(loc.descriptor),
    )


class StoredVectors:
    """The index's stored descriptors of the ids asked for, the last request kept: offline,
    the contrast asks every observation near a block of answers for that block's scores (one
    set of ids, read up to 300 times)."""

    def __init__(self, index: Any) -> None:
        self.index = index
        self._ids: np.ndarray | None = None
        self._rows = np.zeros((0, 0), np.float32)

    def __call__(self, ids: Sequence[int] | np.ndarray) -> np.ndarray:
        key = np.asarray(ids, np.int64).reshape(-1)
        if self._ids is None or not np.array_equal(key, self._ids):
            self._rows, self._ids = self.index.vectors([int(i) for i in key]), key
        return self._rows


class Waits:
    """Which frames of a sequence repeat the one before (the camera waited): a descriptor
    cosine of at least ``repeat_cos`` with the previous frame's."""

    def __init__(self, params: SequenceParams) -> None:
        self.params = params
        self.before: Localization | None = None

    def reset(self) -> None:
        self.before = None

    def __call__(self, loc: Localization, follows: bool = True) -> bool:
        """Whether ``loc`` repeats the frame before it (``follows``: no frame failed between)."""
        prev, self.before = self.before, loc
        if not follows or prev is None or self.params.repeat_cos >= 1.0:
            return False
        cos = cosine(loc, prev)
        return cos is not None and cos >= self.params.repeat_cos


def cosine(a: Localization, b: Localization) -> float | None:
    """The cosine between two frames' descriptors (None without both)."""
    if a.descriptor is None or b.descriptor is None:
        return None
    x = np.asarray(a.descriptor, np.float64).ravel()
    y = np.asarray(b.descriptor, np.float64).ravel()
    den = float(np.linalg.norm(x) * np.linalg.norm(y))
    return float(x @ y) / den if den > 0 else None


def similarity(
    loc: Localization, ids: Sequence[int] | np.ndarray, vectors: Callable[[Sequence[int]], np.ndarray]
) -> np.ndarray:
    """The query descriptor's inner product with the stored descriptors of ``ids`` (read by
    ``vectors``: an index's ``vectors`` or a :class:`StoredVectors`)."""
    return vectors([int(i) for i in ids]) @ np.asarray(loc.descriptor, np.float32)


def answer(
    loc: Localization,
    records: Sequence[ImageRecord],
    db_id: int,
    score: float,
    pose: Pose | None,
    info: dict[str, Any],
    k: int,
) -> None:
    """Make ``db_id`` the answer of ``loc`` (first of ``topk_names``, its pose), keeping the
    single-image answer in ``single_topk_*``."""
    loc.single_topk_names = list(loc.topk_names)
    loc.single_topk_scores = list(loc.topk_scores)
    ids = [db_id] + [i for i in loc.topk_ids if i != db_id]
    sc = [score] + [s for i, s in zip(loc.topk_ids, loc.topk_scores, strict=True) if i != db_id]
    loc.topk_ids = ids[:k]
    loc.topk_scores = sc[:k]
    loc.topk_names = [records[i].name for i in loc.topk_ids]
    loc.pose = pose
    loc.sequence = info


class SequenceRunner:
    """Runs the sequence model (and/or the rig) over the localized queries of a run."""

    def __init__(self, localizer: Localizer, options: SequenceOptions) -> None:
        self.localizer = localizer
        self.options = options
        self.records: list[ImageRecord] = localizer.index.records
        if options.rig is not None and any(r.pose is None for r in self.records):
            missing = sum(r.pose is None for r in self.records)
            raise NightlocError(
                f"{localizer.index.path}: --rig needs database poses, and {missing} of the index's "
                f"{len(self.records)} images have none"
            )
        rig = options.rig.extrinsics if options.rig is not None else None
        c2w = camera_poses(self.records) if rig is not None else None  # once, for both
        self.chart, self.geometry = database_chart(self.records, options.params, rig, c2w)
        # where the database sees from: a camera that sees nothing from a pose is no evidence
        self.coverage = Coverage(self.records, options.rig_params, c2w) if rig is not None else None

    @functools.cached_property
    def fall(self) -> Fall | None:
        """The database's fall (:mod:`.pace`), read on first use: a single camera's sequence
        online needs it."""
        return Fall.of(self.chart, self.localizer.index.vectors)

    def split(
        self,
        names: Sequence[str],
        listed: bool,
        cameras: Sequence[str] | None = None,
        vehicles: Sequence[str] | None = None,
    ) -> tuple[list[FrameSequence], list[str]]:
        """The sequences of ``names`` (``cameras``, ``vehicles``: as :func:`split_sequences`);
        with a rig, every camera must be one of the rig's."""
        rig = self.options.rig is not None
        seqs, notes = split_sequences(names, listed, self.options.max_gap, rig, cameras, vehicles)
        if self.options.rig is not None:
            for seq in seqs:
                for f in seq.frames:
                    self.options.rig.camera(f.camera, f.name)
        if self.options.mode is not None and self.geometry == "name order":
            notes.append(
                "the index has neither poses nor places: its images are taken as one traversal per "
                "folder, in name order"
            )
        return seqs, notes

    def apply(
        self,
        names: Sequence[str],
        locs: Sequence[Localization | None],
        listed: bool = False,
        split: tuple[list[FrameSequence], list[str]] | None = None,
    ) -> SequenceReport:
        """Order ``names`` into sequences and answer every localized one of ``locs`` (the same
        order; None = the image failed, and the sequence goes on around it). ``split``: what
        :meth:`split` already made of ``names``."""
        seqs, notes = split if split is not None else self.split(names, listed)
        rep = SequenceReport(notes=list(notes))
        for seq in seqs:
            n = self._one(seq, locs, rep)
            rep.sequences += n > 0
            rep.frames += n
        for loc in locs:
            if loc is None or loc.sequence is None:
                continue
            rep.fallbacks += loc.sequence.get("fallback") is not None
            if loc.single_topk_names and loc.topk_names[0] != loc.single_topk_names[0]:
                rep.changed += 1
        return rep

    def _groups(
        self, seq: FrameSequence, locs: Sequence[Localization | None]
    ) -> list[tuple[list[tuple[Frame, Localization]], Step]]:
        """The sequence's localized timestamps (groups of frames) and the step to each."""
        groups = [[(f, locs[f.index]) for f in g if locs[f.index] is not None] for g in seq.groups]
        out: list[tuple[list[tuple[Frame, Localization]], Step]] = []
        prev: tuple[int, float | None] | None = None
        for i, g in enumerate(groups):
            if not g:
                continue
            t = g[0][0].time
            gap = t - prev[1] if prev and t is not None and prev[1] is not None else None
            out.append((g, Step(i - prev[0] if prev else 1, gap)))  # type: ignore[misc]
            prev = (i, t)
        return out

    def _one(self, seq: FrameSequence, locs: Sequence[Localization | None], rep: SequenceReport) -> int:
        steps = self._groups(seq, locs)
        if not steps:
            return 0
        frames = sum(len(g) for g, _ in steps)
        base = {"id": seq.id, "order": seq.order}
        if self.options.mode is not None and len(steps) == 1 and self.options.rig is None:
            rep.notes.append(f"sequence {seq.id} has one image: it keeps its single-image answer")
            return frames
        orient = Orientation(self.options.rig_params.window)  # which way the car drives
        if self.options.mode is None:  # the rig alone: each timestamp's own answer (its way: the vote)
            for g, _ in steps:
                t0 = time.perf_counter()
                hyp, obs = self._rig_obs(g, orient)
                self._write(g, int(obs.ids[0]), float(obs.scores[0]), hyp, base, time.perf_counter() - t0)
            return frames
        params = self.options.params
        filt = SequenceFilter(self.chart, params, online=self.options.mode == "online")
        results: list[StepResult] = []
        observations: list[Observation] = []
        hyps: list[Any] = []
        spent: list[float] = []
        waits: defaultdict[str, Waits] = defaultdict(functools.partial(Waits, params))  # per camera
        vectors = StoredVectors(self.localizer.index) if self.options.rig is None else None
        mode = self.options.mode
        for g, step in steps:
            t0 = time.perf_counter()
            # a wait: every camera of the timestamp repeats its frame before (each one's is kept)
            repeat = all([waits[f.camera](loc, step.frames == 1) for f, loc in g])
            hyp, obs = (
                self._rig_obs(g, orient, repeat)
                if self.options.rig is not None
                else (None, observation(g[0][1], vectors, repeat))  # type: ignore[arg-type]
            )
            if mode == "online":
                results.append(filt.step(obs, step))
            observations.append(obs)
            hyps.append(hyp)
            spent.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        if mode == "offline":  # smoothing's forward pass: its hubs are read from the whole sequence
            results = filt.forward_pass(observations, [s for _, s in steps])
        if self.options.rig is not None:  # the rig's support is a mean over its cameras
            params = dataclasses.replace(params, max_deficit=params.rig_max_deficit)
        paced = mode == "online" and self.options.rig is None and params.pace_ratio > 0
        decisions = decide(self.chart, params, results, observations, mode, self.fall if paced else None)
        extra = (time.perf_counter() - t0) / len(results)
        for pos, ((g, _), d, hyp, dt) in enumerate(zip(steps, decisions, hyps, spent, strict=True)):
            info = {**base, "index": pos, "mode": mode, **decision_json(d)}
            score = own_score(g[0][1], d.db_id, self.localizer) if hyp is None else _rig_support(hyp, d.db_id)
            self._write(g, d.db_id, score, hyp, info, dt + extra)
        return frames

    def _rig_obs(
        self, group: list[tuple[Frame, Localization]], orient: Orientation, repeat: bool = False
    ) -> tuple[Hypotheses, Observation]:
        assert self.options.rig is not None
        cands = {f.camera: (loc.cand_ids, loc.cand_scores) for f, loc in group}
        rig, rp = self.options.rig, self.options.rig_params
        hyp = orient(hypotheses(cands, self.records, rig, rp, self.coverage))
        ids, support, _ = hyp.per_state()
        scale = float(np.mean([np.std(loc.cand_scores) for _, loc in group]))
        return hyp, Observation(
            ids,
            support,
            lambda j: support_of(hyp, j, self.records, rig, rp, self.coverage),
            scale=scale,
            repeat=repeat,
        )

    def _write(
        self,
        group: list[tuple[Frame, Localization]],
        db_id: int,
        score: float,
        hyp: Hypotheses | None,
        info: dict[str, Any],
        seconds: float,
    ) -> None:
        """Make ``db_id`` the answer of the group's localizations (a rig: the vehicle's, each
        camera's pose through its extrinsics); ``seconds``: the sequence step's time."""
        per = seconds / len(group)
        k = self.localizer.k
        if hyp is None:
            loc = group[0][1]
            answer(loc, self.records, db_id, score, self.records[db_id].pose, info, k)
            loc.timings["sequence"] = per
            return
        rig = self.options.rig
        assert rig is not None
        vehicle = vehicle_of(hyp, db_id, self.records, rig)
        cams = camera_answers(hyp, vehicle, rig, [f.camera for f, _ in group], self.options.rig_params)
        # turned: the last timestamps say the car drives the database's route the other way
        rig_info = {
            **info,
            "rig_support": score,
            "rig_cameras": len(group),
            "rig_turned": bool(hyp.parts),
        }
        for f, loc in group:
            pose, j, s = cams[f.camera]
            own = s if math.isfinite(s) else own_score(loc, j, self.localizer)
            answer(loc, self.records, j, own, pose, rig_info, k)
            loc.timings["sequence"] = per


def _rig_support(hyp: Hypotheses, db_id: int) -> float:
    mine = np.flatnonzero(hyp.ids == db_id)
    return float(hyp.support[mine].max()) if len(mine) else 0.0


def own_score(loc: Localization, db_id: int, localizer: Localizer) -> float:
    """The query's similarity to database image ``db_id`` (from its top-K, else computed)."""
    hit = np.flatnonzero(loc.cand_ids == db_id)
    if len(hit):
        return float(loc.cand_scores[hit[0]])
    if loc.descriptor is None:
        return float("nan")
    return float(similarity(loc, [db_id], localizer.index.vectors)[0])


class StreamLocalizer:
    """Online sequence localization for a robot that feeds frames one by one.

    ``push(image, timestamp=...)`` localizes a frame and returns its sequence answer, which
    uses only the frames pushed before it (with the same fallback as ``--sequence online``);
    ``skip()`` counts a frame that could not be used; ``reset()`` starts a new sequence (also
    done on a time gap over ``max_gap``). Timestamps are seconds, finite and increasing.
    """

    def __init__(
        self,
        localizer: Localizer,
        condition: str,
        params: SequenceParams | None = None,
        max_gap: float | None = 10.0,
    ) -> None:
        self.localizer = localizer
        self.condition = condition
        self.options = SequenceOptions("online", params or SequenceParams(), max_gap)
        self.chart, _ = database_chart(localizer.index.records, self.options.params)
        self.filter = SequenceFilter(self.chart, self.options.params)
        fall = Fall.of(self.chart, localizer.index.vectors) if self.options.params.pace_ratio > 0 else None
        self.decider = Decider(self.chart, self.options.params, fall)
        self._last: float | None = None
        self._frames = 0
        self._index = 0
        self.waits = Waits(self.options.params)
        self.vectors = StoredVectors(localizer.index)

    def reset(self) -> None:
        """Start a new sequence."""
        self.filter.reset()
        self.decider.reset()
        self._last, self._frames, self._index = None, 0, 0
        self.waits.reset()

    def skip(self) -> None:
        """Count a frame that could not be used (the next step is one frame longer)."""
        self._frames += 1

    def push(
        self,
        image: np.ndarray | str | os.PathLike,
        timestamp: float | None = None,
        name: str | None = None,
        stopped: bool | None = None,
    ) -> Localization:
        """Localize one frame and answer it from the frames pushed so far. ``stopped``: what
        the robot's odometry says (True: the frame is a wait, its answer the last one's; False:
        it moved); None: a wait when the frame repeats the one before."""
        label = name or (str(image) if isinstance(image, (str, os.PathLike)) else "frame")
        if stopped is not None and not isinstance(stopped, (bool, np.bool_)):
            raise NightlocError(f"{label}: stopped must be True, False or None, got {stopped!r}")
        gap = self._gap(timestamp, label)
        loc = self.localizer.localize(image, self.condition, name=name, candidates=self.options.candidates)
        if gap is not None and self.options.max_gap is not None and gap > self.options.max_gap:
            self.reset()
            gap = None
        t0 = time.perf_counter()
        repeat = self.waits(loc, self._frames == 0)
        obs = observation(loc, self.vectors, repeat if stopped is None else bool(stopped))
        res = self.filter.step(obs, Step(self._frames + 1, gap))
        d = self.decider.online(res, obs)
        info = {"id": "stream", "index": self._index, "mode": "online", "order": "pushed", **decision_json(d)}
        recs = self.localizer.index.records
        score = own_score(loc, d.db_id, self.localizer)
        answer(loc, recs, d.db_id, score, recs[d.db_id].pose, info, self.localizer.k)
        loc.timings["sequence"] = time.perf_counter() - t0
        self._last = timestamp if timestamp is not None else self._last
        self._frames, self._index = 0, self._index + 1
        return loc

    def _gap(self, timestamp: float | None, label: str) -> float | None:
        """Seconds since the previous frame (None without timestamps); bad ones are errors."""
        if timestamp is None:
            return None
        if isinstance(timestamp, bool) or not isinstance(timestamp, (int, float, np.integer, np.floating)):
            raise NightlocError(f"{label}: timestamp must be a number of seconds, got {timestamp!r}")
        if not math.isfinite(float(timestamp)):
            raise NightlocError(f"{label}: timestamp must be a finite number of seconds, got {timestamp}")
        if self._last is None:
            return None
        gap = float(timestamp) - self._last
        if gap < 0:
            raise NightlocError(
                f"{label}: timestamp {timestamp} is before the previous frame's ({self._last}); "
                "call reset() to start a new sequence"
            )
        return gap
