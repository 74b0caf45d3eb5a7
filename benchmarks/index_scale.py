"""Index scale: HNSW (hnswlib, inner product) vs exact numpy search, 20,862 .. 1,000,000 descriptors.

Measures, per database size and descriptor dimension: build time, memory (index bytes and the
process RSS growth), single-query latency p50/p95 (one query at a time, as the runtime does;
HNSW and exact interleaved query by query), and recall@1 / recall@10 of HNSW against exact
search. Exact search's own recall is checked too (single-query path vs the batched ground
truth: it must be 1).

Descriptors are *structured*, not uniform: a low-rank, clustered, trajectory-correlated
generator of non-negative L2-normalised GeM-like vectors (:class:`DescriptorModel`), several
views per place; queries are differently-perturbed (condition-shifted) views of database
places, so the true neighbour exists. ``--real-descriptors X.npy`` fits the generator's mean,
basis and spectrum to real descriptors instead. The 512-d set is the 2048-d set after a
PCA-whitening learned on independent places (as nightloc whitens). Uniform random vectors on
the sphere are measured at the smallest size for contrast (HNSW recall collapses on them).

Database generation is chunked, ground truth is accumulated chunk by chunk, and the exact
matrix is only kept resident when it fits ``--exact-resident-gb``; otherwise exact latency is
measured on a resident prefix and scaled linearly (flagged ``extrapolated`` in the JSON).

    python benchmarks/index_scale.py --quick --json benchmarks/results/index_scale.json
    python benchmarks/index_scale.py --json benchmarks/results/index_scale.json   # full sizes
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import gc  # noqa: E402
import importlib.util  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import hnswlib  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import (  # noqa: E402
    Timer,
    cores,
    log,
    machine_info,
    machine_line,
    mem_available,
    result_doc,
    round_robin,
    rss_bytes,
    summarize,
    write_result,
)

ROBOTCAR_DB_SIZE = 20_862
FULL_SIZES = (ROBOTCAR_DB_SIZE, 200_000, 1_000_000)
QUICK_SIZES = (2_000, 6_000)
TOPK = 10
TIE_TOL = 1e-5


# ----------------------------------------------------------------------------- data model
@dataclass
class DescriptorModel:
    """Generator of GeM-like descriptors with realistic structure.

    ``x = l2n(exp(log_mu + gain * (z * spectrum) @ basis + tau * noise))`` — positive like GeM
    over ReLU features, log-normal per dimension, heavy-tailed spectrum. The latent ``z`` of a
    place mixes an AR(1) trajectory (neighbouring places look alike), a scene-type cluster
    (piecewise constant along the route) and a place-unique part; each view adds view noise,
    queries add a shared condition shift (e.g. night) plus stronger noise.
    """

    log_mu: np.ndarray  # (D,)
    basis: np.ndarray  # (r, D), rows ~ unit norm
    spectrum: np.ndarray  # (r,)
    gain: float = 0.5
    tau: float = 0.12  # full-rank per-dimension noise (log domain)
    rho: float = 0.95  # AR(1) correlation of consecutive places
    w_traj: float = 0.35
    w_cluster: float = 0.25
    w_unique: float = 0.40
    n_clusters: int = 64
    segment: int = 150  # mean places per scene-type segment
    sigma_view: float = 0.35
    sigma_query: float = 0.55
    shift_query: float = 0.35
    seed: int = 0

    @property
    def dim(self) -> int:
        return self.log_mu.shape[0]

    @property
    def rank(self) -> int:
        return self.spectrum.shape[0]

    @classmethod
    def synthetic(
        cls, dim: int = 2048, rank: int = 256, alpha: float = 0.6, seed: int = 0
    ) -> DescriptorModel:
        """A prior with a power-law spectrum ``k^-alpha`` and a positive, uneven mean."""
        rng = np.random.default_rng([seed, 7])
        basis = rng.standard_normal((rank, dim), dtype=np.float32) / np.float32(math.sqrt(dim))
        basis *= np.float32(math.sqrt(dim / rank))  # per-dim variance = mean(spectrum^2)
        spec = (np.arange(1, rank + 1, dtype=np.float32)) ** -alpha
        spec *= np.float32(math.sqrt(rank / float(np.sum(spec**2))))
        log_mu = np.log(rng.gamma(2.0, 0.5, dim).astype(np.float32) + 1e-3)
        return cls(log_mu=log_mu, basis=basis, spectrum=spec, seed=seed)

    @classmethod
    def from_real(cls, descs: np.ndarray, rank: int = 256, seed: int = 0) -> DescriptorModel:
        """Fit mean, basis and spectrum (log domain) to real non-negative descriptors ``(N, D)``."""
        x = np.log(np.clip(descs.astype(np.float64), 1e-6, None))
        mu = x.mean(0)
        xc = x - mu
        _, s, vt = np.linalg.svd(xc, full_matrices=False)
        r = min(rank, vt.shape[0])
        sd = s[:r] / math.sqrt(max(1, x.shape[0] - 1))  # std along each component
        gain = float(np.sqrt(np.mean(sd**2) * r / x.shape[1])) or 0.5
        spec = (sd / (gain * math.sqrt(r / x.shape[1]))).astype(np.float32)
        basis = (vt[:r] * math.sqrt(x.shape[1] / r)).astype(np.float32)
        # basis rows have norm sqrt(D/r): (z*spec)@basis has per-dim variance gain^2*mean(spec^2)
        return cls(log_mu=mu.astype(np.float32), basis=basis, spectrum=spec, gain=gain, seed=seed)

    def place_latents(self, n_places: int, stream: int = 0) -> np.ndarray:
        """Latent codes ``(n_places, r)`` of consecutive places along one route."""
        rng = np.random.default_rng([self.seed, 11, stream])
        r = self.rank
        centres = rng.standard_normal((self.n_clusters, r), dtype=np.float32)
        # scene type: piecewise constant along the route
        n_seg = max(1, int(np.ceil(n_places / self.segment)) * 2)
        lengths = rng.geometric(1.0 / self.segment, n_seg)
        while lengths.sum() < n_places:
            lengths = np.concatenate([lengths, rng.geometric(1.0 / self.segment, n_seg)])
        labels = np.repeat(rng.integers(0, self.n_clusters, len(lengths)), lengths)[:n_places]
        # AR(1) trajectory, block-wise: x_t = rho x_{t-1} + sqrt(1-rho^2) e_t
        traj = np.empty((n_places, r), np.float32)
        e = rng.standard_normal((n_places, r), dtype=np.float32) * np.float32(math.sqrt(1 - self.rho**2))
        prev = rng.standard_normal(r, dtype=np.float32)
        rho = np.float32(self.rho)
        for t in range(n_places):
            prev = rho * prev + e[t]
            traj[t] = prev
        del e
        z = traj
        z *= np.float32(math.sqrt(self.w_traj))
        z += np.float32(math.sqrt(self.w_cluster)) * centres[labels]
        z += np.float32(math.sqrt(self.w_unique)) * rng.standard_normal((n_places, r), dtype=np.float32)
        return z

    def query_shift(self) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 13])
        d = rng.standard_normal(self.rank, dtype=np.float32)
        return d / np.float32(np.linalg.norm(d) / math.sqrt(self.rank))

    def render(self, z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Latents ``(m, r)`` -> descriptors ``(m, D)`` float32, non-negative, L2-normalised."""
        y = (z * self.spectrum) @ self.basis
        y *= np.float32(self.gain)
        y += self.log_mu
        y += np.float32(self.tau) * rng.standard_normal(y.shape, dtype=np.float32)
        np.exp(y, out=y)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        return y


class StructuredSet:
    """Database of ``n`` descriptors (``views`` per place) and queries of held-out views."""

    def __init__(self, model: DescriptorModel, n: int, n_queries: int, views: int = 3, seed: int = 0):
        self.model, self.n, self.views = model, n, views
        self.n_places = int(math.ceil(n / views))
        self.z = model.place_latents(self.n_places)
        rng = np.random.default_rng([seed, 17, n])
        self.query_places = rng.choice(self.n_places, size=n_queries, replace=n_queries > self.n_places)
        self.seed = seed

    def queries(self) -> np.ndarray:
        m = self.model
        rng = np.random.default_rng([self.seed, 19, self.n])
        z = self.z[self.query_places] + np.float32(m.shift_query) * m.query_shift()
        z += np.float32(m.sigma_query) * rng.standard_normal(z.shape, dtype=np.float32)
        return m.render(z, rng)

    def chunk(self, lo: int, hi: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 23, self.n, lo])
        place = np.arange(lo, hi) // self.views
        z = self.z[place] + np.float32(self.model.sigma_view) * rng.standard_normal(
            (hi - lo, self.model.rank), dtype=np.float32
        )
        return self.model.render(z, rng)

    def place_of(self, rows: np.ndarray) -> np.ndarray:
        return rows // self.views

    def fit_sample(self, n_fit: int) -> np.ndarray:
        """Descriptors of *other* places (an independent route) to learn the whitening on."""
        z = self.model.place_latents(int(math.ceil(n_fit / self.views)), stream=1)
        z = np.repeat(z, self.views, axis=0)[:n_fit]
        rng = np.random.default_rng([self.seed, 29])
        z = z + np.float32(self.model.sigma_view) * rng.standard_normal(z.shape, dtype=np.float32)
        return self.model.render(z, rng)


class UniformSet:
    """Uniform random unit vectors (isotropic Gaussian, normalised); queries independent."""

    views = 1

    def __init__(self, dim: int, n: int, n_queries: int, seed: int = 0):
        self.dim, self.n, self.n_queries, self.seed = dim, n, n_queries, seed
        self.query_places = np.full(n_queries, -1)

    def _rand(self, m: int, *key: int) -> np.ndarray:
        x = np.random.default_rng([self.seed, *key]).standard_normal((m, self.dim), dtype=np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    def queries(self) -> np.ndarray:
        return self._rand(self.n_queries, 31, self.n)

    def chunk(self, lo: int, hi: int) -> np.ndarray:
        return self._rand(hi - lo, 37, self.n, lo)

    def place_of(self, rows: np.ndarray) -> np.ndarray:
        return np.asarray(rows)


@dataclass
class Whitening:
    """PCA-whitening with shrinkage, learned on independent descriptors: ``l2n(P (x - m))``."""

    mean: np.ndarray
    proj: np.ndarray  # (d, D)

    @classmethod
    def fit(cls, x: np.ndarray, dim: int, shrink: float = 0.1) -> Whitening:
        mean = x.mean(0, dtype=np.float64)
        xc = x.astype(np.float64) - mean
        cov = xc.T @ xc / max(1, len(x) - 1)
        w, v = np.linalg.eigh(cov)
        order = np.argsort(w)[::-1][:dim]
        w, v = w[order], v[:, order]
        w = w + shrink * w.mean()
        proj = (v / np.sqrt(w)).T
        return cls(mean.astype(np.float32), proj.astype(np.float32))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = (x - self.mean) @ self.proj.T
        y /= np.linalg.norm(y, axis=1, keepdims=True) + 1e-12
        return y.astype(np.float32, copy=False)


# ----------------------------------------------------------------------------- search
def _merge_topk(best_s, best_i, s, offset, k):
    """Merge a chunk's scores ``s`` (nq, m) into the running top-k (scores, ids)."""
    kk = min(k, s.shape[1])
    part = np.argpartition(-s, kk - 1, axis=1)[:, :kk]
    return _merge_candidates(best_s, best_i, np.take_along_axis(s, part, 1), part + offset, k)


def exact_single(db: np.ndarray, q: np.ndarray, k: int = TOPK) -> tuple[np.ndarray, np.ndarray]:
    """Exact inner-product search for one query, as a numpy runtime would do it."""
    s = db @ q
    kk = min(k, len(s))
    idx = np.argpartition(-s, kk - 1)[:kk]
    idx = idx[np.argsort(-s[idx])]
    return idx, s[idx]


def recall_at(found_scores: np.ndarray, exact_scores: np.ndarray, k: int) -> float:
    """Fraction of the true top-k found, ties within ``TIE_TOL`` counted as found.

    ``found_scores`` (nq, >=k) are the true scores of the returned items (descending order).
    """
    kth = exact_scores[:, k - 1 : k] - TIE_TOL
    hits = np.minimum((found_scores[:, :k] >= kth).sum(1), k)
    return float(hits.mean() / k)


def index_bytes_estimate(n: int, dim: int, m: int) -> int:
    """hnswlib memory: level-0 links (2M) + vector + label per element, plus upper levels."""
    level0 = n * (2 * m * 4 + 4 + dim * 4 + 8)
    upper = int(n / math.log(m) * (m * 4 + 4)) if m > 1 else 0  # ~1/ln(M) of elements above level 0
    return level0 + upper


# ----------------------------------------------------------------------------- one configuration


def stream_chunks(data: Any, whiten: Any, n: int, chunk: int) -> Iterator[tuple[int, int, np.ndarray, float]]:
    """(lo, hi, descriptors lo:hi, seconds it took to make them), chunk by chunk: the database is
    never held whole."""
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        with Timer() as t:
            x = data.chunk(lo, hi)
            if whiten is not None:
                x = whiten(x)
            x = np.ascontiguousarray(x, dtype=np.float32)
        yield lo, hi, x, t.s
        del x  # before the next chunk is made, as the loops did


def run_one(
    data: Any,
    kind: str,
    dim: int,
    whiten: Whitening | None,
    m: int,
    ef_construction: int,
    efs: list[int],
    n_latency: int,
    chunk: int,
    exact_resident_bytes: int,
    save_index_below: int,
) -> dict[str, Any]:
    n = data.n
    log(f"[{kind} n={n:,} d={dim}] generating queries ...")
    q = data.queries()
    if whiten is not None:
        q = whiten(q)
    nq = len(q)

    resident_rows = n if n * dim * 4 <= exact_resident_bytes else max(1, exact_resident_bytes // (dim * 4))
    resident = np.empty((min(n, resident_rows), dim), np.float32)

    gc.collect()
    rss0 = rss_bytes()
    index = hnswlib.Index(space="ip", dim=dim)
    index.init_index(max_elements=n, ef_construction=ef_construction, M=m, random_seed=100)
    index.set_num_threads(cores())
    best_s = np.full((nq, 0), -np.inf, np.float32)
    best_i = np.zeros((nq, 0), np.int64)
    gen_s = gt_s = build_s = 0.0
    t_start = time.perf_counter()
    for lo, hi, x, took in stream_chunks(data, whiten, n, chunk):
        gen_s += took
        with Timer() as t:
            best_s, best_i = _merge_topk(best_s, best_i, q @ x.T, lo, TOPK)
        gt_s += t.s
        if lo < len(resident):
            resident[lo : min(hi, len(resident))] = x[: min(hi, len(resident)) - lo]
        with Timer() as t:
            index.add_items(x, np.arange(lo, hi), num_threads=cores())
        build_s += t.s
        del x
        if (lo // chunk) % 8 == 7:
            done = hi / n
            el = time.perf_counter() - t_start
            log(f"  {hi:,}/{n:,} added, {el:.0f} s elapsed, ~{el / done - el:.0f} s left")
    gc.collect()
    rss_delta = rss_bytes() - rss0 - resident.nbytes
    index_file = None
    if n * dim * 4 <= save_index_below:
        with tempfile.TemporaryDirectory() as td:
            p = os.path.join(td, "index.bin")
            index.save_index(p)
            index_file = os.path.getsize(p)

    # ---- single-query latency, interleaved: exact and every ef, query by query
    extrapolated = len(resident) < n
    scale = n / len(resident)
    lat_q = q[: min(nq, n_latency)]
    exact_found: dict[int, np.ndarray] = {}

    def run_exact(i: int) -> None:
        exact_found[i], _ = exact_single(resident, lat_q[i])

    runners: dict[str, Any] = {"exact": run_exact}
    for ef in efs:

        def run_hnsw(i: int, ef: int = ef) -> None:
            index.set_ef(max(ef, TOPK))
            index.knn_query(lat_q[i : i + 1], k=TOPK, num_threads=1)

        runners[f"hnsw_ef{ef}"] = run_hnsw
    items = list(range(len(lat_q)))
    times = round_robin(runners, items, rounds=1, warmup=min(3, len(items)))

    # exact search checked against the batched ground truth (must be 1 unless extrapolated)
    exact_rec = {}
    if not extrapolated:
        found = [exact_found[i] for i in items]
        ids = np.stack([np.pad(f, (0, max(0, TOPK - len(f))), constant_values=f[-1]) for f in found])
        sc = np.einsum("qd,qkd->qk", lat_q, resident[ids])
        ks = [k for k in (1, TOPK) if k <= n]
        exact_rec = {f"recall@{k}": recall_at(sc, best_s[: len(lat_q)], k) for k in ks}
    exact_lat = summarize(times["exact"])
    if extrapolated:
        exact_lat = {k: (v * scale if k.endswith("_ms") else v) for k, v in exact_lat.items()}
    place_true = np.asarray(data.query_places)
    row: dict[str, Any] = {
        "data": kind,
        "n": n,
        "dim": dim,
        "whitened": whiten is not None,
        "n_queries": nq,
        "n_latency_queries": len(lat_q),
        "M": m,
        "ef_construction": ef_construction,
        "build_s": build_s,
        "build_rate_per_s": n / build_s if build_s else None,
        "generate_s": gen_s,
        "ground_truth_s": gt_s,
        "index_bytes_estimate": index_bytes_estimate(n, dim, m),
        "index_file_bytes": index_file,
        "rss_delta_bytes": rss_delta,
        "exact_matrix_bytes": n * dim * 4,
        "exact": {
            "latency": exact_lat,
            "extrapolated_from_rows": len(resident) if extrapolated else None,
            **exact_rec,
            "place_recall@1": _place_recall(data, best_i[:, 0], place_true),
        },
        "hnsw": [],
    }
    for ef in efs:
        index.set_ef(max(ef, TOPK))
        k = min(TOPK, n)
        labels, dists = index.knn_query(q, k=k, num_threads=cores())
        found = 1.0 - dists  # hnswlib 'ip' distance is 1 - <x, q>
        row["hnsw"].append(
            {
                "ef": ef,
                "latency": summarize(times[f"hnsw_ef{ef}"]),
                "recall@1": recall_at(found, best_s, 1),
                f"recall@{TOPK}": recall_at(found, best_s, k) if k == TOPK else None,
                "place_recall@1": _place_recall(data, labels[:, 0].astype(np.int64), place_true),
            }
        )
    index = resident = None  # free before the next configuration
    gc.collect()
    _print_row(row)
    return row


def _place_recall(data: Any, top1: np.ndarray, place_true: np.ndarray) -> float | None:
    if np.all(place_true < 0):
        return None
    return float(np.mean(data.place_of(top1) == place_true))


def _print_row(r: dict[str, Any]) -> None:
    ex = r["exact"]
    head = (
        f"{r['data']:<10} n={r['n']:>9,} d={r['dim']:>4}  build {r['build_s']:7.1f} s  "
        f"index {r['index_bytes_estimate'] / 2**20:8.1f} MiB (rss +{r['rss_delta_bytes'] / 2**20:.0f} MiB)  "
        f"exact p50 {ex['latency']['p50_ms']:.2f} ms p95 {ex['latency']['p95_ms']:.2f} ms"
        f"{' (extrapolated)' if ex['extrapolated_from_rows'] else ''}"
        f" recall@1 {ex.get('recall@1', float('nan')):.3f}"
    )
    print(head, flush=True)
    for h in r["hnsw"]:
        lat, r10 = h["latency"], h["recall@10"]
        print(
            f"    hnsw ef={h['ef']:<4} p50 {lat['p50_ms']:.3f} ms p95 {lat['p95_ms']:.3f} ms  "
            f"recall@1 {h['recall@1']:.4f} recall@10 {r10 if r10 is None else round(r10, 4)}"
            f"  place@1 {h['place_recall@1']}",
            flush=True,
        )


# ----------------------------------------------------------------------------- faiss rows
FAISS_FULL_SIZES = (50_000, 1_000_000, 10_000_000)
#: above this size a faiss row draws from a generator at the index dimension (a stream, see
#: :func:`faiss_data`): rendering 10M descriptors at 2048-d costs ~30 min on 2 cores
FAISS_STREAM_FROM = 2_000_000
#: the largest raw-vector file a benchmark row writes for refinement (10M x 512-d: 20 GB)
FAISS_RAW_MAX_BYTES = 32 * 2**30


@dataclass(frozen=True)
class FaissConfig:
    """One faiss index of a row: its factory and whether the raw vectors are kept (refinement)."""

    factory: str
    refine: bool = False

    @classmethod
    def parse(cls, text: str) -> FaissConfig:
        text = text.strip()
        return cls(text.removesuffix("+refine"), text.endswith("+refine"))

    @property
    def label(self) -> str:
        return self.factory + ("+refine" if self.refine else "")


def faiss_configs(n: int, dim: int) -> list[FaissConfig]:
    """The indexes measured at size ``n``: the automatic choice around its steps, PQ with refinement."""
    from nightloc.runtime.index import faiss_plan as P

    nlist = P.default_nlist(n)
    m = P.pq_m(dim)
    bits = "" if n >= P.MIN_PER_CENTROID * 256 else "x4"  # 8-bit PQ needs 9,984 training vectors
    raw = n * dim * 4
    room = shutil.disk_usage(tempfile.gettempdir()).free > 1.2 * raw
    if raw <= FAISS_RAW_MAX_BYTES and not room:
        log(
            f"  no refinement at n={n:,}: {raw / 2**30:.1f} GiB of raw vectors do not fit in "
            f"{tempfile.gettempdir()}"
        )
    pq = FaissConfig(f"IVF{nlist},PQ{m}{bits}np", refine=raw <= FAISS_RAW_MAX_BYTES and room)
    if n <= P.flat_max(dim):
        return [FaissConfig("Flat"), FaissConfig(f"IVF{nlist},Flat"), pq]
    if n <= P.ivf_flat_max(dim):
        return [FaissConfig(f"IVF{nlist},Flat"), pq]
    return [pq]


def faiss_data(model: DescriptorModel, n: int, dim: int, n_queries: int, seed: int, quick: bool) -> tuple:
    """(data set, whitening, generator note) of a faiss row of ``n`` descriptors at ``dim``."""
    if n < FAISS_STREAM_FROM or model.dim == dim:
        return StructuredSet(model, n, n_queries, seed=seed), None, None
    small = DescriptorModel.synthetic(dim=dim, seed=seed)
    data = StructuredSet(small, n, n_queries, seed=seed)
    w = Whitening.fit(data.fit_sample(max(4 * dim, 4000 if quick else 20000)), dim)
    return (
        data,
        w,
        f"{dim}-d GeM-like generator whitened {dim}->{dim} (a stream; 2048-d is too slow at this size)",
    )


def _merge_candidates(best_s, best_i, s, i, k):
    """Merge a chunk's top-k (scores ``s``, ids ``i``) into the running top-k."""
    alls, alli = np.concatenate([best_s, s], 1), np.concatenate([best_i, i], 1)
    top = np.argsort(-alls, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(alls, top, 1), np.take_along_axis(alli, top, 1)


def _id_recall(found: np.ndarray, truth: np.ndarray, k: int) -> float:
    """Fraction of the exact top-k ids among the returned top-k."""
    hits = [len(set(f[:k].tolist()) & set(t[:k].tolist())) for f, t in zip(found, truth, strict=True)]
    return float(np.mean(hits) / k)


def _sample_train(data: Any, whiten: Whitening | None, size: int, piece: int, seed: int) -> np.ndarray:
    """``size`` held-out training descriptors: fresh views (own noise) of places all along the route."""
    if size <= 0:
        return np.zeros((0, 1), np.float32)
    piece = min(piece, data.n)
    pieces = -(-size // piece)
    rng = np.random.default_rng([seed, 43, data.n])
    starts = np.sort(rng.choice(max(1, data.n - piece + 1), size=pieces, replace=pieces > data.n - piece + 1))
    out = []
    for lo in starts:
        x = data.chunk(int(lo), int(min(data.n, lo + piece)))
        out.append(whiten(x) if whiten is not None else x)
    return np.ascontiguousarray(np.concatenate(out)[:size])


def run_faiss_row(
    data: Any,
    dim: int,
    whiten: Whitening | None,
    configs: list[FaissConfig],
    nprobes: list[int],
    n_latency: int,
    chunk: int,
    exact_resident_bytes: int,
    seed: int,
    note: str | None,
    refine_factors: list[int],
) -> dict[str, Any]:
    """Build every faiss index of ``configs`` from one pass over ``data`` (train, then add) and
    measure memory, recall@1/@10 against exact search and single-query latency (1 thread)."""
    import faiss

    from nightloc.runtime.index import faiss_ivf as F
    from nightloc.runtime.index import faiss_plan as P

    n = data.n
    load_start = list(os.getloadavg())
    log(f"[faiss n={n:,} d={dim}] {', '.join(c.label for c in configs)}; load {load_start}")
    q = data.queries()
    if whiten is not None:
        q = whiten(q)
    q = np.ascontiguousarray(q, dtype=np.float32)
    nq = len(q)
    plans = {c: P.plan_factory(n, dim, c.factory) for c in configs}
    n_train = max(p.train_size(n) for p in plans.values())
    gc.collect()
    rss0 = rss_bytes()  # before the training sample (freed during the row) and every index
    with Timer() as t:
        train = _sample_train(data, whiten, n_train, 4096, seed)
    log(f"  {n_train:,} training descriptors generated in {t.s:.1f} s")
    resident_rows = n if n * dim * 4 <= exact_resident_bytes else max(1, exact_resident_bytes // (dim * 4))
    resident = np.empty((min(n, resident_rows), dim), np.float32)
    tmp = tempfile.TemporaryDirectory(prefix="faiss_scale_")
    built: dict[FaissConfig, dict[str, Any]] = {}
    fillers = {}
    for c, plan in plans.items():
        with Timer() as t:
            index = F.train_index(plan, dim, train[: plan.train_size(n)], threads=cores(), seed=seed)
        folder = Path(tmp.name) / c.label.replace(",", "_").replace("+", "_")
        folder.mkdir()
        fillers[c] = F.Filler(index, cores(), folder / F.RAW_NAME if c.refine else None)
        built[c] = {"folder": folder, "train_s": t.s, "add_s": 0.0}
        log(f"  {c.label}: trained on {plan.train_size(n):,} in {t.s:.1f} s")
    del train
    rss_trained = rss_bytes()
    best_s = np.full((nq, 0), -np.inf, np.float32)
    best_i = np.zeros((nq, 0), np.int64)
    gen_s = gt_s = 0.0
    t_start = time.perf_counter()
    for lo, hi, x, took in stream_chunks(data, whiten, n, chunk):
        gen_s += took
        with Timer() as t:
            faiss.omp_set_num_threads(cores())
            s, i = faiss.knn(q, x, min(TOPK, hi - lo), metric=faiss.METRIC_INNER_PRODUCT)
            best_s, best_i = _merge_candidates(best_s, best_i, s, i + lo, TOPK)
        gt_s += t.s
        if lo < len(resident):
            resident[lo : min(hi, len(resident))] = x[: min(hi, len(resident)) - lo]
        for c, f in fillers.items():
            with Timer() as t:
                for b in F.batches([x], dim):
                    f.add(b)
                f.drain()
            built[c]["add_s"] += t.s
        del x
        if (lo // chunk) % 8 == 7:
            el = time.perf_counter() - t_start
            log(f"  {hi:,}/{n:,} added, {el:.0f} s elapsed, ~{el / (hi / n) - el:.0f} s left")
    for c, f in fillers.items():
        with Timer() as t:
            index = f.finish()
        built[c]["add_s"] += t.s
        b = built[c]
        b["meta"] = F.write(
            b["folder"],
            index,
            plans[c],
            nprobe=None,
            raw=c.refine,
            train_size=plans[c].train_size(n),
            seed=seed,
        )
        b["meta"].update(descriptor_dim=dim, count=n)
        b["memory"] = _faiss_memory(index, dim)
    fillers = index = None
    gc.collect()
    rss_delta = rss_bytes() - rss0 - resident.nbytes

    # ---- searchers as the runtime loads them (a file read back, 1 OpenMP thread), per nprobe
    searchers: dict[str, Any] = {}
    variants: dict[str, dict[str, Any]] = {}
    for c in configs:
        meta = built[c]["meta"]
        base = F.load(built[c]["folder"], meta, verify=False, threads=1)
        lists = [p for p in nprobes if p <= (meta["nlist"] or 0)] or [None]
        if meta["nlist"] and meta["nlist"] not in lists and max(nprobes) >= meta["nlist"]:
            lists.append(meta["nlist"])
        for p in lists:
            for factor in (refine_factors if base.raw is not None else []) + [None]:
                s = F.FaissSearcher(base.faiss, p, base.raw if factor else None, factor or base.refine_factor)
                name = f"{c.factory}|{s.search_param}"
                searchers[name] = s
                variants[name] = {
                    "factory": c.factory,
                    "nprobe": p,
                    "refine": bool(factor),
                    "refine_factor": factor,
                    "search": s.search_param,
                }
    extrapolated = len(resident) < n
    scale = n / len(resident)
    lat_q = q[: min(nq, n_latency)]

    def run_exact(i: int) -> None:
        exact_single(resident, lat_q[i])

    runners: dict[str, Any] = {"exact": run_exact}
    for name, s in searchers.items():
        runners[name] = lambda i, s=s: s.search(lat_q[i : i + 1], TOPK)
    faiss.omp_set_num_threads(1)
    items = list(range(len(lat_q)))
    times = round_robin(runners, items, rounds=1, warmup=min(3, len(items)))
    exact_lat = summarize(times["exact"])
    if extrapolated:
        exact_lat = {k: (v * scale if k.endswith("_ms") else v) for k, v in exact_lat.items()}
    place_true = np.asarray(data.query_places)
    faiss.omp_set_num_threads(cores())
    k = min(TOPK, n)
    results = []
    for name, s in searchers.items():
        ids, _ = s.search(q, k)
        results.append(
            {
                **variants[name],
                "latency": summarize(times[name]),
                "recall@1": _id_recall(ids, best_i, 1),
                f"recall@{TOPK}": _id_recall(ids, best_i, k) if k == TOPK else None,
                "place_recall@1": _place_recall(data, ids[:, 0], place_true),
            }
        )
    indexes = []
    for c in configs:
        b, meta = built[c], built[c]["meta"]
        indexes.append(
            {
                "factory": c.factory,
                "refine_file": c.refine,
                "nlist": meta["nlist"],
                "train_size": meta["train_size"],
                "train_s": b["train_s"],
                "add_s": b["add_s"],
                "build_s": b["train_s"] + b["add_s"],
                "add_rate_per_s": n / b["add_s"] if b["add_s"] else None,
                "file_bytes": meta["faiss_size"],
                "raw_file_bytes": meta.get("raw_size"),
                "imbalance": meta.get("imbalance"),
                **b["memory"],
            }
        )
    row = {
        "backend": "faiss",
        "data": "structured",
        "generator": note or "2048-d GeM-like generator, PCA-whitened (as the hnsw rows)",
        "n": n,
        "dim": dim,
        "n_queries": nq,
        "n_latency_queries": len(lat_q),
        "training": "held-out views of places all along the route (not database rows)",
        "generate_s": gen_s,
        "ground_truth_s": gt_s,
        "rss_trained_delta_bytes": rss_trained - rss0,
        "rss_delta_bytes": rss_delta,
        "exact_matrix_bytes": n * dim * 4,
        "exact": {
            "latency": exact_lat,
            "extrapolated_from_rows": len(resident) if extrapolated else None,
            "place_recall@1": _place_recall(data, best_i[:, 0], place_true),
        },
        "indexes": indexes,
        "search": results,
        "loadavg_start": load_start,
        "loadavg_end": list(os.getloadavg()),
    }
    searchers = runners = resident = None
    tmp.cleanup()
    gc.collect()
    _print_faiss_row(row)
    return row


def _faiss_memory(index: Any, dim: int) -> dict[str, int]:
    """Bytes the index holds: codes, ids and the coarse quantizer (what search needs in RAM)."""
    import faiss

    from nightloc.runtime.index import faiss_ivf as F

    ivf = faiss.try_extract_index_ivf(index)
    n = int(index.ntotal)
    codes = n * (F.code_bytes(index) or 0)
    ids = 8 * n if ivf is not None else 0
    quant = int(ivf.nlist) * dim * 4 if ivf is not None else 0
    return {
        "codes_bytes": codes,
        "ids_bytes": ids,
        "quantizer_bytes": quant,
        "memory_bytes": codes + ids + quant,
    }


def _print_faiss_row(r: dict[str, Any]) -> None:
    ex = r["exact"]["latency"]
    print(
        f"faiss      n={r['n']:>10,} d={r['dim']:>4}  exact p50 {ex['p50_ms']:.2f} ms  rss +"
        f"{r['rss_delta_bytes'] / 2**20:.0f} MiB  load {r['loadavg_start']} -> {r['loadavg_end']}",
        flush=True,
    )
    for ix in r["indexes"]:
        print(
            f"    {ix['factory']:<22} train {ix['train_s']:7.1f} s  add {ix['add_s']:7.1f} s  "
            f"memory {ix['memory_bytes'] / 2**20:9.1f} MiB  file {ix['file_bytes'] / 2**20:9.1f} MiB",
            flush=True,
        )
    for s in r["search"]:
        lat = s["latency"]
        print(
            f"    {s['factory']:<22} {s['search']:<22} p50 {lat['p50_ms']:.3f} p95 {lat['p95_ms']:.3f} ms  "
            f"recall@1 {s['recall@1']:.4f} recall@10 {s['recall@10']}  place@1 {s['place_recall@1']}",
            flush=True,
        )


def _ints(s: str) -> list[int]:
    return [int(float(v)) for v in s.split(",") if v.strip()]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--quick", is_flag=True, help=f"Tiny sizes {QUICK_SIZES} (seconds), fewer queries.")
@click.option("--sizes", default=None, help=f"Comma-separated database sizes [default {FULL_SIZES}].")
@click.option("--dims", default="2048,512", show_default=True, help="Descriptor dims; <2048 = whitened.")
@click.option("--M", "m", default=16, show_default=True, help="HNSW M (links per node).")
@click.option("--ef-construction", default=200, show_default=True)
@click.option("--ef", "efs", default="32,64,128,256", show_default=True, help="Search ef values.")
@click.option("--queries", "n_queries", default=None, type=int, help="Recall queries [1000; quick 200].")
@click.option("--latency-queries", default=None, type=int, help="Timed single queries [300; quick 100].")
@click.option("--chunk", default=32768, show_default=True, help="Rows generated and added per chunk.")
@click.option("--exact-resident-gb", default=3.0, show_default=True, help="Largest exact matrix kept in RAM.")
@click.option("--uniform/--no-uniform", default=True, show_default=True, help="Uniform-random contrast.")
@click.option("--uniform-size", default=None, type=int, help="Size of the uniform run [smallest size].")
@click.option(
    "--real-descriptors",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Fit the generator to real descriptors (.npy, (N, 2048) non-negative).",
)
@click.option("--base-dim", default=2048, show_default=True, help="Generator dimension (the GeM output).")
@click.option("--seed", default=0, show_default=True)
@click.option("--cores", default=2, show_default=True, help="CPU cores used (affinity + threads).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Write results here.")
@click.option("--hnsw/--no-hnsw", default=True, show_default=True, help="The hnswlib vs exact rows.")
@click.option(
    "--faiss/--no-faiss",
    "with_faiss",
    default=None,
    help="The faiss backend rows [default: when faiss-cpu is installed].",
)
@click.option(
    "--faiss-sizes",
    default=None,
    help=f"Sizes of the faiss rows [default {FAISS_FULL_SIZES}; quick: the --sizes].",
)
@click.option("--faiss-dims", default=None, help="Dims of the faiss rows [default: the whitened --dims].")
@click.option(
    "--faiss-factories",
    default=None,
    help="';'-separated factories for every faiss row, '+refine' keeps the raw vectors "
    "[default: by size, see faiss_configs].",
)
@click.option(
    "--nprobe", "nprobes", default="8,16,32,64,128,256", show_default=True, help="faiss nprobe values."
)
@click.option(
    "--refine-factors",
    default="8,16",
    show_default=True,
    help="faiss refinement: candidates re-ranked = factor x k (nightloc-index uses 16).",
)
@click.option(
    "--faiss-json",
    type=click.Path(dir_okay=False),
    default=None,
    help="Write the faiss rows here [default: beside --json, as <name>_faiss.json].",
)
def main(
    quick,
    sizes,
    dims,
    m,
    ef_construction,
    efs,
    n_queries,
    latency_queries,
    chunk,
    exact_resident_gb,
    uniform,
    uniform_size,
    real_descriptors,
    base_dim,
    seed,
    cores,
    json_out,
    hnsw,
    with_faiss,
    faiss_sizes,
    faiss_dims,
    faiss_factories,
    nprobes,
    refine_factors,
    faiss_json,
) -> None:
    """HNSW (and the faiss backend) vs exact search at RobotCar scale and beyond (see module docstring)."""
    started = time.time()
    machine = machine_info()
    print(machine_line(machine), flush=True)
    size_list = _ints(sizes) if sizes else list(QUICK_SIZES if quick else FULL_SIZES)
    dim_list = _ints(dims)
    ef_list = _ints(efs)
    n_queries = n_queries or (200 if quick else 1000)
    latency_queries = latency_queries or (100 if quick else 300)
    if quick:
        chunk = min(chunk, 4096)
    if real_descriptors:
        real = np.load(real_descriptors).astype(np.float32)
        base_dim = real.shape[1]
        model = DescriptorModel.from_real(real, seed=seed)
        source = f"fitted to {real.shape[0]} real descriptors ({real_descriptors})"
    else:
        model = DescriptorModel.synthetic(dim=base_dim, seed=seed)
        source = "synthetic low-rank clustered trajectory model"
    if any(d > base_dim for d in dim_list):
        raise click.BadParameter(f"dims must be <= {base_dim}", param_hint="--dims")
    need = max(size_list) * max(dim_list) * 4
    log(
        "largest configuration: HNSW index "
        f"~{index_bytes_estimate(max(size_list), max(dim_list), m) / 2**30:.2f} GiB"
        f" + exact matrix {min(need, exact_resident_gb * 2**30) / 2**30:.2f} GiB resident;"
        f" {mem_available() / 2**30:.1f} GiB available"
    )

    whitenings: dict[int, Whitening] = {}
    results = []
    if hnsw:
        for n in size_list:
            data = StructuredSet(model, n, n_queries, seed=seed)
            for d in dim_list:
                w = None
                if d < base_dim:
                    if d not in whitenings:
                        with Timer() as t:
                            whitenings[d] = Whitening.fit(
                                data.fit_sample(max(4 * d, 4000 if quick else 20000)), d
                            )
                        log(f"whitening {base_dim}->{d} learned in {t.s:.1f} s")
                    w = whitenings[d]
                results.append(
                    run_one(
                        data,
                        "structured",
                        d,
                        w,
                        m,
                        ef_construction,
                        ef_list,
                        latency_queries,
                        chunk,
                        int(exact_resident_gb * 2**30),
                        512 * 2**20,
                    )
                )
            del data
            gc.collect()
        if uniform:
            un = uniform_size or min(size_list)
            for d in dim_list:
                results.append(
                    run_one(
                        UniformSet(d, un, n_queries, seed=seed),
                        "uniform",
                        d,
                        None,
                        m,
                        ef_construction,
                        ef_list,
                        latency_queries,
                        chunk,
                        int(exact_resident_gb * 2**30),
                        512 * 2**20,
                    )
                )
    params = {
        "quick": quick,
        "sizes": size_list,
        "dims": dim_list,
        "M": m,
        "ef_construction": ef_construction,
        "ef": ef_list,
        "queries": n_queries,
        "latency_queries": latency_queries,
        "chunk": chunk,
        "views_per_place": 3,
        "topk": TOPK,
        "descriptor_source": source,
        "cores": cores,
        "exact_resident_gb": exact_resident_gb,
        "whitening": "PCA-whitening with shrinkage 0.1, learned on an independent route",
        "tie_tolerance": TIE_TOL,
    }
    if json_out and hnsw:
        write_result(json_out, result_doc("index_scale", params, results, started, machine))
        log(f"wrote {json_out}")
    faiss_rows = []
    if with_faiss is None:
        with_faiss = importlib.util.find_spec("faiss") is not None
        if not with_faiss:
            log("faiss-cpu is not installed: no faiss rows (pip install 'nightloc[faiss]')")
    if with_faiss:
        fsizes = _ints(faiss_sizes) if faiss_sizes else (size_list if quick else list(FAISS_FULL_SIZES))
        fdims = _ints(faiss_dims) if faiss_dims else ([d for d in dim_list if d < base_dim] or dim_list)
        out = faiss_json or (
            str(Path(json_out).with_name(Path(json_out).stem + "_faiss.json")) if json_out else None
        )
        fparams = {
            **params,
            "sizes": fsizes,
            "dims": fdims,
            "nprobe": _ints(nprobes),
            "refine_factors": _ints(refine_factors),
            "factories": faiss_factories,
            "stream_from": FAISS_STREAM_FROM,
            "recall": "id-based: share of the exact top-k ids among the returned top-k",
            "latency": "one query at a time through the runtime's FaissSearcher, 1 OpenMP thread; "
            "exact = numpy on the resident matrix (BLAS on --cores)",
            "build_threads": cores,
        }
        for k in ("M", "ef_construction", "ef"):
            fparams.pop(k, None)
        for n in fsizes:
            for d in fdims:
                data, w, note = faiss_data(model, n, d, n_queries, seed, quick)
                if w is None and d < base_dim:
                    if d not in whitenings:
                        whitenings[d] = Whitening.fit(
                            data.fit_sample(max(4 * d, 4000 if quick else 20000)), d
                        )
                    w = whitenings[d]
                configs = (
                    [FaissConfig.parse(f) for f in faiss_factories.split(";") if f.strip()]
                    if faiss_factories
                    else faiss_configs(n, d)
                )
                faiss_rows.append(
                    run_faiss_row(
                        data,
                        d,
                        w,
                        configs,
                        _ints(nprobes),
                        latency_queries,
                        chunk if quick else max(chunk, 65536),
                        int(exact_resident_gb * 2**30),
                        seed,
                        note,
                        _ints(refine_factors) or [8],
                    )
                )
                del data
                gc.collect()
                if out:  # after every row: a long run keeps what it measured
                    write_result(out, result_doc("index_scale_faiss", fparams, faiss_rows, started, machine))
                    log(f"wrote {out}")
    print(
        f"index_scale: {len(results)} hnsw and {len(faiss_rows)} faiss configurations in "
        f"{time.time() - started:.1f} s"
    )


if __name__ == "__main__":
    main()
