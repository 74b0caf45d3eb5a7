"""Per-query latency on 2 cores: decode -> descriptor -> search -> pose, ONNX Runtime vs torch eager.

Mode 1 (default): for each backbone (efficientnet_lite0, resnet50), single-scale and multi-scale,
onnxruntime fp32 and int8 (``nightloc.runtime.localize.localizer.Localizer``, as deployed) against torch-eager
extraction of the *same* model on the same pixels (what a research codebase runs today), plus
the same HNSW search and pose lookup. All configurations are measured round-robin, query by
query, so machine noise hits them alike. Reported: p50/p95 per stage and in total, the speed-up,
the descriptor cosine to torch and the Recall@1 difference on the RobotCar night demo.

Mode 2, constant cost: ``--conditions 1,3,6`` measures one query stream against model
directories with 1, 3 and 6 condition bins (N_S >= 1: each bin a distinct graph) and prints
``ratio_nc6_nc1=<p50(6) / p50(1)>`` as its last line; resident memory is measured in a fresh
runtime-only process per directory (only the queried bin's session should be loaded).

Images: ../shared/data/robotcar-night-demo (1024x1024 JPEG); models are off-the-shelf unless
``--checkpoint`` gives trained ones.

    python benchmarks/latency.py --json benchmarks/results/latency.json
    python benchmarks/latency.py --conditions 1,3,6 --json benchmarks/results/constant_cost.json
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import json  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import models as bm  # noqa: E402
from benchmarks.common import (  # noqa: E402
    ROOT,
    Timer,
    cores,
    log,
    machine_info,
    machine_line,
    ratio,
    result_doc,
    round_robin,
    summarize,
    write_result,
)

ARCHS = ("efficientnet_lite0", "resnet50")
STAGES = ("decode", "describe", "search", "pose")
QUERY_CONDITION = "night"


class TorchPipeline:
    """decode (OpenCV) -> torch eager descriptor -> the same HNSW index -> pose of the top match."""

    def __init__(self, describer: bm.TorchDescriber, index: Any, bin_name: str):
        self.describer, self.index, self.bin = describer, index, bin_name

    def __call__(self, path: Path) -> dict[str, float]:
        from nightloc.runtime.imaging import read_image

        t0 = time.perf_counter()
        img = read_image(path)
        t1 = time.perf_counter()
        d = self.describer.describe_bin(img, self.bin)
        t2 = time.perf_counter()
        ids, _ = self.index.search(d, 10)
        t3 = time.perf_counter()
        _ = self.index.records[int(ids[0, 0])].pose
        t4 = time.perf_counter()
        return {"decode": t1 - t0, "describe": t2 - t1, "search": t3 - t2, "pose": t4 - t3}


def _onnx_runner(loc: Any) -> Any:
    def run(path: Path) -> dict[str, float]:
        return dict(loc.localize(path, QUERY_CONDITION).timings)

    return run


def _stage_summary(stage_dicts: list[dict[str, float]]) -> dict[str, Any]:
    return {s: summarize([d[s] for d in stage_dicts]) for s in STAGES}


# ----------------------------------------------------------------------------- mode 1
def run_latency(
    archs: list[str],
    checkpoints: list[str],
    max_side: int,
    n_queries: int,
    work: Path,
    n_specific: int,
    int8: bool,
    max_calibration: int,
) -> dict[str, Any]:
    from nightloc.runtime.localize import Localizer

    d = bm.demo()
    stream = [d.queries[i % len(d.queries)] for i in range(n_queries)]
    imgs = dict(zip(d.all, bm.decode_all(d.all), strict=True))
    sources: list[tuple[str, Path]] = []
    for arch in archs:
        ck = work / f"{arch}.pt"
        bm.offtheshelf_checkpoint(ck, arch, n_specific, max_side=max_side, scales=bm.MULTI_SCALES)
        sources.append((f"{arch} (off-the-shelf)", ck))
    for i, c in enumerate(checkpoints):
        ck = work / f"trained{i}.pt"
        bm.rewrite_checkpoint(c, ck, max_side=max_side, scales=bm.MULTI_SCALES)
        sources.append((f"trained {Path(c).name}", ck))

    runners: dict[str, Any] = {}
    meta: dict[str, dict[str, Any]] = {}
    descs: dict[str, np.ndarray] = {}
    setup: dict[str, float] = {}
    for label, ck in sources:
        with Timer() as t:
            multi_dir = bm.export_dir(
                ck, work / f"{ck.stem}_multi", int8=int8, calibration=bm.DEMO, max_calibration=max_calibration
            )
        setup[f"export {label}"] = t.s
        log(f"exported {label} in {t.s:.0f} s")
        single_dir = bm.with_scales(multi_dir, work / f"{ck.stem}_single", [1.0])
        tdesc_full = bm.TorchDescriber.from_checkpoint(ck)
        arch = tdesc_full.model.arch
        bin_name = tdesc_full.model.bins.bin_of(QUERY_CONDITION)
        db_bin = tdesc_full.model.bins.bin_of(bm.DB_CONDITION)
        for scales_name, mdir, scales in (
            ("single", single_dir, [1.0]),
            ("multi", multi_dir, bm.MULTI_SCALES),
        ):
            tdesc = bm.TorchDescriber(tdesc_full.model, max_side, scales, tdesc_full.whitening)
            precisions = ["fp32", "int8"] if int8 else ["fp32"]
            locs = {}
            for prec in precisions:
                with Timer() as t:
                    idx = bm.build_demo_index(
                        mdir, d.db, work / f"{ck.stem}_{scales_name}_{prec}.index", prec
                    )
                setup[f"index {label} {scales_name} {prec}"] = t.s
                locs[prec] = Localizer(mdir, idx, precision=prec, threads=cores())
            torch_name = f"{label}|{scales_name}|torch"
            runners[torch_name] = TorchPipeline(tdesc, locs["fp32"].index, bin_name)
            meta[torch_name] = {"arch": arch, "source": label, "engine": "torch eager", "scales": scales_name}
            descs[torch_name] = np.stack(
                [tdesc.describe_bin(imgs[p], db_bin if p in d.db else bin_name) for p in d.all]
            )
            for prec, loc in locs.items():
                name = f"{label}|{scales_name}|onnx-{prec}"
                runners[name] = _onnx_runner(loc)
                meta[name] = {
                    "arch": arch,
                    "source": label,
                    "engine": f"onnxruntime {prec}",
                    "scales": scales_name,
                }
                descs[name] = np.stack(
                    [loc.describer.describe_bin(imgs[p], db_bin if p in d.db else bin_name) for p in d.all]
                )
    log(f"measuring {len(runners)} configurations x {n_queries} queries, round-robin")
    stages: dict[str, list[dict[str, float]]] = {}
    times = round_robin(runners, stream, warmup=1, collect=stages)
    configs, comps = [], []
    nd = len(d.db)
    for name, m in meta.items():
        configs.append(
            {
                **m,
                "name": name,
                "total": summarize(times[name]),
                "stages": _stage_summary(stages[name]),
                "recall@1_demo": bm.recall_at_1_demo(d, descs[name][:nd], descs[name][nd:]),
            }
        )
    by_name = {c["name"]: c for c in configs}
    for c in configs:
        if c["engine"] == "torch eager":
            continue
        tname = f"{c['source']}|{c['scales']}|torch"
        t = by_name[tname]
        cos = bm.cosines(descs[c["name"]], descs[tname])
        comps.append(
            {
                "arch": c["arch"],
                "source": c["source"],
                "scales": c["scales"],
                "engine": c["engine"],
                "speedup_p50": ratio(t["total"]["p50_ms"], c["total"]["p50_ms"]),
                "speedup_p95": ratio(t["total"]["p95_ms"], c["total"]["p95_ms"]),
                "describe_speedup_p50": ratio(
                    t["stages"]["describe"]["p50_ms"], c["stages"]["describe"]["p50_ms"]
                ),
                "cosine_mean": float(cos.mean()),
                "cosine_min": float(cos.min()),
                "cosine_images": len(cos),
                "recall1_torch": t["recall@1_demo"],
                "recall1": c["recall@1_demo"],
                "recall1_diff": c["recall@1_demo"] - t["recall@1_demo"],
            }
        )
    for c in comps:
        print(
            f"{c['source']:<32} {c['scales']:<6} {c['engine']:<18} speed-up p50 {c['speedup_p50']:.2f} "
            f"p95 {c['speedup_p95']:.2f}  cosine mean {c['cosine_mean']:.5f} min {c['cosine_min']:.5f}  "
            f"R@1 {c['recall1']:.2f} (torch {c['recall1_torch']:.2f})",
            flush=True,
        )
    for c in configs:
        print(
            f"{c['name']:<50} total p50 {c['total']['p50_ms']:8.1f} ms p95 {c['total']['p95_ms']:8.1f} ms  "
            f"describe p50 {c['stages']['describe']['p50_ms']:8.1f} ms",
            flush=True,
        )
    return {"configs": configs, "comparisons": comps, "setup_s": setup}


# ----------------------------------------------------------------------------- mode 2
def _probe(model_dir: Path, index_dir: Path, image: Path) -> dict[str, Any]:
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "_probe.py"),
        str(model_dir),
        str(index_dir),
        str(image),
        QUERY_CONDITION,
        "--cores",
        str(cores()),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"memory probe failed: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_constant_cost(
    ns: list[int], arch: str, n_specific: int, max_side: int, scales: list[float], n_queries: int, work: Path
) -> dict[str, Any]:
    from nightloc.runtime.localize import Localizer

    d = bm.demo()
    stream = [d.queries[i % len(d.queries)] for i in range(n_queries)]
    runners: dict[str, Any] = {}
    dirs: dict[int, tuple[Path, Path]] = {}
    for n in ns:
        ck = bm.offtheshelf_checkpoint(
            work / f"nc{n}.pt", arch, n_specific, bm.bins_with(n), max_side, scales, seed=n
        )
        with Timer() as t:
            mdir = bm.export_dir(ck, work / f"nc{n}_model")
            idx = bm.build_demo_index(mdir, d.db, work / f"nc{n}.index", "fp32")
        log(f"N_c={n}: exported and indexed in {t.s:.0f} s")
        dirs[n] = (mdir, idx)
        runners[f"nc{n}"] = _onnx_runner(Localizer(mdir, idx, threads=cores()))
    log(f"measuring N_c in {ns} x {n_queries} queries, round-robin")
    stages: dict[str, list[dict[str, float]]] = {}
    times = round_robin(runners, stream, warmup=1, collect=stages)
    rows = []
    for n in ns:
        mdir, idx = dirs[n]
        mem = _probe(mdir, idx, d.queries[0])
        rows.append(
            {
                "n_bins": n,
                "bins": list(bm.bins_with(n).names),
                "latency": summarize(times[f"nc{n}"]),
                "stages": _stage_summary(stages[f"nc{n}"]),
                "model_dir_bytes": bm.dir_bytes(mdir),
                "night_graph_sha256": bm.graph_sha(mdir, bm.bins_with(n).bin_of(QUERY_CONDITION)),
                **mem,
            }
        )
    for r in rows:
        print(
            f"N_c={r['n_bins']}: p50 {r['latency']['p50_ms']:.1f} ms p95 {r['latency']['p95_ms']:.1f} ms  "
            f"sessions {r['sessions_loaded']}  loaded ONNX {r['loaded_onnx_bytes'] / 2**20:.1f} MiB of "
            f"{r['model_dir_bytes'] / 2**20:.1f} MiB  RSS {r['rss_bytes'] / 2**20:.0f} MiB",
            flush=True,
        )
    lo, hi = rows[0], rows[-1]
    return {
        "conditions": rows,
        f"ratio_nc{hi['n_bins']}_nc{lo['n_bins']}": ratio(hi["latency"]["p50_ms"], lo["latency"]["p50_ms"]),
        "ratio_p95": ratio(hi["latency"]["p95_ms"], lo["latency"]["p95_ms"]),
        "rss_ratio": ratio(hi["rss_bytes"], lo["rss_bytes"]),
    }


def _floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",") if v.strip()]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--quick", is_flag=True, help="Small images (longest side 160), few queries, one backbone: a smoke run."
)
@click.option("--conditions", default=None, help="Constant-cost mode: bin counts, e.g. 1,3,6.")
@click.option(
    "--archs",
    default=None,
    help="Backbones (mode 1) [efficientnet_lite0,resnet50; quick efficientnet_lite0].",
)
@click.option(
    "--arch", default="efficientnet_lite0", show_default=True, help="Backbone (constant-cost mode)."
)
@click.option(
    "--checkpoint",
    "checkpoints",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Trained model.pt to measure too (repeatable).",
)
@click.option("--max-side", default=None, type=int, help="Longest side fed to the network [1024; quick 160].")
@click.option("--scales", default="1", show_default=True, help="Scales in constant-cost mode.")
@click.option(
    "--queries",
    "n_queries",
    default=None,
    type=int,
    help="Timed queries per configuration [latency 24, constant cost 60; quick 3 / 6].",
)
@click.option(
    "--n-specific",
    default=None,
    type=int,
    help="Condition-specific blocks [latency 0 (same compute as N_S>=1), constant cost 1].",
)
@click.option("--int8/--no-int8", default=True, show_default=True, help="Also measure int8 graphs (mode 1).")
@click.option(
    "--max-calibration", default=8, show_default=True, help="int8 calibration images (demo images)."
)
@click.option("--work", type=click.Path(file_okay=False), default=None, help="Keep exported models here.")
@click.option("--cores", default=2, show_default=True, help="CPU cores used (affinity + threads).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Write results here.")
def main(
    quick,
    conditions,
    archs,
    arch,
    checkpoints,
    max_side,
    scales,
    n_queries,
    n_specific,
    int8,
    max_calibration,
    work,
    cores,
    json_out,
) -> None:
    """Latency benchmark (see module docstring)."""
    started = time.time()
    machine = machine_info()
    print(machine_line(machine), flush=True)
    max_side = max_side or (160 if quick else 1024)
    tmp = None
    if work:
        wdir = Path(work)
        wdir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="nightloc-latency-")
        wdir = Path(tmp.name)
    try:
        if conditions:
            ns = [int(v) for v in conditions.split(",") if v.strip()]
            n_queries = n_queries or (6 if quick else 60)
            nsp = 1 if n_specific is None else n_specific
            sc = _floats(scales)
            res = run_constant_cost(ns, arch, nsp, max_side, sc, n_queries, wdir)
            params = {
                "mode": "constant_cost",
                "quick": quick,
                "conditions": ns,
                "arch": arch,
                "n_specific": nsp,
                "max_side": max_side,
                "scales": sc,
                "queries": n_queries,
                "condition": QUERY_CONDITION,
                "images": str(bm.DEMO / "query"),
                "image_size": "1024x1024",
                "cores": cores,
            }
            name = "constant_cost"
        else:
            archs = archs or ("efficientnet_lite0" if quick else ",".join(ARCHS))
            alist = [a for a in archs.split(",") if a.strip()]
            n_queries = n_queries or (3 if quick else 24)
            nsp = 0 if n_specific is None else n_specific
            res = run_latency(alist, list(checkpoints), max_side, n_queries, wdir, nsp, int8, max_calibration)
            params = {
                "mode": "latency",
                "quick": quick,
                "archs": alist,
                "checkpoints": list(checkpoints),
                "n_specific": nsp,
                "max_side": max_side,
                "scales": bm.MULTI_SCALES,
                "queries": n_queries,
                "int8": int8,
                "images": str(bm.DEMO / "query"),
                "image_size": "1024x1024",
                "database": "the 5 demo day images (search cost at 20,862 and beyond: index_scale)",
                "cores": cores,
                "condition": QUERY_CONDITION,
            }
            name = "latency"
    finally:
        if tmp is not None:
            tmp.cleanup()
    if json_out:
        write_result(json_out, result_doc(name, params, res, started, machine))
        log(f"wrote {json_out}")
    key = next((k for k in res if k.startswith("ratio_nc")), None)
    if key:
        print(f"{key}={res[key]:.4f}")


if __name__ == "__main__":
    main()
