"""hloc interop: global-descriptor HDF5 files and retrieval pairs (the optional ``[hloc]`` extra).

nightloc's condition-aware retrieval feeds hloc's local matching and PnP through the two
files hloc's pipelines exchange:

* ``global-feats-*.h5``: one HDF5 group per image name (``night/rear/<ts>.jpg``: nested groups,
  as ``h5py.File.create_group`` makes them) holding a ``global_descriptor`` dataset, float32
  ``(D,)`` (hloc's ``extract_features`` layout, read by ``pairs_from_retrieval``);
* ``pairs-*.txt``: ``query_name db_name`` per line, best match first (``pairs_from_retrieval``).

Names are the datasets' own (the paths hloc's image folders use). Both files are written
atomically; h5py is imported only when a file is written or read.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import NightlocError
from ..core.io_utils import atomic_open

KEY = "global_descriptor"


def require_h5py() -> Any:
    try:
        import h5py
    except ImportError:
        raise NightlocError("hloc descriptor files need h5py: pip install 'nightloc[hloc]'") from None
    return h5py


def write_global_descriptors(path: str | os.PathLike, items: Iterable[tuple[str, np.ndarray]]) -> int:
    """Write ``(name, descriptor)`` pairs as hloc's global-descriptor file; returns the count.
    A name given twice, an empty name or a non-finite descriptor is a ValueError (nothing is
    written)."""
    h5py = require_h5py()
    n = 0
    with atomic_open(path, "w+b") as f, h5py.File(f, "w", libver="latest") as fd:
        for name, desc in items:
            d = np.asarray(desc, dtype=np.float32).reshape(-1)
            if not name or name.startswith("/") or name in fd:
                raise ValueError(f"{name!r}: empty, absolute or repeated image name")
            if not np.isfinite(d).all():
                raise ValueError(f"{name}: descriptor has non-finite values")
            fd.create_group(name).create_dataset(KEY, data=d)
            n += 1
    return n


def read_global_descriptors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """{name: descriptor} of an hloc global-descriptor file, found as hloc's ``list_h5_names``
    finds them (the parent group of every dataset)."""
    h5py = require_h5py()
    out: dict[str, np.ndarray] = {}
    with h5py.File(str(path), "r", libver="latest") as fd:

        def visit(_: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset) and obj.name.rsplit("/", 1)[1] == KEY:
                out[obj.parent.name.strip("/")] = obj[()]

        fd.visititems(visit)
    return out


def write_pairs(path: str | os.PathLike, pairs: Iterable[tuple[str, str]]) -> int:
    """Write hloc's retrieval pairs file, ``query_name db_name`` per line; returns the count."""
    lines = []
    for q, d in pairs:
        for n in (q, d):
            if not n or any(c.isspace() for c in n):
                raise ValueError(f"pair name {n!r} is empty or has whitespace")
        lines.append(f"{q} {d}\n")
    with atomic_open(Path(path), "w", encoding="utf-8") as f:
        f.write("".join(lines))
    return len(lines)


def read_pairs(path: str | os.PathLike) -> list[tuple[str, str]]:
    """The pairs of an hloc pairs file (as hloc's ``parse_retrieval`` reads them)."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if line.strip():
            q, d = line.split()
            out.append((q, d))
    return out
