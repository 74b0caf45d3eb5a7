"""HNSW backend of nightloc-index (hnswlib, inner product over L2-normalised descriptors).

Files: ``hnsw.bin`` (hnswlib's saveIndex; ids = record positions). index.json keys written
here: ``M``, ``ef_construction``, ``ef``, ``hnsw_file``, ``hnsw_size``, ``hnsw_sha256`` and
``hnsw_header``; :func:`load` checks size, header and hash before hnswlib reads the file.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import hnswlib
import numpy as np

from ..core.errors import FormatError
from ..core.io_utils import check_stored_sha256, check_stored_size, sha256_file

NAME = "hnsw"
LABEL = "HNSW"
HNSW_NAME = "hnsw.bin"
#: index.json keys this backend needs
REQUIRED_META = ("M", "ef_construction", "ef", "hnsw_size", "hnsw_sha256")
#: the build options this backend takes (``build_index(backend_options=...)``) -> nightloc-index flag
OPTIONS = {"M": "--hnsw-m", "ef_construction": "--ef-construction", "ef": "--ef"}
#: hnswlib's saveIndex header: offsetLevel0, max_elements, cur_element_count,
#: size_data_per_element, label_offset, offsetData (size_t), maxlevel (int),
#: enterpoint_node (uint32), maxM, maxM0, M (size_t), mult (double), ef_construction (size_t)
_HNSW_HEADER = struct.Struct("<6QiI3QdQ")

#: (largest database size, search ef) chosen from benchmarks/index_scale.py (M=16, efC=200):
#: recall@1 against exact search stays >= ~0.975 at 2048-D and >= ~0.98 at whitened 512-D.
EF_BY_SIZE: tuple[tuple[int, int], ...] = ((50_000, 64), (500_000, 128))
EF_LARGE = 256


def default_ef(n: int) -> int:
    """Search ef for a database of ``n`` descriptors when the user gives none."""
    for limit, ef in EF_BY_SIZE:
        if n <= limit:
            return ef
    return EF_LARGE


def default_ef_text() -> str:
    """The size rule of :func:`default_ef` in words, for the CLI help."""
    steps = ", ".join(f"{ef} up to {limit:,} images" for limit, ef in EF_BY_SIZE)
    return f"{steps}, {EF_LARGE} beyond"


def check_options(
    count: int, dim: int, *, M: int = 16, ef_construction: int = 200, ef: int | None = None
) -> None:
    """Validate the build options (for about ``count`` descriptors) before any image is described."""
    if M < 2 or ef_construction < 1 or (ef is not None and ef < 1):
        raise ValueError(
            f"HNSW needs M >= 2, ef_construction >= 1 and ef >= 1 (got {M}, {ef_construction}, {ef})"
        )


def build(
    tmp: Path,
    chunks: Iterable[np.ndarray],
    count: int,
    dim: int,
    *,
    threads: int,
    seed: int = 0,
    M: int = 16,
    ef_construction: int = 200,
    ef: int | None = None,
    say: Callable[[str], None] = lambda s: None,
) -> dict[str, Any]:
    """Write ``hnsw.bin`` of ``count`` descriptors given in order as ``chunks``; its index.json keys."""
    check_options(count, dim, M=M, ef_construction=ef_construction, ef=ef)
    say(
        f"building the HNSW index: {count} descriptors of dim {dim}, M={M}, ef_construction={ef_construction}"
    )
    index = hnswlib.Index(space="ip", dim=dim)
    index.init_index(max_elements=count, ef_construction=ef_construction, M=M, random_seed=seed)
    index.set_num_threads(threads)
    pos = 0
    for c in chunks:
        if len(c):
            index.add_items(np.asarray(c, dtype=np.float32), np.arange(pos, pos + len(c)))
        pos += len(c)
    hfile = tmp / HNSW_NAME
    index.save_index(str(hfile))
    header = read_header(hfile)
    return {
        "space": "ip",
        "M": M,
        "ef_construction": ef_construction,
        "ef": ef or default_ef(count),
        "hnsw_file": HNSW_NAME,
        "hnsw_size": hfile.stat().st_size,
        "hnsw_sha256": sha256_file(hfile),
        "hnsw_header": {
            "count": header[2],
            "size_data_per_element": header[3],
            "M": header[10],
            "ef_construction": header[12],
        },
    }


def read_header(path: Path) -> tuple:
    with open(path, "rb") as f:
        head = f.read(_HNSW_HEADER.size)
    if len(head) < _HNSW_HEADER.size:
        raise FormatError(path, f"truncated HNSW index ({len(head)} bytes, header needs {_HNSW_HEADER.size})")
    return _HNSW_HEADER.unpack(head)


def check(path: Path, meta: dict[str, Any], verify: bool) -> None:
    """Size, header and hash of hnsw.bin against index.json, before hnswlib touches it."""
    size = check_stored_size(path, meta["hnsw_size"], "HNSW index", "HNSW index file missing")
    h = read_header(path)
    count, per_elem, M, efc, max_m0 = h[2], h[3], h[10], h[12], h[9]
    expect = max_m0 * 4 + 4 + meta["descriptor_dim"] * 4 + 8
    if (
        count != meta["count"]
        or M != meta["M"]
        or efc != meta["ef_construction"]
        or per_elem != expect
        or h[0] != 0
        or h[1] < count
        or size < _HNSW_HEADER.size + count * (per_elem + 4)
    ):
        raise FormatError(path, "corrupt HNSW index: its header does not match index.json")
    if verify:
        check_stored_sha256(path, meta["hnsw_sha256"], "HNSW index")


class HnswSearcher:
    """Search side of the HNSW backend (the ``AnnIndex`` interface of runtime/index.py)."""

    def __init__(self, index: hnswlib.Index, ef: int, path: Path | None = None) -> None:
        self.hnsw, self.ef = index, int(ef)
        index.set_ef(self.ef)
        self.path = path  # hnsw.bin, whose rows vectors() reads in place

    @property
    def search_param(self) -> str:
        return f"ef={self.ef}"

    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        self.hnsw.set_ef(max(self.ef, k))
        ids, dist = self.hnsw.knn_query(q, k=k)
        return ids.astype(np.int64), (1.0 - dist).astype(np.float32)

    def vectors(self, ids: Sequence[int]) -> np.ndarray:
        """Stored descriptors of ``ids``: rows of hnsw.bin read in place (hnswlib's get_items
        takes about 50-90 us per 1280-D item, 2.6 ms per frame of a sequence run)."""
        idx = np.asarray(ids, dtype=np.int64).reshape(-1)
        if self._rows is not None:
            vecs, row = self._rows
            return np.array(vecs[row[idx]], dtype=np.float32)
        return np.asarray(self.hnsw.get_items(idx.tolist()), dtype=np.float32).reshape(len(idx), -1)

    @functools.cached_property
    def _rows(self) -> tuple[np.ndarray, np.ndarray] | None:
        """hnsw.bin's rows, mapped on the first lookup (:func:`stored_vectors`)."""
        return stored_vectors(self.path, self.hnsw) if self.path is not None else None


def stored_vectors(path: Path, index: hnswlib.Index) -> tuple[np.ndarray, np.ndarray] | None:
    """(read-only view of the descriptors in hnsw.bin by internal row, the row of each id), or
    None when the file is not laid out as hnswlib's saveIndex of :func:`build` (then get_items).

    The level-0 block after the header holds one element per row: its links, its descriptor
    (``offsetData``), its id (``label_offset``); the ids must be 0..count-1 and two rows must
    equal what hnswlib returns for them."""
    h = read_header(path)
    count, per_elem, label_off, data_off = h[2], h[3], h[4], h[5]
    dim = index.dim
    if count == 0 or data_off + 4 * dim > label_off or label_off + 8 > per_elem:
        return None
    block = np.memmap(path, dtype=np.uint8, mode="r", offset=_HNSW_HEADER.size, shape=(count, per_elem))
    vecs = block[:, data_off : data_off + 4 * dim].view("<f4")
    ids = block[:, label_off : label_off + 8].view("<u8").reshape(-1)
    if ids.max() >= count or len(np.unique(ids)) != count:
        return None
    row = np.empty(count, np.int64)
    row[ids.astype(np.int64)] = np.arange(count)
    probe = [0, count - 1]
    if not np.array_equal(vecs[row[probe]], np.asarray(index.get_items(probe), np.float32)):
        return None
    return vecs, row


def load(
    index_dir: Path, meta: dict[str, Any], *, verify: bool, threads: int, ef: int | None = None, **_: Any
) -> HnswSearcher:
    """Check then open ``hnsw.bin``; ``ef`` overrides index.json's."""
    hpath = index_dir / meta.get("hnsw_file", HNSW_NAME)
    check(hpath, meta, verify)
    hnsw = hnswlib.Index(space=meta.get("space", "ip"), dim=int(meta["descriptor_dim"]))
    try:
        hnsw.load_index(str(hpath), max_elements=int(meta["count"]))
    except RuntimeError as e:
        raise FormatError(hpath, f"hnswlib cannot load the index ({e})") from None
    hnsw.set_num_threads(threads)
    return HnswSearcher(hnsw, ef or int(meta["ef"]), hpath)
