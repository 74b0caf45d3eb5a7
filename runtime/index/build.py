"""Building an index: check the outputs, describe the database in shards, write the backend and records."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click

from ..core.errors import NightlocError, UnknownConditionError
from ..core.io_utils import atomic_dir, atomic_open, exclusive_lock, sha256_file, write_json_atomic
from ..core.outputs import Input, check_outputs
from ..core.progress import progress_bar
from ..core.records import Dataset, ImageRecord
from ..describe.describer import Describer
from .base import INDEX_FORMAT, INDEX_VERSION, META_NAME, RECORDS_NAME, backend_module, record_to_json
from .database import indexable, load_database
from .options import IndexOptions
from .shards import (
    DescribeSpec,
    ShardJob,
    default_shard_size,
    describe_shards_local,
    engine_module,
    finished_shard,
    index_outputs,
    lock_file_of,
    plan_of,
    prepare_work,
    work_dir_of,
)


# -- building ----------------------------------------------------------------------------
@dataclass
class BuildSummary:
    """What :func:`build_index` did."""

    out_dir: Path
    indexed: int
    skipped: list[tuple[str, str]] = field(default_factory=list)
    resumed_shards: int = 0
    seconds: float = 0.0
    #: finished shards of an interrupted build described again: their images changed since
    changed_shards: int = 0

    def line(self) -> str:
        per = 1000 * self.seconds / max(1, self.indexed + len(self.skipped))
        changed = f", {self.changed_shards} redone: their images changed" if self.changed_shards else ""
        return (
            f"indexed {self.indexed} images ({len(self.skipped)} skipped, {self.resumed_shards} shards "
            f"resumed{changed}) in {self.seconds:.1f} s ({per:.1f} ms/image) -> {self.out_dir}"
        )


def build_inputs(model_dir: str | os.PathLike | None, dataset: object) -> list[Input]:
    """Model folder and dataset of a build, as inputs that no output may touch."""
    ins: list[Input] = [("--model", model_dir)] if model_dir is not None else []
    if isinstance(dataset, Dataset):
        ins.append(("--db", dataset.root))
    elif isinstance(dataset, (str, os.PathLike)):
        ins.append(("--db", dataset))
    return ins


def build_index(
    model_dir: str | os.PathLike,
    dataset: str | os.PathLike | Dataset | Sequence[ImageRecord],
    out_dir: str | os.PathLike,
    options: IndexOptions | None = None,
    *,
    describer: Describer | None = None,
    **keywords: Any,
) -> BuildSummary:
    """Describe every database image with its condition's bin and write ``out_dir``.

    ``options`` (:class:`IndexOptions`), or its fields as keywords, say how. ``describer``
    reuses a loaded model. One build at a time writes ``out_dir``: the outputs are checked
    first (a bad ``out_dir`` creates no lock file), then the build holds ``out_dir``'s lock
    (:func:`lock_file_of`) and a second build stops at once, naming the first one's process.
    """
    if options is not None and keywords:
        raise TypeError("build_index takes options or keywords, not both")
    opts = options if options is not None else IndexOptions(**keywords)
    out_dir = Path(out_dir)
    ins = build_inputs(describer.model_dir if describer else model_dir, dataset)
    check_outputs(index_outputs(out_dir), ins, opts.overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(lock_file_of(out_dir), str(out_dir)):
        return _build(model_dir, dataset, out_dir, opts, describer)


def _build(
    model_dir: str | os.PathLike,
    dataset: str | os.PathLike | Dataset | Sequence[ImageRecord],
    out_dir: Path,
    opts: IndexOptions,
    describer: Describer | None,
) -> BuildSummary:
    """The build itself, holding the lock of ``out_dir``."""
    t0 = time.perf_counter()
    check_outputs(
        index_outputs(out_dir),
        build_inputs(describer.model_dir if describer else model_dir, dataset),
        opts.overwrite,
    )
    back = backend_module(opts.backend)  # its options were checked by IndexOptions
    eng = engine_module(opts.engine)
    if eng is not None:
        eng.check_available()
    describer = describer or Describer(model_dir, precision=opts.precision, threads=opts.threads)
    label, recs = load_database(dataset, opts.condition, opts.missing)
    recs, name_skipped = indexable(recs, opts.strict)
    if not recs:
        raise NightlocError(f"{label}: no database image can be indexed ({len(name_skipped)} skipped)")
    shard_size = opts.shard_size or default_shard_size(len(recs))
    # every condition must map to a bin before any work
    bins = []
    for r in recs:
        try:
            bins.append(describer.bin_for(r.condition))
        except UnknownConditionError as e:
            hint = " (pass --condition for a plain folder)" if not r.condition else ""
            raise UnknownConditionError(f"{r.path}: condition {r.condition!r}: {e}{hint}") from None
    dim = describer.dim
    # the option values for this database (e.g. a faiss factory too big for it): before describing
    back.check_options(len(recs), dim, **opts.backend_options)
    work = work_dir_of(out_dir)
    prepare_work(work, plan_of(describer, recs, shard_size), opts.restart)

    n_shards = (len(recs) + shard_size - 1) // shard_size
    jobs = [
        ShardJob(s, s * shard_size, min(len(recs), (s + 1) * shard_size), work / f"shard_{s:05d}.npz")
        for s in range(n_shards)
    ]
    finished = {j.number: finished_shard(j, dim, recs) for j in jobs}
    todo = [j for j in jobs if finished[j.number] is None]
    resumed = n_shards - len(todo)
    changed = sum(1 for j in todo if j.path.is_file())  # kept, but their images changed since

    with progress_bar(len(recs), "describing database", opts.progress) as bar:
        bar.update(sum(j.hi - j.lo for j in jobs if finished[j.number] is not None))

        def done(job: ShardJob) -> None:
            bar.update(job.hi - job.lo)

        if eng is None:
            describe_shards_local(describer, recs, bins, todo, opts.strict, done)
        elif todo:
            spec = DescribeSpec(str(describer.model_dir), describer.precision, opts.threads, opts.strict)
            eng.describe_shards(spec, recs, bins, todo, done, **opts.engine_options)
    shards = []
    for j in jobs:
        s = finished[j.number] or finished_shard(j, dim)
        if s is None:
            raise NightlocError(f"{j.path}: shard {j.number} was not written by engine {opts.engine!r}")
        shards.append(s)

    skipped = name_skipped + [
        (str(recs[int(i)].path), str(m))
        for s in shards
        for i, m in zip(s["err_idx"], s["err_msg"], strict=True)
    ]
    ok = [int(i) for s in shards for i in s["ok"]]
    if not ok:
        shutil.rmtree(work, ignore_errors=True)  # nothing worth resuming
        raise NightlocError(f"{label}: no database image could be described ({failure_causes(skipped)})")
    say = (lambda msg: click.echo(msg, err=True)) if opts.progress else (lambda msg: None)
    with atomic_dir(out_dir, overwrite=opts.overwrite) as tmp:
        t_build = time.perf_counter()
        backend_meta = back.build(
            tmp,
            [s["desc"] for s in shards],
            len(ok),
            dim,
            threads=describer.sessions.threads,
            seed=opts.seed,
            say=say,
            **opts.backend_options,
        )
        say(f"{back.LABEL} index built in {time.perf_counter() - t_build:.1f} s")
        rfile = tmp / RECORDS_NAME
        with atomic_open(rfile, "w", encoding="utf-8") as f:
            for i in ok:
                f.write(json.dumps(record_to_json(recs[i])) + "\n")
        m = describer.manifest
        meta = {
            "format": INDEX_FORMAT,
            "format_version": INDEX_VERSION,
            "backend": opts.backend,
            "model_manifest_sha256": describer.manifest_hash,
            "model_arch": m.arch,
            "bins": m.bins,
            "precision": describer.precision,
            "descriptor_dim": dim,
            "count": len(ok),
            **backend_meta,
            "records_file": RECORDS_NAME,
            "records_sha256": sha256_file(rfile),
            "dataset": label,
            "skipped": [{"path": p, "error": e} for p, e in skipped],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        write_json_atomic(tmp / META_NAME, meta)
    shutil.rmtree(work, ignore_errors=True)
    return BuildSummary(out_dir, len(ok), skipped, resumed, time.perf_counter() - t0, changed)


def failure_causes(skipped: Sequence[tuple[str, str]], show: int = 3) -> str:
    """The problems of failed images, commonest first, with how many share each and the first
    image: ``10 failed: 7 x zero-byte file (e.g. db/a.png); 3 x ...``."""
    by: dict[str, list[str]] = {}
    for path, msg in skipped:
        by.setdefault(msg.removeprefix(f"{path}: "), []).append(path)
    ranked = sorted(by.items(), key=lambda kv: -len(kv[1]))
    parts = [f"{len(ps)} x {why} (e.g. {ps[0]})" for why, ps in ranked[:show]]
    rest = sum(len(ps) for _, ps in ranked[show:])
    return f"{len(skipped)} failed: " + "; ".join(parts) + (f"; {rest} with other problems" if rest else "")
