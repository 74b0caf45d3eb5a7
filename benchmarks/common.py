"""Shared benchmark plumbing: core limits, machine description, timing statistics, JSON output.

Every benchmark calls :func:`limit_cores_from_argv` *before* importing numpy, onnxruntime or
torch, so the BLAS / OpenMP pools are created with the right thread count, pins itself to
``--cores`` CPUs (default 2, the deployment target) and records what it did in its JSON.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("NIGHTLOC_DATA", ROOT.parent / "shared" / "data"))
DEFAULT_CORES = 2
THREAD_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)
_LIBS = ("numpy", "onnxruntime", "hnswlib", "torch", "opencv-python-headless", "onnx", "click")

_core_info: dict[str, Any] = {}


# ----------------------------------------------------------------------------- cores
def limit_cores(n: int) -> dict[str, Any]:
    """Pin this process to ``n`` CPUs (the first ``n`` it may use) and cap thread pools at ``n``.

    Sets the OpenMP/BLAS thread variables (only effective for libraries imported afterwards,
    which is why scripts call this first) and ``os.sched_setaffinity``. Returns a description
    that benchmarks store in their JSON.
    """
    if n < 1:
        raise ValueError(f"--cores must be >= 1 (got {n})")
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    cpus = allowed[:n] if allowed else []
    if cpus and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cpus)
    for var in THREAD_ENV_VARS:
        os.environ[var] = str(n)
    late = [m for m in ("numpy", "onnxruntime", "torch", "cv2") if m in sys.modules]
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(n)
    _core_info.clear()
    _core_info.update(
        {
            "cores": n,
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "available_before": len(allowed) or os.cpu_count(),
            "short_of_cores": bool(allowed) and len(allowed) < n,
            "imported_before_limit": late,
            "env": {v: os.environ[v] for v in THREAD_ENV_VARS},
        }
    )
    return dict(_core_info)


def limit_cores_from_argv(argv: Sequence[str] | None = None, default: int = DEFAULT_CORES) -> dict[str, Any]:
    """Read ``--cores N`` from the command line early (before click parses it) and apply it."""
    argv = list(sys.argv[1:] if argv is None else argv)
    n = default
    for i, a in enumerate(argv):
        if a == "--cores" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif a.startswith("--cores="):
            n = int(a.split("=", 1)[1])
    return limit_cores(n)


def cores() -> int:
    """The core count set by :func:`limit_cores` (or the default)."""
    return int(_core_info.get("cores", DEFAULT_CORES))


def torch_threads(n: int | None = None) -> None:
    """Cap torch's intra- and inter-op pools (call after importing torch)."""
    import torch

    n = n or cores()
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set once in this process
        pass


# ----------------------------------------------------------------------------- machine
def cpu_model() -> str:
    """The CPU model name of this machine (/proc/cpuinfo, else platform)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_flags() -> list[str]:
    from nightloc.runtime.describe import cpu_flags

    have = cpu_flags()
    return [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8") if f in have]


def _meminfo() -> dict[str, int]:
    out: dict[str, int] = {}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            key, rest = line.split(":", 1)
            if key in ("MemTotal", "MemAvailable"):
                out[key] = int(rest.split()[0]) * 1024
    except OSError:
        pass
    return out


def mem_available() -> int:
    """Bytes of memory the kernel says are available now (0 when unknown)."""
    return _meminfo().get("MemAvailable", 0)


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=5,
        )
        if out.returncode == 0:
            return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return None


def cpu_times() -> list[int] | None:
    """Aggregate /proc/stat CPU jiffies (user .. steal), or None off Linux."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            return [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None


def steal_fraction(before: list[int] | None, after: list[int] | None) -> float | None:
    """Share of CPU time the hypervisor took (``steal``) between two :func:`cpu_times` samples.

    On a shared VM a high value (say > 0.1) means absolute times are inflated; ratios measured
    side by side in the same run stay comparable.
    """
    if not before or not after:
        return None
    d = [b - a for a, b in zip(before, after, strict=True)]
    total = sum(d)
    return round(d[7] / total, 3) if total > 0 else None


def machine_info() -> dict[str, Any]:
    """CPU model, cores, affinity, RAM, load, python and library versions, thread settings."""
    mem = _meminfo()
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "cpu_model": cpu_model(),
        "cpu_flags": _cpu_flags(),
        "logical_cpus": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "ram_total_gib": round(mem.get("MemTotal", 0) / 2**30, 1),
        "ram_available_gib": round(mem.get("MemAvailable", 0) / 2**30, 1),
        "loadavg": load,
        "os": platform.platform(),
        "python": platform.python_version(),
        "versions": {d: _version(d) for d in _LIBS},
        "nightloc": _version("nightloc"),
        "git": _git_commit(),
        "threads": dict(_core_info) or {"cores": None, "note": "limit_cores() not called"},
    }


def machine_line(info: dict[str, Any] | None = None) -> str:
    """One-line summary printed at the start of every benchmark."""
    m = info or machine_info()
    v = m["versions"]
    libs = ", ".join(f"{k.replace('opencv-python-headless', 'opencv')} {val}" for k, val in v.items() if val)
    return (
        f"machine: {m['cpu_model']} | using {m['threads'].get('cores')} of {m['logical_cpus']} cpus "
        f"(affinity {m['affinity']}) | RAM {m['ram_total_gib']} GiB | load {m['loadavg']} | "
        f"python {m['python']} | {libs}"
    )


# ----------------------------------------------------------------------------- memory
def rss_bytes() -> int:
    """Current resident set size of this process."""
    return _proc_status("VmRSS")


def peak_rss_bytes() -> int:
    """Peak resident set size of this process so far."""
    return _proc_status("VmHWM")


def _proc_status(key: str) -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


# ----------------------------------------------------------------------------- statistics
def percentile(values: Sequence[float], q: float) -> float:
    """``q``-th percentile (0..100) with linear interpolation (numpy's default method)."""
    if not values:
        return math.nan
    xs = sorted(values)
    pos = (len(xs) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def summarize(seconds: Iterable[float]) -> dict[str, float]:
    """p50 / p95 / mean / min / max in milliseconds of a list of durations in seconds."""
    xs = [float(s) * 1000.0 for s in seconds]
    if not xs:
        return {"n": 0}
    return {
        "n": len(xs),
        "p50_ms": percentile(xs, 50),
        "p95_ms": percentile(xs, 95),
        "mean_ms": sum(xs) / len(xs),
        "min_ms": min(xs),
        "max_ms": max(xs),
    }


def ratio(a: float, b: float) -> float:
    """``a / b`` or NaN when ``b`` is zero or missing."""
    return a / b if b else math.nan


def round_robin(
    runners: dict[str, Callable[[Any], Any]],
    items: Sequence[Any],
    rounds: int = 1,
    warmup: int = 1,
    collect: dict[str, list[Any]] | None = None,
) -> dict[str, list[float]]:
    """Time every runner on every item, interleaved: item i goes through all runners in turn.

    Machine noise (other processes on shared cores) therefore hits every configuration alike;
    the first ``warmup`` items are run but not timed. The runner order rotates per item. With
    ``collect``, the return values of the timed calls are appended to ``collect[name]``.
    """
    names = list(runners)
    times: dict[str, list[float]] = {n: [] for n in names}
    for it in items[:warmup]:
        for n in names:
            runners[n](it)
    k = 0
    for _ in range(rounds):
        for it in items:
            order = names[k % len(names) :] + names[: k % len(names)]
            k += 1
            for n in order:
                t0 = time.perf_counter()
                value = runners[n](it)
                times[n].append(time.perf_counter() - t0)
                if collect is not None:
                    collect.setdefault(n, []).append(value)
    return times


class Timer:
    """``with Timer() as t: ...; t.s`` — wall-clock seconds of a block."""

    def __enter__(self) -> Timer:
        self.t0 = time.perf_counter()
        self.s = 0.0
        return self

    def __exit__(self, *exc: object) -> None:
        self.s = time.perf_counter() - self.t0


# ----------------------------------------------------------------------------- output
def command_line() -> str:
    """The command that ran this benchmark, relative to the repository root when possible."""
    exe = sys.executable
    try:
        exe = os.path.relpath(exe, ROOT) if Path(exe).absolute().is_relative_to(ROOT) else exe
    except ValueError:
        pass
    script = sys.argv[0]
    try:
        script = os.path.relpath(Path(script).resolve(), ROOT)
    except ValueError:
        pass
    return shlex.join([exe, script, *sys.argv[1:]])


def result_doc(
    name: str, params: dict[str, Any], results: Any, started: float, machine: dict | None = None, **extra: Any
) -> dict[str, Any]:
    """The JSON document every benchmark writes."""
    return {
        "benchmark": name,
        "format_version": 1,
        "command": command_line(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "duration_s": round(time.time() - started, 2),
        "machine": machine or machine_info(),
        "loadavg_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "params": params,
        "results": results,
        **extra,
    }


def write_result(path: str | os.PathLike, doc: dict[str, Any]) -> Path:
    """Write a benchmark document atomically (NaN becomes null) and return the path."""
    from nightloc.runtime.core import write_json_atomic

    path = Path(path)
    write_json_atomic(path, _clean(doc))
    return path


def portable(obj: Any) -> Any:
    """A copy with this machine's absolute paths made relative: the repository root becomes
    ``.`` (``ROOT/x`` -> ``x``) and the shared data folder beside it ``../shared``."""
    if isinstance(obj, dict):
        return {k: portable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [portable(v) for v in obj]
    if isinstance(obj, str):
        shared = str(ROOT.parent / "shared")
        return obj.replace(shared, "../shared").replace(str(ROOT) + "/", "").replace(str(ROOT), ".")
    return obj


def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python numbers, tuples -> lists,
    absolute paths of this machine made relative (:func:`portable`)."""
    if isinstance(obj, str):
        return portable(obj)
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "ndim", 1) == 0:
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def log(msg: str) -> None:
    """Progress line on stderr (stdout is kept for results)."""
    print(msg, file=sys.stderr, flush=True)
