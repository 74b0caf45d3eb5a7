"""faiss backend of nightloc-index (``--backend faiss``, needs ``pip install 'nightloc[faiss]'``).

Inner product over L2-normalised descriptors, ids = record positions. Files:

    faiss.index   ``faiss.write_index`` of the whole index (one file: shards are merged)
    vectors.f32   with refinement only: the raw float32 descriptors, row-major (count, dim),
                  memory-mapped at search time to re-rank the candidates exactly

**Factory.** ``--factory`` or the size-based choice of :mod:`.faiss_plan`.

**Build.** Trained once on a seeded sample of ``TRAIN_PER_LIST`` vectors per IVF list
(at least 39 per PQ centroid), then filled in batches of :data:`FILL_BATCH` rows: every
batch is added to its own clone of the trained, empty index in a pool of ``threads``
worker threads (one OpenMP thread each), and the clones are merged into the index in batch
order, which gives exactly the file of one sequential add: the same descriptors give a
byte-identical ``faiss.index`` whatever the thread count.

**Search.** ``nprobe`` (IVF lists searched) comes from index.json (by size, see
:func:`default_nprobe`) or ``nightloc-run --nprobe``. An IVF search that finds fewer than
``k`` vectors in its ``nprobe`` lists pads with id -1; those never reach the caller (nor
runtime/localize/, which indexes the records with them): the short rows are searched again
with twice the lists until ``k`` are found (at ``nprobe = nlist`` every vector is scanned,
and ``k <= count`` is guaranteed by ``ImageIndex.search``), so a search returns ``k`` real
ids, best first, and run.py needs no change. A faiss HNSW widens ``efSearch`` the same way;
an index with no such knob drops the -1 columns (fewer columns, never a -1). With
refinement the index returns ``REFINE_FACTOR x k`` candidates (REFINE_FACTOR = 16) that are
re-scored exactly with the raw descriptors.

**Integrity.** :func:`check` compares every file's size, faiss header (fourcc, dimension,
ntotal, trained, metric) and, with ``verify``, sha256 with index.json before faiss reads
it. faiss reads its file whole (never ``IO_FLAG_MMAP``: it crashed at search in faiss
1.16.1); ``vectors.f32`` is memory-mapped read-only with read-ahead off (``MADV_RANDOM``).
"""

from __future__ import annotations

import mmap
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import FormatError, NightlocError
from ..core.io_utils import check_stored_sha256, check_stored_size, sha256_file

try:
    import faiss
except ImportError:  # pragma: no cover - exercised by the missing-extra test
    raise NightlocError("backend faiss needs faiss-cpu: pip install 'nightloc[faiss]'") from None
from .faiss_plan import Plan, default_nprobe, faiss_error, index_parts, new_index, plan_factory
from .faiss_plan import check_options as check_options  # the backend surface (index.base)

NAME = "faiss"
LABEL = "faiss"
#: the build options this backend takes (``build_index(backend_options=...)``) -> nightloc-index flag
OPTIONS = {"factory": "--factory", "nprobe": "--nprobe", "refine": "--refine/--no-refine"}
FAISS_NAME = "faiss.index"
RAW_NAME = "vectors.f32"
#: index.json keys this backend needs
REQUIRED_META = (
    "factory",
    "nprobe",
    "metric",
    "refine",
    "faiss_size",
    "faiss_sha256",
    "faiss_header",
    "ntotal",
)
#: faiss's write_index_header: fourcc, d (int32), ntotal (int64), two unused int64, is_trained
#: (bool), metric_type (int32)
_HEADER = struct.Struct("<4siqqq?i")
METRIC_IP = 0
FILL_BATCH = 32_768
#: candidates re-ranked with the raw descriptors: REFINE_FACTOR x k (1M x 512-d, IVF4096,PQ64np,
#: nprobe 128: recall@1 0.612 unrefined, 0.983 at 8x, 0.986 at 16x; recall@10 0.58, 0.88, 0.92)
REFINE_FACTOR = 16


# -- building --------------------------------------------------------------------------
def batches(chunks: Iterable[np.ndarray], dim: int, size: int | None = None) -> Iterator[np.ndarray]:
    """Consecutive rows of ``chunks`` regrouped into contiguous float32 batches of ~``size`` rows."""
    size = size or FILL_BATCH
    buf: list[np.ndarray] = []
    held = 0
    for c in chunks:
        c = np.asarray(c, dtype=np.float32)
        if c.ndim != 2 or c.shape[1] != dim:
            raise ValueError(f"descriptor chunk of shape {c.shape}, expected (n, {dim})")
        if not len(c):
            continue
        buf.append(c)
        held += len(c)
        if held >= size:
            yield np.ascontiguousarray(np.concatenate(buf) if len(buf) > 1 else buf[0])
            buf, held = [], 0
    if buf:
        yield np.ascontiguousarray(np.concatenate(buf) if len(buf) > 1 else buf[0])


def sample_rows(chunks: Sequence[np.ndarray], count: int, size: int, seed: int) -> np.ndarray:
    """``size`` rows drawn without replacement (seeded) from the ``count`` rows of ``chunks``, in order."""
    pos = np.sort(np.random.default_rng([seed, 41]).choice(count, size=size, replace=False))
    out, lo = [], 0
    for c in chunks:
        hi = lo + len(c)
        a, b = np.searchsorted(pos, [lo, hi])
        if b > a:
            out.append(np.asarray(c, dtype=np.float32)[pos[a:b] - lo])
        lo = hi
    return np.ascontiguousarray(np.concatenate(out))


def train_index(plan: Plan, dim: int, sample: np.ndarray | None, *, threads: int, seed: int = 0) -> Any:
    """A trained, empty faiss index of ``plan`` (k-means seeded by ``seed``)."""
    faiss.omp_set_num_threads(max(1, threads))
    index = new_index(plan.factory, dim)
    if not plan.needs_training:
        return index
    if sample is None or len(sample) < plan.min_train():
        got = 0 if sample is None else len(sample)
        raise NightlocError(
            f"faiss factory {plan.factory!r}: {got} training descriptors, needs {plan.min_train()}"
        )
    ivf, inner = index_parts(index)
    if ivf is not None:
        ivf.cp.seed = 1234 + seed
    if getattr(inner, "pq", None) is not None:
        inner.pq.cp.seed = 4321 + seed
    try:
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
    except RuntimeError as e:
        raise NightlocError(f"faiss factory {plan.factory!r}: training failed ({faiss_error(e)})") from None
    return index


def _fill_batch(empty: Any, x: np.ndarray, start: int) -> Any:
    """A clone of the trained, empty ``empty`` holding rows ``x`` as ids ``start..``."""
    faiss.omp_set_num_threads(1)
    shard = faiss.clone_index(empty)
    shard.add_with_ids(x, np.arange(start, start + len(x), dtype=np.int64))
    return shard


class Filler:
    """Adds batches to a trained index: IVF batches in parallel shards merged in order."""

    def __init__(self, index: Any, threads: int, raw: Path | None = None) -> None:
        self.index, self.threads, self.count = index, max(1, threads), 0
        self.shards = isinstance(index, faiss.IndexIVF)
        self.empty = faiss.clone_index(index) if self.shards else None
        self.pool = ThreadPoolExecutor(self.threads) if self.shards and self.threads > 1 else None
        self.pending: list[Future] = []
        self.raw = open(raw, "wb") if raw is not None else None  # noqa: SIM115 - closed in finish()

    def add(self, x: np.ndarray) -> None:
        """Queue one contiguous float32 batch (rows get the next ids)."""
        if self.raw is not None:
            np.ascontiguousarray(x, dtype="<f4").tofile(self.raw)
        start, self.count = self.count, self.count + len(x)
        if not self.shards:
            faiss.omp_set_num_threads(self.threads)
            self.index.add(x)
        elif self.pool is None:
            self.index.merge_from(_fill_batch(self.empty, x, start), 0)
        else:
            self.pending.append(self.pool.submit(_fill_batch, self.empty, x, start))
            while len(self.pending) > self.threads:  # bounded: merge the oldest shard, in order
                self.index.merge_from(self.pending.pop(0).result(), 0)

    def drain(self) -> None:
        """Wait for the queued shards and merge them, in order."""
        while self.pending:
            self.index.merge_from(self.pending.pop(0).result(), 0)

    def finish(self) -> Any:
        """Merge what is left; the filled index."""
        try:
            self.drain()
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=True, cancel_futures=True)
            if self.raw is not None:
                self.raw.close()
        faiss.omp_set_num_threads(self.threads)
        return self.index


def code_bytes(index: Any) -> int | None:
    """Bytes stored per vector by the codes (IVF lists or flat codes), None when faiss does not say."""
    size = getattr(index_parts(index)[1], "code_size", None)
    return int(size) if size is not None else None


def read_header(path: Path) -> dict[str, Any]:
    """The top-level header faiss writes first: fourcc, d, ntotal, is_trained, metric_type."""
    with open(path, "rb") as f:
        head = f.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise FormatError(path, f"truncated faiss index ({len(head)} bytes, header needs {_HEADER.size})")
    fourcc, d, ntotal, _, _, trained, metric = _HEADER.unpack(head)
    return {
        "fourcc": fourcc.decode("latin-1"),
        "d": d,
        "ntotal": ntotal,
        "is_trained": bool(trained),
        "metric_type": metric,
    }


def wants_raw(plan: Plan, refine: bool | None) -> bool:
    """Whether to keep the raw vectors for refinement (default: when the codes are lossy)."""
    return (not plan.exact_codes) if refine is None else (bool(refine) and not plan.exact_codes)


def build(
    tmp: Path,
    chunks: Iterable[np.ndarray],
    count: int,
    dim: int,
    *,
    threads: int,
    seed: int = 0,
    factory: str | None = None,
    nprobe: int | None = None,
    refine: bool | None = None,
    train: np.ndarray | None = None,
    say: Callable[[str], None] = lambda s: None,
    timings: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Write ``faiss.index`` (and ``vectors.f32`` with refinement) of ``count`` descriptors; index.json keys.

    ``chunks`` are the descriptors in id order; the training sample is drawn from them (a
    sequence) unless ``train`` is given (then ``chunks`` may be a one-pass stream).
    ``timings`` receives ``train_s`` and ``add_s``.
    """
    if nprobe is not None and nprobe < 1:
        raise ValueError(f"nprobe must be >= 1, got {nprobe}")
    plan = plan_factory(count, dim, factory)
    for note in plan.notes:
        say(note)
    if refine and plan.exact_codes:
        say(f"faiss: {plan.factory!r} stores the raw vectors already: no refinement file written")
    if nprobe is not None and plan.nlist is None:
        say(f"faiss: {plan.factory!r} has no IVF lists: --nprobe ignored")
    use_raw = wants_raw(plan, refine)
    n_train = plan.train_size(count)
    if train is None and n_train:
        if not isinstance(chunks, Sequence):
            chunks = list(chunks)
        train = sample_rows(chunks, count, n_train, seed)
    elif train is not None:
        train = np.ascontiguousarray(train, dtype=np.float32)
        n_train = len(train)
    how = f"trained on {n_train:,} sampled descriptors, " if n_train else ""
    say(
        f"building the faiss index {plan.factory}: {count:,} descriptors of dim {dim}, {how}"
        f"{'refined with the raw vectors, ' if use_raw else ''}{threads} thread(s)"
    )
    t0 = time.perf_counter()
    index = train_index(plan, dim, train, threads=threads, seed=seed)
    t1 = time.perf_counter()
    del train
    filler = Filler(index, threads, tmp / RAW_NAME if use_raw else None)
    try:
        for x in batches(chunks, dim):
            filler.add(x)
    finally:
        index = filler.finish()
    if timings is not None:
        timings.update(train_s=t1 - t0, add_s=time.perf_counter() - t1)
    if filler.count != count:
        raise ValueError(f"{filler.count} descriptors given, count says {count}")
    return write(tmp, index, plan, nprobe=nprobe, raw=use_raw, train_size=n_train, seed=seed)


def write(
    tmp: Path, index: Any, plan: Plan, *, nprobe: int | None, raw: bool, train_size: int, seed: int
) -> dict[str, Any]:
    """Write the filled ``index`` to ``tmp/faiss.index``; the index.json keys of it (and of vectors.f32)."""
    count = int(index.ntotal)
    fpath = tmp / FAISS_NAME
    faiss.write_index(index, str(fpath))
    ivf, _ = index_parts(index)
    nprobe_used = None
    if plan.nlist is not None:
        nprobe_used = min(nprobe, plan.nlist) if nprobe else default_nprobe(count, plan.nlist)
    meta: dict[str, Any] = {
        "metric": "ip",
        "factory": plan.factory,
        "factory_given": plan.given,
        "index_type": type(faiss.downcast_index(index)).__name__,
        "nlist": plan.nlist,
        "nprobe": nprobe_used,
        "refine": raw,
        "refine_factor": REFINE_FACTOR if raw else None,
        "train_size": train_size,
        "train_seed": seed,
        "code_bytes": code_bytes(index),
        "ntotal": count,
        "is_trained": bool(index.is_trained),
        "faiss_version": faiss.__version__,
        "faiss_file": FAISS_NAME,
        "faiss_size": fpath.stat().st_size,
        "faiss_sha256": sha256_file(fpath),
        "faiss_header": read_header(fpath),
    }
    if ivf is not None:
        meta["imbalance"] = round(float(ivf.invlists.imbalance_factor()), 3)
    if raw:
        rpath = tmp / RAW_NAME
        meta.update(raw_file=RAW_NAME, raw_size=rpath.stat().st_size, raw_sha256=sha256_file(rpath))
    return meta


# -- loading ---------------------------------------------------------------------------
def check(index_dir: Path, meta: dict[str, Any], verify: bool) -> tuple[Path, Path | None]:
    """Size, header and (``verify``) sha256 of every file against index.json, before faiss reads it."""
    fpath = index_dir / meta.get("faiss_file", FAISS_NAME)
    check_stored_size(fpath, meta["faiss_size"], "faiss index", "faiss index file missing")
    h = read_header(fpath)
    want = meta["faiss_header"]
    if (
        h["fourcc"] != want.get("fourcc")
        or h["d"] != int(meta["descriptor_dim"])
        or h["ntotal"] != int(meta["count"])
        or h["ntotal"] != int(meta["ntotal"])
        or not h["is_trained"]
        or h["metric_type"] != METRIC_IP
    ):
        raise FormatError(fpath, "corrupt faiss index: its header does not match index.json")
    if verify:
        check_stored_sha256(fpath, meta["faiss_sha256"], "faiss index")
    rpath = None
    if meta.get("refine"):
        rpath = index_dir / meta.get("raw_file", RAW_NAME)
        expect = int(meta["count"]) * int(meta["descriptor_dim"]) * 4
        missing = "raw vectors file missing (the index is refined with it)"
        rsize = check_stored_size(rpath, expect, "raw vectors", missing, says="expected")
        if rsize != meta.get("raw_size"):
            raise FormatError(rpath, f"corrupt or truncated raw vectors: {rsize} bytes, expected {expect}")
        if verify:
            check_stored_sha256(rpath, meta.get("raw_sha256"), "raw vectors")
    return fpath, rpath


class FaissSearcher:
    """Search side of the faiss backend (the ``AnnIndex`` interface of runtime/index.py)."""

    def __init__(
        self,
        index: Any,
        nprobe: int | None,
        raw: np.ndarray | None = None,
        refine_factor: int = REFINE_FACTOR,
    ) -> None:
        self.faiss = index
        self.ivf, _ = index_parts(index)
        self.nlist = int(self.ivf.nlist) if self.ivf is not None else None
        self.nprobe = min(int(nprobe), self.nlist) if (nprobe and self.nlist) else None
        self.raw, self.refine_factor = raw, int(refine_factor)
        self._lock = threading.Lock()
        self._direct_map = False
        hnsw = getattr(faiss.downcast_index(index), "hnsw", None)
        self.ef_search = int(hnsw.efSearch) if hnsw is not None else None
        self._widen(None)

    @property
    def search_param(self) -> str:
        p = f"nprobe={self.nprobe}" if self.nprobe is not None else "exhaustive"
        if self.ef_search is not None:
            p = f"efSearch={self.ef_search}"
        return p + (f",refine={self.refine_factor}x" if self.raw is not None else "")

    def _widen(self, value: int | None) -> int | None:
        """Set the breadth knob (IVF nprobe, HNSW efSearch) to ``value``; the wider next value or None."""
        if self.ivf is not None:
            self.ivf.nprobe = value or self.nprobe or 1
            return min(self.nlist, 2 * self.ivf.nprobe) if self.ivf.nprobe < self.nlist else None
        hnsw = getattr(faiss.downcast_index(self.faiss), "hnsw", None)
        if hnsw is not None:
            hnsw.efSearch = value or self.ef_search
            ntotal = int(self.faiss.ntotal)
            return min(ntotal, 2 * hnsw.efSearch) if hnsw.efSearch < ntotal else None
        return None

    def _search(self, q: np.ndarray, kb: int, need: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to ``kb`` candidates per row; rows short of ``need`` real ids are searched wider."""
        with self._lock:
            wider = self._widen(None)
            dist, ids = self.faiss.search(q, kb)
            short = np.flatnonzero((ids >= 0).sum(1) < need)
            try:
                while len(short) and wider is not None:
                    wider = self._widen(wider)
                    d2, i2 = self.faiss.search(np.ascontiguousarray(q[short]), kb)
                    dist[short], ids[short] = d2, i2
                    short = short[(i2 >= 0).sum(1) < need]
            finally:
                self._widen(None)
        return ids, dist

    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        ntotal = int(self.faiss.ntotal)
        k = min(k, ntotal)
        kb = min(ntotal, k * self.refine_factor) if self.raw is not None else k
        ids, dist = self._search(q, kb, k)
        if self.raw is not None:
            return self._rerank(q, ids, k)
        valid = ids >= 0
        if valid.all():
            return ids.astype(np.int64), dist.astype(np.float32)
        # not an IVF (nothing to widen): keep the real ids, as many columns as every row has
        width = int(valid.sum(1).min())
        out_i = np.stack([row[m][:width] for row, m in zip(ids, valid, strict=True)])
        out_d = np.stack([row[m][:width] for row, m in zip(dist, valid, strict=True)])
        return out_i.astype(np.int64), out_d.astype(np.float32)

    def _rerank(self, q: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The best ``k`` of each row's candidates by exact inner product with the raw vectors."""
        width = min(k, int((cand >= 0).sum(1).min()))
        out_i = np.empty((len(q), width), np.int64)
        out_d = np.empty((len(q), width), np.float32)
        for r in range(len(q)):
            ids = cand[r][cand[r] >= 0]
            s = np.asarray(self.raw[ids], dtype=np.float32) @ q[r]
            order = np.lexsort((ids, -s))[:width]
            out_i[r], out_d[r] = ids[order], s[order]
        return out_i, out_d

    def vectors(self, ids: Sequence[int]) -> np.ndarray:
        idx = np.asarray(list(ids), dtype=np.int64)
        if self.raw is not None:
            return np.array(self.raw[idx], dtype=np.float32)
        if self.ivf is not None and not self._direct_map:
            self.ivf.make_direct_map()
            self._direct_map = True
        return np.asarray(self.faiss.reconstruct_batch(idx), dtype=np.float32).reshape(len(idx), -1)


def _map_raw(path: Path, count: int, dim: int) -> np.ndarray:
    """``vectors.f32`` memory-mapped read-only for random row reads.

    MADV_RANDOM turns off the kernel's read-ahead: re-ranking touches ~REFINE_FACTOR x k
    scattered rows per query, and with read-ahead a file larger than the page cache (10M x
    512-d: 20 GB) read ~100x the bytes it used (measured: hundreds of GB in one benchmark row).
    """
    with open(path, "rb") as f:
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    if hasattr(mm, "madvise") and hasattr(mmap, "MADV_RANDOM"):
        mm.madvise(mmap.MADV_RANDOM)
    return np.frombuffer(mm, dtype="<f4").reshape(count, dim)


def load(
    index_dir: Path,
    meta: dict[str, Any],
    *,
    verify: bool,
    threads: int,
    nprobe: int | None = None,
    **_: Any,
) -> FaissSearcher:
    """Check then read ``faiss.index`` (and map ``vectors.f32``); ``nprobe`` overrides index.json's."""
    fpath, rpath = check(index_dir, meta, verify)
    faiss.omp_set_num_threads(max(1, threads))
    try:
        index = faiss.read_index(str(fpath))
    except RuntimeError as e:
        raise FormatError(fpath, f"faiss cannot read the index ({faiss_error(e)})") from None
    dim, count = int(meta["descriptor_dim"]), int(meta["count"])
    if index.d != dim or index.ntotal != count or index.metric_type != METRIC_IP:
        raise FormatError(fpath, "corrupt faiss index: its contents do not match index.json")
    raw = _map_raw(rpath, count, dim) if rpath is not None else None
    factor = int(meta.get("refine_factor") or REFINE_FACTOR)
    return FaissSearcher(index, nprobe or meta.get("nprobe"), raw, factor)
