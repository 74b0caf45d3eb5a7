"""nightloc-index: describe a database with its conditions' branches into a search index.

Layout of ``INDEX_DIR`` (written whole, by renaming a finished temporary directory)::

    index.json      metadata: format, backend, model manifest sha256, descriptor dim, count,
                    the backend's settings, files, sizes and sha256, records.jsonl sha256,
                    dataset, precision, skipped images
    hnsw.bin        backend ``hnsw`` (default, runtime/index/hnsw.py; ``faiss``: faiss.index
                    and vectors.f32, runtime/index/faiss_ivf.py): hnswlib over
                    L2-normalised descriptors (ids = record positions)
    records.jsonl   one database image per line: name, path, condition, camera, pose, place

Backends live in their own modules behind :class:`AnnIndex` (``search``, ``vectors``) and a
``build`` / ``load`` pair, chosen by ``--backend`` and recorded as index.json's ``backend``.
Describing the shards is the engine's job (``--engine local`` here, ``ray`` in
runtime/index/ray_extract.py); every engine writes the same shard files.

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

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..core.errors import NightlocError
from ..core.pose import Pose
from ..core.records import ImageRecord

INDEX_FORMAT = "nightloc-index"
INDEX_VERSION = 1
META_NAME = "index.json"
RECORDS_NAME = "records.jsonl"
#: the backend of an index that names none (written before backends existed) and of --backend
DEFAULT_BACKEND = "hnsw"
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
    return str(meta.get("backend", DEFAULT_BACKEND))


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


def check_search_meta(meta: dict[str, Any], where: Path, options: dict[str, Any]) -> None:
    """NightlocError when a given search option (not None) belongs to another backend."""
    backend = ix_backend(meta)
    takes = backend_module(backend).OPTIONS
    bad = [k for k, v in options.items() if v is not None and k not in takes]
    if not bad:
        return
    own = ", ".join(takes[k] for k in SEARCH_OPTIONS if k in takes) or "none"
    said = "; ".join(_whose(bad, backend))
    raise NightlocError(f"{said}: {where} is an index of --backend {backend} (its search option: {own})")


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
