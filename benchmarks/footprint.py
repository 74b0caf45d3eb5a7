"""Deployment footprint: model-directory size and process memory against N_c, and speed vs the bound.

1. Disk: 6-bin model directories of ResNet-50 and EfficientNet-Lite0 at N_S = 0..4, exported
   with shared weights (the default) and ``--self-contained`` (one full network per graph, the
   layout before), each bin's specific blocks made distinct (as training makes them).
2. Memory: RSS of a fresh runtime-only process that has described the RobotCar night query
   (1024 px, multi-scale) with k = 1, 3, 6 branches loaded, ResNet-50 at N_S = 1 and 2, for
   ``before`` (onnxruntime's per-session arenas, no weight sharing), ``arena`` (the shared arena
   alone) and ``shared`` (the default: from the second branch on pooled weights + shared arena).
3. Speed and peak: p50 of describing the three RobotCar night queries (1024 px, multi-scale)
   with each ``NIGHTLOC_ORT_ARENA`` mode side by side (round-robin, one process), peak RSS of
   ``nightloc-run`` on them per mode, and each graph's achieved GFLOP/s at 1024x1024 next to this
   machine's float32 GEMM rate (numpy, 2 cores), the bound for fp32 convolutions.

    python benchmarks/footprint.py --json benchmarks/results/footprint.json
    python benchmarks/footprint.py --quick --json /tmp/footprint.json      # EfficientNet only, minutes
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import models as bm  # noqa: E402
from benchmarks.common import (  # noqa: E402
    ROOT,
    cores,
    log,
    machine_info,
    machine_line,
    result_doc,
    summarize,
    write_result,
)  # noqa: E402

MEMORY_CONFIGS = {  # name -> (NIGHTLOC_ORT_ARENA, share_weights)
    "before": ("session", False),
    "arena": ("shared", False),
    "shared": ("shared", True),
}


def distinct_specific(src: Path, dst: Path, seed: int) -> Path:
    """A copy of checkpoint ``src`` whose bins' specific blocks differ (1 % multiplicative noise)."""
    import torch

    from nightloc.train.checkpoint import load_checkpoint, save_checkpoint

    model, cfg, white = load_checkpoint(src)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for head in model.specific:
            for t in [*head.parameters(), *(b for n, b in head.named_buffers() if "running" in n)]:
                t.mul_(1 + 0.01 * torch.randn(t.shape, generator=g))
    return save_checkpoint(dst, model, cfg, white)


def _tree_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


def run_disk(archs: list[str], n_specifics: list[int], work: Path) -> tuple[list[dict[str, Any]], dict]:
    """Directory sizes, shared vs self-contained; returns rows and the model dirs by (arch, N_S)."""
    from nightloc.export.onnx_export import export_model

    rows, dirs = [], {}
    for arch in archs:
        for ns in n_specifics:
            ck = bm.offtheshelf_checkpoint(work / f"{arch}{ns}.pt", arch, ns, max_side=1024)
            if ns:
                ck = distinct_specific(ck, work / f"{arch}{ns}d.pt", seed=ns)
            t0 = time.perf_counter()
            shared = export_model(ck, work / f"{arch}{ns}", overwrite=True)
            t_shared = time.perf_counter() - t0
            t0 = time.perf_counter()
            export_model(ck, work / f"{arch}{ns}-full", overwrite=True, self_contained=True)
            t_full = time.perf_counter() - t0
            network = (work / f"{arch}{ns}-full" / shared.branches["night"].file).stat().st_size
            own = [n for n in shared.branches["night"].data if not n.startswith("_")]
            own_bytes = sum((work / f"{arch}{ns}" / n).stat().st_size for n in own)
            s_bytes, f_bytes = _tree_bytes(work / f"{arch}{ns}"), _tree_bytes(work / f"{arch}{ns}-full")
            n_bins = len(shared.branches)
            row = {
                "arch": arch,
                "n_specific": ns,
                "n_bins": n_bins,
                "network_bytes": network,
                "specific_bytes_per_bin": own_bytes,
                "self_contained_bytes": f_bytes,
                "shared_bytes": s_bytes,
                "ratio_self_contained": round(f_bytes / network, 3),
                "ratio_shared": round(s_bytes / network, 3),
                "goal_ratio": round((network + n_bins * own_bytes) / network, 3),
                "export_s": {"shared": round(t_shared, 1), "self_contained": round(t_full, 1)},
            }
            rows.append(row)
            dirs[(arch, ns)] = work / f"{arch}{ns}"
            log(
                f"{arch} N_S={ns}: {f_bytes / 1e6:.1f} MB -> {s_bytes / 1e6:.1f} MB "
                f"({row['ratio_self_contained']:.2f} -> {row['ratio_shared']:.2f} x one network "
                f"of {network / 1e6:.1f} MB)"
            )
    return rows, dirs


def _probe_cmd(model_dir: Path, k: int, share: bool, image: Path, reps: int) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--probe", str(model_dir), str(k), str(int(share)),
            str(image), str(reps), "--cores", str(cores())]  # fmt: skip


def probe(model_dir: str, k: int, share: bool, image: str, reps: int) -> dict[str, Any]:
    """In this (fresh) process: describe ``image`` with ``k`` bins, then ``reps`` rounds; memory."""
    from benchmarks.common import peak_rss_bytes, rss_bytes
    from nightloc.runtime.describe import Describer
    from nightloc.runtime.imaging import read_image

    img = read_image(image)
    base = rss_bytes()
    d = Describer(model_dir, threads=cores(), share_weights=share)
    bins = list(d.manifest.branches)[:k]
    t0 = time.perf_counter()
    for b in bins:
        d.describe_bin(img, b)
    load_s = time.perf_counter() - t0
    times = []
    for i in range(reps * k):
        t = time.perf_counter()
        d.describe_bin(img, bins[i % k])
        times.append(time.perf_counter() - t)
    pool = d.sessions.pool
    return {
        "k": k,
        "rss_bytes": rss_bytes() - base,
        "peak_rss_bytes": peak_rss_bytes(),
        "first_describes_s": round(load_s, 2),
        "latency": summarize(times),
        "pooled_tensors": len(pool) if pool else 0,
        "pooled_bytes": pool.nbytes if pool else 0,
    }


def run_memory(dirs: dict, archs_ns: list[tuple[str, int]], ks: list[int], reps: int) -> list[dict[str, Any]]:
    image = bm.demo().queries[0]
    rows = []
    for key in archs_ns:
        for name, (arena, share) in MEMORY_CONFIGS.items():
            for k in ks:
                env = {**os.environ, "NIGHTLOC_ORT_ARENA": arena}
                out = subprocess.run(
                    _probe_cmd(dirs[key], k, share, image, reps), env=env, capture_output=True, text=True,
                    cwd=ROOT, timeout=900,
                )  # fmt: skip
                if out.returncode != 0:
                    raise RuntimeError(f"memory probe failed: {out.stderr.strip().splitlines()[-1:]}")
                r = {
                    "arch": key[0],
                    "n_specific": key[1],
                    "config": name,
                    **json.loads(out.stdout.splitlines()[-1]),
                }
                rows.append(r)
                log(
                    f"{key[0]} N_S={key[1]} {name:6s} k={k}: RSS {r['rss_bytes'] / 2**20:.0f} MiB "
                    f"(peak {r['peak_rss_bytes'] / 2**20:.0f}), p50 {r['latency']['p50_ms']:.0f} ms"
                )
    for key in archs_ns:
        for name in MEMORY_CONFIGS:
            sel = {r["k"]: r for r in rows if (r["arch"], r["n_specific"], r["config"]) == (*key, name)}
            if 1 in sel and max(sel) > 1:
                for r in sel.values():
                    r["rss_ratio_to_k1"] = round(r["rss_bytes"] / sel[1]["rss_bytes"], 3)
    return rows


def gemm_gflops(n: int = 2048, reps: int = 10) -> float:
    """This machine's float32 GEMM rate (numpy, the cores this process may use): the best of
    ``reps`` products (the bound is the best the machine does, not its average)."""
    a = np.random.default_rng(0).random((n, n), dtype=np.float32)
    a @ a
    best = min(_timed(lambda: a @ a) for _ in range(reps))
    return 2 * n**3 / best / 1e9


def _timed(fn: Any) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def graph_macs(checkpoint: Path, side: int) -> int:
    """Multiply-accumulates of one night-branch run on a ``side`` x ``side`` image (Conv and
    Linear layers of the checkpoint's torch model, counted by forward hooks)."""
    import torch

    from nightloc.train.checkpoint import load_checkpoint

    model, _, _ = load_checkpoint(checkpoint)
    branch = model.branch("night").eval()
    macs = [0]

    def hook(mod: torch.nn.Module, _inp: Any, out: torch.Tensor) -> None:
        if isinstance(mod, torch.nn.Conv2d):
            macs[0] += out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]
        elif isinstance(mod, torch.nn.Linear):
            macs[0] += out.numel() * mod.in_features

    handles = [
        m.register_forward_hook(hook)
        for m in branch.modules()
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))
    ]
    with torch.inference_mode():
        branch(torch.zeros(1, 3, side, side))
    for h in handles:
        h.remove()
    return macs[0]


def run_speed(models: dict[str, Path], checkpoints: dict[str, Path], reps: int, work: Path) -> dict[str, Any]:
    """p50 per arena mode (side by side), nightloc-run peak RSS per mode, GFLOP/s vs the GEMM bound."""
    from nightloc.runtime.describe import ARENA_ENV, Describer
    from nightloc.runtime.imaging import read_image

    modes = ("session", "shared", "none")

    d = bm.demo()
    imgs = [read_image(p) for p in d.queries]
    out: dict[str, Any] = {"gemm_gflops": round(gemm_gflops(), 1), "models": {}}
    log(f"numpy float32 GEMM: {out['gemm_gflops']} GFLOP/s on {cores()} cores")
    for arch, mdir in models.items():
        describers = {}
        for mode in modes:
            os.environ[ARENA_ENV] = mode
            describers[mode] = Describer(mdir, threads=cores())
            describers[mode].describe_bin(imgs[0], "night")
        os.environ.pop(ARENA_ENV, None)
        times: dict[str, list[float]] = {m: [] for m in modes}
        for _ in range(reps):
            for img in imgs:
                for mode, desc in describers.items():
                    times[mode].append(_timed(lambda desc=desc, img=img: desc.describe_bin(img, "night")))
        lat = {m: summarize(t) for m, t in times.items()}
        # achieved GFLOP/s of the graph at 1024 x 1024, single scale
        t = _graph_seconds(describers["session"].sessions.get("night"), imgs[0], max(3, reps))
        macs = graph_macs(checkpoints[arch], 1024)
        gflops = 2 * macs / t / 1e9
        del describers
        peaks = {m: _run_peak(mdir, d, work, m) for m in modes}
        out["gemm_gflops"] = max(out["gemm_gflops"], round(gemm_gflops(), 1))  # again, after the runs
        out["models"][arch] = {
            "latency_multiscale_1024": lat,
            "p50_vs_session": {m: round(lat[m]["p50_ms"] / lat["session"]["p50_ms"], 3) for m in modes},
            "nightloc_run_peak_rss_bytes": peaks,
            "single_scale_1024": {
                "gmac": round(macs / 1e9, 2),
                "seconds": round(t, 4),
                "gflops": round(gflops, 1),
                "fraction_of_gemm": round(gflops / out["gemm_gflops"], 3),
                "bound_s": round(2 * macs / 1e9 / out["gemm_gflops"], 4),
            },
        }
        log(
            f"{arch}: p50 " + ", ".join(f"{m} {lat[m]['p50_ms']:.0f} ms" for m in modes)
            + "; nightloc-run peak " + ", ".join(f"{m} {v / 2**20:.0f} MiB" for m, v in peaks.items())
            + f"; {macs / 1e9:.1f} GMAC at 1024 px in {t:.3f} s = {gflops:.0f} GFLOP/s"
        )  # fmt: skip
    return out


def _graph_seconds(sess: Any, img: np.ndarray, reps: int) -> float:
    """Best time of one run of ``sess`` on ``img`` resized to 1024 x 1024."""
    import cv2

    from nightloc.runtime.imaging import to_input

    x = to_input(cv2.resize(img, (1024, 1024), interpolation=cv2.INTER_LINEAR))
    sess.run(["descriptor"], {"image": x})
    return min(_timed(lambda: sess.run(["descriptor"], {"image": x})) for _ in range(reps))


def _run_peak(model_dir: Path, d: bm.Demo, work: Path, mode: str) -> int:
    """Peak RSS of ``nightloc-run`` on the demo's night queries (its own process, by wait4)."""
    index = work / f"{model_dir.name}.index"
    if not index.exists():
        bm.build_demo_index(model_dir, d.db, index)
    args = [*map(str, d.queries), "--condition", "night", "--model", str(model_dir),
            "--index", str(index), "-o", str(work / f"r-{mode}.txt"), "--threads", str(cores()),
            "--overwrite", "--quiet"]  # fmt: skip
    # the process's own VmHWM at exit (a child's ru_maxrss would include the forking parent's RSS)
    code = (
        "import sys, json; from nightloc.runtime.cli.run import cli\n"
        "try:\n    cli(sys.argv[1:], standalone_mode=False)\n"
        "finally:\n    print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1])"
    )
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "NIGHTLOC_ORT_ARENA": mode}, timeout=900)  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"nightloc-run failed: {out.stderr[-500:]}")
    return int(out.stdout.strip().splitlines()[-1]) * 1024


def run_peak_only(json_path: str | None) -> None:
    """nightloc-run's peak RSS per arena mode for ResNet-50 and EfficientNet-Lite0 at N_S=1."""
    started = time.time()
    print(f"machine: {machine_line()}", flush=True)
    archs = ("resnet50", "efficientnet_lite0")
    with tempfile.TemporaryDirectory(prefix="nightloc-footprint-") as td:
        work = Path(td)
        _, dirs = run_disk(list(archs), [1], work)
        modes = ("session", "shared", "none")
        peaks = {a: {m: _run_peak(dirs[(a, 1)], bm.demo(), work, m) for m in modes} for a in archs}
    for a, v in peaks.items():
        log(f"{a}: nightloc-run peak " + ", ".join(f"{m} {b / 2**20:.0f} MiB" for m, b in v.items()))
    if json_path:
        doc = result_doc("footprint_peak", {"n_specific": 1, "bins": 6}, peaks, started, machine_info())
        write_result(json_path, doc)
        print(f"wrote {json_path}")


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--quick", is_flag=True, help="EfficientNet-Lite0 only, N_S 0 and 1, k 1 and 6, one round.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="write results here")
@click.option(
    "--cores", "n_cores", default=2, show_default=True, help="CPU cores (pinned before numpy loads)"
)
@click.option("--reps", default=None, type=int, help="timed rounds [3; quick 1]")
@click.option("--probe", "probe_args", nargs=5, default=None, hidden=True)
@click.option("--peak-only", is_flag=True, help="only nightloc-run's peak RSS per arena mode (N_S=1 models)")
def main(
    quick: bool,
    json_path: str | None,
    n_cores: int,
    reps: int | None,
    probe_args: tuple | None,
    peak_only: bool,
) -> None:
    """Model-directory size, memory with k branches loaded, arena modes and GFLOP/s (see module doc)."""
    if probe_args:
        m, k, share, image, r = probe_args
        print(json.dumps(probe(m, int(k), share == "1", image, int(r))))
        return
    if peak_only:
        run_peak_only(json_path)
        return
    started = time.time()
    reps = reps or (1 if quick else 3)
    print(f"machine: {machine_line()}", flush=True)
    archs = ["efficientnet_lite0"] if quick else ["resnet50", "efficientnet_lite0"]
    with tempfile.TemporaryDirectory(prefix="nightloc-footprint-") as td:
        work = Path(td)
        disk, dirs = run_disk(archs, [0, 1] if quick else [0, 1, 2, 3, 4], work)
        mem_keys = [(archs[0], 1)] if quick else [("resnet50", 1), ("resnet50", 2), ("efficientnet_lite0", 1)]
        memory = run_memory(dirs, mem_keys, [1, 6] if quick else [1, 3, 6], reps)
        speed = run_speed(
            {a: dirs[(a, 1)] for a in archs}, {a: work / f"{a}1d.pt" for a in archs}, reps, work
        )
    results = {"disk": disk, "memory": memory, "speed": speed}
    params = {
        "quick": quick,
        "reps": reps,
        "cores": cores(),
        "bins": 6,
        "image": "robotcar-night-demo queries",
    }
    if json_path:
        write_result(json_path, result_doc("footprint", params, results, started, machine_info()))
        print(f"wrote {json_path}")


if __name__ == "__main__":
    main()
