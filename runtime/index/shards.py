"""Resumable shards of a build: the work folder and its plan, shard files, engines that describe them."""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import ImageError, MismatchError, NightlocError
from ..core.io_utils import atomic_open, write_json_atomic
from ..core.outputs import Output
from ..core.records import ImageRecord
from ..describe.describer import Describer
from ..readers.sources import decode_sources
from .base import ENGINES, META_NAME
from .database import file_stats


def default_shard_size(n: int) -> int:
    """Images per resumable shard: about a tenth of the database, 16..256, so that an
    interrupted build of even a small database keeps most of its work."""
    return max(16, min(256, -(-n // 10)))


def work_dir_of(out_dir: str | os.PathLike) -> Path:
    """Where the shards of an unfinished build of ``out_dir`` live."""
    out_dir = Path(out_dir)
    return out_dir.with_name(out_dir.name + ".work")


def lock_file_of(out_dir: str | os.PathLike) -> Path:
    """The lock a build of ``out_dir`` holds while it runs (one writer at a time)."""
    out_dir = Path(out_dir)
    return out_dir.with_name(out_dir.name + ".lock")


def index_outputs(out_dir: str | os.PathLike) -> list[Output]:
    """The index folder (replaced only if it holds an index.json), its resumable work folder
    and the lock file of its build."""
    out_dir = Path(out_dir)
    return [
        Output(out_dir, "-o/--out", is_dir=True, marker=META_NAME),
        Output(work_dir_of(out_dir), "-o/--out (work folder)", is_dir=True, reusable=True),
        Output(lock_file_of(out_dir), "-o/--out (lock file)", reusable=True),
    ]


def plan_of(describer: Describer, recs: list[ImageRecord], shard_size: int) -> dict[str, Any]:
    h = hashlib.sha256()
    for r in recs:
        h.update(f"{r.name}\t{r.path}\t{r.condition}\n".encode())
    return {
        "model_manifest_sha256": describer.manifest_hash,
        "precision": describer.precision,
        "shard_size": shard_size,
        "count": len(recs),
        "records_sha256": h.hexdigest(),
    }


def prepare_work(work: Path, plan: dict[str, Any], restart: bool) -> None:
    pfile = work / "plan.json"
    if work.exists() and restart:
        shutil.rmtree(work)
    if pfile.is_file():
        try:
            old = json.loads(pfile.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = None
        if old != plan:
            raise MismatchError(
                f"{work}: holds shards of a different build (model, dataset, precision or shard size "
                "differ); pass --restart to discard them"
            )
    work.mkdir(parents=True, exist_ok=True)
    if not pfile.is_file():
        write_json_atomic(pfile, plan)


def _read_shard(path: Path, dim: int) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            s = {"desc": z["desc"], "ok": z["ok"], "err_idx": z["err_idx"], "err_msg": z["err_msg"]}
            if "stat" in z.files:
                s["stat"] = z["stat"]
    except (OSError, ValueError, KeyError, EOFError):
        return None
    if s["desc"].ndim != 2 or s["desc"].shape[1] != dim or len(s["desc"]) != len(s["ok"]):
        return None
    return s


@dataclass(frozen=True)
class ShardJob:
    """One resumable shard: records ``lo:hi`` described into ``path``."""

    number: int
    lo: int
    hi: int
    path: Path


@dataclass(frozen=True)
class DescribeSpec:
    """What an engine's worker needs to describe shards: the model and how to run it."""

    model_dir: str
    precision: str
    threads: int | None
    strict: bool


def describe_shard(
    describer: Describer, recs: Sequence[ImageRecord], bins: Sequence[str], lo: int, hi: int, strict: bool
) -> dict[str, np.ndarray]:
    """Descriptors of records ``lo:hi`` (each with its bin), which images failed why, and
    ``stat``: the (size, mtime_ns, digest) of each file, taken before it was read (:func:`file_stats`).
    A descriptor with a non-finite value (NaN, inf) is a failure of its image, never indexed."""
    stat = file_stats(recs, lo, hi)
    descs, ok, err_idx, err_msg = [], [], [], []
    for d in decode_sources([(recs[i].path, recs[i].name) for i in range(lo, hi)]):  # files or bag frames
        d.item += lo
        err = d.error
        if err is None:
            desc = describer.describe_bin(d.image, bins[d.item])
            if np.isfinite(desc).all():
                descs.append(desc)
                ok.append(d.item)
                continue
            err = ImageError(f"{recs[d.item].path}: its descriptor has non-finite values (NaN or inf)")
        if strict:
            raise err
        err_idx.append(d.item)
        err_msg.append(str(err))
    return {
        "desc": np.stack(descs).astype(np.float32) if descs else np.zeros((0, describer.dim), np.float32),
        "ok": np.asarray(ok, dtype=np.int64),
        "err_idx": np.asarray(err_idx, dtype=np.int64),
        "err_msg": np.asarray(err_msg, dtype=str),
        "stat": stat,
    }


def write_shard(job: ShardJob, shard: dict[str, np.ndarray]) -> None:
    """Save a finished shard atomically (a crash leaves no half-written shard)."""
    with atomic_open(job.path, "wb") as f:
        np.savez(f, **shard)


def describe_shards_local(
    describer: Describer,
    recs: Sequence[ImageRecord],
    bins: Sequence[str],
    jobs: Sequence[ShardJob],
    strict: bool,
    done: Callable[[ShardJob], None],
) -> None:
    """The local engine: describe the shards one after another in this process."""
    for job in jobs:
        write_shard(job, describe_shard(describer, recs, bins, job.lo, job.hi, strict))
        done(job)


def engine_module(name: str) -> Any:
    if name not in ENGINES:
        raise NightlocError(f"unknown engine {name!r} (known: {', '.join(ENGINES)})")
    return importlib.import_module(ENGINES[name]) if ENGINES[name] else None


def finished_shard(
    job: ShardJob, dim: int, recs: Sequence[ImageRecord] | None = None
) -> dict[str, np.ndarray] | None:
    """A shard file that is complete for its job, else None. With ``recs`` (resuming) the
    shard must also hold finite descriptors and its images' sizes and mtimes must not have
    changed (a shard without them, from an older build, is described again)."""
    s = _read_shard(job.path, dim) if job.path.is_file() else None
    if s is None or len(s["ok"]) + len(s["err_idx"]) != job.hi - job.lo:
        return None
    if recs is not None:
        if "stat" not in s or not np.array_equal(s["stat"], file_stats(recs, job.lo, job.hi)):
            return None
        if not np.isfinite(s["desc"]).all():
            return None
    return s
