"""onnxruntime sessions that hold the weights their branch graphs share once in memory.

onnxruntime copies every initializer into each session, and at ``ORT_ENABLE_ALL`` it also
re-lays Conv weights out (NCHWc) per session, so k loaded branches cost k networks. Here a
branch is optimised once at ``ORT_ENABLE_ALL`` and saved (the re-laid graph of this machine),
then reopened without further optimisation with every large initializer handed in through
``SessionOptions.add_initializer`` from a :class:`WeightPool` keyed by the tensor's bytes: the
shared blocks' tensors (byte-identical in every branch after optimisation) exist once. The
sessions share the process's CPU arena for activations (``session.session_options``). The speed
is that of ``ORT_ENABLE_ALL``; loading costs one extra graph optimisation per branch.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort

#: initializers at least this large are pooled (the rest stay in the optimised graph)
POOL_FROM_BYTES = 1024


def available() -> bool:
    """Whether the ``onnx`` package that reads the optimised graphs is installed (not imported
    here: importing it costs 17 MiB, which a one-branch process never needs)."""
    import importlib.util

    return importlib.util.find_spec("onnx") is not None


class WeightPool:
    """OrtValues keyed by (dtype, shape, sha256 of bytes): one copy of each distinct tensor."""

    def __init__(self) -> None:
        self._values: dict[tuple[int, tuple[int, ...], str], ort.OrtValue] = {}
        self.requests = 0

    def __len__(self) -> int:
        return len(self._values)

    @property
    def nbytes(self) -> int:
        """Bytes held by the pooled tensors."""
        return sum(int(v.tensor_size_in_bytes()) for v in self._values.values())

    def get(self, tensor) -> ort.OrtValue:  # noqa: ANN001 - an onnx.TensorProto
        """The pooled OrtValue with the bytes and shape of ``tensor`` (created on first sight)."""
        from onnx import numpy_helper

        self.requests += 1
        key = (
            int(tensor.data_type),
            tuple(int(d) for d in tensor.dims),
            hashlib.sha256(tensor.raw_data).hexdigest(),
        )
        value = self._values.get(key)
        if value is None:
            value = ort.OrtValue.ortvalue_from_numpy(
                np.ascontiguousarray(numpy_helper.to_array(tensor)).copy()
            )
            self._values[key] = value
        return value


def open_pooled(
    path: str | os.PathLike, options: Callable[[], ort.SessionOptions], pool: WeightPool
) -> ort.InferenceSession:
    """A CPU session of ``path`` whose large initializers come from ``pool``.

    ``options()`` makes the session options (threads, memory, logging). The graph is optimised
    at ``ORT_ENABLE_ALL`` into a temporary file, whose initializers are pooled and whose external
    data is emptied before the session reads the graph (onnxruntime then reads no weights of its own).
    """
    import onnx
    from onnx.external_data_helper import load_external_data_for_tensor, uses_external_data

    with tempfile.TemporaryDirectory(prefix="nightloc-ort-") as td:
        opt, data = Path(td) / "optimized.onnx", "optimized.onnx.data"
        so = options()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.optimized_model_filepath = str(opt)
        so.add_session_config_entry("session.optimized_model_external_initializers_file_name", data)
        so.add_session_config_entry(
            "session.optimized_model_external_initializers_min_size_in_bytes", str(POOL_FROM_BYTES)
        )
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        _trim_heap()
        graph = onnx.load(str(opt), load_external_data=False)
        reopen = options()
        reopen.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # already optimised
        for t in graph.graph.initializer:
            if uses_external_data(t):
                load_external_data_for_tensor(t, td)
                reopen.add_initializer(t.name, pool.get(t))
                t.ClearField("raw_data")
        del graph
        open(Path(td) / data, "wb").close()  # every external tensor is handed in: nothing to read
        sess = ort.InferenceSession(str(opt), reopen, providers=["CPUExecutionProvider"])
    _trim_heap()
    return sess


def _trim_heap() -> None:
    """Give the graph parsing's freed heap back to the OS (glibc only; a no-op elsewhere)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
