"""Store the weights of a model's branch graphs once: shared blocks in one external-data file.

Every ``<bin>.onnx`` stays a complete ONNX graph, but its large initializers live in ONNX
external-data files next to it: a tensor whose bytes are identical in every branch graph (the
shared blocks, and at N_S=0 the whole network) is stored once in :data:`SHARED_DATA`, every
other tensor in the bin's own ``<bin>.onnx.data``. Tensors are matched by content (sha256 of
their bytes), not by name, because the exporter names folded Conv+BN weights ``onnx::Conv_N``.
Offsets of large tensors are page aligned so onnxruntime can map them instead of copying.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import onnx
from onnx import TensorProto

from nightloc.runtime.describe.manifest import SHARED_DATA, SHARED_INT8_DATA

__all__ = ["SHARED_DATA", "SHARED_INT8_DATA", "data_name", "share_weights"]

#: tensors smaller than this stay inside the graph file (shape constants, scalars, biases)
INLINE_BELOW = 1024
#: tensors at least this large start at a multiple of :data:`PAGE` (mmap needs page offsets)
ALIGN_ABOVE = 64 * 1024
PAGE = 4096


@dataclass
class DataFile:
    """One external-data file being written: unique tensors by content hash."""

    name: str
    offsets: dict[str, tuple[int, int]] = field(default_factory=dict)
    size: int = 0
    chunks: list[tuple[int, bytes]] = field(default_factory=list)

    def add(self, key: str, data: bytes) -> tuple[int, int]:
        """Offset and length of ``data`` in this file (appended once per content)."""
        if key not in self.offsets:
            start = self.size
            if len(data) >= ALIGN_ABOVE and start % PAGE:
                start += PAGE - start % PAGE
            self.chunks.append((start, data))
            self.offsets[key] = (start, len(data))
            self.size = start + len(data)
        return self.offsets[key]

    def write(self, folder: Path) -> None:
        with open(folder / self.name, "wb") as f:
            for start, data in self.chunks:
                f.write(b"\0" * (start - f.tell()))
                f.write(data)


def data_name(graph_file: str) -> str:
    """The own external-data file of ``<bin>.onnx`` (``<bin>.onnx.data``)."""
    return f"{graph_file}.data"


def _large(t: TensorProto) -> bool:
    return t.data_location != TensorProto.EXTERNAL and len(t.raw_data) >= INLINE_BELOW


def _key(t: TensorProto) -> str:
    return hashlib.sha256(t.raw_data).hexdigest()


def share_weights(folder: str | os.PathLike, graph_files: Sequence[str], shared: str = SHARED_DATA) -> dict:
    """Rewrite ``folder/<graph>`` files to external data; return ``{graph: [data files]}``.

    Tensors with identical bytes in every graph of ``graph_files`` go to ``shared``; the rest to
    each graph's own :func:`data_name` file. Graphs that end up with no own tensors reference
    ``shared`` alone. The graphs are loaded one at a time (memory of one network plus the
    shared tensors' hashes).
    """
    folder = Path(folder)
    files = list(dict.fromkeys(graph_files))
    keys: dict[str, dict[str, str]] = {}  # graph -> {initializer name: content hash}
    for g in files:
        model = onnx.load(str(folder / g))
        keys[g] = {t.name: _key(t) for t in model.graph.initializer if _large(t)}
    common = set.intersection(*(set(k.values()) for k in keys.values())) if keys else set()
    shared_file = DataFile(shared)
    uses: dict[str, list[str]] = {}
    for g in files:
        model = onnx.load(str(folder / g))
        own = DataFile(data_name(g))
        used: set[str] = set()
        for t in model.graph.initializer:
            key = keys[g].get(t.name)
            if key is None:
                continue
            target = shared_file if key in common else own
            offset, length = target.add(key, t.raw_data)
            used.add(target.name)
            _set_external(t, target.name, offset, length)
        if own.chunks:
            own.write(folder)
        onnx.save_model(model, str(folder / g))
        uses[g] = sorted(used, key=lambda n: (n != shared, n))
    if shared_file.chunks:
        shared_file.write(folder)
    return uses


def _set_external(t: TensorProto, location: str, offset: int, length: int) -> None:
    del t.external_data[:]
    for k, v in (("location", location), ("offset", str(offset)), ("length", str(length))):
        entry = t.external_data.add()
        entry.key, entry.value = k, v
    t.data_location = TensorProto.EXTERNAL
    t.ClearField("raw_data")
