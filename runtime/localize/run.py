"""nightloc-run: localize query images against an index (retrieval, pose of the top match).

Outputs the benchmark result file (``NAME qw qx qy qz tx ty tz``, NAME as the query's dataset
names it: RobotCar Seasons ``camera/<ts>.jpg``) and a JSON-lines
file with, per query, the top-k database names and scores, the pose and per-stage timings.
Both are written atomically: an interrupted run leaves neither behind half-written, a run
that localizes no image leaves neither, and both are checked before any work (never an
input, never replaced without ``--overwrite``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import Any

from ..core.errors import ImageError, NightlocError
from ..core.io_utils import atomic_open, outputs_or_none
from ..core.localization import Localization
from ..core.outputs import check_outputs
from ..core.pose import Pose
from ..core.progress import progress_bar
from ..core.results import write_results
from ..formats.bag_out import bag_output, write_pose_bag
from ..sequence.runner import SequenceRunner
from .bag_queries import pose_messages
from .localizer import Localizer
from .options import RunOptions
from .queries import (
    QueryItem,
    item_layouts,
    split_nameable,
)
from .run_files import (
    RunSummary,
    default_jsonl,
    record,
    record_failure,
    run_outputs,
    write_hloc,
    write_report_file,
)


# -- running ------------------------------------------------------------------------------
class _NothingLocalized(Exception):
    """Raised inside the writing block of a run in which every image failed: nothing is kept."""


def run_queries(
    localizer: Localizer,
    items: list[QueryItem],
    conditions: list[str],
    out: str | os.PathLike,
    options: RunOptions | None = None,
    *,
    log: Callable[[str], None] | None = None,
    **keywords: Any,
) -> RunSummary:
    """Localize ``items`` and write the result file ``out`` and the JSON-lines file atomically.

    ``options`` (:class:`RunOptions`, or its fields as keywords) name the side outputs and the
    sequence settings. Outputs are checked first (:func:`check_outputs`). Queries whose name the
    result file cannot hold are skipped from the start (``log`` gets one line each), the rest
    still run. With ``options.sequence`` the queries are localized as time-ordered sequences
    and/or camera-rig observations (:mod:`nightloc.runtime.sequence.runner`); each query's
    answer is then the sequence's, its single-image answer kept beside it. A run in which every
    image fails (``summary.all_failed``) writes none of its outputs.
    """
    if options is not None and keywords:
        raise TypeError("run_queries takes options or keywords, not both")
    o = options if options is not None else RunOptions(**keywords)
    out = Path(out)
    jsonl = o.jsonl or default_jsonl(out)
    bag_outs = [bag_output(o.bag_out, o.bag_out_format)] if o.bag_out is not None else []
    check_outputs(
        run_outputs(out, jsonl, o.h5, o.pairs, o.report) + bag_outs,
        [*localizer.inputs(), *(("query image", p) for p in dict.fromkeys(it.path for it in items))],
        o.overwrite,
    )
    summary = RunSummary(total=len(items))
    t0 = time.perf_counter()
    keep, keep_conds, bad = split_nameable(items, conditions)
    poses: list[tuple[str, Pose]] = []
    runner = SequenceRunner(localizer, o.sequence) if o.sequence is not None else None  # checks the database
    if runner is not None:  # and the order of the frames, before any work
        cams = [it.camera for it in keep]  # bag frames: the topic's camera, one vehicle per bag
        vehicles = [str(it.path) if it.camera else "" for it in keep]
        frames = runner.split([it.name for it in keep], any(it.source for it in keep), cams, vehicles)
    # a failure at any step (e.g. writing --pairs), or no image localized, leaves none of the outputs
    outs = [out, jsonl, o.h5, o.pairs, o.report, o.kapture, o.bag_out]
    with suppress(_NothingLocalized), outputs_or_none(outs), atomic_open(jsonl, "w", encoding="utf-8") as fj:
        for it, why in bad:
            if o.strict:
                raise NightlocError(f"{it.where}: {why} (--strict)")
            record_failure(summary, fj, it, f"{it.where}: {why}")
            summary.reported.add(it.where)
            if log is not None:
                log(f"skipped {it.where}: {why}")
        done: list[tuple[QueryItem, Localization]] = []
        locs: list[Localization | None] = []
        with progress_bar(len(keep), "localizing", o.progress) as bar:
            cands = runner.options.candidates if runner is not None else None
            for it, loc, err in localizer.localize_paths(keep, keep_conds, o.queue_size, cands):
                bar.update(1)
                locs.append(loc)
                if err is not None:
                    named = f" (named by {it.source})" if it.source else ""
                    if o.strict:
                        raise ImageError(f"{err}{named} (--strict)")
                    record_failure(summary, fj, it, f"{err}{named}")
                    continue
                assert loc is not None
                if runner is None:
                    record(summary, fj, it, loc, poses)
                done.append((it, loc))
        if summary.all_failed:
            raise _NothingLocalized  # unwinds the writers: the JSONL's temporary is removed
        if runner is not None:
            summary.sequence = runner.apply([it.name for it in keep], locs, split=frames)
            for it, loc in done:
                record(summary, fj, it, loc, poses)
        found = [loc for _, loc in done]
        found_items = [it for it, _ in done]
        write_results(out, poses)
        write_hloc(found, o.h5, o.pairs, o.pairs_k)
        if o.kapture is not None:  # kapture-localization's inputs (runtime/formats/kapture_out.py)
            from ..formats.kapture_out import write_run_kapture

            paths = [it.path for it in found_items]
            layouts = item_layouts(found_items, o.dataset)  # for the intrinsics
            mhash = localizer.describer.manifest_hash
            write_run_kapture(o.kapture, found, paths, mhash, o.pairs_k, o.overwrite, layouts)
        if o.report is not None:
            write_report_file(o.report, localizer, found_items, found, o.dataset, o.pairs_k)
        if o.bag_out is not None:  # the poses of bag frames as a bag (runtime/formats/bag_out.py)
            rig = o.sequence.rig if o.sequence is not None else None
            msgs = pose_messages(found_items, found, rig)
            ins = [*localizer.inputs(), *(("query image", p) for p in dict.fromkeys(it.path for it in items))]
            summary.bag_poses = write_pose_bag(o.bag_out, msgs, o.bag_out_format, o.overwrite, ins)
    summary.seconds = time.perf_counter() - t0
    return summary
