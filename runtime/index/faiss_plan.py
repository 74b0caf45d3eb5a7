"""The faiss backend's factory plan: which index a database of a given size and dimension gets.

``--factory`` is any faiss factory string (metric inner product); without it
:func:`auto_factory` picks by size: ``Flat`` (exact) up to 50,000 512-d descriptors
(:func:`flat_max`), ``IVF{nlist},Flat`` up to 1M (:func:`ivf_flat_max`), ``IVF{nlist},PQ{m}np``
with refinement beyond, with ``nlist`` the power of two nearest ``4 sqrt(n)`` (at most 4096)
and ``m = dim / 8`` (64 bytes per 512-d descriptor); benchmarks/index_scale.py measured the
steps (benchmarks/results/index_scale_faiss.json). A factory is checked before any
work: an IVF needs >= 39 training vectors per list and a PQ >= 39 per centroid (faiss
itself only warns and clusters badly); ``PQ{m}`` without ``np`` would train polysemous codes
(100+ s) that nightloc's search never uses, so it is built as ``PQ{m}np`` with a one-line
note.
"""

import math
import re
from dataclasses import dataclass
from typing import Any

from ..core.errors import NightlocError

try:
    import faiss
except ImportError:  # pragma: no cover - exercised by the missing-extra test
    raise NightlocError("backend faiss needs faiss-cpu: pip install 'nightloc[faiss]'") from None

#: faiss's k-means warns below 39 training points per centroid (lists, PQ centroids)
MIN_PER_CENTROID = 39
TRAIN_PER_LIST = 50

#: automatic factory by size x dim (benchmarks/index_scale.py, faiss rows): exact search up to
#: FLAT_MAX_FLOATS stored floats (50,000 x 512-d: single-query p50 12-14 ms on 1 thread, ~3 % of
#: the fastest describe), IVF over the raw vectors up to IVF_FLAT_MAX_FLOATS (1M x 512-d,
#: 1.9 GiB, the RAM an HNSW index holds too), PQ codes with refinement beyond
FLAT_MAX_FLOATS = 50_000 * 512
IVF_FLAT_MAX_FLOATS = 1_000_000 * 512
#: automatic IVF lists stop growing here: k-means and the add grow with nlist, and at 10M x
#: 512-d 4096 lists still search in a few ms (a larger nlist: --factory)
MAX_AUTO_NLIST = 4096
#: (largest database size, nprobe) chosen from benchmarks/index_scale.py (structured 512-d data):
#: the smallest nprobe with recall@1 >= ~0.975 against exact search, as EF_BY_SIZE for hnsw:
#: 50k / 1024 lists: 16 -> 0.979; 200k / 2048 (a 500-query probe): 64 -> 0.986 (32: 0.968);
#: 1M / 4096: 128 -> 0.988 IVF,Flat, 0.983 PQ64 + refinement (64: 0.973 / 0.969); NPROBE_LARGE
#: beyond (not measured with refinement)
NPROBE_BY_SIZE: tuple[tuple[int, int], ...] = ((100_000, 16), (500_000, 64), (2_000_000, 128))
NPROBE_LARGE = 256

_PQ_NO_NP = re.compile(r"(?<![A-Za-z0-9])PQ(\d+)(x\d+)?(?=,|$)")


# -- factory ---------------------------------------------------------------------------
def default_nlist(n: int) -> int:
    """IVF lists for ``n`` descriptors: the power of two nearest 4 sqrt(n), at most n / 39 and
    :data:`MAX_AUTO_NLIST`."""
    cap = max(1, min(MAX_AUTO_NLIST, n // MIN_PER_CENTROID))
    nlist = 2 ** round(math.log2(max(1.0, 4 * math.sqrt(n))))
    while nlist > cap:
        nlist //= 2
    return max(1, nlist)


def flat_max(dim: int) -> int:
    """The largest database searched exactly (``Flat``) by default at ``dim``."""
    return FLAT_MAX_FLOATS // dim


def ivf_flat_max(dim: int) -> int:
    """The largest database kept as raw vectors in IVF lists by default at ``dim``."""
    return IVF_FLAT_MAX_FLOATS // dim


def pq_m(dim: int) -> int:
    """PQ sub-quantizers for ``dim``: 8 dimensions each (64 for 512-d), at most 64, dividing dim."""
    m = max(1, min(64, dim // 8))
    while dim % m:
        m -= 1
    return m


def auto_factory(n: int, dim: int) -> str:
    """The factory nightloc-index uses for ``n`` descriptors of ``dim`` without ``--factory``."""
    if n <= flat_max(dim):
        return "Flat"
    nlist = default_nlist(n)
    if n <= ivf_flat_max(dim):
        return f"IVF{nlist},Flat"
    return f"IVF{nlist},PQ{pq_m(dim)}np"


def default_nprobe(n: int, nlist: int) -> int:
    """IVF lists searched for a database of ``n`` descriptors (never more than ``nlist``)."""
    for limit, nprobe in NPROBE_BY_SIZE:
        if n <= limit:
            return min(nprobe, nlist)
    return min(NPROBE_LARGE, nlist)


@dataclass(frozen=True)
class Plan:
    """A checked factory: what is built, how it trains, how it searches."""

    factory: str
    given: str | None
    nlist: int | None
    ksub: int | None
    exact_codes: bool
    needs_training: bool
    notes: tuple[str, ...] = ()

    def min_train(self) -> int:
        return MIN_PER_CENTROID * max(self.nlist or 0, self.ksub or 0)

    def train_size(self, count: int) -> int:
        """Descriptors sampled to train on (0: nothing to train)."""
        if not self.needs_training:
            return 0
        return min(count, max(self.min_train(), TRAIN_PER_LIST * (self.nlist or 0)))


def faiss_error(e: Exception) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text.split("Error: ", 1)[-1].strip()


def new_index(factory: str, dim: int) -> Any:
    try:
        return faiss.index_factory(dim, factory, faiss.METRIC_INNER_PRODUCT)
    except (RuntimeError, ValueError, TypeError) as e:
        raise NightlocError(f"faiss factory {factory!r}: {faiss_error(e)}") from None


def index_parts(index: Any) -> tuple[Any | None, Any]:
    """(the IVF inside ``index`` or None, the object holding the codes: IVF or index)."""
    ivf = faiss.try_extract_index_ivf(index)
    ivf = faiss.downcast_index(ivf) if ivf is not None else None
    return ivf, (ivf if ivf is not None else faiss.downcast_index(index))


def _exact(index: Any) -> bool:
    """Whether the stored codes are the raw float32 vectors (refinement would change nothing)."""
    exact = (faiss.IndexFlat, faiss.IndexIVFFlat, faiss.IndexHNSWFlat, faiss.IndexRefineFlat)
    return isinstance(faiss.downcast_index(index), exact)


def plan_factory(count: int, dim: int, factory: str | None = None) -> Plan:
    """Check ``factory`` (None: :func:`auto_factory`) for ``count`` descriptors; NightlocError if unfit."""
    given = factory.strip() if factory else None
    if given == "":
        raise NightlocError("faiss factory is empty (leave --factory out for the automatic choice)")
    fac = given or auto_factory(count, dim)
    index = new_index(fac, dim)
    notes = []
    _, inner = index_parts(index)
    if getattr(inner, "do_polysemous_training", False):
        fixed = _PQ_NO_NP.sub(lambda m: m.group(0) + "np", fac)
        if fixed != fac and not getattr(
            index_parts(new_index(fixed, dim))[1], "do_polysemous_training", False
        ):
            notes.append(
                f"faiss: {fac!r} would train polysemous codes (100+ s, unused by nightloc's search): "
                f"building {fixed!r}"
            )
            fac = fixed
            index = new_index(fac, dim)
    ivf, inner = index_parts(index)
    pq = getattr(inner, "pq", None)
    plan = Plan(
        factory=fac,
        given=given,
        nlist=int(ivf.nlist) if ivf is not None else None,
        ksub=int(pq.ksub) if pq is not None else None,
        exact_codes=_exact(index),
        needs_training=not index.is_trained,
        notes=tuple(notes),
    )
    if plan.nlist is not None and count < MIN_PER_CENTROID * plan.nlist:
        most = count // MIN_PER_CENTROID
        hint = f"use IVF{1 << (most.bit_length() - 1)} or fewer lists" if most else "use 'Flat'"
        raise NightlocError(
            f"faiss factory {fac!r}: IVF{plan.nlist} needs >= {MIN_PER_CENTROID * plan.nlist:,} descriptors "
            f"to train ({MIN_PER_CENTROID} per list), the database has {count:,}: {hint}"
        )
    if plan.ksub is not None and count < MIN_PER_CENTROID * plan.ksub:
        raise NightlocError(
            f"faiss factory {fac!r}: a PQ of {plan.ksub} centroids needs >= {MIN_PER_CENTROID * plan.ksub:,} "
            f"descriptors to train, the database has {count:,}: use fewer bits (PQ{pq.M}x4np) or Flat codes"
        )
    return plan


def check_options(
    count: int, dim: int, *, factory: str | None = None, nprobe: int | None = None, refine: bool | None = None
) -> None:
    """Validate the backend options for about ``count`` descriptors before any image is described."""
    if nprobe is not None and nprobe < 1:
        raise ValueError(f"nprobe must be >= 1, got {nprobe}")
    plan_factory(count, dim, factory)
