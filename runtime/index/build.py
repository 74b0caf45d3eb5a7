"""nightloc-index: describe a database with its conditions' branches into a search index.

Layout of ``INDEX_DIR`` (written whole, by renaming a finished temporary directory)::

    index.json      metadata: format, backend, model manifest sha256, descriptor dim, count,
                    the backend's settings, files, sizes and sha256, records.jsonl sha256,
                    dataset, precision, skipped images
    hnsw.bin        backend ``hnsw`` (default, runtime/index_hnsw.py; ``faiss``: faiss.index
                    and vectors.f32, runtime/index_faiss.py): hnswlib over
                    L2-normalised descriptors (ids = record positions)
    records.jsonl   one database image per line: name, path, condition, camera, pose, place

Backends live in their own modules behind :class:`AnnIndex` (``search``, ``vectors``) and a
``build`` / ``load`` pair, chosen by ``--backend`` and recorded as index.json's ``backend``.
Describing the shards is the engine's job (``--engine local`` here, ``ray`` in
runtime/extract_ray.py); every engine writes the same shard files.

While it runs, descriptor shards go to ``INDEX_DIR.work/`` (``plan.json`` + one
``shard_NNNNN.npz`` per ``shard_size`` images, each written atomically, with the size, mtime
and a sampled digest of every image it describes, :func:`file_stats`); an interrupted build
resumes from the finished shards whose images are unchanged (a shard whose images changed is
described again), and the work directory is removed on success (and when no image at all
could be described). One build at a time writes an ``INDEX_DIR``: it holds
``INDEX_DIR.lock`` (``flock``) while it runs, and a second one stops at once naming the
first one's process. ``load_index`` checks both
files against their sha256 and refuses a model or precision that the index was not built with.

Database images whose name holds whitespace (which hloc's pairs and the result files cannot
hold) and images whose descriptor is not finite are skipped with a message, never indexed.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import inspect
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import click
import numpy as np

from ..cli.common import friendly_errors
from ..core.conditions import REFERENCE_CONDITION, ROBOTCAR_CONDITIONS
from ..core.errors import FormatError, ImageError, MismatchError, NightlocError, UnknownConditionError
from ..core.io_utils import atomic_dir, atomic_open, exclusive_lock, read_json, sha256_file, write_json_atomic
from ..core.outputs import Input, Output, check_outputs
from ..core.pose import Pose
from ..core.progress import progress_bar
from ..core.records import Dataset, ImageRecord
from ..describe.describer import Describer
from ..describe.manifest import Manifest, load_manifest, manifest_sha256
from ..imaging.prefetch import prefetch_images
from ..readers import detect_kind, open_dataset
from ..readers.folder import POSES_CSV
from .hnsw import default_ef_text as _default_ef_text

INDEX_FORMAT = "nightloc-index"
INDEX_VERSION = 1
META_NAME = "index.json"
RECORDS_NAME = "records.jsonl"
#: backend name -> module (``build``, ``load``, ``REQUIRED_META``); extra backends import lazily
BACKENDS = {"hnsw": "nightloc.runtime.index.hnsw", "faiss": "nightloc.runtime.index.faiss_ivf"}
#: engine name -> module with ``describe_shards`` (local is :func:`describe_shards_local`)
ENGINES = {"local": None, "ray": "nightloc.runtime.index.ray_extract"}


class AnnIndex(Protocol):
    """What a backend's ``load`` returns: search by inner product over record positions."""

    search_param: str

    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(ids int64, inner-product scores float32), best first, of float32 rows ``q``."""
        ...

    def vectors(self, ids: Sequence[int]) -> np.ndarray:
        """The stored (possibly approximate) descriptors of ``ids``."""
        ...


def ix_backend(meta: dict[str, Any]) -> str:
    """The backend an index.json names (indexes written before backends existed are hnsw)."""
    return str(meta.get("backend", "hnsw"))


def backend_module(name: str) -> Any:
    """The module of backend ``name`` (a missing optional engine is a one-line error)."""
    if name not in BACKENDS:
        raise NightlocError(f"unknown index backend {name!r} (known: {', '.join(BACKENDS)})")
    return importlib.import_module(BACKENDS[name])


def check_backend_options(backend: str, options: dict[str, Any]) -> Any:
    """The module of ``backend`` once it takes every key of ``options`` (its ``OPTIONS``).

    An option of another backend (``nprobe`` without ``backend="faiss"``) is a one-line
    NightlocError naming its flag and the backend that takes it, before any work.
    """
    back = backend_module(backend)
    bad = [k for k in options if k not in back.OPTIONS]
    if not bad:
        return back
    takes = ", ".join(back.OPTIONS.values())
    raise NightlocError(f"{'; '.join(_whose(bad, backend))} (the {backend} index backend takes {takes})")


def _whose(options: Sequence[str], backend: str) -> list[str]:
    """For each option that ``backend`` does not take, which backend's flag it is."""
    owners: dict[str, tuple[str, str]] = {}
    for other in BACKENDS:
        try:
            mod = backend_module(other)
        except NightlocError:  # its optional extra is not installed
            continue
        owners.update({k: (other, mod.OPTIONS[k]) for k in options if k in mod.OPTIONS and k not in owners})
    return [
        f"{owners[k][1]} is an option of --backend {owners[k][0]}"
        if k in owners
        else f"{k!r} is not an option of the {backend} index backend"
        for k in options
    ]


#: the search settings ``nightloc-run`` / :func:`load_index` may override (each backend's
#: ``OPTIONS`` says which is whose)
SEARCH_OPTIONS = ("ef", "nprobe")


def _check_search_options(meta: dict[str, Any], where: Path, options: dict[str, Any]) -> None:
    """NightlocError when a given search option (not None) belongs to another backend."""
    backend = ix_backend(meta)
    takes = backend_module(backend).OPTIONS
    bad = [k for k, v in options.items() if v is not None and k not in takes]
    if not bad:
        return
    own = ", ".join(takes[k] for k in SEARCH_OPTIONS if k in takes) or "none"
    said = "; ".join(_whose(bad, backend))
    raise NightlocError(f"{said}: {where} is an index of --backend {backend} (its search option: {own})")


def check_search_options(index_dir: str | os.PathLike, **options: Any) -> None:
    """Before any work: refuse a search option of another backend than the index's
    (``nightloc-run --nprobe`` on an HNSW index, ``--ef`` on a faiss one); None = not given."""
    index_dir = Path(index_dir)
    _check_search_options(_read_meta(index_dir), index_dir, options)


# -- datasets --------------------------------------------------------------------------
def load_database(
    dataset: str | os.PathLike | Dataset | Sequence[ImageRecord],
    condition: str | None = None,
    missing: str = "error",
) -> tuple[str, list[ImageRecord]]:
    """(dataset label, database records); ``condition`` overrides every record's condition;
    ``missing="skip"`` leaves out images that a dataset's lists name but that do not exist."""
    if isinstance(dataset, Dataset):
        label, recs = str(dataset.root), list(dataset.database)
    elif isinstance(dataset, (str, os.PathLike)):
        path = Path(dataset)
        if not path.exists():
            raise FormatError(path, "dataset not found")
        label, recs = str(path), list(open_dataset(path, missing=missing).database)
    else:
        label, recs = "<records>", list(dataset)
    if condition is not None:
        recs = [_with_condition(r, condition) for r in recs]
    if not recs:
        raise NightlocError(f"{label}: the dataset has no database images")
    return label, recs


def plain_folder_note(dataset: object, condition: str | None) -> str | None:
    """The note that a plain folder (no poses.csv, no ``condition``) is taken as the reference."""
    if condition is not None or not isinstance(dataset, (str, os.PathLike)):
        return None
    path = Path(dataset)
    try:
        kind = detect_kind(path)
    except FormatError:
        return None
    if kind != "folder" or (path / POSES_CSV).is_file():
        return None
    return (
        f"note: {path} is a plain folder of images (no poses.csv): every image is taken as condition "
        f"{REFERENCE_CONDITION!r}, without pose (pass --condition to choose another)"
    )


def _with_condition(r: ImageRecord, condition: str) -> ImageRecord:
    return dataclasses.replace(r, condition=condition)


# -- records (de)serialisation ---------------------------------------------------------
def record_to_json(r: ImageRecord) -> dict[str, Any]:
    return {
        "name": r.name,
        "path": str(r.path),
        "condition": r.condition,
        "camera": r.camera,
        "pose": r.pose.to_list() if r.pose is not None else None,
        "place": r.place,
    }


def record_from_json(d: dict[str, Any]) -> ImageRecord:
    pose = Pose.from_list(d["pose"]) if d.get("pose") is not None else None
    return ImageRecord(
        name=d["name"],
        path=Path(d["path"]),
        condition=d.get("condition", ""),
        camera=d.get("camera", ""),
        pose=pose,
        place=d.get("place"),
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


def name_problem(name: str) -> str | None:
    """Why a database image's name cannot be indexed (whitespace: hloc's pairs file and the
    space-separated result files cannot hold it), or None."""
    if not name or any(c.isspace() for c in name):
        return (
            f"its name {name!r} is empty or has whitespace, which hloc's pairs and the result files "
            "cannot hold (rename the file)"
        )
    return None


def _indexable(recs: list[ImageRecord], strict: bool) -> tuple[list[ImageRecord], list[tuple[str, str]]]:
    """(records whose name can be indexed, [(path, why)] of the others); ``strict``: an error."""
    keep, skipped = [], []
    for r in recs:
        why = name_problem(r.name)
        if why is None:
            keep.append(r)
        elif strict:
            raise NightlocError(f"{r.path}: {why} (--strict)")
        else:
            skipped.append((str(r.path), f"{r.path}: {why}"))
    return keep, skipped


#: bytes read at the start, middle and end of an image for its resume fingerprint
SAMPLE_BYTES = 4096


def sample_digest(path: str | os.PathLike) -> int:
    """A cheap 64-bit fingerprint of a file's bytes: blake2b of :data:`SAMPLE_BYTES` at its
    start, middle and end (the whole file up to 12 KiB). It tells a replaced image of the same
    size and mtime; a change that touches none of the three windows goes unseen."""
    h = hashlib.blake2b(digest_size=8)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        for at in sorted({0, max(0, (size - SAMPLE_BYTES) // 2), max(0, size - SAMPLE_BYTES)}):
            f.seek(at)
            h.update(f.read(SAMPLE_BYTES))
    return int.from_bytes(h.digest(), "little", signed=True)


def file_stats(recs: Sequence[ImageRecord], lo: int, hi: int) -> np.ndarray:
    """``(hi - lo, 3)`` int64 (size, mtime_ns, :func:`sample_digest`) of records ``lo:hi``'s
    files (-1: unreadable), stored in each shard: a resumed shard must still describe the same
    files (one of an older build, without the digest, is described again)."""
    out = np.full((hi - lo, 3), -1, dtype=np.int64)
    for k in range(lo, hi):
        try:
            st = os.stat(recs[k].path)
            out[k - lo] = (st.st_size, st.st_mtime_ns, sample_digest(recs[k].path))
        except (OSError, ValueError):
            continue
    return out


def _build_inputs(model_dir: str | os.PathLike | None, dataset: object) -> list[Input]:
    """Model folder and dataset of a build, as inputs that no output may touch."""
    ins: list[Input] = [("--model", model_dir)] if model_dir is not None else []
    if isinstance(dataset, Dataset):
        ins.append(("--db", dataset.root))
    elif isinstance(dataset, (str, os.PathLike)):
        ins.append(("--db", dataset))
    return ins


def _plan(describer: Describer, recs: list[ImageRecord], shard_size: int) -> dict[str, Any]:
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


def _prepare_work(work: Path, plan: dict[str, Any], restart: bool) -> None:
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
    for d in prefetch_images(range(lo, hi), lambda i: recs[i].path):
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


def _engine(name: str) -> Any:
    if name not in ENGINES:
        raise NightlocError(f"unknown engine {name!r} (known: {', '.join(ENGINES)})")
    return importlib.import_module(ENGINES[name]) if ENGINES[name] else None


def _one_writer(build: Callable[..., BuildSummary]) -> Callable[..., BuildSummary]:
    """Run ``build`` holding the lock of its output (:func:`lock_file_of`): a second build of
    the same ``out_dir`` stops at once, before any work, naming the first one's process. The
    outputs are checked first, so a bad ``out_dir`` creates no lock file."""
    sig = inspect.signature(build)

    @functools.wraps(build)
    def wrapper(*args: Any, **kwargs: Any) -> BuildSummary:
        a = sig.bind(*args, **kwargs)
        a.apply_defaults()
        out_dir, describer = Path(a.arguments["out_dir"]), a.arguments["describer"]
        ins = _build_inputs(
            describer.model_dir if describer else a.arguments["model_dir"], a.arguments["dataset"]
        )
        check_outputs(index_outputs(out_dir), ins, a.arguments["overwrite"])
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        with exclusive_lock(lock_file_of(out_dir), str(out_dir)):
            return build(*a.args, **a.kwargs)

    return wrapper


@_one_writer
def build_index(
    model_dir: str | os.PathLike,
    dataset: str | os.PathLike | Dataset | Sequence[ImageRecord],
    out_dir: str | os.PathLike,
    *,
    condition: str | None = None,
    precision: str = "fp32",
    threads: int | None = None,
    shard_size: int | None = None,
    strict: bool = False,
    overwrite: bool = False,
    restart: bool = False,
    progress: bool = False,
    seed: int = 0,
    describer: Describer | None = None,
    missing: str = "error",
    backend: str = "hnsw",
    backend_options: dict[str, Any] | None = None,
    engine: str = "local",
    engine_options: dict[str, Any] | None = None,
) -> BuildSummary:
    """Describe every database image with its condition's bin and write ``out_dir``.

    ``shard_size`` images per resumable shard (None: :func:`default_shard_size`).
    ``backend`` picks the index and ``backend_options`` are its build options (its module's
    ``OPTIONS``: hnsw ``M``, ``ef_construction``, ``ef``; faiss ``factory``, ``nprobe``,
    ``refine``; another backend's option is an error before any work); ``engine`` picks who
    describes the shards (``local`` or ``ray`` with ``engine_options`` such as ``address`` and
    ``actors``). One build at a time writes
    ``out_dir`` (an OutputError names the process of the other one).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    check_outputs(
        index_outputs(out_dir),
        _build_inputs(describer.model_dir if describer else model_dir, dataset),
        overwrite,
    )
    if shard_size is not None and shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    opts = dict(backend_options or {})
    # an unknown backend, a missing extra or another backend's option: before any work
    back = check_backend_options(backend, opts)
    eng = _engine(engine)
    if eng is not None:
        eng.check_available()
    describer = describer or Describer(model_dir, precision=precision, threads=threads)
    label, recs = load_database(dataset, condition, missing)
    recs, name_skipped = _indexable(recs, strict)
    if not recs:
        raise NightlocError(f"{label}: no database image can be indexed ({len(name_skipped)} skipped)")
    shard_size = shard_size or default_shard_size(len(recs))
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
    back.check_options(len(recs), dim, **opts)
    work = work_dir_of(out_dir)
    _prepare_work(work, _plan(describer, recs, shard_size), restart)

    n_shards = (len(recs) + shard_size - 1) // shard_size
    jobs = [
        ShardJob(s, s * shard_size, min(len(recs), (s + 1) * shard_size), work / f"shard_{s:05d}.npz")
        for s in range(n_shards)
    ]
    finished = {j.number: _finished_shard(j, dim, recs) for j in jobs}
    todo = [j for j in jobs if finished[j.number] is None]
    resumed = n_shards - len(todo)
    changed = sum(1 for j in todo if j.path.is_file())  # kept, but their images changed since

    with progress_bar(len(recs), "describing database", progress) as bar:
        bar.update(sum(j.hi - j.lo for j in jobs if finished[j.number] is not None))

        def done(job: ShardJob) -> None:
            bar.update(job.hi - job.lo)

        if eng is None:
            describe_shards_local(describer, recs, bins, todo, strict, done)
        elif todo:
            spec = DescribeSpec(str(describer.model_dir), describer.precision, threads, strict)
            eng.describe_shards(spec, recs, bins, todo, done, **(engine_options or {}))
    shards = []
    for j in jobs:
        s = finished[j.number] or _finished_shard(j, dim)
        if s is None:
            raise NightlocError(f"{j.path}: shard {j.number} was not written by engine {engine!r}")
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
    say = (lambda msg: click.echo(msg, err=True)) if progress else (lambda msg: None)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        t_build = time.perf_counter()
        backend_meta = back.build(
            tmp,
            [s["desc"] for s in shards],
            len(ok),
            dim,
            threads=describer.sessions.threads,
            seed=seed,
            say=say,
            **opts,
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
            "backend": backend,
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


def _finished_shard(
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


# -- loading -----------------------------------------------------------------------------
@dataclass
class ImageIndex:
    """A loaded index: a backend's search structure plus the database records."""

    path: Path
    meta: dict[str, Any]
    records: list[ImageRecord]
    ann: AnnIndex

    @property
    def backend(self) -> str:
        return str(self.meta.get("backend", "hnsw"))

    @property
    def dim(self) -> int:
        return int(self.meta["descriptor_dim"])

    @property
    def ef(self) -> int:
        """HNSW search ef in use (hnsw backend only)."""
        return int(self._hnsw_searcher().ef)

    @property
    def hnsw(self) -> Any:
        """The hnswlib index (hnsw backend only)."""
        return self._hnsw_searcher().hnsw

    def _hnsw_searcher(self) -> Any:
        if self.backend != "hnsw":
            raise NightlocError(f"{self.path}: a {self.backend} index has no HNSW settings")
        return self.ann

    def __len__(self) -> int:
        return len(self.records)

    def search(self, desc: np.ndarray, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """(ids, inner-product scores) of the ``k`` nearest records, best first, per row.

        Scores are always finite: a query descriptor with NaN or inf is an ImageError, and an
        index that holds a non-finite descriptor (built before such images were skipped) a
        FormatError saying to rebuild it."""
        q = np.atleast_2d(np.asarray(desc, dtype=np.float32))
        if q.shape[1] != self.dim:
            raise MismatchError(f"query descriptor dim {q.shape[1]} != index dim {self.dim} ({self.path})")
        if not np.isfinite(q).all():
            raise ImageError("the query's descriptor has non-finite values (NaN or inf): nothing to search")
        k = max(1, min(int(k), len(self)))
        ids, scores = self.ann.search(np.ascontiguousarray(q), k)
        if not np.isfinite(scores).all():
            raise FormatError(self.path, "the index holds non-finite descriptors (NaN or inf): rebuild it")
        return ids, scores

    def vectors(self, ids: Sequence[int] | None = None) -> np.ndarray:
        """Stored descriptors of ``ids`` (all records when None)."""
        return self.ann.vectors(range(len(self)) if ids is None else ids)


def _read_meta(index_dir: Path) -> dict[str, Any]:
    mpath = index_dir / META_NAME
    if not index_dir.is_dir():
        raise FormatError(index_dir, "index directory not found")
    meta = read_json(mpath, "no index.json: is this a nightloc-index output?")
    if not isinstance(meta, dict) or meta.get("format") != INDEX_FORMAT:
        raise FormatError(mpath, "not a nightloc index")
    if meta.get("format_version") != INDEX_VERSION:
        raise FormatError(mpath, f"unsupported format_version {meta.get('format_version')!r}")
    backend = meta.get("backend", "hnsw")
    if backend not in BACKENDS:
        raise FormatError(mpath, f"unknown index backend {backend!r} (known: {', '.join(BACKENDS)})")
    need = ("model_manifest_sha256", "descriptor_dim", "count", *backend_module(backend).REQUIRED_META)
    missing = [k for k in need if k not in meta]
    if missing:
        raise FormatError(mpath, f"missing keys {missing}")
    return meta


def check_compatible(
    meta: dict[str, Any],
    where: Path,
    manifest: Manifest | None,
    manifest_hash: str | None,
    precision: str | None = None,
) -> None:
    """MismatchError when an index was not built with this model (or at this precision)."""
    if manifest is not None and int(manifest.descriptor_dim) != int(meta["descriptor_dim"]):
        raise MismatchError(
            f"{where}: index descriptors have dim {meta['descriptor_dim']}, the model gives "
            f"{manifest.descriptor_dim}: index and model do not belong together"
        )
    if manifest_hash is not None and manifest_hash != meta["model_manifest_sha256"]:
        raise MismatchError(
            f"{where}: index was built with model manifest {meta['model_manifest_sha256'][:12]}..., "
            f"this model is {manifest_hash[:12]}...: rebuild the index with this model"
        )
    built = meta.get("precision")
    if precision is not None and built is not None and built != precision:
        raise MismatchError(
            f"{where}: the index holds {built} descriptors but the queries would be described with "
            f"the {precision} graphs: pass --precision {built} (or rebuild the index with "
            f"--precision {precision})"
        )


def _read_records_text(rpath: Path, meta: dict[str, Any], verify: bool) -> str:
    """records.jsonl as text, its sha256 checked against index.json (indexes that have one)."""
    try:
        raw = rpath.read_bytes()
    except FileNotFoundError:
        raise FormatError(rpath, "records file missing") from None
    want = meta.get("records_sha256")
    if verify and want is not None and hashlib.sha256(raw).hexdigest() != want:
        raise FormatError(
            rpath,
            "records do not match index.json (sha256 differs: the file was edited, reordered or "
            "corrupted); rebuild the index",
        )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise FormatError(rpath, "records file is not UTF-8 text") from None


def load_index(
    index_dir: str | os.PathLike,
    manifest: Manifest | str | os.PathLike | None = None,
    manifest_hash: str | None = None,
    threads: int | None = None,
    verify: bool = True,
    ef: int | None = None,
    precision: str | None = None,
    nprobe: int | None = None,
) -> ImageIndex:
    """Load ``INDEX_DIR``; with ``manifest`` (a Manifest or a model dir) check it belongs to that model.

    Every check (model match, ``precision`` match, records sha256 and count, hnsw.bin size,
    header, sha256) runs before hnswlib reads the file; ``verify=False`` skips the two
    hashes. ``ef`` (hnsw) and ``nprobe`` (faiss IVF) override the search setting stored in
    index.json; the other backend's option is a NightlocError.
    """
    for name, v in (("ef", ef), ("nprobe", nprobe)):
        if v is not None and v < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")
    index_dir = Path(index_dir)
    meta = _read_meta(index_dir)
    _check_search_options(meta, index_dir, {"ef": ef, "nprobe": nprobe})
    if isinstance(manifest, (str, os.PathLike)):
        manifest_hash = manifest_hash or manifest_sha256(manifest)
        manifest = load_manifest(manifest, verify=False)
    check_compatible(meta, index_dir, manifest, manifest_hash, precision)
    rpath = index_dir / meta.get("records_file", RECORDS_NAME)
    lines = _read_records_text(rpath, meta, verify).splitlines()
    records = []
    for i, line in enumerate(lines, 1):
        try:
            records.append(record_from_json(json.loads(line)))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise FormatError(rpath, f"bad record ({e})", i) from None
    if len(records) != meta["count"]:
        raise FormatError(rpath, f"{len(records)} records, index.json says {meta['count']}")
    ann = backend_module(ix_backend(meta)).load(
        index_dir, meta, verify=verify, threads=int(threads) if threads else 1, ef=ef, nprobe=nprobe
    )
    ix = ImageIndex(index_dir, meta, records, ann)
    return ix


# -- CLI ---------------------------------------------------------------------------------
@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--model", "model_dir", required=True, type=click.Path(path_type=Path), help="exported model dir"
)
@click.option(
    "--db",
    "dataset",
    required=True,
    type=click.Path(path_type=Path),
    help="dataset root (any reader) or a plain folder of images",
)
@click.option(
    "-o", "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="index dir to write"
)
@click.option(
    "--condition",
    default=None,
    help="condition (or bin) of every database image, e.g. for a plain folder "
    f"({', '.join(ROBOTCAR_CONDITIONS)}); a plain folder without it is taken as "
    f"{REFERENCE_CONDITION}",
)
@click.option(
    "--precision",
    type=click.Choice(["fp32", "int8"]),
    default="fp32",
    show_default=True,
    help="graphs to describe the database with; nightloc-run must use the same",
)
@click.option(
    "--threads",
    type=click.IntRange(1, None),
    metavar="INTEGER",
    default=None,
    help="onnxruntime intra-op threads [default: all cores]",
)
@click.option(
    "--hnsw-m",
    "M",
    type=click.IntRange(2, None),
    metavar="INTEGER",
    default=None,
    help="hnsw: M, the graph degree [default: 16]",
)
@click.option(
    "--ef-construction",
    type=click.IntRange(1, None),
    metavar="INTEGER",
    default=None,
    help="hnsw: ef at construction [default: 200]",
)
@click.option(
    "--ef",
    type=click.IntRange(1, None),
    metavar="INTEGER",
    default=None,
    help=f"hnsw: search ef, stored in index.json [default: by size, {_default_ef_text()}]",
)
@click.option(
    "--shard-size",
    type=click.IntRange(1, None),
    default=None,
    help="images per resumable shard [default: a tenth of the database, 16..256]",
)
@click.option("--strict", is_flag=True, help="fail on the first bad image instead of skipping it")
@click.option(
    "--overwrite", is_flag=True, help="replace an existing INDEX_DIR (once the new one is complete)"
)
@click.option("--restart", is_flag=True, help="discard shards left by an interrupted build")
@click.option(
    "--skip-missing",
    is_flag=True,
    help="leave out images that the dataset's lists name but that do not exist",
)
@click.option(
    "--h5",
    type=click.Path(path_type=Path),
    default=None,
    help="also write hloc's global-descriptor file of the database (needs nightloc[hloc])",
)
@click.option(
    "--kapture",
    type=click.Path(path_type=Path),
    default=None,
    help="also write the database as a kapture folder for kapture-localization (its mapping): "
    "records, poses as trajectories, global features; needs nightloc[kapture]",
)
@click.option(
    "--images",
    "kapture_images",
    type=click.Path(path_type=Path),
    default=None,
    help="the images folder of the kapture dataset --db (kapture's -i/images option), when its "
    "images are not under sensors/records_data/",
)
@click.option(
    "--backend",
    type=click.Choice(list(BACKENDS)),
    default="hnsw",
    show_default=True,
    help="search index: hnsw (hnswlib) or faiss (needs nightloc[faiss])",
)
@click.option(
    "--factory",
    default=None,
    help="faiss index factory string, e.g. 'IVF4096,PQ64np' [default: chosen by database size]",
)
@click.option("--nprobe", type=click.IntRange(1, None), default=None, help="faiss IVF lists searched, stored")
@click.option(
    "--refine/--no-refine",
    default=None,
    help="faiss: re-rank the candidates with the raw descriptors (kept beside the codes)",
)
@click.option(
    "--engine",
    type=click.Choice(list(ENGINES)),
    default="local",
    show_default=True,
    help="who describes the shards: this process, or Ray tasks (needs nightloc[ray])",
)
@click.option("--address", default=None, help="ray: cluster address ('auto': a running cluster)")
@click.option("--actors", type=click.IntRange(1, None), default=None, help="ray: describing actors")
@click.option("-q", "--quiet", is_flag=True, help="no progress bar")
@friendly_errors
def cli(
    model_dir: Path,
    dataset: Path,
    out_dir: Path,
    condition: str | None,
    precision: str,
    threads: int | None,
    M: int | None,
    ef_construction: int | None,
    ef: int | None,
    shard_size: int | None,
    strict: bool,
    overwrite: bool,
    restart: bool,
    skip_missing: bool,
    h5: Path | None,
    kapture: Path | None,
    kapture_images: Path | None,
    backend: str,
    factory: str | None,
    nprobe: int | None,
    refine: bool | None,
    engine: str,
    address: str | None,
    actors: int | None,
    quiet: bool,
) -> None:
    """Describe the database of DATASET with MODEL and write a search index to INDEX_DIR.

    A plain folder of images (no poses.csv) without --condition is taken as the reference
    condition (overcast-reference), without poses. An interrupted build resumes with the same
    command; a finished shard is described again when one of its images changed size, mtime or
    the bytes at its start, middle or end (4 KiB each, sampled: not every byte is compared).
    """
    options = _given(
        M=M, ef_construction=ef_construction, ef=ef, factory=factory, nprobe=nprobe, refine=refine
    )
    check_backend_options(backend, options)  # --nprobe without --backend faiss: before any work
    outs = index_outputs(out_dir) + ([Output(h5, "--h5")] if h5 is not None else [])
    check_outputs(outs, _build_inputs(model_dir, dataset), overwrite)
    if h5 is not None:
        from ..formats.hloc import _h5py

        _h5py()  # a missing h5py is an error before any work
    db: Path | Dataset = dataset
    if kapture is not None or kapture_images is not None:  # runtime/kapture_out.py, before any work
        from ..formats.kapture_out import check_kapture_index

        missing = "skip" if skip_missing else "error"
        db = check_kapture_index(kapture, kapture_images, dataset, outs, model_dir, overwrite, missing)
    note = plain_folder_note(dataset, condition)
    if note:
        click.echo(note, err=True)
    try:
        s = build_index(
            model_dir,
            db,
            out_dir,
            condition=condition,
            precision=precision,
            threads=threads,
            shard_size=shard_size,
            strict=strict,
            overwrite=overwrite,
            restart=restart,
            progress=not quiet,
            missing="skip" if skip_missing else "error",
            backend=backend,
            backend_options=options,
            engine=engine,
            engine_options=_given(address=address, actors=actors),
        )
    except ImageError as e:
        raise ImageError(f"{e} (--strict; finished shards are kept in {work_dir_of(out_dir)})") from None
    except KeyboardInterrupt:
        work = work_dir_of(out_dir)
        kept = len(list(work.glob("shard_*.npz"))) if work.is_dir() else 0
        click.echo(
            f"interrupted: {kept} finished shard(s) kept in {work}; run the same command again to resume "
            "(--restart discards them)",
            err=True,
        )
        sys.exit(130)
    for path, err in s.skipped:
        click.echo(f"skipped {path}: {err.removeprefix(path + ': ')}", err=True)
    click.echo(s.line())
    if h5 is not None:
        n = write_index_descriptors(out_dir, h5)
        click.echo(f"wrote the hloc descriptors of {n} database images to {h5}")
    if kapture is not None:
        from ..formats.kapture_out import write_index_kapture

        n = write_index_kapture(load_index(out_dir), kapture, overwrite)
        click.echo(f"wrote the kapture of {n} database images (records, poses, global features) to {kapture}")


def _given(**options: Any) -> dict[str, Any]:
    """The options the user gave (None: left to the backend or engine)."""
    return {k: v for k, v in options.items() if v is not None}


def write_index_descriptors(index_dir: str | os.PathLike, h5: str | os.PathLike) -> int:
    """hloc's global-descriptor file of an index's database (the vectors HNSW holds)."""
    from ..formats.hloc import write_global_descriptors

    ix = load_index(index_dir)
    vecs = ix.vectors()
    return write_global_descriptors(h5, zip((r.name for r in ix.records), vecs, strict=True))


if __name__ == "__main__":  # pragma: no cover
    cli()
