"""Sequences and camera rigs: one image vs ``--sequence online|offline`` vs ``--rig``, on every route.

(a) Gardens Point 100..199 (``../shared/data``): night_right walks against day_left and day_right,
    the database at every 1, 2 and 3 frames, on a route matrix (:func:`routes`): forward,
    reverse, 0.5x / 2x / 3x speed, stop-and-go, 30 % random drops, a mid-route start, a
    teleport, a detour off the database and a loop; R@1 within +-2 frames. And the cold start
    (``cold_start``): online R@1 on the walk's last 30 % of places, reached from the start,
    started there forward, and started there in reverse.
(b) Nordland: winter walks against the summer database on places 1788..2287 (outside the
    project's training places; ``--nordland-places`` for others), the same matrix, R@1 within
    +-1 and +-2 frames.
(c) The synthetic world, each query route of ``nightloc-synth --route`` (drive, reverse,
    stop-and-go, scattered) and world seed (``--seeds``): night and day sequences of all three
    cameras, % localized at (0.25 m, 2 deg) / (0.5 m, 5 deg) / (5 m, 10 deg), single camera and
    rig.
(d) The filter's cost per query at 1k, 20k and 1M database entries.
(e) Deployment sizes for streams: Gardens Point R@1 (single, online) against describe time per
    frame at 160 / 240 / 320 / 512 / 1024 px, fp32 and int8.

Descriptors come from the exported model (``--model``, or the off-the-shelf ImageNet
EfficientNet-Lite0 exported at ``--side``); each database is searched exactly in memory (what
the HNSW index approximates) so that one set of descriptors serves every route, and the
sequence model and its fallback are the product's own
(:class:`~nightloc.runtime.sequence.runner.SequenceRunner`).

    .venv/bin/python benchmarks/sequence.py --json benchmarks/results/sequence.json
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import limit_cores_from_argv  # noqa: E402

_CORES = limit_cores_from_argv()

import argparse  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from types import SimpleNamespace  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.common import (  # noqa: E402
    DATA,
    command_line,
    log,
    machine_info,
    machine_line,
    result_doc,
    summarize,
    write_result,
)
from nightloc.runtime.core import (  # noqa: E402
    ImageRecord,  # noqa: E402
    Localization,  # noqa: E402
    localized,
    pose_errors,
)
from nightloc.runtime.describe import Describer  # noqa: E402
from nightloc.runtime.imaging import read_image  # noqa: E402
from nightloc.runtime.sequence import (  # noqa: E402
    Decider,
    Fall,
    Observation,
    OrderChart,
    PoseChart,
    Rig,
    SequenceFilter,
    SequenceOptions,
    SequenceParams,
    SequenceRunner,
    Step,
    decide,
)

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
#: the cost part's database fall (Gardens Point day_left's, per place: :mod:`~nightloc.runtime.sequence.pace`)
COST_FALL = Fall(
    np.array([0.965, 0.923, 0.881, 0.844, 0.828, 0.813, 0.801, 0.790, 0.781, 0.770, 0.760, 0.750, 0.746])
)
#: the cost part's descriptor size (EfficientNet-Lite0's 1280)
COST_DIM = 1280
K = 10
SIDES = (160, 240, 320, 512, 1024)


class MemoryIndex:
    """Exact inner-product search over stored descriptors (the interface the runner uses)."""

    def __init__(self, records: list[ImageRecord], vectors: np.ndarray) -> None:
        self.records, self._v, self.path = records, np.asarray(vectors, np.float32), Path("memory")

    def search(self, d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        s = self._v @ np.asarray(d, np.float32)
        k = min(k, len(s))
        ids = np.argpartition(-s, k - 1)[:k]
        ids = ids[np.argsort(-s[ids], kind="stable")]
        return ids, s[ids]

    def vectors(self, ids: Any) -> np.ndarray:
        return self._v[np.asarray(ids, np.int64)]


def describe(describer: Describer, paths: list[Path], condition: str, *aliases: str) -> np.ndarray:
    """Descriptors of ``paths`` through the branch of ``condition``, or of the first of
    ``aliases`` the model knows (a model trained on Gardens Point names its conditions by the
    folders: ``day_left``, ``night_right``)."""
    table = describer.manifest.bin_table
    b = describer.bin_for(next((n for n in (condition, *aliases) if n in table), condition))
    return np.stack([describer.describe_bin(read_image(p), b) for p in paths])


def localizations(index: MemoryIndex, names: list[str], descs: np.ndarray, topk: int) -> list[Localization]:
    out = []
    for n, d in zip(names, descs, strict=True):
        ids, sc = index.search(d, max(topk, K))
        out.append(
            Localization(
                name=n,
                pose=index.records[int(ids[0])].pose,
                topk_names=[index.records[int(i)].name for i in ids[:K]],
                topk_scores=[float(s) for s in sc[:K]],
                timings={},
                topk_ids=[int(i) for i in ids[:K]],
                descriptor=d,
                cand_ids=ids,
                cand_scores=sc.astype(np.float64),
            )
        )
    return out


def answers(
    index: MemoryIndex,
    names: list[str],
    locs: list[Localization],
    options: SequenceOptions | None,
    listed: bool = False,
) -> list[Localization]:
    if options is None:
        return locs
    locs = copy.deepcopy(locs)
    SequenceRunner(SimpleNamespace(index=index, k=K), options).apply(names, locs, listed=listed)  # type: ignore[arg-type]
    return locs


# -- the route matrix ----------------------------------------------------------------------------
#: route classes of a walk of n frames
ROUTES = (
    "forward",
    "reverse",
    "0.5x",
    "2x",
    "3x",
    "stop-and-go",
    "drops 30%",
    "mid-route start",
    "teleport",
    "detour",
    "loop",
)


def routes(n: int, seed: int = 0) -> dict[str, tuple[list[int], set[int]]]:
    """Each route class: (the walk's frame indices in order, frames whose place the database
    leaves out). 0.5x shows every frame twice; stop-and-go waits 3-8 frames every 12; the
    teleport skips from 40 % to 70 % of the walk; the detour's 40-60 % stretch is not in the
    database (a street the map does not have); the loop walks there and back."""
    rng = np.random.default_rng(seed)
    walk = list(range(n))
    stop: list[int] = []
    for i in walk:
        stop += [i] * (1 + (int(rng.integers(3, 9)) if i % 12 == 6 else 0))
    drops = sorted(rng.choice(n, int(round(0.7 * n)), replace=False).tolist())
    a, b, c = int(0.4 * n), int(0.6 * n), int(0.7 * n)
    return {
        "forward": (walk, set()),
        "reverse": (walk[::-1], set()),
        "0.5x": ([i for i in walk for _ in range(2)], set()),
        "2x": (walk[::2], set()),
        "3x": (walk[::3], set()),
        "stop-and-go": (stop, set()),
        "drops 30%": (drops, set()),
        "mid-route start": (walk[a:], set()),
        "teleport": (walk[:a] + walk[c:], set()),
        "detour": (walk, set(range(a, b))),
        "loop": (walk + walk[-2::-1], set()),
    }


def place_index(
    db_desc: np.ndarray, db: str, files: list[str], keep: list[int]
) -> tuple[list[ImageRecord], MemoryIndex]:
    """The database of the places ``keep``: their records and index."""
    recs = [ImageRecord(f"{db}/{files[i]}", Path(files[i]), "overcast-reference", place=i) for i in keep]
    return recs, MemoryIndex(recs, db_desc[keep])


def walk_localizations(
    index: MemoryIndex, q_desc: np.ndarray, query: str, files: list[str], walk: list[int], topk: int
) -> tuple[list[str], list[Localization]]:
    """(query names, localizations) of ``walk``: names unique in walk order (a frame shown twice
    is two frames); the list gives the order."""
    names = [f"{query}/f{k:04d}_{files[i]}" for k, i in enumerate(walk)]
    return names, localizations(index, names, q_desc[walk], topk)


def place_set(
    db_desc: np.ndarray,
    q_desc: np.ndarray,
    db: str,
    query: str,
    files: list[str],
    strides: tuple[int, ...],
    tolerances: tuple[int, ...],
    params: SequenceParams,
) -> list[dict[str, Any]]:
    """The route matrix on one place set (descriptors of ``files`` in both folders)."""
    rows = []
    for stride in strides:
        for route, (walk, off) in routes(len(files)).items():
            keep = [i for i in range(0, len(files), stride) if i not in off]
            recs, index = place_index(db_desc, db, files, keep)
            names, locs = walk_localizations(index, q_desc, query, files, walk, params.topk)
            on_map = [k for k, i in enumerate(walk) if i not in off]
            row: dict[str, Any] = {
                "db": db,
                "query": query,
                "db_stride": stride,
                "route": route,
                "queries": len(on_map),
            }
            for mode in ("single", "online", "offline"):
                opts = None if mode == "single" else SequenceOptions(mode, params, None)
                got = answers(index, names, locs, opts, listed=True)
                for tol in tolerances:
                    hits = [abs(walk[k] - recs[got[k].topk_ids[0]].place) <= tol for k in on_map]
                    row[f"{mode}_r1_pm{tol}"] = round(100 * float(np.mean(hits)), 1)
                if mode != "single":
                    row[f"{mode}_fallbacks"] = sum(g.sequence.get("fallback") is not None for g in got)
            rows.append(row)
            log("  " + json.dumps(row))
    return rows


def cold_start(
    db_desc: np.ndarray,
    q_desc: np.ndarray,
    db: str,
    files: list[str],
    strides: tuple[int, ...],
    params: SequenceParams,
    tail: float = 0.3,
) -> list[dict[str, Any]]:
    """Online R@1 (within +-2 frames) on the walk's last ``tail`` of places, reached three ways:
    by the forward walk from the start (a track arrives there), by a forward walk that starts
    there, and by the reverse walk (which starts there). Whether the reverse walk's online loss
    is its direction or its cold start."""
    n = len(files)
    last = list(range(int(round((1 - tail) * n)), n))
    scored = set(last)
    walks = {"forward from the start": list(range(n)), "forward from there": last, "reverse": last[::-1]}
    rows = []
    for stride in strides:
        recs, index = place_index(db_desc, db, files, list(range(0, n, stride)))
        row: dict[str, Any] = {"db": db, "db_stride": stride, "places": [last[0], last[-1]]}
        for label, walk in walks.items():
            names, locs = walk_localizations(index, q_desc, "night_right", files, walk, params.topk)
            for mode, opts in (("single", None), ("online", SequenceOptions("online", params, None))):
                got = answers(index, names, locs, opts, listed=True)
                hits = [
                    abs(i - recs[g.topk_ids[0]].place) <= 2
                    for i, g in zip(walk, got, strict=True)
                    if i in scored
                ]
                row[f"{label}: {mode}"] = round(100 * float(np.mean(hits)), 1)
        rows.append(row)
        log("  " + json.dumps(row))
    return rows


#: (file names, night_right descriptors, each day side's descriptors) of a Gardens Point place range
GardensPoint = tuple[list[str], np.ndarray, dict[str, np.ndarray]]


def gardens_point_descriptors(describer: Describer, places: range) -> GardensPoint:
    """The night_right walk's and both day sides' descriptors of ``places``."""
    root = DATA / "gardens-point-100-199"
    files = [f"Image{p:03d}.jpg" for p in places]
    q = describe(describer, [root / "night_right" / f for f in files], "night", "night_right")
    sides = {
        db: describe(describer, [root / db / f for f in files], "overcast-reference", db)
        for db in ("day_left", "day_right")
    }
    return files, q, sides


def gardens_point(gp: GardensPoint, params: SequenceParams) -> list[dict[str, Any]]:
    files, q, sides = gp
    strides, tolerances = (1, 2, 3), (2,)
    return [
        r
        for db, d in sides.items()
        for r in place_set(d, q, db, "night_right", files, strides, tolerances, params)
    ]


def gardens_point_cold_start(gp: GardensPoint, params: SequenceParams) -> list[dict[str, Any]]:
    files, q, sides = gp
    return [r for db, d in sides.items() for r in cold_start(d, q, db, files, (1, 2, 3), params)]


def nordland(
    describer: Describer, params: SequenceParams, places: range = range(1788, 2288)
) -> list[dict[str, Any]]:
    """The route matrix on Nordland's ``places`` (indices in file order)."""
    root = DATA / "nordland-64x32"
    files = sorted(p.name for p in (root / "summer").iterdir())[places.start : places.stop]
    d = describe(describer, [root / "summer" / f for f in files], "overcast-reference")
    q = describe(describer, [root / "winter" / f for f in files], "overcast-winter")
    return place_set(d, q, "summer", "winter", files, (1, 2), (1, 2), params)


# -- (c) the synthetic world ---------------------------------------------------------------------
def synthetic(
    describer: Describer, params: SequenceParams, seed: int, route: str = "drive"
) -> list[dict[str, Any]]:
    from nightloc.runtime.readers import open_ground_truth
    from nightloc.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        world = Path(tmp) / "world"
        synthesize(world, seed=seed, route=route)
        ds = open_ground_truth(world)
        db = ds.database
        index = MemoryIndex(db, describe(describer, [r.path for r in db], "overcast-reference"))
        rig = Rig.from_dataset(world)
        rows = []
        for group, conds in (
            ("night", ("night", "night-rain")),
            ("day", ("dawn", "overcast-summer", "overcast-winter", "sun")),
        ):
            qs = [q for q in ds.queries if q.condition in conds]
            descs = np.concatenate(
                [describe(describer, [q.path for q in qs if q.condition == c], c) for c in conds]
            )
            qs = [q for c in conds for q in qs if q.condition == c]
            names = [q.name for q in qs]
            locs = localizations(index, names, descs, params.topk)
            variants = {
                "single": None,
                "online": SequenceOptions("online", params),
                "offline": SequenceOptions("offline", params),
                "rig": SequenceOptions(None, params, rig=rig),
                "rig+online": SequenceOptions("online", params, rig=rig),
                "rig+offline": SequenceOptions("offline", params, rig=rig),
            }
            for name, opts in variants.items():
                got = answers(index, names, locs, opts)
                row: dict[str, Any] = {"seed": seed, "route": route, "queries": group, "variant": name}
                for cam in ("left", "rear", "right"):
                    mine = [
                        (loc, q)
                        for loc, q in zip(got, qs, strict=True)
                        if q.camera == cam and q.pose is not None
                    ]
                    errs = [pose_errors(loc.pose, q.pose) for loc, q in mine]
                    row[cam] = [
                        round(100 * float(np.mean([localized(*e, th) for e in errs])), 1) for th in THRESHOLDS
                    ]
                    row[f"{cam}_n"] = len(mine)
                rows.append(row)
                log("  " + json.dumps(row))
        return rows


# -- (d) cost ------------------------------------------------------------------------------------
def cost(sizes: tuple[int, ...], steps: int, params: SequenceParams, rounds: int = 1) -> list[dict[str, Any]]:
    """Filter + fallback cost per frame on a walk 1 m apart through a database of ``n``, two
    kinds of evidence: ``tracking`` (the walk's place scores above a clutter of candidates
    anywhere, as in a night walk the sequence follows) and ``lost`` (random scores: the
    newborn states never settle, the most states a frame can hold). Each frame carries a
    descriptor, and the fallback a database fall (:data:`COST_FALL`), so the pace a slow track
    needs is read as in a run (:mod:`~nightloc.runtime.sequence.pace`). Posed steps carry a 10 Hz
    camera's timestamps with 2 % jitter, as real ones do. Each case's walk is replayed
    ``rounds`` times, every size's cases taking turns: a host whose speed drifts by the minute
    shows it in the spread of the rounds' medians instead of in one case or one size."""
    rng = np.random.default_rng(0)
    jitter = np.random.default_rng(1)
    frames = np.random.default_rng(2)  # the descriptors: the walks' own draws stay as they were
    cases, built = [], {}
    for n in sizes:
        x = np.arange(n, dtype=np.float64)
        centres = np.stack([x, rng.normal(0, 0.3, n), np.zeros(n)], axis=1)
        axes = np.tile([1.0, 0.0, 0.0], (n, 1))
        t0 = time.perf_counter()
        charts = (("order", OrderChart(np.arange(n))), ("pose", PoseChart(centres, axes)))
        built[n] = time.perf_counter() - t0
        cases += [
            (n, kind, chart, evidence, _cost_walk(rng, jitter, frames, n, steps, params, kind, evidence))
            for kind, chart in charts
            for evidence in ("tracking", "lost")
        ]
    # every size and case takes its turn in each round: a slow minute lands on all of them
    timed: dict[tuple[int, str, str], list[tuple[list[float], list[float], float]]] = {}
    for _ in range(max(1, rounds)):
        for n, kind, chart, evidence, walk in cases:
            timed.setdefault((n, kind, evidence), []).append(_time_walk(chart, params, walk))
    rows = []
    for n, kind, _, evidence, _ in cases:
        got = timed[(n, kind, evidence)]
        online = [t for r in got for t in r[0]]
        rows.append(
            {
                "n": n,
                "graph": kind,
                "evidence": evidence,
                "rounds": len(got),
                "online_ms": summarize(online),
                "filter_ms": summarize([t for r in got for t in r[1]]),
                # each round's p50: the lowest is the host at its quietest
                "online_round_p50_ms": [round(summarize(r[0])["p50_ms"], 4) for r in got],
                "offline_ms_per_frame": round(1000 * float(np.median([r[2] for r in got])), 4),
                "offline_plain_ms_per_frame": round(1000 * float(np.median([r[3] for r in got])), 4),
                "charts_built_s": round(built[n], 2),
            }
        )
        log(f"  cost n={n} {kind} {evidence}: online p50 {rows[-1]['online_ms']['p50_ms']:.3f} ms")
    return [{"filter": rows}]


def _cost_walk(
    rng: np.random.Generator,
    jitter: np.random.Generator,
    frames: np.random.Generator,
    n: int,
    steps: int,
    params: SequenceParams,
    kind: str,
    evidence: str,
) -> list[tuple[Observation, Step]]:
    """The cost benchmark's walk: one observation and step per frame."""
    walk = []
    true = 100
    for _ in range(steps):
        true = min(n - 1, true + 1)
        near = np.clip(true + rng.integers(-3, 4, 10), 0, n - 1)
        ids = np.unique(np.concatenate([near, rng.integers(0, n, params.topk)]))[: params.topk]
        scores = rng.normal(0.5, 0.03, n)
        if evidence == "tracking":
            scores[true] += 0.1
        order = np.argsort(-scores[ids], kind="stable")
        desc = frames.standard_normal(COST_DIM).astype(np.float32)
        obs = Observation(ids[order], scores[ids][order], lambda j, s=scores: s[j], descriptor=desc)
        # posed: a 10 Hz camera's timestamps, 2 % jitter (every step's reach differs)
        walk.append((obs, Step(1, 0.1 * (1 + 0.02 * jitter.normal()) if kind == "pose" else None)))
    return walk


def _time_walk(
    chart: OrderChart | PoseChart, params: SequenceParams, walk: list[tuple[Observation, Step]]
) -> tuple[list[float], list[float], float, float]:
    """(seconds per frame online: filter and fallback; the filter alone; offline per frame;
    offline per frame without the hub discount, side by side) of one pass over ``walk``."""
    filt, decider = SequenceFilter(chart, params), Decider(chart, params, COST_FALL)
    online, alone, results = [], [], []
    for obs, step in walk:
        t0 = time.perf_counter()
        results.append(filt.step(obs, step))
        t1 = time.perf_counter()
        decider.online(results[-1], obs)
        online.append(time.perf_counter() - t0)
        alone.append(t1 - t0)
    offline = [_time_offline(chart, p, walk) for p in (params, dataclasses.replace(params, hub_weight=0))]
    return online, alone, offline[0], offline[1]


def _time_offline(
    chart: OrderChart | PoseChart, params: SequenceParams, walk: list[tuple[Observation, Step]]
) -> float:
    """Seconds per frame offline: a new filter's forward pass (its hubs read from the whole
    walk), smoothing and the fallback."""
    observations = [o for o, _ in walk]
    t0 = time.perf_counter()
    forward = SequenceFilter(chart, params, online=False).forward_pass(observations, [s for _, s in walk])
    decide(chart, params, forward, observations, "offline")
    return (time.perf_counter() - t0) / len(walk)


# -- (e) deployment sizes --------------------------------------------------------------------------
def sizes(tmp: Path, params: SequenceParams, cores: int) -> list[dict[str, Any]]:
    """R@1 (single, online; forward walk, database every frame) and describe time per frame at
    each side, fp32 and int8 (calibrated on ../shared's unpaired RobotCar day/night frames)."""
    root = DATA / "gardens-point-100-199"
    files = [f"Image{p:03d}.jpg" for p in range(100, 200)]
    calib = _calibration(tmp / "calibration", DATA / "robotcar-day-night-unpaired")
    rows = []
    for side in SIDES:
        for precision in ("fp32", "int8"):
            model = _offtheshelf(
                tmp / f"{side}-{precision}", side, int8_calibration=calib if precision == "int8" else None
            )
            d = Describer(model, precision=precision, threads=cores)
            t0 = time.perf_counter()
            q = describe(d, [root / "night_right" / f for f in files], "night", "night_right")
            ms = 1000 * (time.perf_counter() - t0) / len(files)
            row: dict[str, Any] = {"side": side, "precision": precision, "describe_ms": round(ms, 1)}
            row["fps"] = round(1000 / ms, 1)
            for db in ("day_left", "day_right"):
                dd = describe(d, [root / db / f for f in files], "overcast-reference", db)
                got = place_set(dd, q, db, "night_right", files, (1,), (2,), params)
                fwd = next(r for r in got if r["route"] == "forward")
                row[f"{db}_single"] = fwd["single_r1_pm2"]
                row[f"{db}_online"] = fwd["online_r1_pm2"]
                row[f"{db}_offline"] = fwd["offline_r1_pm2"]
            rows.append(row)
            log("  " + json.dumps(row))
    return rows


def _calibration(out: Path, src: Path) -> Path:
    """A calibration folder named by condition: the unpaired RobotCar day and night frames."""
    for sub, cond in (("day", "overcast-reference"), ("night", "night")):
        (out / cond).mkdir(parents=True, exist_ok=True)
        for f in sorted((src / sub).iterdir()):
            (out / cond / f.name).symlink_to(f)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=None, help="exported model dir [default: off-the-shelf]")
    ap.add_argument("--label", default=None, help="the model's name in the tables [default: its folder]")
    ap.add_argument("--side", type=int, default=320, help="max side of the off-the-shelf export")
    ap.add_argument("--parts", default="gardens_point,cold_start,nordland,synthetic,cost,sizes")
    ap.add_argument(
        "--gp-places", default="100-199", help="Gardens Point places (a trained model: the held-out 170-199)"
    )
    ap.add_argument(
        "--nordland-places", default="1788-2287", help="Nordland places (file order; others are held out)"
    )
    ap.add_argument("--sizes", default="1000,20000,1000000")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=5, help="cost: passes per walk, all cases taking turns")
    ap.add_argument("--seeds", default="0,1,2,3", help="synthetic world seeds (the tables show the first)")
    ap.add_argument("--routes", default="drive,reverse,stop-and-go,scattered", help="synthetic query routes")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a sequence setting other than its default (SequenceParams), e.g. --set pace_memory=0.5",
    )
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--merge", action="store_true", help="keep what --json holds of other parts and other models"
    )
    a = ap.parse_args(argv)
    started = time.time()
    machine = machine_info()
    log(machine_line(machine))
    params = settings(a.set)
    parts = a.parts.split(",")
    lo, hi = (int(x) for x in a.gp_places.split("-"))
    results: dict[str, Any] = {}
    label = a.label or (
        a.model.name if a.model else f"off-the-shelf EfficientNet-Lite0, {a.side} px, 3 scales"
    )
    cmd = command_line()

    def store(part: str, rows: Any, model: str, **extra: Any) -> None:
        # the load over the run so far with it: a merged file keeps each part's own
        load = {"loadavg_start": machine.get("loadavg"), "loadavg_end": list(os.getloadavg())}
        results[part] = {"runs": [{"model": model, "command": cmd, "rows": rows, **load, **extra}]}

    with tempfile.TemporaryDirectory() as tmp:
        model_dir = a.model
        if model_dir is None and set(parts) & {"gardens_point", "cold_start", "nordland", "synthetic"}:
            model_dir = _offtheshelf(Path(tmp) / "m", a.side)
        describer = Describer(model_dir, threads=a.cores) if model_dir is not None else None
        if {"gardens_point", "cold_start"} & set(parts):
            gp = gardens_point_descriptors(describer, range(lo, hi + 1))  # type: ignore[arg-type]
            if "gardens_point" in parts:
                store("gardens_point", gardens_point(gp, params), label)
            if "cold_start" in parts:
                store("cold_start", gardens_point_cold_start(gp, params), label)
        if "nordland" in parts:
            n_lo, n_hi = (int(x) for x in a.nordland_places.split("-"))
            rows = nordland(describer, params, range(n_lo, n_hi + 1))  # type: ignore[arg-type]
            store("nordland", rows, label, places=[n_lo, n_hi])
        if "synthetic" in parts:
            syn, syn_label = describer, label
            if a.model is None:
                syn = Describer(_offtheshelf(Path(tmp) / "s", 160, scales="1"), threads=a.cores)
                syn_label = "off-the-shelf EfficientNet-Lite0, 160 px"
            rows = [
                r
                for seed in (int(x) for x in a.seeds.split(","))
                for route in a.routes.split(",")
                for r in synthetic(syn, params, seed, route)  # type: ignore[arg-type]
            ]
            store("synthetic", rows, syn_label)
        if "cost" in parts:
            sizes_ = tuple(int(s) for s in a.sizes.split(","))
            store("cost", cost(sizes_, a.steps, params, a.rounds), "-")
        if "sizes" in parts:
            store(
                "sizes",
                sizes(Path(tmp) / "sizes", params, a.cores),
                "off-the-shelf EfficientNet-Lite0, 3 scales",
            )
    if a.merge and a.json and a.json.is_file():
        results = merge(json.loads(a.json.read_text()).get("results", {}), results)
    doc = result_doc("sequence", {"sequence_params": params.__dict__}, results, started, machine)
    if a.json:
        write_result(a.json, doc)
        log(f"wrote {a.json}")
    return 0


def settings(pairs: list[str]) -> SequenceParams:
    """The default :class:`SequenceParams` with ``KEY=VALUE`` pairs replaced (each value read as
    its field's type)."""
    base = SequenceParams()
    fields = {f.name for f in dataclasses.fields(base)}
    over: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in fields:
            raise SystemExit(f"--set {pair}: expected KEY=VALUE with KEY a SequenceParams field")
        try:
            over[key] = type(getattr(base, key))(value)
        except ValueError:
            raise SystemExit(
                f"--set {pair}: {value!r} is not a {type(getattr(base, key)).__name__}"
            ) from None
    try:
        return dataclasses.replace(base, **over)
    except ValueError as e:
        raise SystemExit(f"--set: {e}") from None


def merge(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``old`` with ``new``'s runs: a run of the same part and model replaces the stored one."""
    out = {k: {"runs": list(v["runs"])} for k, v in old.items()}
    for part, v in new.items():
        runs = out.setdefault(part, {"runs": []})["runs"]
        for run in v["runs"]:
            runs[:] = [r for r in runs if r["model"] != run["model"]] + [run]
    return out


def _offtheshelf(
    tmp: Path, side: int, scales: str = "1,0.7071,0.5", int8_calibration: Path | None = None
) -> Path:
    """The off-the-shelf ImageNet EfficientNet-Lite0 (N_S=0) exported at ``side`` px."""
    tmp.mkdir(parents=True, exist_ok=True)
    bindir = Path(sys.executable).parent
    ckpt = tmp / "m.pt"
    init = [str(bindir / "nightloc-train"), "init", "--arch", "efficientnet_lite0", "--n-specific", "0"]
    subprocess.run([*init, "-o", str(ckpt)], check=True, capture_output=True)
    out = tmp / "onnx"
    export = [str(bindir / "nightloc-export"), str(ckpt), "-o", str(out), "--max-side", str(side)]
    export += ["--scales", scales]
    if int8_calibration is not None:
        export += ["--int8", "--calibration", str(int8_calibration)]
    subprocess.run(export, check=True, capture_output=True)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
