"""nightloc-eval: benchmark percentages, error distributions and Recall@k of a run.

* % of queries localized within (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) per condition,
  for "day-all" and "night-all" and overall; a query with no estimate is a failure;
* cumulative distributions of position and rotation error as PNG plots (matplotlib, the
  optional ``[plots]`` extra);
* Recall@1/5/10 of place-aligned sets (Nordland, SPED) from the run's ``results.jsonl``,
  a match being correct within the dataset's place tolerance.

A condition none of whose queries has a result (nor a line in ``results.jsonl``) was not
run: it is reported as "not run" and left out of day-all / night-all / all, never as 0 %.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..core.conditions import DAY, DAY_CONDITIONS, NIGHT_CONDITIONS
from ..core.errors import FormatError, NightlocError
from ..core.io_utils import atomic_open, outputs_or_none
from ..core.pose import THRESHOLDS, Pose, localized, pose_errors
from ..core.records import Dataset, ImageRecord
from ..core.results import read_results

RECALL_KS = (1, 5, 10)
#: the conditions of "day-all": RobotCar Seasons' seven day conditions and Aachen's day queries
DAY_GROUP = (*DAY_CONDITIONS, DAY)
#: unmatched result names listed in messages and reports (then a count)
SHOW_UNMATCHED = 5
PLOT_FILES = ("cdf_position.png", "cdf_rotation.png")


# -- reading -----------------------------------------------------------------------------
def read_result_file(path: str | os.PathLike) -> dict[str, Pose]:
    """``name qw qx qy qz tx ty tz`` lines -> {name: Pose} (runtime.results.read_results)."""
    return read_results(path)


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The per-query lines of a ``results.jsonl``."""
    path = Path(path)
    rows = []
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise FormatError(path, "JSON-lines file not found") from None
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise FormatError(path, f"not valid JSON ({e.msg})", i) from None
    return rows


class NameMatcher:
    """The record of a name, matched exactly: the result-file name the dataset's reader gives
    it (``rear/<ts>.jpg`` for RobotCar Seasons), or with ``dataset_names`` also its dataset
    name (``night/rear/<ts>.jpg``, as results.jsonl holds it). Nothing is guessed:
    :meth:`hint` only says which name a near miss probably meant, for the report."""

    def __init__(self, records: Iterable[ImageRecord], dataset_names: bool = False) -> None:
        records = list(records)
        self.exact = {r.submission_name: r for r in records}
        if dataset_names:
            self.exact.update({r.name: r for r in records})
        self._ends: dict[str, str | None] = {}
        for r in records:
            for full in {r.submission_name, r.name}:
                parts = full.split("/")
                for j in range(1, len(parts)):
                    key = "/".join(parts[j:])
                    mine = r.submission_name
                    self._ends[key] = mine if self._ends.get(key, mine) == mine else None

    def __call__(self, name: str) -> ImageRecord | None:
        return self.exact.get(name)

    def hint(self, name: str) -> str | None:
        """The one record's result name that ``name`` is a tail or a longer form of, if any."""
        if self._ends.get(name):
            return self._ends[name]
        parts = name.split("/")
        for j in range(1, len(parts)):
            r = self.exact.get("/".join(parts[j:]))
            if r is not None:
                return r.submission_name
        return None


# -- pose accuracy -----------------------------------------------------------------------
def _rates(errs: list[tuple[float, float]], thresholds) -> list[float]:
    n = len(errs)
    return [
        100.0 * sum(localized(dt, dr, th) for dt, dr in errs) / n if n else float("nan") for th in thresholds
    ]


def _group(errs: list[tuple[float, float]], estimated: int, thresholds) -> dict[str, Any]:
    finite = [(dt, dr) for dt, dr in errs if math.isfinite(dt)]
    return {
        "n": len(errs),
        "estimated": estimated,
        "localized_pct": _rates(errs, thresholds),
        "median_position_m": float(np.median([e[0] for e in finite])) if finite else None,
        "median_rotation_deg": float(np.median([e[1] for e in finite])) if finite else None,
    }


def evaluate_poses(
    results: dict[str, Pose],
    queries: list[ImageRecord],
    thresholds=THRESHOLDS,
    attempted: Iterable[str] = (),
    split_out: dict[str, Iterable[ImageRecord]] | None = None,
) -> dict[str, Any]:
    """Percentages per condition / day-all / night-all / all over queries with a GT pose.

    A condition was run when one of its queries has a result or is among ``attempted``
    (the names of a run's results.jsonl, failures included); the others are listed under
    ``not_run`` and left out of the groups (unless no condition was run at all).
    ``split_out``: the queries that ``--split`` left out, by where they are (``{"the train split":
    [...], "neither split list": [...]}``); results named for them are counted in
    ``results_left_out`` under that label, not as names the ground truth does not know.
    """
    gt = [q for q in queries if q.pose is not None]
    match = NameMatcher(gt)
    others = [(label, NameMatcher(recs)) for label, recs in (split_out or {}).items()]
    left_out = dict.fromkeys((label for label, _ in others), 0)
    est: dict[str, Pose] = {}
    unmatched = []
    hint = None
    for name, pose in results.items():
        r = match(name)
        where = next((label for label, m in others if m(name) is not None), None) if r is None else None
        if where is not None:
            left_out[where] += 1
        elif r is None:
            unmatched.append(name)
            near = None if hint else match.hint(name)
            hint = hint or ((name, near) if near else None)
        else:
            est[r.name] = pose
    jmatch = NameMatcher(gt, dataset_names=True)
    tried = {r.name for r in map(jmatch, attempted) if r is not None} | set(est)
    per: dict[str, list[tuple[float, float]]] = {}
    n_est: dict[str, int] = {}
    ran: set[str] = set()
    for q in gt:
        e = est.get(q.name)
        err = pose_errors(e, q.pose) if e is not None else (math.inf, math.inf)
        per.setdefault(q.condition, []).append(err)
        n_est[q.condition] = n_est.get(q.condition, 0) + (e is not None)
        if q.name in tried:
            ran.add(q.condition)
    ran = ran or set(per)  # nothing matched at all: every condition failed
    not_run = {c: len(per[c]) for c in sorted(per) if c not in ran}
    per = {c: v for c, v in per.items() if c in ran}
    groups = {c: _group(per[c], n_est[c], thresholds) for c in sorted(per)}
    summary: dict[str, Any] = {}
    for label, conds in (("day-all", DAY_GROUP), ("night-all", NIGHT_CONDITIONS)):
        errs = [e for c in conds for e in per.get(c, [])]
        if errs:
            summary[label] = _group(errs, sum(n_est.get(c, 0) for c in conds if c in per), thresholds)
    summary["all"] = _group([e for v in per.values() for e in v], sum(n_est[c] for c in per), thresholds)
    return {
        "thresholds": [list(t) for t in thresholds],
        "conditions": groups,
        "summary": summary,
        "not_run": not_run,
        "queries_with_gt": len(gt),
        "queries_without_gt": len(queries) - len(gt),
        "gt_with_result": len(est),
        "results_not_in_gt": len(unmatched),
        "results_left_out": {label: n for label, n in left_out.items() if n},
        "unmatched_examples": unmatched[:SHOW_UNMATCHED],
        "unmatched_hint": list(hint) if hint and hint[1] else None,
        "errors": {c: [[float(a), float(b)] for a, b in v] for c, v in per.items()},
    }


def match_line(pose: dict[str, Any], results: object) -> str:
    """How many ground-truth queries have a result, the result names not in the ground truth,
    and those of the split ``--split`` left out."""
    line = (
        f"{pose['gt_with_result']} of {pose['queries_with_gt']} ground-truth queries have a result "
        f"in {results}"
    )
    n, shown = pose["results_not_in_gt"], pose["unmatched_examples"]
    if n:
        more = f" (and {n - len(shown)} more)" if n > len(shown) else ""
        are = "result name is" if n == 1 else "result names are"
        line += f"; {n} {are} not in the ground truth: {', '.join(shown)}{more}"
        if pose.get("unmatched_hint"):
            got, want = pose["unmatched_hint"]
            line += (
                f" (names must match exactly: {got!r} is probably {want!r}; nightloc-run names queries "
                "as their dataset does, see its --dataset)"
            )
    out, split = pose.get("results_left_out") or {}, pose.get("split")
    if out and split:
        n = sum(out.values())
        are = "result is a query" if n == 1 else "results are queries"
        where = ", ".join(f"{k} in {label}" for label, k in out.items())
        line += f"; {n} {are} that --split {split} leaves out ({where})"
    return line


# -- retrieval recall --------------------------------------------------------------------
def evaluate_recall(
    rows: list[dict[str, Any]], dataset: Dataset, ks: tuple[int, ...] = RECALL_KS
) -> dict[str, Any]:
    """Recall@k over the dataset's queries with a place; missing queries count as failures."""
    queries = [q for q in dataset.queries if q.place is not None]
    if not queries:
        raise NightlocError(f"{dataset.root}: the queries have no place ids (not a place-aligned set)")
    qmatch = NameMatcher(queries, dataset_names=True)
    dbmatch = NameMatcher(dataset.database, dataset_names=True)
    tol = int(dataset.place_tolerance)
    top: dict[str, list[int | None]] = {}
    unmatched: list[str] = []
    for row in rows:
        name = str(row.get("submission_name") or row.get("name", ""))
        q = qmatch(name)
        if q is None:
            unmatched.append(name)
            continue
        if "topk_names" not in row:
            continue
        places = []
        for n in row["topk_names"]:
            r = dbmatch(n)
            places.append(r.place if r is not None else None)
        top[q.name] = places
    kmax = max(ks)
    per: dict[str, list[list[bool]]] = {}
    short = 0
    for q in queries:
        places = top.get(q.name, [])
        if places and len(places) < kmax:
            short += 1
        hit = [p is not None and abs(p - q.place) <= tol for p in places]
        per.setdefault(q.condition, []).append([any(hit[:k]) for k in ks])

    def rec(v: list[list[bool]]) -> dict[str, float]:
        a = np.asarray(v, dtype=float)
        return {f"R@{k}": float(100 * a[:, j].mean()) for j, k in enumerate(ks)}

    return {
        "tolerance": tol,
        "n": len(queries),
        "answered": len(top),
        "rows_not_in_dataset": len(unmatched),
        "unmatched_examples": unmatched[:SHOW_UNMATCHED],
        "fewer_than_k": short,
        "all": rec([x for v in per.values() for x in v]),
        "conditions": {c: rec(v) for c, v in sorted(per.items())},
    }


def timing_summary(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Mean per-stage timings (ms) over the localized queries of a results.jsonl."""
    t = [r["timings_ms"] for r in rows if isinstance(r.get("timings_ms"), dict)]
    if not t:
        return {}
    return {k: float(np.mean([x.get(k, 0.0) for x in t])) for k in t[0]}


# -- plots -------------------------------------------------------------------------------
def plot_cdfs(errors: dict[str, list[list[float]]], out_dir: str | os.PathLike) -> list[Path]:
    """Cumulative position / rotation error plots (PNG); raises ImportError without matplotlib.
    A failure leaves neither plot behind, nor ``out_dir`` when this made it."""
    import matplotlib

    matplotlib.use("Agg")

    out_dir = Path(out_dir)
    with outputs_or_none(out_dir / f for f in PLOT_FILES):
        out_dir.mkdir(parents=True, exist_ok=True)
        return _plot_cdfs(errors, out_dir)


def _plot_cdfs(errors: dict[str, list[list[float]]], out_dir: Path) -> list[Path]:
    import matplotlib.pyplot as plt

    groups = dict(errors)
    for label, conds in (("day-all", DAY_GROUP), ("night-all", NIGHT_CONDITIONS)):
        v = [e for c in conds for e in errors.get(c, [])]
        if v:
            groups[label] = v
    written = []
    for j, (what, unit, xmax, marks) in enumerate(
        (
            ("position", "m", 10.0, [t[0] for t in THRESHOLDS]),
            ("rotation", "deg", 20.0, [t[1] for t in THRESHOLDS]),
        )
    ):
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        x = np.linspace(0.0, xmax, 400)
        for label, v in groups.items():
            e = np.sort(np.asarray([row[j] for row in v], dtype=float))
            y = 100.0 * np.searchsorted(e, x, side="right") / max(1, len(e))
            style = "-" if label in ("day-all", "night-all") else "--"
            ax.plot(x, y, style, label=f"{label} (n={len(e)})")
        for m in marks:
            ax.axvline(m, color="0.7", lw=0.8)
        ax.set_xlabel(f"{what} error [{unit}]")
        ax.set_ylabel("% of queries within")
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / f"cdf_{what}.png"
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format="png")
        plt.close(fig)
        written.append(path)
    return written


# -- CLI ---------------------------------------------------------------------------------
def _open_gt(path: Path) -> Dataset:
    from ..readers import open_dataset

    # held-out test poses (the synthetic world writes them; real RobotCar keeps them private)
    return open_dataset(path, test_poses=True)


def _only_split(ds: Dataset, split: str) -> tuple[Dataset, dict[str, list[ImageRecord]]]:
    """(``ds`` with the queries of ``split`` only, the others by where they are: in the other
    split's list or in neither, e.g. left and right images posed through the rig)."""
    from ..readers.robotcar import split_names

    names = split_names(ds.root)
    keep = names.get(split)
    if not keep:
        raise FormatError(ds.root, f"no {split} split here (robotcar_v2_{split}.txt is missing or empty)")
    other = "test" if split == "train" else "train"
    kept = dataclasses.replace(ds, queries=[q for q in ds.queries if q.name in keep])
    out = {
        f"the {other} split": [q for q in ds.queries if q.name in names[other] and q.name not in keep],
        "neither split list": [q for q in ds.queries if q.name not in names[other] | keep],
    }
    return kept, out


def format_table(report: dict[str, Any]) -> str:
    """A plain-text table of the pose percentages (and the recall when present)."""
    lines = []
    pose = report.get("poses")
    if pose:
        lines += _pose_table(pose)
    rec = report.get("recall")
    if rec:
        ks = list(rec["all"])
        lines.append(
            f"{'recall (tol ' + str(rec['tolerance']) + ')':<18}{'n':>6}  " + "  ".join(f"{k:>8}" for k in ks)
        )
        for c, v in [*rec["conditions"].items(), ("all", rec["all"])]:
            lines.append(f"{c:<18}{'':>6}  " + "  ".join(f"{v[k]:>8.1f}" for k in ks))
    return "\n".join(lines)


def _pose_table(pose: dict[str, Any]) -> list[str]:
    """Rows per condition (``not run`` for conditions without any result), then the groups."""
    th = "  ".join(f"{f'({t[0]:g}m,{t[1]:g}deg)':>14}" for t in pose["thresholds"])
    lines = [f"{'condition':<18}{'n':>6}  {th}"]
    not_run = pose.get("not_run", {})
    rows = dict(pose["conditions"]) | dict.fromkeys(not_run)
    for c in sorted(rows):
        lines.append(_row(c, rows[c], not_run.get(c, 0)))
    lines.append("-" * len(lines[0]))
    for label, conds in (("day-all", DAY_GROUP), ("night-all", NIGHT_CONDITIONS)):
        if label in pose["summary"]:
            lines.append(_row(label, pose["summary"][label], 0))
        elif any(c in not_run for c in conds):
            lines.append(_row(label, None, sum(not_run.get(c, 0) for c in conds)))
    lines.append(_row("all", pose["summary"]["all"], 0))
    return lines


def _row(label: str, group: dict[str, Any] | None, n_not_run: int) -> str:
    if group is None:
        return f"{label:<18}{n_not_run:>6}  {'not run':>14}"
    pct = "  ".join(f"{p:>14.1f}" for p in group["localized_pct"])
    return f"{label:<18}{group['n']:>6}  {pct}"


def default_jsonl(results: str | os.PathLike) -> Path:
    """The run's JSON-lines file beside a result file: RESULTS with suffix ``.jsonl``."""
    return Path(results).with_suffix(".jsonl")


def _has_places(ds: Dataset) -> bool:
    """Whether Recall@k applies: queries and every database image have a place id."""
    return (
        any(q.place is not None for q in ds.queries)
        and bool(ds.database)
        and all(r.place is not None for r in ds.database)
    )


def evaluate(
    results: str | os.PathLike,
    gt: str | os.PathLike | Dataset,
    jsonl: str | os.PathLike | None = None,
    plots: str | os.PathLike | None = None,
    split: str = "all",
) -> dict[str, Any]:
    """Everything ``nightloc-eval`` reports, as a dict.

    ``split`` ("all", "train" or "test") keeps only the queries of that RobotCar v2 split list.
    An empty result file is an error (unless Recall@k is scored from the JSON lines), and so
    is one none of whose names is a ground-truth query.
    """
    results = Path(results)
    ds = gt if isinstance(gt, Dataset) else _open_gt(Path(gt))
    split_out: dict[str, list[ImageRecord]] = {}
    if split != "all":
        ds, split_out = _only_split(ds, split)
    report: dict[str, Any] = {"results": str(results), "gt": str(ds.root)}
    poses = read_result_file(results)
    jpath = Path(jsonl) if jsonl else default_jsonl(results)
    rows = read_jsonl(jpath) if jsonl or jpath.is_file() else []  # a --jsonl given must exist
    has_recall = _has_places(ds)
    if not poses and not has_recall:
        raise FormatError(results, "empty result file: no query has a pose to score")
    if poses and any(q.pose is not None for q in ds.queries):
        attempted = [str(r.get("name", "")) for r in rows]
        report["poses"] = evaluate_poses(poses, ds.queries, attempted=attempted, split_out=split_out)
        if split != "all":
            report["poses"]["split"] = split
        if not report["poses"]["gt_with_result"]:
            raise FormatError(
                results, f"no result name is a query of {ds.root}: {match_line(report['poses'], results)}"
            )
    if rows:
        report["timings_ms"] = timing_summary(rows)
    if has_recall:
        if not rows:
            raise FormatError(jpath, "Recall@k needs the run's results.jsonl (pass --jsonl)")
        report["recall"] = evaluate_recall(rows, ds)
    if "poses" not in report and "recall" not in report:
        raise NightlocError(f"{ds.root}: its queries have neither poses nor places: nothing to evaluate")
    if plots is not None and "poses" in report:
        try:
            report["plots"] = [str(p) for p in plot_cdfs(report["poses"]["errors"], plots)]
        except ImportError:
            report["plots"] = []
            report["plots_skipped"] = "matplotlib is not installed (pip install 'nightloc[plots]')"
    return report
