"""Sequence localization: the HMM, its graphs, frame ordering, rigs, and nightloc-run --sequence/--rig."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.cli.index import cli as index_cli
from nightloc.runtime.cli.run import cli as run_cli
from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.sequence.fallback import Decider, contrasts, decide
from nightloc.runtime.sequence.frames import natural_key, split_sequences, timestamp
from nightloc.runtime.sequence.graph import OrderChart, PoseChart, database_chart
from nightloc.runtime.sequence.hmm import Motion, Observation, SequenceFilter, Step, StepResult, smooth
from nightloc.runtime.sequence.pace import Fall, PaceWatch
from nightloc.runtime.sequence.params import SequenceParams
from nightloc.runtime.sequence.rig import (
    Coverage,
    Orientation,
    Rig,
    RigParams,
    camera_answers,
    hypotheses,
    support_of,
    vehicle_of,
)


# -- the model ---------------------------------------------------------------------------------
def test_order_chart_offsets_are_in_database_spacings():
    ch = OrderChart([100, 102, 104, 106, 108, 120])  # a place set at every 2nd place, a gap
    assert ch.unit == 2.0
    nb = ch.neighbours(np.array([1]), 2.0)
    assert sorted(zip(nb.dst.tolist(), nb.along.tolist(), strict=True)) == [
        (0, -1.0),
        (1, 0.0),
        (2, 1.0),
        (3, 2.0),
    ]
    assert ch.close(np.array([0, 0]), np.array([1, 3]), 1.5).tolist() == [True, False]


def test_pose_chart_spacing_route_direction_and_heading():
    x = np.arange(0, 30, 2.5)
    centres = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    forward = np.tile([1.0, 0, 0], (len(x), 1))
    # a second camera at the same places looking sideways: never a neighbour of the first
    ch = PoseChart(np.vstack([centres, centres]), np.vstack([forward, np.tile([0, 1.0, 0], (len(x), 1))]))
    assert ch.unit == pytest.approx(2.5)
    assert abs(ch.tangent(np.array([3]))[0] @ [1, 0, 0]) == pytest.approx(1.0)
    nb = ch.neighbours(np.array([3]), 2.0)
    assert set(nb.dst.tolist()) == {1, 2, 3, 4, 5} and np.allclose(sorted(nb.along), [-2, -1, 0, 1, 2])
    side = ch.neighbours(np.array([len(x) + 3]), 2.0)
    assert set(side.dst.tolist()) <= set(range(len(x), 2 * len(x)))


def test_motion_chain_keeps_speed_and_stops_keep_it():
    p = SequenceParams()
    m = Motion(p)
    c = m.matrix(1)
    assert np.allclose(c.sum(axis=1), 1.0)
    b = int(np.flatnonzero(np.isclose(p.velocities, 1.0))[0])
    assert c[b, b] > 0.98 and c[b, m.bins + b] == pytest.approx(p.stop * (1 - 0), rel=0.1)
    assert c[m.bins + b, b] == pytest.approx(1 - p.stay) and c[m.bins + b, m.bins + b] == pytest.approx(
        p.stay
    )
    assert p.velocities[m.mirror(np.array([b]))[0]] == pytest.approx(-1.0)


def _walk(speed: float, n_db=240, n_frames=60, seed=0):
    """A walk at ``speed`` database frames per frame (negative: backward) through flat, noisy
    evidence: the true state is often not the top-1, and a decoy elsewhere often beats it."""
    rng = np.random.default_rng(seed)
    start = 40 if speed > 0 else n_db - 40
    true = np.round(start + speed * np.arange(n_frames)).astype(int)
    obs = []
    for t in true:
        s = rng.normal(0.5, 0.03, n_db)
        s[t] += 0.08
        s[rng.integers(0, n_db, 3)] += 0.1
        ids = np.argsort(-s)[:30]
        obs.append(Observation(ids, s[ids], lambda j, s=s: s[j]))
    return true, obs


@pytest.mark.parametrize("speed", [1.0, -1.0, 2.0, 0.5, -3.0])
def test_filter_and_smoother_follow_walks_either_way_at_any_speed(speed):
    true, obs = _walk(speed)
    p = SequenceParams()
    chart = OrderChart(np.arange(240))
    single = np.mean([abs(o.ids[0] - t) <= 1 for o, t in zip(obs, true, strict=True)])
    f = SequenceFilter(chart, p)
    steps = [f.step(o) for o in obs]
    online = np.mean([abs(s.best()[0] - t) <= 1 for s, t in zip(steps, true, strict=True)])
    posts = smooth(steps)
    offline = np.mean([abs(s.best(q)[0] - t) <= 1 for s, q, t in zip(steps, posts, true, strict=True)])
    assert single < 0.3 and online > single + 0.5 and offline >= online - 0.05, (single, online, offline)
    # the state carries the walk's direction and speed
    j = steps[-1].best()[0]
    assert steps[-1].speed(j, p.velocities) == pytest.approx(speed, rel=0.3)


def test_a_repeated_frame_is_a_wait_that_keeps_the_belief_and_the_walks_pace():
    """Every frame of a walk shown twice, the copies flagged as repeats: the filter's and the
    smoother's answers are the walk's own, each twice, and the speed stays one spacing per
    frame of motion. Unflagged, the same frames are a walk at half the pace."""
    true, obs = _walk(1.0, seed=5)
    chart = OrderChart(np.arange(240))
    p = SequenceParams()
    ref = SequenceFilter(chart, p)
    steps = [ref.step(o) for o in obs]
    twice = [x for o in obs for x in (o, Observation(o.ids, o.scores, o.score_of, repeat=True))]
    f = SequenceFilter(chart, p)
    waits = [f.step(o) for o in twice]
    assert [s.repeat for s in waits] == [False, True] * len(obs)
    assert [s.best() for s in waits] == [s.best() for s in steps for _ in range(2)]
    ref_post, wait_post = smooth(steps), smooth(waits)
    for t, s in enumerate(steps):
        for u in (2 * t, 2 * t + 1):
            assert waits[u].best(wait_post[u]) == s.best(ref_post[t])
    j = waits[-1].best()[0]
    assert waits[-1].speed(j, p.velocities) == pytest.approx(1.0)
    plain = SequenceFilter(chart, p)
    halves = [plain.step(Observation(o.ids, o.scores, o.score_of)) for o in twice]
    assert halves[-1].speed(halves[-1].best()[0], p.velocities) == pytest.approx(0.5, rel=0.3)
    # the decisions: a wait keeps the frame's answer and says so
    online = decide(chart, p, waits, twice, "online")
    offline = decide(chart, p, waits, twice, "offline")
    for got in (online, offline):
        assert [d.wait for d in got] == [False, True] * len(obs)
        assert all(got[u].db_id == got[u - 1].db_id for u in range(1, len(got), 2))
    assert [d.db_id for d in offline[::2]] == [d.db_id for d in decide(chart, p, steps, obs, "offline")]


def _walk_with_a_hub(seed: int, true: np.ndarray, place: float, hub: float) -> list[Observation]:
    """Frames of a walk over 240 images in order: scores of noise 0.03 around 0.5, the true
    place ``place`` above it and image 150 (a hub) ``hub`` above it in every frame; top-30."""
    rng = np.random.default_rng(seed)
    obs = []
    for t in true:
        s = rng.normal(0.5, 0.03, 240)
        s[t] += place
        s[150] += hub
        ids = np.argsort(-s)[:30]
        obs.append(Observation(ids, s[ids], lambda j, s=s: s[j]))
    return obs


def test_online_an_image_retrieved_wherever_the_walk_is_is_a_hub_and_discounted():
    """A hub (one image that scores as well as the true place in every frame of a walk) holds
    the online filter's answer; discounted by how strongly it was retrieved in the frames so
    far, the walk wins back most of the frames where the hub held it. Without hub sums (an
    offline filter before it has seen its sequence) it is the plain model."""
    gains = []
    for seed in range(4):
        true = 40 + np.arange(60)
        obs = _walk_with_a_hub(seed, true, place=0.08, hub=0.08)
        share = {}
        for w in (0.0, SequenceParams().hub_weight):
            f = SequenceFilter(OrderChart(np.arange(240)), SequenceParams(hub_weight=w))
            share[w] = np.mean([abs(f.step(o).best()[0] - t) <= 1 for o, t in zip(obs, true, strict=True)])
        plain = SequenceFilter(OrderChart(np.arange(240)), SequenceParams(), online=False)
        off = np.mean([abs(plain.step(o).best()[0] - t) <= 1 for o, t in zip(obs, true, strict=True)])
        assert share[w] >= share[0.0] and off == share[0.0], (seed, share, off)
        gains.append(share[w] - share[0.0])
    assert np.mean(gains) >= 0.2, gains  # measured: +0.65, +0.67, 0 (no hold), 0


def test_hub_sums_add_each_frames_scores_above_its_floor_and_decay_per_frame():
    from nightloc.runtime.sequence.hubs import Hubs

    h = Hubs(0.5, 12)
    assert h.excess(np.array([1, 3]), 0.0).tolist() == [0.0, 0.0]
    # scores 0.9 / 0.8 / 0.7 / 0.6: spread sqrt(0.0125), floor 0.6; image 7 listed twice counts
    # its best score once
    obs = Observation(np.array([7, 3, 7, 5]), np.array([0.9, 0.8, 0.7, 0.6]))
    z7, z3 = 0.3 / obs.spread, 0.2 / obs.spread
    for _ in range(3):
        h.add(obs)
    h.add(Observation(np.array([9, 5]), np.array([0.7, 0.5])))  # spread 0.1: 2 spreads above
    now = h.now(np.array([3, 7, 9, 5, 11]))
    assert now == pytest.approx([z3 * 0.875, z7 * 0.875, 2.0, 0.0, 0.0])
    assert h.excess(np.array([1, 9, 7]), 1.5).tolist() == pytest.approx([0.0, 0.5, z7 * 0.875 - 1.5])


def test_far_hub_sums_count_the_frames_beyond_the_gap_on_both_sides():
    """Offline, a frame's hub sum counts the frames more than ``gap`` away, before and after,
    decayed by their distance beyond the gap; the frames near it do not count."""
    from nightloc.runtime.sequence.hubs import FarHubs

    # scores 0.9 / 0.7: spread 0.1, floor 0.7: the best image is 2 spreads above the floor
    obs = [Observation(np.array([7, 3]), np.array([0.9, 0.7])) for _ in range(6)]
    obs[3] = Observation(np.array([5, 7]), np.array([0.9, 0.7]))
    h = FarHubs(obs, 0.5, 1)
    # frame 0: frames 2..5 count, weights 1, 0.5, 0.25, 0.125; frame 3 gives image 5 its 2
    assert h.sums(np.array([7, 5, 3])) == pytest.approx([2 + 0.5 + 0.25, 1.0, 0.0])
    assert h.excess(np.array([7, 5]), 1.0) == pytest.approx([1.75, 0.0])
    h.add(obs[0])
    h.add(obs[1])
    # frame 2: frame 0 (weight 1) and frames 4, 5 (1, 0.5); frames 1 and 3 lie within the gap;
    # a position listed twice reads the same sum
    assert h.sums(np.array([7, 7, 5, 11])) == pytest.approx([5.0, 5.0, 0.0, 0.0])
    assert FarHubs(obs, 0.5, 6).sums(np.array([7])).tolist() == [0.0]  # every frame is near


def test_far_hub_sums_leave_out_the_frames_beyond_their_reach():
    """A frame's far sum reads only the frames whose weight is at least :data:`TAIL`: a long
    log costs the same per frame as a short one."""
    from nightloc.runtime.sequence.hubs import TAIL, FarHubs

    o = Observation(np.array([1, 2]), np.array([0.9, 0.7]))
    h = FarHubs([o] * 40, 0.5, 2)
    assert h.reach == 10 and 0.5 ** (h.reach - 1) >= TAIL > 0.5**h.reach
    # frame 0: frames 3..12 count (weights 1 .. 0.5^9), frames 13..39 not
    assert h.sums(np.array([1]))[0] == pytest.approx(2 * sum(0.5**k for k in range(10)))
    for _ in range(20):
        h.add(o)
    # frame 20: 10 frames on either side beyond the gap
    assert h.sums(np.array([1]))[0] == pytest.approx(4 * sum(0.5**k for k in range(10)))


def test_offline_a_hub_stronger_than_the_place_holds_plain_smoothing_and_far_hubs_free_it():
    """An image that scores above the true place in every frame of a walk takes the smoothed
    answer of the plain model in every frame; discounted by how strongly it was retrieved in
    the frames away from each one (:class:`FarHubs`), the walk's places win: a place is
    retrieved strongly only in the few frames near it."""
    chart = OrderChart(np.arange(240))
    right = {False: [], True: []}
    for seed in range(4):
        true = 40 + np.arange(60)
        obs = _walk_with_a_hub(seed, true, place=0.06, hub=0.08)
        for far in (False, True):
            f = SequenceFilter(chart, SequenceParams(), online=False)
            if far:
                f.see(obs)
            steps = [f.step(o) for o in obs]
            right[far].append(
                np.mean(
                    [abs(s.best(p)[0] - t) <= 1 for s, p, t in zip(steps, smooth(steps), true, strict=True)]
                )
            )
    # measured: plain 0, 0, 0, 0; far hubs 0.98, 0.92, 1.0, 1.0
    assert max(right[False]) <= 0.1 and min(right[True]) >= 0.8, right


def test_a_wait_is_a_descriptor_within_repeat_cos_of_the_frame_before():
    from nightloc.runtime.core.localization import Localization
    from nightloc.runtime.sequence.runner import Waits

    rng = np.random.default_rng(0)
    a = rng.normal(size=64)
    loc = lambda d: Localization(name="q", pose=None, topk_names=[], topk_scores=[], timings={}, descriptor=d)  # noqa: E731
    near = a + 0.02 * np.linalg.norm(a) / 8 * rng.normal(size=64)  # cosine about 0.9998
    far = a + 0.3 * np.linalg.norm(a) / 8 * rng.normal(size=64)  # about 0.95
    w = Waits(SequenceParams())
    got = [w(loc(d)) for d in (a, near, far, far)]
    assert got == [False, True, False, True]  # the first frame has none before it
    assert not w(loc(far), follows=False)  # a frame failed in between
    assert not w(loc(None)) and not w(loc(a))  # no descriptor: no wait, and none to compare with
    w.reset()
    assert not w(loc(a))
    off = Waits(SequenceParams(repeat_cos=1.0))  # 1: off
    assert [off(loc(a)), off(loc(a))] == [False, False]
    with pytest.raises(ValueError, match="repeat_cos"):
        SequenceParams(repeat_cos=0.0)


def test_online_answer_of_a_frame_ignores_later_frames():
    true, obs = _walk(1.0, seed=3)
    p = SequenceParams()
    a = SequenceFilter(OrderChart(np.arange(240)), p)
    b = SequenceFilter(OrderChart(np.arange(240)), p)
    rng = np.random.default_rng(9)
    first = [a.step(o).best() for o in obs]
    junk = [Observation(rng.integers(0, 240, 30), np.sort(rng.uniform(0, 1, 30))[::-1]) for _ in obs[30:]]
    second = [b.step(o).best() for o in obs[:30] + junk]
    assert first[:30] == second[:30] and first[30:] != second[30:]


def test_a_walk_off_the_database_end_does_not_pile_up_on_the_last_state():
    p = SequenceParams()
    chart = OrderChart(np.arange(50))
    f = SequenceFilter(chart, p)
    rng = np.random.default_rng(0)
    for t in range(30, 50):  # a clear forward walk to the end
        s = rng.normal(0.5, 0.01, 50)
        s[t] += 0.2
        ids = np.argsort(-s)[:20]
        f.step(Observation(ids, s[ids], lambda j, s=s: s[j]))
    flat = [f.step(Observation(np.arange(20), np.full(20, 0.5))) for _ in range(5)]  # beyond the end
    assert flat[-1].marginal()[1][flat[-1].marginal()[0] == 49].sum() < 0.5


def test_timestamps_turn_gaps_into_frames():
    f = SequenceFilter(OrderChart(np.arange(10)), SequenceParams())
    assert f.frames_of(Step(1, 1.0)) == 1.0 and f.frames_of(Step(1, 1.0)) == 1.0
    assert f.frames_of(Step(1, 2.0)) == pytest.approx(2.0)  # a dropped frame: two frames
    assert f.frames_of(Step(3, None)) == 3.0


def test_observation_and_params_are_checked():
    with pytest.raises(ValueError, match="at least one candidate"):
        Observation(np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="finite"):
        Observation([1, 2], [0.5, np.nan])
    with pytest.raises(ValueError, match="temperature"):
        SequenceParams(temperature=0)
    with pytest.raises(ValueError, match="max_step"):
        SequenceParams(max_step=float("nan"))
    for bad in (
        {"pace_memory": 1.0},
        {"speed_noise": -0.1},
        {"rig_max_deficit": 0},
        {"min_posterior": 1.0},
        {"born_min": float("nan")},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SequenceParams(**bad)


def test_decider_falls_back_to_the_single_image_when_retrieval_stops_confirming():
    """A walk, then a teleport: retrieval sees the new place at once; the sequence's answers
    lag behind until the evidence turns, and meanwhile the single-image answers stand."""
    p = SequenceParams()
    chart = OrderChart(np.arange(240))
    rng = np.random.default_rng(1)
    true = list(range(40, 80)) + list(range(180, 200))
    obs = []
    for t in true:
        s = rng.normal(0.5, 0.02, 240)
        s[t] += 0.15
        ids = np.argsort(-s)[:30]
        obs.append(Observation(ids, s[ids], lambda j, s=s: s[j]))
    f = SequenceFilter(chart, p)
    res = [f.step(o) for o in obs]
    d = decide(chart, p, res, obs, "online")
    after = d[40:44]
    assert any(x.fallback == "single" for x in after)
    assert all(abs(x.db_id - t) <= 1 for x, t in zip(d, true, strict=True) if x.fallback == "single")
    assert np.mean([abs(x.db_id - t) <= 1 for x, t in zip(d, true, strict=True)]) >= 0.95
    assert d[20].fallback is None and d[20].support == 1.0 and d[20].speed == pytest.approx(1.0)


def test_offline_an_answer_that_matches_every_frame_alike_is_a_hub_and_the_single_answer_stands():
    """Near-chance retrieval (the true place 0.05 above noise of 0.03) and a hub that scores
    0.08 above it in every frame, a drive at 3 spacings per frame: smoothing explains the walk
    as a camera creeping on the hub (measured: 8 of the 8 seeds' 192 frames right, against 27
    for single images). The hub matches its frame no better than the sequence's other frames,
    so its answers fall back (24 right; every seed within two frames of single images)."""
    chart = OrderChart(np.arange(240))
    right = {"single": 0, "off": 0, "on": 0}
    for seed in range(8):
        true = 30 + 3 * np.arange(24)
        obs = _walk_with_a_hub(seed, true, place=0.05, hub=0.08)
        single = sum(abs(int(o.ids[0]) - t) <= 1 for o, t in zip(obs, true, strict=True))
        right["single"] += single
        for key, c in (("off", -np.inf), ("on", SequenceParams().contrast)):
            p = SequenceParams(contrast=c)
            f = SequenceFilter(chart, p, online=False)
            d = decide(chart, p, [f.step(o) for o in obs], obs, "offline")
            got = sum(abs(x.db_id - t) <= 1 for x, t in zip(d, true, strict=True))
            right[key] += got
            if key == "on":
                assert got >= single - 2, (seed, got, single)
                assert all(x.contrast is not None for x in d)
                # an answer that does not stand out is the single image's (or agrees with it)
                common = [(x, o) for x, o in zip(d, obs, strict=True) if x.contrast < c]
                assert common and all(abs(x.db_id - int(o.ids[0])) <= 1 for x, o in common)
    assert right["off"] < right["single"] - 10 and right["on"] >= right["single"] - 4, right


def test_contrast_is_the_answers_score_in_its_frame_against_the_frames_further_away():
    """In each frame's own units: minus the mean of its candidates, over their spread."""
    scores = [np.array([0.9, 0.5, 0.4]), np.array([0.6, 0.5, 0.4]), np.array([0.7, 0.6, 0.5])] * 3
    obs = [Observation(np.array([0, 1, 2]), s, lambda j, s=s: s[j]) for s in scores]
    p = SequenceParams(contrast_gap=3, contrast_min=3)
    c = contrasts(obs, list(range(9)), [0] * 9, p)
    z = [(s[0] - s.mean()) / s.std() for s in scores]
    assert c[0] == pytest.approx(z[0] - np.median([z[t] for t in (4, 5, 6, 7, 8)]))
    assert c[4] is None  # frames 0 and 8 only lie more than 3 frames away
    # within a horizon of 5 observations: frame 0 against frames 4 and 5 only
    near = contrasts(obs, list(range(9)), [0] * 9, SequenceParams(contrast_min=2, contrast_horizon=5))
    assert near[0] == pytest.approx(z[0] - np.median([z[4], z[5]]))
    assert near[8] == pytest.approx(z[8] - np.median([z[3], z[4]]))
    assert (
        contrasts([Observation(np.array([0]), np.array([1.0]))] * 9, list(range(9)), [0] * 9, p) == [None] * 9
    )


def test_after_a_stretch_off_the_map_newborn_states_keep_the_walks_pace():
    """A walk at 2 frames per frame, then 12 frames of places the database lacks (their best
    matches anywhere): the states born afterwards still carry the walk's pace with
    ``pace_memory``; without it the pace fades towards any motion."""
    chart = OrderChart(np.arange(240))
    rng = np.random.default_rng(0)
    frames = []
    for t in [*range(20, 80, 2), *([None] * 12)]:
        s = rng.normal(0.5, 0.01, 240)
        s[t if t is not None else rng.integers(0, 240, 3)] += 0.2
        ids = np.argsort(-s)[:20]
        frames.append(Observation(ids, s[ids], lambda j, s=s: s[j]))
    two = int(np.flatnonzero(np.isclose(SequenceParams().velocities, 2.0))[0])
    born = {}
    for memory in (0.0, 0.5):
        f = SequenceFilter(chart, SequenceParams(pace_memory=memory))
        for o in frames:
            f.step(o)
        born[memory] = f.born[two]
    assert born[0.5] > 0.4 and born[0.0] < 0.2, born


def test_newborn_states_take_the_paces_few_speeds_once_the_walk_has_shown_one():
    """Before any pace, a newborn state may move at every speed; once a walk at 2 spacings per
    frame is tracked, newborn states take only the motions with ``born_min`` of their
    distribution (about half of the support's transitions per step), and the walk is followed as
    well as with all of them."""
    true, obs = _walk(2.0)
    chart = OrderChart(np.arange(240))
    moves, hits = {}, {}
    for born_min in (1e-4, 0.03):
        f = SequenceFilter(chart, SequenceParams(born_min=born_min))
        motion = f.motion
        assert len(motion.transitions(np.array([-1]), 1, f.born)[1]) == motion.bins  # no pace yet
        steps, count = [], []
        for o in obs:
            count.append(len(motion.transitions(f.code, 1, f.born)[0]))
            steps.append(f.step(o))
        moves[born_min] = np.mean(count[10:])
        hits[born_min] = np.mean([abs(s.best()[0] - t) <= 1 for s, t in zip(steps, true, strict=True)])
        codes = motion.transitions(np.array([-1]), 1, f.born)[1]
        two = int(np.flatnonzero(np.isclose(f.params.velocities, 2.0))[0])
        assert two in codes and (len(codes) <= 4 if born_min > 0.011 else len(codes) == motion.bins)
    assert moves[0.03] < 0.65 * moves[1e-4], moves
    assert hits[0.03] >= hits[1e-4] - 0.02 and hits[0.03] > 0.8, hits


def test_speed_noise_widens_moves_on_posed_databases_only():
    true, obs = _walk(2.0, n_db=120, n_frames=30)
    x = np.arange(120, dtype=float)
    charts = {
        "order": OrderChart(x),
        "pose": PoseChart(np.stack([x, np.zeros(120), np.zeros(120)], 1), np.tile([1.0, 0, 0], (120, 1))),
    }
    for kind, chart in charts.items():
        runs = []
        for noise in (0.0, 0.5):
            f = SequenceFilter(chart, SequenceParams(speed_noise=noise))
            runs.append([f.step(o).posterior for o in obs])
        same = all(len(a) == len(b) and np.allclose(a, b) for a, b in zip(*runs, strict=True))
        assert same == (kind == "order"), kind


def test_posed_neighbour_tables_are_shared_by_steps_with_jittered_timestamps():
    """Timestamps make every step's reach a little different: the chart keeps its tables at a
    ladder of reaches (not one per reach, each a pass over the whole database) and gives each
    step exactly the neighbours within its own reach."""
    rng = np.random.default_rng(4)
    n = 3000
    x = np.arange(n, dtype=float)
    chart = PoseChart(np.stack([x, rng.normal(0, 0.3, n), np.zeros(n)], 1), np.tile([1.0, 0, 0], (n, 1)))
    f = SequenceFilter(chart, SequenceParams())
    for t in range(40):
        ids = np.unique(np.clip(100 + t + rng.integers(-3, 4, 10), 0, n - 1))
        f.step(Observation(ids, np.linspace(0.9, 0.5, len(ids))), Step(1, 0.1 * (1 + 0.02 * rng.normal())))
    assert len(chart._tables) <= 2  # was one table per step (4 kept, each rebuilt)
    src = rng.choice(n, 50, replace=False)
    for reach in (3.3, 6.83, 7.1):
        got, want = chart.neighbours(src, reach), chart._near(src, reach)
        pairs = [sorted(zip(nb.owner.tolist(), nb.dst.tolist(), strict=True)) for nb in (got, want)]
        assert pairs[0] == pairs[1]
        assert len(got.dst) == len(want.dst) > 0


def _two_states(pos: tuple[int, int], code: int, posterior: tuple[float, ...], n_all: int) -> StepResult:
    """A frame's support of two states (scores 0.89 and 0.9), with no transitions."""
    return StepResult(
        pos=np.array(pos),
        code=np.array([code, code]),
        posterior=np.array(posterior),
        emission=np.ones(3),
        scores=np.array([0.89, 0.9]),
        src=np.zeros(0, np.int64),
        dst=np.zeros(0, np.int64),
        weight=np.zeros(0),
        jump=1e-3,
        n_all=n_all,
    )


def test_decider_on_a_posed_database_keeps_retrieval_where_the_posterior_is_diffuse():
    """The sequence's answer (image 5) is confirmed by retrieval and scores near the top-1
    (image 12), but holds only 0.1 of the posterior: on a posed database it overrides retrieval
    only with at least ``min_posterior``."""
    x = np.arange(20, dtype=float)
    chart = PoseChart(np.stack([x, np.zeros(20), np.zeros(20)], 1), np.tile([1.0, 0, 0], (20, 1)))
    res = _two_states((5, 12), 0, (0.1, 0.05, 0.85), 20)
    obs = Observation([12, 5, 17, 1], [0.9, 0.89, 0.5, 0.4])
    strict = Decider(chart, SequenceParams()).online(res, obs)
    loose = Decider(chart, SequenceParams(min_posterior=0.05)).online(res, obs)
    assert (strict.db_id, strict.fallback) == (12, "single")
    assert (loose.db_id, loose.fallback) == (5, None) and loose.support == 1.0


def test_a_database_without_poses_or_places_is_in_name_order():
    recs = [ImageRecord(f"a/{i}.jpg", Path(f"{i}.jpg"), "overcast-reference") for i in (10, 2, 1)]
    recs.append(ImageRecord("b/1.jpg", Path("b1.jpg"), "overcast-reference"))
    chart, how = database_chart(recs, SequenceParams())
    assert how == "name order" and chart.order[2] < chart.order[1] < chart.order[0]
    assert chart.order[3] - chart.order[0] > 100  # another folder: another traversal


# -- frames ------------------------------------------------------------------------------------
def test_timestamps_and_natural_order():
    assert timestamp("night/rear/1418235223450115.jpg") == pytest.approx(1418235223.450115)
    assert timestamp("img_00119_c0_1303398474779439us.jpg") == pytest.approx(1303398474.779439)
    assert timestamp("Image100.jpg") is None
    assert sorted(["Image10.jpg", "Image9.jpg"], key=natural_key) == ["Image9.jpg", "Image10.jpg"]


def test_sequences_break_at_folders_and_gaps_and_order_by_time():
    names = [
        "night/rear/0000000003000000.jpg",  # 16 digits: microseconds
        "night/rear/0000000001000000.jpg",
        "night/rear/0000000002000000.jpg",
        "night/rear/0000000099000000.jpg",
        "night/left/0000000001000000.jpg",
    ]
    seqs, notes = split_sequences(names, listed=True, max_gap=10)
    by = {s.id: [f.name for f in s.frames] for s in seqs}
    assert by["night/rear"] == [names[1], names[2], names[0]]
    assert by["night/rear#2"] == [names[3]] and by["night/left"] == [names[4]]
    assert any("differs from the timestamps" in n for n in notes)
    seqs, _ = split_sequences(["a/Image10.jpg", "a/Image9.jpg"])
    assert [f.name for f in seqs[0].frames] == ["a/Image9.jpg", "a/Image10.jpg"] and seqs[
        0
    ].order == "name order"
    seqs, _ = split_sequences(["a/Image10.jpg", "a/Image9.jpg"], listed=True)
    assert seqs[0].order == "list order" and seqs[0].frames[0].name == "a/Image10.jpg"


def test_duplicated_timestamps_and_rig_without_timestamps_are_errors():
    with pytest.raises(NightlocError, match="same timestamp"):
        split_sequences(["n/rear/1000000000000000.jpg", "n/rear/1000000000000000.png"])
    with pytest.raises(NightlocError, match="--rig needs timestamped names"):
        split_sequences(["n/rear/a.jpg"], rig=True)
    seqs, _ = split_sequences(
        ["n/rear/1000000000000000.jpg", "n/left/1000000000000000.jpg", "n/left/1000000001000000.jpg"],
        rig=True,
    )
    assert [[f.camera for f in g] for g in seqs[0].groups] == [["left", "rear"], ["left"]]


# -- rig ---------------------------------------------------------------------------------------
def _shift(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_rig_picks_the_vehicle_pose_the_cameras_agree_on():
    rig = Rig({"left": _shift(0.5), "rear": _shift(-0.5)})
    # database images of both cameras every 10 m; each pose is camera-to-world = car @ E
    recs = []
    for i in range(5):
        for cam in ("left", "rear"):
            T = _shift(10.0 * i) @ rig.extrinsics[cam]
            recs.append(
                ImageRecord(
                    f"db/{cam}/{i}.jpg", Path("x"), "overcast-reference", cam, Pose.from_cam_to_world(T)
                )
            )
    # rear's top-1 is wrong (place 4), left and rear's second agree on place 2
    cands = {"left": (np.array([4]), np.array([0.8])), "rear": (np.array([9, 5]), np.array([0.85, 0.8]))}
    hyp = hypotheses(cands, recs, rig)
    ids, support, _ = hyp.per_state()
    assert ids[0] == 4 and support[0] == pytest.approx(0.8)  # left's place-2 image, backed by rear's
    vehicle = vehicle_of(hyp, int(ids[0]), recs, rig)
    assert vehicle[0, 3] == pytest.approx(20.0)
    ans = camera_answers(hyp, vehicle, rig, ["left", "rear"])
    assert ans["rear"][1] == 5 and ans["rear"][0].center[0] == pytest.approx(19.5)
    assert ans["left"][0].center[0] == pytest.approx(20.5)
    # the support of any database image's vehicle pose, retrieved or not (the model's score of a
    # predicted state): place 2 has both cameras', place 4 rear's alone, place 0 none
    got = support_of(hyp, np.array([4, 5, 8, 0]), recs, rig)
    np.testing.assert_allclose(got, [0.8, 0.8, 0.425, 0.0])


def _yaw(deg: float, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:2, 3] = x, y
    return T


def _facing_rig() -> Rig:
    """RobotCar's layout: left and right cameras look sideways, the rear one back (a camera
    looks along its z axis; vehicle x forward, y left)."""
    look = {"left": 90.0, "rear": 180.0, "right": -90.0}
    ext = {}
    for cam, yaw in look.items():
        cam_to_body = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # z forward
        E = _yaw(yaw, *{"left": (0.0, 0.8), "rear": (-2.0, 0.0), "right": (0.0, -0.8)}[cam])
        E[:3, :3] = E[:3, :3] @ cam_to_body
        ext[cam] = E
    return Rig(ext)


def _forward_drive(rig: Rig, places: int = 10) -> list[ImageRecord]:
    """Database images of a drive east along x, every camera every 10 m (id = 3 * place + cam)."""
    return [
        ImageRecord(
            f"db/{cam}/{i}.jpg",
            Path("x"),
            "overcast-reference",
            cam,
            Pose.from_cam_to_world(_yaw(0.0, 10.0 * i) @ rig.extrinsics[cam]),
        )
        for i in range(places)
        for cam in ("left", "rear", "right")
    ]


def _at(place: int, cam: str) -> int:
    """The id of camera ``cam``'s image of ``place`` in :func:`_forward_drive`."""
    return 3 * place + {"left": 0, "rear": 1, "right": 2}[cam]


def _two_cars(turned: tuple[float, float], forward: tuple[float, float, float]) -> dict[str, Any]:
    """Candidates for a car turned round at place 3 (its left camera retrieves the database's
    right image, its right camera the left one; scores ``turned``) and for a forward car at place
    7 (left, right and rear images; scores ``forward``)."""
    return {
        "left": (np.array([_at(3, "right"), _at(7, "left")]), np.array([turned[0], forward[0]])),
        "right": (np.array([_at(3, "left"), _at(7, "right")]), np.array([turned[1], forward[1]])),
        "rear": (np.array([_at(7, "rear")]), np.array([forward[2]])),
    }


def test_coverage_finds_the_database_images_a_pose_sees():
    rig = _facing_rig()
    recs = _forward_drive(rig)
    cov = Coverage(recs)
    left_at_30 = recs[9].pose.cam_to_world()
    moved = [left_at_30.copy() for _ in range(4)]
    moved[1][0, 3] += 4.0  # within 5 m
    moved[2][0, 3] += 105.0  # beyond the drive's end
    moved[3][:3, :3] = _yaw(-90.0)[:3, :3] @ left_at_30[:3, :3]  # looks ahead, as no image does
    np.testing.assert_array_equal(cov.covered(np.stack(moved)), [True, True, False, False])
    # a car turned round: its left and right cameras see what the other side's saw, its rear
    # camera looks east, where no database camera looked
    turned = _yaw(180.0, 30.0)
    got = {c: bool(cov.covered((turned @ rig.extrinsics[c])[None])[0]) for c in ("left", "rear", "right")}
    assert got == {"left": True, "rear": False, "right": True}
    assert not Coverage([]).covered(turned[None]).any()


def test_a_rig_turned_round_is_not_outvoted_by_the_camera_that_cannot_see():
    """The car drives the database's route the other way: its left camera retrieves the
    database's right image of place 3 and its right camera the left one. Its rear camera looks
    where no database camera did and retrieves a wrong place (7), which, with a weaker left and
    right candidate there, backs a forward-facing car at place 7 with all three cameras."""
    rig = _facing_rig()
    recs = _forward_drive(rig)
    at = _at
    cands = _two_cars((0.9, 0.85), (0.7, 0.7, 0.8))
    truth = _yaw(180.0, 30.0)
    old = hypotheses(cands, recs, rig)
    ids, _, best = old.per_state()
    assert old.vehicles[best[0]][0, 3] == pytest.approx(70.0)  # without coverage: outvoted
    hyp = hypotheses(cands, recs, rig, coverage=Coverage(recs))
    ids, support, best = hyp.per_state()
    np.testing.assert_allclose(hyp.vehicles[best[0]], truth, atol=1e-9)
    # the rear camera counts with its typical value (what it adds where it sees): 0.8
    assert hyp.typical["rear"] == pytest.approx(0.8)
    # the turned car's two images (left's and right's), then the forward car's three
    np.testing.assert_allclose(support, [(0.9 + 0.85 + 0.8) / 3] * 2 + [(0.7 + 0.8 + 0.7) / 3] * 3)
    ans = camera_answers(hyp, hyp.vehicles[best[0]], rig, ["left", "right"])
    assert ans["left"][1] == at(3, "right") and ans["right"][1] == at(3, "left")
    # a predicted state keeps the same rule: place 5's forward car, which no candidate backs,
    # has 0 from the left and right cameras (they see the database there) and 0 from the rear
    got = support_of(hyp, np.array([at(5, "left"), at(7, "left")]), recs, rig, coverage=Coverage(recs))
    np.testing.assert_allclose(got, [0.0, (0.7 + 0.8 + 0.7) / 3])


def test_orientation_keeps_the_blind_rule_for_a_sequence_that_drives_the_other_way():
    """The turned car of the test above leads by 0.117; a timestamp where a forward car leads
    by 0.2 keeps the blind rule while the last window's margins sum above 0, and after enough
    such timestamps the sequence drives the database's way: a blind camera adds 0. Turned round,
    the camera that cannot see from the turned car is no evidence for any pose."""
    rig = _facing_rig()
    recs = _forward_drive(rig)
    cov = Coverage(recs)
    turned = hypotheses(_two_cars((0.9, 0.85), (0.7, 0.7, 0.8)), recs, rig, coverage=cov)
    forward = hypotheses(_two_cars((0.6, 0.6), (0.9, 0.9, 0.9)), recs, rig, coverage=cov)
    assert turned.blind_margin() == pytest.approx((0.9 + 0.85 + 0.8) / 3 - (0.7 + 0.8 + 0.7) / 3)
    assert forward.blind_margin() == pytest.approx((0.6 + 0.6 + 0.9) / 3 - 0.9)
    orient = Orientation(window=3)
    for _ in range(2):
        got = orient(turned)  # turned round: the rear camera is no evidence for any pose
        assert got.deaf == {"rear"} and got.strict is not None
        np.testing.assert_allclose(got.support, turned.support)  # its typical value is its 0.8
    got = orient(forward)  # 0.117 + 0.117 - 0.2 > 0: still turned round
    assert got.deaf == {"rear"}
    chosen = orient(forward)  # the window: 0.117 - 0.2 - 0.2
    assert chosen.typical == {} and chosen.strict is None and chosen.blind is None and not chosen.deaf
    np.testing.assert_allclose(chosen.support, forward.strict)
    assert chosen.support[0] == pytest.approx((0.6 + 0.6 + 0.0) / 3)  # the rear camera's 0
    # turned round, the rear camera's chance match (place 7, 0.9) backs the forward car no more
    # than any pose: its typical value, over the poses it sees (0.9 three times, and 0 at a
    # forward car at place 5 that left alone retrieves)
    cands = _two_cars((0.6, 0.6), (0.9, 0.9, 0.9))
    cands["left"] = (np.append(cands["left"][0], _at(5, "left")), np.append(cands["left"][1], 0.5))
    ft = hypotheses(cands, recs, rig, coverage=cov).turned()
    t = (0.9 * 3 + 0.0) / 4
    assert ft.deaf == {"rear"} and ft.typical["rear"] == pytest.approx(t)
    # poses: left's turned car, forward 7, forward 5; right's turned car, forward 7; rear's forward 7
    expect = [1.2 + t, 1.8 + t, 0.5 + t, 1.2 + t, 1.8 + t, 1.8 + t]
    np.testing.assert_allclose(ft.support, np.array(expect) / 3)
    got = support_of(ft, np.array([_at(7, "left"), _at(9, "left")]), recs, rig, coverage=cov)
    np.testing.assert_allclose(got, [(1.8 + t) / 3, t / 3])  # a predicted state's rear: the same
    # without a coverage nothing is blind and the rule cannot matter
    plain = hypotheses({"left": (np.array([_at(3, "right")]), np.array([0.9]))}, recs, rig)
    assert plain.blind_margin() == 0.0 and plain.without_blind_rule() is plain and plain.turned() is plain
    with pytest.raises(ValueError, match="window >= 1"):
        RigParams(window=0)


def test_a_rig_driven_the_other_way_localizes_better_than_its_side_cameras(offtheshelf_graph, tmp_path):
    """The seed-0 world driven the other way (the car turned round): its left camera sees what
    the database's right camera saw, and its rear camera looks where no database camera looked
    (0 of 12 alone; the side cameras 9 each). In the sun ``--rig`` localized none of it (the
    rear camera's 0 outvoted the side cameras); now every camera, the rear one too, is better
    through the rig than the best side camera alone, and the sequence keeps it."""
    from nightloc.synth import synthesize

    world = synthesize(tmp_path / "world", seed=0, route="reverse")
    model = offtheshelf_graph.parent
    r = CliRunner().invoke(
        index_cli, ["--model", str(model), "--db", str(world), "-o", str(tmp_path / "idx"), "-q"]
    )
    assert r.exit_code == 0, r.output
    cond = "sun"
    base = ["--condition", cond, "--model", str(model), "--index", str(tmp_path / "idx"), "-q"]
    hits = {}
    for name, extra in {
        "single": [],
        "rig": ["--rig"],
        "rig+online": ["--rig", "--sequence", "online"],
    }.items():
        out = tmp_path / f"{name.replace('+', '_')}.txt"
        r = CliRunner().invoke(run_cli, [str(world / "images" / cond), *base, *extra, "-o", str(out)])
        assert r.exit_code == 0, r.output
        hits[name] = {cam: n[-1] for cam, n in _hits(world, out, cond).items()}  # (5 m, 10 deg)
    single = hits["single"]
    assert single["rear"] == 0 and min(single["left"], single["right"]) > 6, hits
    rows = [json.loads(x) for x in (tmp_path / "rig.jsonl").read_text().splitlines()]
    assert sum(x["sequence"]["rig_turned"] for x in rows) > 3 * len(rows) / 4  # the other way
    best = max(single["left"], single["right"])
    assert all(hits["rig"][c] > best for c in single), hits
    assert all(hits["rig+online"][c] >= hits["rig"][c] for c in single), hits


# -- nightloc-run --sequence on real Gardens Point night walks -----------------------------------
def _r1(jsonl: Path) -> float:
    rows = [json.loads(line) for line in jsonl.read_text().splitlines()]
    num = lambda s: int(re.findall(r"\d+", s)[-1])  # noqa: E731
    return 100 * np.mean(
        [abs(num(r["name"]) - num(r["topk_names"][0])) <= 2 for r in rows if "topk_names" in r]
    )


@pytest.fixture(scope="module")
def gp_layout(tmp_path_factory, offtheshelf_graph):
    gp = data_dir("gardens-point-100-199")
    root = tmp_path_factory.mktemp("gp")
    out = {"model": offtheshelf_graph.parent, "root": root}
    for stride in (1, 2):
        r = root / f"every{stride}"
        (r / "day_left").mkdir(parents=True)
        (r / "night_right").symlink_to(gp / "night_right")
        for p in range(100, 200, stride):
            (r / "day_left" / f"Image{p}.jpg").symlink_to(gp / "day_left" / f"Image{p}.jpg")
        res = CliRunner().invoke(
            index_cli,
            [
                "--model",
                str(out["model"]),
                "--db",
                str(r),
                "--condition",
                "overcast-reference",
                "-o",
                str(root / f"idx{stride}"),
                "-q",
            ],
        )
        assert res.exit_code == 0, res.output
    return out


def _run(gp, stride, out, *extra, queries=None):
    args = [
        str(queries or gp["root"] / f"every{stride}" / "night_right"),
        "--condition", "night", "--model", str(gp["model"]), "--index", str(gp["root"] / f"idx{stride}"),
        "-o", str(out), "-q", "--threads", "2", *extra,
    ]  # fmt: skip
    return CliRunner().invoke(run_cli, args)


def _walk_list(gp, stride: int, tmp: Path, reverse: bool) -> Path:
    """A list file of the night walk, forward or driven the other way."""
    files = sorted((gp["root"] / f"every{stride}" / "night_right").glob("Image*.jpg"), key=lambda f: f.name)
    lst = tmp / ("reverse.txt" if reverse else "forward.txt")
    lst.write_text("".join(f"{f}\n" for f in (files[::-1] if reverse else files)))
    return lst


@pytest.mark.parametrize("stride,reverse", [(1, False), (1, True), (2, True)])
def test_sequences_beat_single_images_on_gardens_point_night_either_way(gp_layout, tmp_path, stride, reverse):
    walk = _walk_list(gp_layout, stride, tmp_path, reverse)
    got = {}
    for mode in ("single", "online", "offline"):
        extra = [] if mode == "single" else ["--sequence", mode]
        r = _run(gp_layout, stride, tmp_path / f"{mode}.txt", *extra, queries=walk)
        assert r.exit_code == 0, r.output
        got[mode] = _r1(tmp_path / f"{mode}.jsonl")
    # measured (160 px, one scale): single 40 / 40 / 41, online +27 / +13 / +10, offline +55 / +50 / +52
    assert got["online"] >= got["single"] + 8, got
    assert got["offline"] >= got["single"] + 40, got
    row = json.loads((tmp_path / "online.jsonl").read_text().splitlines()[50])
    assert row["sequence"]["order"] == "list order" and 0 < row["sequence"]["posterior"] <= 1
    assert row["sequence"]["fallback"] in (None, "single") and 0 <= row["sequence"]["support"] <= 1
    assert "sequence" in row["timings_ms"] and len(row["single_topk_names"]) == len(row["topk_names"]) == 10
    speeds = [
        json.loads(x)["sequence"]["speed"] for x in (tmp_path / "offline.jsonl").read_text().splitlines()
    ]
    sign = -1 if reverse else 1
    assert np.median([v for v in speeds if v is not None]) == pytest.approx(sign / stride, rel=0.3)


def test_a_camera_that_waits_keeps_its_answers_on_real_night_frames(gp_layout, tmp_path):
    """The night walk with every frame taken twice (a camera that waits after each move): both
    modes answer each frame as on the walk itself and mark the second take a wait."""
    src = gp_layout["root"] / "every1" / "night_right"
    for name, takes in (("walk", 1), ("waits", 2)):
        q = tmp_path / name / "night_right"
        q.mkdir(parents=True)
        for k, p in enumerate(range(100, 160)):
            for t in range(takes):
                (q / f"f{takes * k + t:03d}.jpg").symlink_to(src / f"Image{p}.jpg")
    for mode in ("online", "offline"):
        rows = {}
        for name in ("walk", "waits"):
            out = tmp_path / f"{name}_{mode}.txt"
            assert (
                _run(gp_layout, 1, out, "--sequence", mode, queries=tmp_path / name / "night_right").exit_code
                == 0
            )
            rows[name] = [json.loads(x) for x in out.with_suffix(".jsonl").read_text().splitlines()]
        assert len(rows["waits"]) == 2 * len(rows["walk"]) == 120
        assert [r["topk_names"][0] for r in rows["waits"]] == [
            r["topk_names"][0] for r in rows["walk"] for _ in (0, 1)
        ]
        assert [r["sequence"]["wait"] for r in rows["waits"]] == [False, True] * 60
        assert not any(r["sequence"]["wait"] for r in rows["walk"])


def test_online_run_never_reads_later_frames(gp_layout, tmp_path):
    q = tmp_path / "q" / "night_right"
    q.mkdir(parents=True)
    src = gp_layout["root"] / "every1" / "night_right"
    for p in range(100, 160):
        shutil.copy(src / f"Image{p}.jpg", q / f"Image{p}.jpg")
    assert _run(gp_layout, 1, tmp_path / "a.txt", "--sequence", "online", queries=q).exit_code == 0
    for p in range(140, 160):  # later frames: other places' pixels, and one that fails to decode
        shutil.copy(src / f"Image{p + 40}.jpg", q / f"Image{p}.jpg")
    (q / "Image150.jpg").write_bytes(b"not a jpeg")
    r = _run(gp_layout, 1, tmp_path / "b.txt", "--sequence", "online", queries=q)
    assert r.exit_code == 0 and "Image150.jpg" in r.output
    a = [json.loads(x) for x in (tmp_path / "a.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (tmp_path / "b.jsonl").read_text().splitlines()]
    key = lambda rows: {Path(r["name"]).name: r.get("topk_names", [None])[0] for r in rows}  # noqa: E731
    ka, kb = key(a), key(b)
    earlier = [f"Image{p}.jpg" for p in range(100, 140)]
    assert [ka[n] for n in earlier] == [kb[n] for n in earlier]
    assert [ka[f"Image{p}.jpg"] for p in range(141, 160)] != [
        kb.get(f"Image{p}.jpg") for p in range(141, 160)
    ]
    assert "error" in next(r for r in b if r["name"].endswith("Image150.jpg"))


def test_sequence_fallbacks_and_errors(gp_layout, tmp_path):
    one = tmp_path / "one" / "night_right"
    one.mkdir(parents=True)
    shutil.copy(gp_layout["root"] / "every1" / "night_right" / "Image120.jpg", one)
    r = _run(gp_layout, 1, tmp_path / "o.txt", "--sequence", "online", queries=one)
    assert r.exit_code == 0 and "has one image: it keeps its single-image answer" in r.output
    r = _run(gp_layout, 1, tmp_path / "auto.txt", "--sequence", "offline", queries=one.parent)
    assert r.exit_code == 0, r.output
    args = ["--condition", "auto"]
    r = CliRunner().invoke(
        run_cli,
        [
            str(gp_layout["root"] / "every1" / "night_right"),
            *args,
            "--model",
            str(gp_layout["model"]),
            "--index",
            str(gp_layout["root"] / "idx1"),
            "-o",
            str(tmp_path / "a.txt"),
            "-q",
            "--sequence",
            "online",
        ],
    )
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (tmp_path / "a.jsonl").read_text().splitlines()]
    assert all("sequence" in x for x in rows) and {x["bin"] for x in rows} <= {
        "night",
        "overcast",
        "dawn",
        "snow",
        "sun",
        "dusk-rain",
    }
    # a plain folder database (one traversal): its images in name order, and the run says so
    plain = tmp_path / "plain"
    plain.mkdir()
    for p in range(100, 140):
        shutil.copy(gp_layout["root"] / "every1" / "day_left" / f"Image{p}.jpg", plain)
    r = CliRunner().invoke(
        index_cli,
        ["--model", str(gp_layout["model"]), "--db", str(plain), "-o", str(tmp_path / "pidx"), "-q"],
    )
    assert r.exit_code == 0, r.output
    walk = tmp_path / "w" / "night_right"
    walk.mkdir(parents=True)
    for p in range(100, 140):
        shutil.copy(gp_layout["root"] / "every1" / "night_right" / f"Image{p}.jpg", walk)
    args = ["--condition", "night", "--model", str(gp_layout["model"]), "--index", str(tmp_path / "pidx")]
    r = CliRunner().invoke(
        run_cli, [str(walk), *args, "-o", str(tmp_path / "p.txt"), "--sequence", "offline"]
    )
    assert r.exit_code == 0 and "in name order" in r.output, r.output
    rows = [json.loads(x) for x in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert np.median([x["sequence"]["speed"] for x in rows if x["sequence"]["speed"] is not None]) == 1.0


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--sequence", "online", "--max-gap", "0"], "--max-gap must be > 0"),
        (["--sequence", "online", "--max-gap", "nan"], "--max-gap must be a finite number"),
        (["--sequence", "online", "--max-step", "nan"], "--max-step must be a finite number"),
        (["--sequence", "online", "--max-step", "-1"], "--max-step must be in (0, 1000]"),
        (["--sequence", "online", "--seq-topk", "0"], "--seq-topk must be >= 1"),
        (["--max-step", "-1", "--seq-topk", "0"], "--max-step must be in (0, 1000]"),
        (["--max-step", "2"], "--max-step go(es) with --sequence or --rig"),
    ],
)
def test_sequence_options_are_checked_with_or_without_sequence(gp_layout, tmp_path, extra, message):
    r = _run(gp_layout, 1, tmp_path / "o.txt", *extra)
    assert r.exit_code == 2 and message in r.output, r.output
    assert not (tmp_path / "o.txt").exists()


def test_stream_localizer_gives_the_online_runs_answers(gp_layout, tmp_path):
    from nightloc.runtime.localize.localizer import Localizer
    from nightloc.runtime.sequence.runner import StreamLocalizer

    q = gp_layout["root"] / "every1" / "night_right"
    r = _run(gp_layout, 1, tmp_path / "o.txt", "--sequence", "online")
    assert r.exit_code == 0, r.output
    rows = {json.loads(x)["name"]: json.loads(x) for x in (tmp_path / "o.jsonl").read_text().splitlines()}
    stream = StreamLocalizer(Localizer(gp_layout["model"], gp_layout["root"] / "idx1", threads=2), "night")
    for p in range(100, 125):
        loc = stream.push(q / f"Image{p}.jpg")
        row = rows[f"night_right/Image{p}.jpg"]
        assert loc.topk_names[0] == row["topk_names"][0]
        assert loc.sequence["posterior"] == pytest.approx(row["sequence"]["posterior"], abs=1e-5)
    stream.reset()
    first = stream.push(q / "Image130.jpg")
    assert first.sequence["index"] == 0 and first.single_topk_names[0] == first.topk_names[0]


def test_stream_localizer_takes_the_robots_word_that_it_stopped(gp_layout):
    """A frame pushed with ``stopped=True`` (the odometry's word; here a new place's image) is
    a wait: it keeps the answer before it and leaves the belief as it was, so the frames after
    it are answered as if it had not come. ``stopped=False`` makes a repeated image a step."""
    from nightloc.runtime.localize.localizer import Localizer
    from nightloc.runtime.sequence.runner import StreamLocalizer

    q = gp_layout["root"] / "every1" / "night_right"
    loc = Localizer(gp_layout["model"], gp_layout["root"] / "idx1", threads=2)
    plain, told = StreamLocalizer(loc, "night"), StreamLocalizer(loc, "night")
    for p in range(100, 112):
        assert plain.push(q / f"Image{p}.jpg").topk_names == told.push(q / f"Image{p}.jpg").topk_names
    last = told.push(q / "Image111.jpg", stopped=False)  # the same image, said to have moved
    assert last.sequence["wait"] is False
    told.reset()
    plain.reset()
    before = None
    for p in range(100, 112):
        before = told.push(q / f"Image{p}.jpg")
        plain.push(q / f"Image{p}.jpg")
    held = told.push(q / "Image150.jpg", stopped=True)
    assert held.sequence["wait"] is True and held.topk_names[0] == before.topk_names[0]
    for p in range(112, 124):
        assert told.push(q / f"Image{p}.jpg").topk_names == plain.push(q / f"Image{p}.jpg").topk_names
    with pytest.raises(NightlocError, match="stopped must be True, False or None, got 'yes'"):
        told.push(q / "Image124.jpg", stopped="yes")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "stamps,message",
    [
        ([float("nan")], "timestamp must be a finite number of seconds, got nan"),
        ([1.0, float("inf")], "timestamp must be a finite number of seconds, got inf"),
        ([5.0, 4.0], "timestamp 4.0 is before the previous frame's (5.0)"),
        (["12:00"], "timestamp must be a number of seconds, got '12:00'"),
    ],
)
def test_stream_localizer_refuses_bad_timestamps(gp_layout, stamps, message):
    from nightloc.runtime.localize.localizer import Localizer
    from nightloc.runtime.sequence.runner import StreamLocalizer

    q = gp_layout["root"] / "every1" / "night_right"
    stream = StreamLocalizer(Localizer(gp_layout["model"], gp_layout["root"] / "idx1", threads=2), "night")
    for i, t in enumerate(stamps[:-1]):
        stream.push(q / f"Image{100 + i}.jpg", timestamp=t)
    with pytest.raises(NightlocError) as e:
        stream.push(q / "Image120.jpg", timestamp=stamps[-1])
    assert message in str(e.value) and "Image120.jpg" in str(e.value)
    # the stream goes on after a refused frame, and a finite timestamp after inf is not refused
    loc = stream.push(q / "Image121.jpg", timestamp=1e4)
    assert loc.sequence is not None and loc.sequence["mode"] == "online"


# -- the camera rig on the synthetic world ------------------------------------------------------
@pytest.fixture(scope="module")
def synth_world(tmp_path_factory, offtheshelf_graph):
    from nightloc.synth import synthesize

    root = tmp_path_factory.mktemp("rig")
    world = synthesize(root / "world", seed=0, route="drive")
    model = offtheshelf_graph.parent
    r = CliRunner().invoke(
        index_cli, ["--model", str(model), "--db", str(world), "-o", str(root / "idx"), "-q"]
    )
    assert r.exit_code == 0, r.output
    return {"world": world, "model": model, "idx": root / "idx", "root": root}


def _night_hits(world: Path, results: Path) -> dict[str, int]:
    """Night queries per camera within (5 m, 10 deg) of their true pose."""
    return {cam: n[-1] for cam, n in _hits(world, results, "night").items()}


def test_rig_and_sequence_localize_more_night_queries_for_every_camera(synth_world, tmp_path):
    w = synth_world
    base = [
        "--condition",
        "night",
        "--model",
        str(w["model"]),
        "--index",
        str(w["idx"]),
        "-q",
        "--threads",
        "2",
    ]
    night = w["world"] / "images" / "night"
    r = CliRunner().invoke(run_cli, [str(night), *base, "-o", str(tmp_path / "single.txt")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(
        run_cli, [str(night), *base, "-o", str(tmp_path / "rig.txt"), "--rig", "--sequence", "online"]
    )
    assert r.exit_code == 0, r.output
    single, rig = (
        _night_hits(w["world"], tmp_path / "single.txt"),
        _night_hits(w["world"], tmp_path / "rig.txt"),
    )
    assert all(rig[c] >= single[c] for c in rig) and sum(rig.values()) > sum(single.values()) + 3, (
        single,
        rig,
    )
    rows = [json.loads(x) for x in (tmp_path / "rig.jsonl").read_text().splitlines()]
    assert all(x["sequence"]["rig_cameras"] == 3 and x["sequence"]["mode"] == "online" for x in rows)
    assert sum(x["sequence"]["rig_turned"] for x in rows) < len(rows) / 4  # the database's way
    # each camera's pose follows from one vehicle pose through the rig
    rig_def = Rig.from_dataset(w["world"])
    poses = {x["name"]: Pose.from_list(x["pose"]) for x in rows}
    ts = next(iter(poses)).split("/")[-1]
    cars = [
        poses[f"night/{c}/{ts}"].cam_to_world() @ np.linalg.inv(rig_def.extrinsics[c])
        for c in ("left", "rear", "right")
    ]
    np.testing.assert_allclose(cars[0], cars[1], atol=1e-6)
    np.testing.assert_allclose(cars[0], cars[2], atol=1e-6)


def _hits(world: Path, results: Path, condition: str) -> dict[str, list[int]]:
    """Queries of ``condition`` per camera localized at each of the benchmark's thresholds."""
    from nightloc.runtime.core.pose import THRESHOLDS, localized, pose_errors
    from nightloc.runtime.readers import open_ground_truth

    gt = {q.submission_name: q for q in open_ground_truth(world).queries if q.condition == condition}
    hits = {c: [0] * len(THRESHOLDS) for c in ("left", "rear", "right")}
    for line in results.read_text().splitlines():
        name, *v = line.split()
        if name in gt:
            err = pose_errors(Pose.from_list([float(x) for x in v]), gt[name].pose)
            for i, th in enumerate(THRESHOLDS):
                hits[name.split("/")[0]][i] += localized(*err, th)
    return hits


def test_sequences_are_never_below_single_images_on_the_synthetic_night(offtheshelf_graph, tmp_path):
    """The seed-2 world, whose night has a hub: one camera online and offline against single
    images (offline was 0/0/0 and 0/0/2 night queries against 0/0/1 and 1/1/3 on the left and
    right cameras: the smoother crept on the hub), and the rig offline against the rig, at
    every threshold; in the rain, one camera online against single images."""
    from nightloc.synth import synthesize

    world = synthesize(tmp_path / "world", seed=2, route="drive")
    model = offtheshelf_graph.parent
    r = CliRunner().invoke(
        index_cli, ["--model", str(model), "--db", str(world), "-o", str(tmp_path / "idx"), "-q"]
    )
    assert r.exit_code == 0, r.output

    def hits_of(condition: str, variants: dict[str, list[str]]) -> dict[str, dict[str, list[int]]]:
        base = ["--condition", condition, "--model", str(model), "--index", str(tmp_path / "idx"), "-q"]
        hits = {}
        for name, extra in variants.items():
            out = tmp_path / f"{condition}_{name.replace('+', '_')}.txt"
            r = CliRunner().invoke(
                run_cli, [str(world / "images" / condition), *base, *extra, "-o", str(out)]
            )
            assert r.exit_code == 0, r.output
            hits[name] = _hits(world, out, condition)
        return hits

    def never_below(hits: dict[str, dict[str, list[int]]], seq: str, ref: str) -> None:
        for cam in ("left", "rear", "right"):
            assert all(a >= b for a, b in zip(hits[seq][cam], hits[ref][cam], strict=True)), (seq, hits)

    online = ["--sequence", "online"]
    hits = hits_of(
        "night",
        {
            "single": [],
            "online": online,
            "offline": ["--sequence", "offline"],
            "rig": ["--rig"],
            "rig+offline": ["--rig", "--sequence", "offline"],
        },
    )
    for seq, ref in (("online", "single"), ("offline", "single"), ("rig+offline", "rig")):
        never_below(hits, seq, ref)
    rows = [json.loads(x) for x in (tmp_path / "night_offline.jsonl").read_text().splitlines()]
    assert any(x["sequence"]["contrast"] is not None for x in rows)
    # in the rain, the left camera online was 0/0/1 against single images' 1/1/3 while 0.15 of
    # the posterior let a posed answer override retrieval (it now needs 0.3, ``min_posterior``)
    never_below(hits_of("night-rain", {"single": [], "online": online}), "online", "single")


def test_online_a_night_drive_is_not_taken_for_a_car_creeping_past_a_hub(offtheshelf_graph, tmp_path):
    """The seed-3 world's night drive (3.5 spacings per frame, each place in about one frame):
    online, the left camera's track crept backwards at 0.25 spacings per frame past a night hub
    and overrode a right single answer (1/1/2 night queries against single images' 1/1/3 at
    the three thresholds). Its stream does not fall as a creeping camera's would: the single
    answer stands (``sequence.pace`` below 0.2), and every camera is at least level with single
    images."""
    from nightloc.synth import synthesize

    world = synthesize(tmp_path / "world", seed=3, route="drive")
    model = offtheshelf_graph.parent
    r = CliRunner().invoke(
        index_cli, ["--model", str(model), "--db", str(world), "-o", str(tmp_path / "idx"), "-q"]
    )
    assert r.exit_code == 0, r.output
    base = ["--condition", "night", "--model", str(model), "--index", str(tmp_path / "idx"), "-q"]
    hits = {}
    for name, extra in (("single", []), ("online", ["--sequence", "online"])):
        out = tmp_path / f"{name}.txt"
        r = CliRunner().invoke(run_cli, [str(world / "images" / "night"), *base, *extra, "-o", str(out)])
        assert r.exit_code == 0, r.output
        hits[name] = _hits(world, out, "night")
    for cam in ("left", "rear", "right"):
        assert all(a >= b for a, b in zip(hits["online"][cam], hits["single"][cam], strict=True)), hits
    rows = [json.loads(x) for x in (tmp_path / "online.jsonl").read_text().splitlines()]
    creeping = [x for x in rows if x["sequence"]["pace"] is not None and x["sequence"]["pace"] < 0.2]
    assert creeping and all(x["sequence"]["fallback"] == "single" for x in creeping)


def test_rig_with_a_missing_camera_image_localizes_from_the_others(synth_world, tmp_path):
    w = synth_world
    q = tmp_path / "world"
    shutil.copytree(w["world"], q, symlinks=True)
    left = sorted((q / "images" / "night" / "left").iterdir())
    left[2].unlink()
    args = ["--condition", "night", "--model", str(w["model"]), "--index", str(w["idx"]), "-q", "--rig"]
    r = CliRunner().invoke(run_cli, [str(q / "images" / "night"), *args, "-o", str(tmp_path / "r.txt")])
    assert r.exit_code == 0, r.output
    rows = {json.loads(x)["name"]: json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()}
    ts = left[2].name
    assert f"night/left/{ts}" not in rows
    for cam in ("rear", "right"):
        row = rows[f"night/{cam}/{ts}"]
        assert row["pose"] is not None and row["sequence"]["rig_cameras"] == 2
    assert f"rear/{ts}" in (tmp_path / "r.txt").read_text()


@pytest.mark.parametrize("mode", ["online", "offline"])
def test_a_rig_that_waits_keeps_the_vehicles_answer(synth_world, tmp_path, mode):
    """Every camera's image of one timestamp taken again a microsecond later (the vehicle
    waits): that timestamp is a wait, and each camera keeps the pose of the one before."""
    w = synth_world
    shutil.copytree(w["world"], tmp_path / "world", symlinks=True)
    night = tmp_path / "world" / "images" / "night"
    for cam in ("left", "rear", "right"):
        frames = sorted((night / cam).iterdir())
        src = frames[4]
        (night / cam / f"{int(src.stem) + 1:016d}.jpg").symlink_to(src.resolve())
    args = ["--condition", "night", "--model", str(w["model"]), "--index", str(w["idx"]), "-q", "--rig"]
    r = CliRunner().invoke(run_cli, [str(night), *args, "--sequence", mode, "-o", str(tmp_path / "r.txt")])
    assert r.exit_code == 0, r.output
    rows = {json.loads(x)["name"]: json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()}
    ts = src.stem
    again = f"{int(ts) + 1:016d}"
    for cam in ("left", "rear", "right"):
        first, second = rows[f"night/{cam}/{ts}.jpg"], rows[f"night/{cam}/{again}.jpg"]
        assert second["sequence"]["wait"] is True and first["sequence"]["wait"] is False
        assert second["pose"] == first["pose"] and second["topk_names"][0] == first["topk_names"][0]
    assert sum(x["sequence"]["wait"] for x in rows.values()) == 3


def test_rig_needs_extrinsics_and_timestamps(gp_layout, tmp_path):
    r = _run(gp_layout, 1, tmp_path / "r.txt", "--rig")
    assert r.exit_code != 0 and "--rig needs" in r.output and not (tmp_path / "r.txt").exists()


def test_sequence_benchmark_cost_part_and_its_report(tmp_path):
    import subprocess
    import sys

    from benchmarks.report import section_sequence

    out = tmp_path / "seq.json"
    root = Path(__file__).resolve().parents[1]
    args = ["--parts", "cost", "--sizes", "1000", "--steps", "20", "--cores", "1", "--json", str(out)]
    bench = [sys.executable, str(root / "benchmarks" / "sequence.py")]
    r = subprocess.run([*bench, *args, "--set", "pace_memory=0.5"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    rows = doc["results"]["cost"]["runs"][0]["rows"][0]["filter"]
    assert {x["graph"] for x in rows} == {"order", "pose"} and all(x["online_ms"]["p50_ms"] > 0 for x in rows)
    assert all(0 < x["filter_ms"]["p50_ms"] <= x["online_ms"]["p50_ms"] for x in rows)  # a part of it
    assert all(x["offline_ms_per_frame"] > 0 and x["offline_plain_ms_per_frame"] > 0 for x in rows)
    assert doc["params"]["sequence_params"]["pace_memory"] == 0.5 != SequenceParams().pace_memory
    text = section_sequence(doc)
    assert "| 1,000 | order |" in text and "--parts cost" in text and "without the hub discount" in text
    for bad, says in (
        ("speeds=x", "--set speeds=x: 'x' is not a int"),
        ("pace_memory=1.5", "invalid sequence setting(s): pace_memory=1.5"),
        ("nope=1", "KEY a SequenceParams field"),
    ):
        r = subprocess.run([*bench, *args, "--set", bad], capture_output=True, text=True)
        assert r.returncode != 0 and says in r.stderr and "Traceback" not in r.stderr


def test_sequence_report_sums_the_synthetic_seeds_against_each_variants_base():
    """The per-route tables show the first seed; the summary sums, over seeds and routes, the
    queries each variant localizes more or fewer than its base (4 queries per camera here); the
    rig's base is single images."""
    from benchmarks.report import section_sequence

    rows = []
    for seed, single, online, rig in (
        (3, [50, 50, 50], [50, 50, 75], [75, 75, 75]),
        (5, [25, 25, 50], [0, 25, 50], [25, 25, 25]),
    ):
        for variant, pct in (("single", single), ("online", online), ("rig", rig)):
            cams = {c: pct for c in ("left", "rear", "right")} | {
                f"{c}_n": 4 for c in ("left", "rear", "right")
            }
            rows.append({"seed": seed, "route": "drive", "queries": "night", "variant": variant, **cams})
    doc = {"results": {"synthetic": {"runs": [{"model": "m", "command": "c", "rows": rows}]}}}
    text = section_sequence(doc)
    assert "Synthetic world (seed 3, `--route drive`)" in text and "(seed 5," not in text
    assert "| night | online | 50/50/75 | 50/50/75 | 50/50/75 |" in text
    # seed 3 gains a query at (5 m, 10 deg), seed 5 loses one at (0.25 m, 2 deg): 3 cells of 18 below
    assert "| night (8 per camera) | online vs single | -1/+0/+1 | -1/+0/+1 | -1/+0/+1 | 3 of 18 |" in text
    # seed 3's rig gains a query at every threshold, seed 5's loses one at (5 m, 10 deg)
    assert "| night (8 per camera) | rig vs single | +1/+1/+0 | +1/+1/+0 | +1/+1/+0 | 3 of 18 |" in text


def test_rig_messages_say_what_is_wrong():
    from types import SimpleNamespace

    from nightloc.runtime.core.errors import FormatError
    from nightloc.runtime.readers.robotcar import dataset_name
    from nightloc.runtime.sequence.runner import SequenceOptions, SequenceRunner

    with pytest.raises(FormatError, match="camera folder 'front' is not one of the RobotCar Seasons rig's"):
        dataset_name("images/night/front/1418235223450115.png")
    with pytest.raises(FormatError, match="not under images/<condition>/<camera>/"):
        dataset_name("images/night/1418235223450115.png")
    recs = [ImageRecord(f"db/{i}.jpg", Path("x"), "overcast-reference", place=i) for i in range(3)]
    loc = SimpleNamespace(index=SimpleNamespace(records=recs, path=Path("IDX")), k=10)
    with pytest.raises(NightlocError) as e:
        SequenceRunner(loc, SequenceOptions(None, rig=Rig({"rear": np.eye(4)})))  # type: ignore[arg-type]
    assert str(e.value) == "IDX: --rig needs database poses, and 3 of the index's 3 images have none"


def test_online_a_moving_answer_that_stays_on_one_image_is_a_hub_and_the_single_answer_stands():
    """The sequence's answer (place 10, moving at 0.5 spacings per frame, confirmed by
    retrieval) stays on one image frame after frame: after 2 / 0.5 = 4 frames a hub holds the
    track and the single top-1 (place 30) stands; a stopped track may stay, and the rule can be
    switched off."""
    chart = OrderChart(np.arange(50))
    params = SequenceParams()
    v = params.velocities
    moving, stopped = int(np.argmin(np.abs(v - 0.5))), len(v) + int(np.argmin(np.abs(v - 0.5)))

    obs = Observation([30, 10, 40, 1], [0.9, 0.89, 0.5, 0.4])
    for code, p, want in (
        (moving, params, [10] * 4 + [30] * 4),
        (stopped, params, [10] * 8),
        (moving, SequenceParams(held_frames=0), [10] * 8),
    ):
        d = Decider(chart, p)
        got = [d.online(_two_states((10, 30), code, (0.8, 0.1, 0.1), 50), obs) for _ in range(8)]
        assert [x.db_id for x in got] == want
        assert [x.fallback for x in got] == ["single" if w == 30 else None for w in want]
    with pytest.raises(ValueError, match="held_frames"):
        SequenceParams(held_frames=float("nan"))


def _street(x: np.ndarray, night: bool, seed: int = 0) -> np.ndarray:
    """Descriptors of views at positions ``x`` (spacings) along one street: scene content that
    changes within a spacing or two on a shared part, unit length; ``night``: another domain
    (its own offset) and more noise per frame."""
    rng = np.random.default_rng(seed)
    knots = rng.standard_normal((100, 64))
    shared, dark = rng.standard_normal(64), rng.standard_normal(64)
    w = np.exp(-0.5 * ((np.asarray(x, float)[:, None] - np.arange(100)[None]) / 1.0) ** 2)
    v = w @ knots / np.sqrt((w**2).sum(1, keepdims=True)) + 2.0 * shared
    noise = np.random.default_rng(seed + 1 + night).standard_normal(v.shape)
    v = v + (1.5 * dark + 0.3 * noise if night else 0.2 * noise)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_the_stream_falls_as_fast_as_the_database_at_its_own_pace():
    """The database's similarity falls with the offset between its images; a night stream
    creeping at 0.25 spacings per frame falls (its frames are more alike at a lag of 1 than at
    4-10) by more than 0.2 of what the database shows at that pace, one driving 5 spacings per
    frame (a new place in every frame) by less, though night frames' own level is another."""
    db = _street(np.arange(90), night=False)
    fall = Fall.of(OrderChart(np.arange(90)), lambda ids: db[np.asarray(ids)])
    assert fall is not None
    assert np.all(np.diff(fall.curve[:5]) < 0)  # alike nearby, less so further away
    assert fall.expected(0.25) > 0.05 and fall.expected(0.25, 1) < fall.expected(0.25)
    got = {}
    for name, x in (("creeps", 10 + 0.25 * np.arange(16)), ("drives", 5.0 * np.arange(16))):
        watch = PaceWatch(10)
        got[name] = []
        for d in _street(x, night=True):
            watch.push(d)
            got[name].append(watch.ratio(fall, 0.25))
        assert got[name][:4] == [None] * 4  # no frame 4 back yet
    assert all(r > 0.2 for r in got["creeps"][4:]), got
    assert all(r < 0.2 for r in got["drives"][4:]), got
    assert Fall.of(OrderChart(np.arange(2)), lambda ids: db[np.asarray(ids)]) is None


def test_online_a_slow_track_whose_stream_does_not_slow_down_is_a_hub():
    """A track at 0.25 spacings per frame on place 10, confirmed by retrieval, against the
    single top-1 (place 30): from the fifth frame (the first with a frame 4 back) the stream of
    a car that sees a new place in every frame says the track is not its motion, and the
    single answer stands, with ``sequence.pace`` below 0.2; a stream that creeps keeps the
    sequence's answer, as do a faster track (no pace measured) and the rule switched off."""
    chart = OrderChart(np.arange(90))
    db = _street(np.arange(90), night=False)
    fall = Fall.of(chart, lambda ids: db[np.asarray(ids)])
    params = SequenceParams(held_frames=0)
    v = params.velocities
    slow, fast = int(np.argmin(np.abs(v - 0.25))), int(np.argmin(np.abs(v - 2.0)))
    streams = {"creeps": 10 + 0.25 * np.arange(8), "drives": 5.0 * np.arange(8)}
    off = SequenceParams(held_frames=0, pace_ratio=0)
    for stream, code, p, want in (
        ("drives", slow, params, [10] * 4 + [30] * 4),
        ("creeps", slow, params, [10] * 8),
        ("drives", fast, params, [10] * 8),
        ("drives", slow, off, [10] * 8),
    ):
        d = Decider(chart, p, fall)
        got = [
            d.online(
                _two_states((10, 30), code, (0.8, 0.1, 0.1), 90),
                Observation([30, 10, 40, 1], [0.9, 0.89, 0.5, 0.4], descriptor=q),
            )
            for q in _street(streams[stream], night=True)
        ]
        assert [x.db_id for x in got] == want, (stream, code)
        assert [x.fallback for x in got] == ["single" if w == 30 else None for w in want]
        paces = [x.pace for x in got]
        assert paces[:4] == [None] * 4
        if code == fast:
            assert paces[4:] == [None] * 4
        else:
            assert all((x < 0.2) == (stream == "drives") for x in paces[4:]), paces
    with pytest.raises(ValueError, match="pace_ratio"):
        SequenceParams(pace_ratio=1.5)
