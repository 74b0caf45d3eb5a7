"""onnxruntime sessions, one per condition bin, created lazily on first use.

ONNX Runtime sessions share no weights, so a model with N_c bins costs N_c times the memory
when every branch is loaded. The runtime therefore loads only the branches that are asked
for: a night-only deployment holds one session whatever N_c.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .errors import FormatError, NightlocError
from .manifest import Manifest

PRECISIONS = ("fp32", "int8")


def session_options(threads: int | None = None) -> ort.SessionOptions:
    """CPU options: ``threads`` intra-op threads (default: all cores), sequential execution."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads) if threads else (os.cpu_count() or 1)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return so


def open_session(path: str | os.PathLike, threads: int | None = None) -> ort.InferenceSession:
    """An InferenceSession on the CPU provider; FormatError naming the file when it fails."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "ONNX file not found")
    try:
        return ort.InferenceSession(
            str(path), sess_options=session_options(threads), providers=["CPUExecutionProvider"]
        )
    except Exception as e:  # onnxruntime raises its own Fail/InvalidGraph/... types
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise FormatError(path, f"onnxruntime cannot load this graph ({msg})") from None


class BranchSessions:
    """Lazily created sessions of a model directory, keyed by bin name."""

    def __init__(
        self,
        model_dir: str | os.PathLike,
        manifest: Manifest,
        precision: str = "fp32",
        threads: int | None = None,
    ) -> None:
        if precision not in PRECISIONS:
            raise NightlocError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
        self.model_dir = Path(model_dir)
        self.manifest = manifest
        self.precision = precision
        self.threads = int(threads) if threads else (os.cpu_count() or 1)
        self.input_name = str(manifest.input.get("name", "image"))
        self._sessions: dict[str, ort.InferenceSession] = {}
        self._lock = threading.Lock()
        if precision == "int8":
            missing = [b for b, br in manifest.branches.items() if not br.int8_file]
            if missing:
                raise NightlocError(
                    f"{self.model_dir}: no int8 graph for bin(s) {', '.join(missing)} "
                    "(export with quantisation, or use precision fp32)"
                )

    @property
    def loaded(self) -> tuple[str, ...]:
        """Bins whose session exists (in creation order)."""
        return tuple(self._sessions)

    def file_of(self, bin_name: str) -> Path:
        """The ONNX file of a bin at this precision."""
        br = self.manifest.branches.get(bin_name)
        if br is None:
            raise NightlocError(
                f"{self.model_dir}: the model has no branch for bin {bin_name!r} "
                f"(branches: {', '.join(self.manifest.branches)})"
            )
        name = br.int8_file if self.precision == "int8" else br.file
        return self.model_dir / str(name)

    def get(self, bin_name: str) -> ort.InferenceSession:
        """The session of a bin, created on first use."""
        sess = self._sessions.get(bin_name)
        if sess is not None:
            return sess
        with self._lock:
            if bin_name not in self._sessions:
                path = self.file_of(bin_name)
                sess = open_session(path, self.threads)
                names = {o.name for o in sess.get_outputs()}
                need = {"descriptor", "pooled"}
                if not need <= names:
                    raise FormatError(path, f"graph outputs {sorted(names)} lack {sorted(need - names)}")
                if self.input_name not in {i.name for i in sess.get_inputs()}:
                    raise FormatError(path, f"graph has no input named {self.input_name!r}")
                self._sessions[bin_name] = sess
            return self._sessions[bin_name]

    def run(self, bin_name: str, x: np.ndarray, outputs: list[str]) -> list[np.ndarray]:
        """Run a bin's graph on an ``(N, 3, H, W)`` float32 batch."""
        return self.get(bin_name).run(outputs, {self.input_name: x})

    def close(self) -> None:
        """Drop every session (they are recreated on demand)."""
        with self._lock:
            self._sessions.clear()
