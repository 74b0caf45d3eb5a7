"""Loading a finished index: its checks (model, precision, hashes), search and vectors."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import FormatError, ImageError, MismatchError, NightlocError
from ..core.io_utils import read_json
from ..core.records import ImageRecord
from ..describe.manifest import Manifest, load_manifest, manifest_sha256
from .base import (
    BACKENDS,
    INDEX_FORMAT,
    INDEX_VERSION,
    META_NAME,
    RECORDS_NAME,
    AnnIndex,
    backend_module,
    check_search_meta,
    ix_backend,
    record_from_json,
)


def check_search_options(index_dir: str | os.PathLike, **options: Any) -> None:
    """Before any work: refuse a search option of another backend than the index's
    (``nightloc-run --nprobe`` on an HNSW index, ``--ef`` on a faiss one); None = not given."""
    index_dir = Path(index_dir)
    check_search_meta(_read_meta(index_dir), index_dir, options)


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
        return ix_backend(self.meta)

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
    backend = ix_backend(meta)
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
    check_search_meta(meta, index_dir, {"ef": ef, "nprobe": nprobe})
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
