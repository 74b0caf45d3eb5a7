"""What a run writes: its summary, the JSON-lines records, and the hloc and report side files."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.localization import Localization
from ..core.outputs import Output
from ..core.records import ImageRecord
from ..sequence.runner import SequenceReport
from .localizer import Localizer
from .queries import QueryItem, item_layouts

#: the stages a query's timings hold (``classify`` only with ``--condition auto``)
STAGES = ("decode", "classify", "describe", "search", "pose", "sequence")


# -- result files ------------------------------------------------------------------------
@dataclass
class RunSummary:
    total: int = 0
    localized: int = 0
    no_pose: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    stage_sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    seconds: float = 0.0
    #: paths of ``failed`` already reported while the run went (names the result file cannot hold)
    reported: set[str] = field(default_factory=set)
    #: ``--condition auto``: queries per chosen bin, and how many searched two bins
    auto_bins: dict[str, int] = field(default_factory=dict)
    auto_two: int = 0
    #: ``--sequence``/``--rig``: what the sequence step did
    sequence: SequenceReport | None = None
    #: ``bag_out``: pose messages written (cameras and, with a rig, the vehicle)
    bag_poses: int = 0

    @property
    def all_failed(self) -> bool:
        """Whether no query image at all could be localized or retrieved."""
        return self.total > 0 and len(self.failed) == self.total

    def line(self, out: Path, jsonl: Path) -> str:
        n = max(1, self.total - len(self.failed))
        shown = [s for s in STAGES if s not in ("classify", "sequence") or self.stage_sums[s] > 0]
        per = ", ".join(f"{s} {1000 * self.stage_sums[s] / n:.1f}" for s in shown)
        auto = ""
        if self.auto_bins:
            counts = ", ".join(f"{b} {c}" for b, c in sorted(self.auto_bins.items(), key=lambda x: -x[1]))
            auto = f"; auto bins: {counts}" + (f" ({self.auto_two} searched two)" if self.auto_two else "")
        where = "; nothing written" if self.all_failed else f" -> {out}, {jsonl}"
        return (
            f"localized {self.localized}/{self.total} images ({len(self.failed)} failed, "
            f"{self.no_pose} without pose) in {self.seconds:.1f} s; mean ms/query: {per}{auto}{where}"
        )

    def no_pose_note(self, jsonl: Path) -> str | None:
        """Why queries retrieved fine but got no pose, and where their matches are."""
        if not self.no_pose:
            return None
        return (
            f"note: retrieval worked for {self.no_pose} queries, but their database matches have no pose "
            f"(the indexed database has none), so the result file has no line for them; their top-k "
            f"database names and scores are in {jsonl}"
        )

    def failure_line(self) -> str:
        """The summary of a run in which every query image failed."""
        return f"no query image could be localized: all {self.total} failed (see the skipped lines above)"


def default_jsonl(out: str | os.PathLike) -> Path:
    """The JSON-lines file that goes with a result file: OUT with suffix ``.jsonl``."""
    return Path(out).with_suffix(".jsonl")


def run_outputs(
    out: str | os.PathLike,
    jsonl: str | os.PathLike | None = None,
    h5: str | os.PathLike | None = None,
    pairs: str | os.PathLike | None = None,
    report: str | os.PathLike | None = None,
) -> list[Output]:
    """The files a run writes, for :func:`check_outputs`."""
    outs = [Output(Path(out), "-o/--out"), Output(Path(jsonl) if jsonl else default_jsonl(out), "--jsonl")]
    extra = ((h5, "--h5"), (pairs, "--pairs"), (report, "--report"))
    outs += [Output(Path(p), flag) for p, flag in extra if p is not None]
    return outs


def write_hloc(
    found: list[Localization], h5: str | os.PathLike | None, pairs: str | os.PathLike | None, k: int | None
) -> None:
    """hloc's files of a run: query descriptors and retrieval pairs (dataset names)."""
    if h5 is not None:
        from ..formats.hloc import write_global_descriptors

        write_global_descriptors(h5, [(loc.name, loc.descriptor) for loc in found])
    if pairs is not None:
        from ..formats.hloc import write_pairs

        write_pairs(pairs, [(loc.name, d) for loc in found for d in loc.topk_names[:k]])


def write_report_file(
    path: str | os.PathLike,
    localizer: Localizer,
    items: list[QueryItem],
    found: list[Localization],
    dataset: Path | None,
    k: int | None,
) -> dict[str, int]:
    """The HTML report of a run, with each query's ground truth where its dataset has it."""
    from ..formats.report import ReportRow, write_report
    from ..readers import open_ground_truth

    layouts = set(item_layouts(items, dataset))
    gt: dict[str, ImageRecord] = {}
    tolerance = 0
    for layout in sorted(lay for lay in layouts if lay is not None):
        ds = open_ground_truth(*layout)
        tolerance = max(tolerance, int(ds.place_tolerance))
        gt.update({q.name: q for q in ds.queries})
    recs = localizer.index.records
    rows = [
        ReportRow(
            it.name,
            it.path,
            loc.condition,
            [(recs[i], s) for i, s in zip(loc.topk_ids[:k], loc.topk_scores[:k], strict=True)],
            loc.pose,
            gt.get(it.name),
        )
        for it, loc in zip(items, found, strict=True)
    ]
    return write_report(path, rows, f"nightloc-run: {len(rows)} queries", tolerance)


def record_failure(summary: RunSummary, fj: Any, it: QueryItem, err: str) -> None:
    summary.failed.append((it.where, err))
    row = {"name": it.name, "submission_name": it.submission_name, "path": str(it.path), "error": err}
    fj.write(json.dumps(row) + "\n")


def record(summary: RunSummary, fj: Any, it: QueryItem, loc: Localization, poses: list) -> None:
    for s in STAGES:
        summary.stage_sums[s] += loc.timings.get(s, 0.0)
    if loc.choice is not None:
        summary.auto_bins[loc.bin] = summary.auto_bins.get(loc.bin, 0) + 1
        summary.auto_two += len(loc.searched) > 1
    fj.write(json.dumps({**loc.to_json(), "path": str(it.path)}) + "\n")
    if loc.pose is None:
        summary.no_pose += 1
    else:
        summary.localized += 1
        poses.append((it.submission_name, loc.pose))
