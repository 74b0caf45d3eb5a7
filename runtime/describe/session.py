"""onnxruntime sessions, one per condition bin, created lazily on first use.

Only the branches that are asked for are loaded: a night-only deployment holds one session
whatever N_c. ONNX Runtime sessions share no weights, so from the second loaded branch on (when
the model stores its shared blocks once, see ``nightloc.export.external``) the sessions are
reopened through :mod:`.shared_weights`: the shared blocks' weights and the activation arena
exist once, and each further branch adds about its own blocks.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..core.errors import FormatError, NightlocError
from . import shared_weights
from .manifest import Manifest

PRECISIONS = ("fp32", "int8")
#: OrtArenaCfg arena_extend_strategy kSameAsRequested
ARENA_SAME_AS_REQUESTED = 1
_ARENA_LOCK = threading.Lock()
_arena_registered = False


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU feature flags of ``/proc/cpuinfo`` (empty where there is none), read once."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def shared_arena() -> None:
    """Register one CPU arena in onnxruntime's environment (once per process) that every session
    of :func:`session_options` allocates from; it grows by what is requested (no power-of-two
    rounding), so k loaded branches hold one run's activations, not k."""
    global _arena_registered
    with _ARENA_LOCK:
        if not _arena_registered:
            info = ort.OrtMemoryInfo(
                "Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT
            )
            ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, ARENA_SAME_AS_REQUESTED, -1, -1))
            _arena_registered = True


#: environment variable choosing the activation memory of sessions (see :func:`session_options`)
ARENA_ENV = "NIGHTLOC_ORT_ARENA"
ARENAS = ("shared", "session", "none")


def arena_mode() -> str:
    """``$NIGHTLOC_ORT_ARENA``: ``shared`` (default), ``session`` or ``none``."""
    mode = os.environ.get(ARENA_ENV, "shared").strip().lower() or "shared"
    if mode not in ARENAS:
        raise NightlocError(f"{ARENA_ENV}={mode!r}: choose one of {', '.join(ARENAS)}")
    return mode


#: onnxruntime graph transformers our int8 graphs must not get: ``WeightBiasQuantization`` (a
#: basic-level one in recent onnxruntime) rounds the float weights of every Conv between a
#: DequantizeLinear and a QuantizeLinear to one int8 scale per tensor, so a Conv that an int8
#: recipe keeps in float ran coarser than its per-channel int8 twin. EfficientNet-Lite0 with its
#: depthwise Convs kept in float, Gardens Point night at 160 px: cosine error to fp32 0.064 with
#: it, 0.0075 without it, 0.0096 all int8 (tests/test_quantize.py)
DISABLED_OPTIMIZERS = ("WeightBiasQuantization",)


def session_options(threads: int | None = None) -> ort.SessionOptions:
    """CPU options: ``threads`` intra-op threads (default: all cores), sequential execution, all
    graph optimisations but :data:`DISABLED_OPTIMIZERS`, and activation memory by
    :func:`arena_mode`: ``shared`` = the process's one arena (:func:`shared_arena`) without
    memory patterns (a pattern allocates one block per session and input size, which fragments
    a shared arena); ``session`` = onnxruntime's default (an arena
    per session, memory patterns); ``none`` = plain malloc. benchmarks/footprint.py measured
    ``shared`` at -28 % (ResNet-50) and -33 % (EfficientNet-Lite0) peak RSS of nightloc-run
    against ``session``, at equal p50 within 5 %."""
    mode = arena_mode()
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads) if threads else (os.cpu_count() or 1)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # an onnxruntime without these transformers ignores the names
    so.add_session_config_entry("optimization.disable_specified_optimizers", ";".join(DISABLED_OPTIMIZERS))
    if mode == "shared":
        shared_arena()
        so.enable_mem_pattern = False
        so.add_session_config_entry("session.use_env_allocators", "1")
    elif mode == "none":
        so.enable_cpu_mem_arena = False
    return so


def open_session(
    path: str | os.PathLike, threads: int | None = None, pool: shared_weights.WeightPool | None = None
) -> ort.InferenceSession:
    """An InferenceSession on the CPU provider; FormatError naming the file when it fails.

    With ``pool`` its weights come from (and go to) that pool (:func:`shared_weights.open_pooled`).
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "ONNX file not found")
    try:
        if pool is not None:
            return shared_weights.open_pooled(path, lambda: session_options(threads), pool)
        return ort.InferenceSession(
            str(path), sess_options=session_options(threads), providers=["CPUExecutionProvider"]
        )
    except NightlocError:  # ours (a bad $NIGHTLOC_ORT_ARENA): already names the problem
        raise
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
        share_weights: bool | None = None,
    ) -> None:
        """``share_weights``: pool the weights of loaded branches (None: when the model stores
        shared weights, has several bins and the ``onnx`` package is installed)."""
        if precision not in PRECISIONS:
            raise NightlocError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
        self.model_dir = Path(model_dir)
        self.manifest = manifest
        self.precision = precision
        self.threads = int(threads) if threads else (os.cpu_count() or 1)
        self.input_name = str(manifest.input.get("name", "image"))
        self._sessions: dict[str, ort.InferenceSession] = {}
        self._lock = threading.Lock()
        if share_weights is None:
            data = [n for br in manifest.branches.values() for n in br.files(precision)[1:]]
            share_weights = (
                len(manifest.branches) > 1 and len(set(data)) < len(data) and shared_weights.available()
            )
        self.share_weights = bool(share_weights)
        #: the pool of the loaded sessions' weights, created when a second branch is loaded
        self.pool: shared_weights.WeightPool | None = None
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
                if self.share_weights and self._sessions and self.pool is None:
                    # a second branch: reopen the loaded one(s) with pooled weights first
                    self.pool = shared_weights.WeightPool()
                    for b in list(self._sessions):
                        del self._sessions[b]  # freed before its pooled twin is made
                        self._sessions[b] = self._open(b)
                self._sessions[bin_name] = self._open(bin_name)
            return self._sessions[bin_name]

    def _open(self, bin_name: str) -> ort.InferenceSession:
        path = self.file_of(bin_name)
        sess = open_session(path, self.threads, self.pool)
        names = {o.name for o in sess.get_outputs()}
        need = {"descriptor", "pooled"}
        if not need <= names:
            raise FormatError(path, f"graph outputs {sorted(names)} lack {sorted(need - names)}")
        if self.input_name not in {i.name for i in sess.get_inputs()}:
            raise FormatError(path, f"graph has no input named {self.input_name!r}")
        return sess

    def run(self, bin_name: str, x: np.ndarray, outputs: list[str]) -> list[np.ndarray]:
        """Run a bin's graph on an ``(N, 3, H, W)`` float32 batch."""
        return self.get(bin_name).run(outputs, {self.input_name: x})

    def close(self) -> None:
        """Drop every session (they are recreated on demand)."""
        with self._lock:
            self._sessions.clear()
            self.pool = None
