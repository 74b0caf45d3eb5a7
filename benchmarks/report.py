"""Generate ``benchmarks/RESULTS.md`` and the tables of ``docs/*.md`` from the benchmark JSON files
(nothing is typed by hand).

python benchmarks/report.py --results benchmarks/results/ --out benchmarks/RESULTS.md
python benchmarks/report.py --docs docs/        # refill every generated block of docs/*.md
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import portable  # noqa: E402

#: benchmark name (its JSON is ``<name>.json``) -> section title, in report order
TITLES = {
    "latency": "1. Per-query latency: ONNX Runtime vs torch eager",
    "constant_cost": "2. Constant cost in the number of condition bins N_c",
    "index_scale": "3. Index scale: HNSW vs exact search",
    "index_throughput": "4. Index build throughput (nightloc-index)",
    "accuracy": "5. Accuracy on the shared real images",
    "footprint": "6. Deployment footprint: disk, memory with k branches loaded, arenas, GFLOP/s",
    # every int8_recovery* section is a run of benchmarks/int8_recovery.py
    "int8_recovery": "7. int8 recipes on real night images (Gardens Point)",
    "int8_recovery_bias": "7b. int8 bias correction on a trained, whitened model (Gardens Point)",
    "int8_recovery_bias16": "7c. int8 bias correction, 16 calibration images per condition (GP N_S=1 seed 0)",
    "int8_recovery_bias16_ns0": "7d. int8 bias correction, 16 per condition, another model (GP N_S=0 seed 0)",
    "int8_recovery_bias16_ns2": "7e. int8 bias correction, 16 per condition, another model (GP N_S=2 seed 2)",
    "int8_recovery_gptq16_ns1": "7f. int8 GPTQ weight rounding + empirical bias correction (GP N_S=1 seed 0)",
    "int8_recovery_gptq16_ns0": "7g. int8 GPTQ weight rounding + empirical bias correction (GP N_S=0 seed 0)",
    "int8_recovery_gptq16_ns2": "7h. int8 GPTQ weight rounding + empirical bias correction (GP N_S=2 seed 2)",
    "int8_recovery_84q": "7i. int8 recipes on 84 night queries (off-the-shelf, GP 100..199 uncalibrated)",
    "int8_recovery_first6_ns1": "7j. int8 with the first 6 Convs in float (GP N_S=1 seed 0)",
    "int8_recovery_first6_ns0": "7k. int8 with the first 6 Convs in float (GP N_S=0 seed 0)",
    "int8_recovery_first6_ns2": "7l. int8 with the first 6 Convs in float (GP N_S=2 seed 2)",
    "int8_float_layers": "7m. int8: how many first Convs to keep in float (GP N_S=1 night graph)",
    "int8_recovery_first6a_ns1": "7n. int8, first 6 Convs in float + analytic bias corr. (GP N_S=1 seed 0)",
    "int8_recovery_first6a_ns0": "7o. int8, first 6 Convs in float + analytic bias corr. (GP N_S=0 seed 0)",
    "int8_recovery_first6a_ns2": "7p. int8, first 6 Convs in float + analytic bias corr. (GP N_S=2 seed 2)",
    "int8_recovery_first6_ns0s1": "7q. int8 with the first 6 Convs in float (GP N_S=0 seed 1, a fresh model)",
    "int8_recovery_first6_ns2s0": "7r. int8 with the first 6 Convs in float (GP N_S=2 seed 0, a fresh model)",
    "condition_auto": "8. `--condition auto`: condition classifiers",
}
ORDER = list(TITLES)
#: benchmark name -> JSON file name written by run_all.py (or the benchmark's ``--json``)
FILES = {name: f"{name}.json" for name in TITLES}


# ----------------------------------------------------------------------------- formatting
def fmt(v: Any, nd: int = 2) -> str:
    """A table cell: numbers rounded, None/NaN as an en dash."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if v != 0 and abs(v) < 10 ** (-nd):
            return f"{v:.2g}"
        return f"{v:,.{nd}f}"
    return str(v)


def mib(b: Any) -> str:
    return "–" if b is None else f"{b / 2**20:,.1f}"


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table."""
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        out.append("| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |")
    return "\n".join(out)


def get(d: Any, *path: Any, default: Any = None) -> Any:
    for p in path:
        if isinstance(d, dict):
            d = d.get(p)
        elif isinstance(d, list) and isinstance(p, int) and -len(d) <= p < len(d):
            d = d[p]
        else:
            return default
        if d is None:
            return default
    return d


# ----------------------------------------------------------------------------- sections
def section_index_scale(doc: dict[str, Any]) -> str:
    res = doc["results"]
    p = doc["params"]
    lines = [
        f"Descriptors: {p.get('descriptor_source')}; {p.get('views_per_place')} views per place, queries are "
        f"condition-shifted views of database places; 512-d = {p.get('whitening')}. HNSW M={p.get('M')}, "
        f"ef_construction={p.get('ef_construction')}; {p.get('queries')} recall queries, "
        f"{p.get('latency_queries')} timed single queries (HNSW and exact interleaved query by query). "
        "Recall is against exact search (ties within "
        f"{p.get('tie_tolerance')} count as found); place@1 = top-1 is a view of the query's place.",
        "",
        "Build and memory:",
        "",
    ]
    rows = []
    for r in res:
        rows.append(
            [
                r["data"],
                r["n"],
                str(r["dim"]),
                fmt(r["build_s"], 1),
                fmt(r.get("build_rate_per_s"), 0),
                mib(r.get("index_bytes_estimate")),
                mib(r.get("index_file_bytes")),
                mib(r.get("rss_delta_bytes")),
                mib(r.get("exact_matrix_bytes")),
            ]
        )
    lines.append(
        table(
            [
                "data",
                "n",
                "dim",
                "build s",
                "inserts/s",
                "HNSW MiB (est.)",
                "HNSW file MiB",
                "RSS growth MiB",
                "exact matrix MiB",
            ],
            rows,
        )
    )
    lines += ["", "Single-query latency (ms) and recall against exact search:", ""]
    rows = []
    for r in res:
        ex = r["exact"]
        note = " (extrap.)" if ex.get("extrapolated_from_rows") else ""
        rows.append(
            [
                r["data"],
                r["n"],
                str(r["dim"]),
                "exact" + note,
                fmt(get(ex, "latency", "p50_ms"), 3),
                fmt(get(ex, "latency", "p95_ms"), 3),
                fmt(ex.get("recall@1"), 4),
                fmt(ex.get("recall@10"), 4),
                fmt(ex.get("place_recall@1"), 3),
                "1.0",
            ]
        )
        for h in r["hnsw"]:
            sp = get(ex, "latency", "p50_ms", default=math.nan) / max(
                1e-9, get(h, "latency", "p50_ms", default=math.nan)
            )
            rows.append(
                [
                    r["data"],
                    r["n"],
                    str(r["dim"]),
                    f"HNSW ef={h['ef']}",
                    fmt(get(h, "latency", "p50_ms"), 3),
                    fmt(get(h, "latency", "p95_ms"), 3),
                    fmt(h.get("recall@1"), 4),
                    fmt(h.get("recall@10"), 4),
                    fmt(h.get("place_recall@1"), 3),
                    fmt(sp, 1),
                ]
            )
    lines.append(
        table(
            ["data", "n", "dim", "search", "p50", "p95", "recall@1", "recall@10", "place@1", "speed-up p50"],
            rows,
        )
    )
    return "\n".join(lines)


#: the faiss rows of index_scale.py (their own file, rendered inside section 3 when present)
FAISS_FILE = "index_scale_faiss.json"
FAISS_TITLE = "3b. Index scale: the faiss backend (nightloc-index --backend faiss)"


def _load(v: Any) -> str:
    return "–" if not v else "/".join(f"{x:.1f}" for x in v[:3])


def section_index_scale_faiss(doc: dict[str, Any]) -> str:
    p = doc["params"]
    res = doc["results"]
    gens = "; ".join(f"n={r['n']:,}: {r.get('generator')}" for r in res)
    lines = [
        f"Descriptors as in section 3 ({gens}). Each index "
        "is trained once on held-out views of places along the route, then filled chunk by chunk "
        f"in parallel shards merged in order ({p.get('build_threads')} cores); recall is "
        f"{p.get('recall')}; latency is {p.get('latency')}. The 1-minute load average at the start "
        "and end of each row shows whether the shared machine was busy (2 cores: > 2 is contention).",
        "",
        "Build and memory (memory = codes + ids + coarse quantizer, what search holds in RAM; the raw "
        "file is memory-mapped for refinement only):",
        "",
    ]
    rows = []
    for r in res:
        for ix in r["indexes"]:
            rows.append(
                [
                    r["n"],
                    str(r["dim"]),
                    ix["factory"],
                    ix.get("train_size"),
                    fmt(ix.get("train_s"), 1),
                    fmt(ix.get("add_s"), 1),
                    fmt(ix.get("add_rate_per_s"), 0),
                    mib(ix.get("memory_bytes")),
                    mib(ix.get("file_bytes")),
                    mib(ix.get("raw_file_bytes")),
                    mib(r.get("rss_delta_bytes")),
                    f"{_load(r.get('loadavg_start'))} -> {_load(r.get('loadavg_end'))}",
                ]
            )
    lines.append(
        table(
            [
                "n",
                "dim",
                "factory",
                "train vectors",
                "train s",
                "add s",
                "adds/s",
                "memory MiB",
                "file MiB",
                "raw file MiB",
                "row RSS growth MiB",
                "load start -> end",
            ],
            rows,
        )
    )
    lines += ["", "Single-query latency (ms, 1 thread) and recall against exact search:", ""]
    rows = []
    for r in res:
        ex = r["exact"]
        note = " (extrap.)" if ex.get("extrapolated_from_rows") else ""
        rows.append(
            [
                r["n"],
                str(r["dim"]),
                "exact" + note,
                "",
                fmt(get(ex, "latency", "p50_ms"), 3),
                fmt(get(ex, "latency", "p95_ms"), 3),
                "1.0",
                "1.0",
                fmt(ex.get("place_recall@1"), 3),
            ]
        )
        for s in r["search"]:
            rows.append(
                [
                    r["n"],
                    str(r["dim"]),
                    s["factory"],
                    s["search"],
                    fmt(get(s, "latency", "p50_ms"), 3),
                    fmt(get(s, "latency", "p95_ms"), 3),
                    fmt(s.get("recall@1"), 4),
                    fmt(s.get("recall@10"), 4),
                    fmt(s.get("place_recall@1"), 3),
                ]
            )
    lines.append(
        table(["n", "dim", "factory", "search", "p50", "p95", "recall@1", "recall@10", "place@1"], rows)
    )
    notes = [doc["merged"]] if doc.get("merged") else []
    for r in res:
        if r.get("command") and r["command"] != doc.get("command"):
            notes.append(f"n={r['n']:,} was measured by `{r['command']}`")
        notes += [f"n={r['n']:,}: {n}" for n in r.get("notes", [])]
    if notes:
        lines += ["", "Notes:", "", *(f"- {n}" for n in notes)]
    return "\n".join(lines)


def section_latency(doc: dict[str, Any]) -> str:
    res = doc["results"]
    p = doc["params"]
    lines = [
        f"Images: {p.get('images')} ({p.get('image_size')}), fed at longest side {p.get('max_side')}; "
        f"{p.get('queries')} queries per configuration, configurations interleaved round-robin. "
        "Stages: decode (OpenCV) -> describe -> search (HNSW) -> pose. Multi-scale = "
        f"scales {p.get('scales')} combined by a GeM power mean.",
        "",
    ]
    rows = []
    for c in res.get("configs", []):
        st = c.get("stages", {})
        rows.append(
            [
                c["arch"],
                c["engine"],
                c["scales"],
                fmt(get(st, "decode", "p50_ms"), 1),
                fmt(get(st, "describe", "p50_ms"), 1),
                fmt(get(st, "search", "p50_ms"), 3),
                fmt(get(c, "total", "p50_ms"), 1),
                fmt(get(c, "total", "p95_ms"), 1),
            ]
        )
    lines.append(
        table(
            [
                "arch",
                "engine",
                "scales",
                "decode p50",
                "describe p50",
                "search p50",
                "total p50 ms",
                "total p95 ms",
            ],
            rows,
        )
    )
    comps = res.get("comparisons", [])
    if comps:
        lines += ["", "Against torch eager (same model, same pixels):", ""]
        rows = [
            [
                c["arch"],
                c["scales"],
                c["engine"],
                fmt(c.get("speedup_p50")),
                fmt(c.get("speedup_p95")),
                fmt(c.get("cosine_mean"), 5),
                fmt(c.get("cosine_min"), 5),
                fmt(c.get("recall1_torch"), 3),
                fmt(c.get("recall1"), 3),
                fmt(c.get("recall1_diff"), 3),
            ]
            for c in comps
        ]
        lines.append(
            table(
                [
                    "arch",
                    "scales",
                    "engine",
                    "speed-up p50",
                    "speed-up p95",
                    "cosine mean",
                    "cosine min",
                    "R@1 torch",
                    "R@1 engine",
                    "R@1 diff",
                ],
                rows,
            )
        )
    return "\n".join(lines)


def section_constant_cost(doc: dict[str, Any]) -> str:
    res = doc["results"]
    p = doc["params"]
    lines = [
        f"Same query stream ({p.get('queries')} queries, condition {p.get('condition')!r}, "
        f"arch {p.get('arch')}, "
        f"longest side {p.get('max_side')}), model directories with 1..N_c bins, interleaved round-robin. "
        "Memory is measured in a fresh process per model directory (RSS after loading and one query).",
        "",
    ]
    rows = []
    base = None
    for c in res.get("conditions", []):
        base = base or get(c, "latency", "p50_ms")
        rows.append(
            [
                c["n_bins"],
                fmt(get(c, "latency", "p50_ms"), 1),
                fmt(get(c, "latency", "p95_ms"), 1),
                fmt(get(c, "latency", "p50_ms", default=math.nan) / base if base else None, 3),
                ", ".join(c.get("sessions_loaded") or []),
                mib(c.get("model_dir_bytes")),
                mib(c.get("loaded_onnx_bytes")),
                mib(c.get("rss_bytes")),
            ]
        )
    lines.append(
        table(
            [
                "N_c bins",
                "p50 ms",
                "p95 ms",
                "p50 / N_c=1",
                "sessions loaded",
                "model dir MiB",
                "loaded ONNX MiB",
                "process RSS MiB",
            ],
            rows,
        )
    )
    for key, r in res.items():
        if key.startswith("ratio_nc") and r is not None:
            lines += [
                "",
                f"**{key} = {fmt(r, 3)}** (p50; goal: within 1.05); p95 ratio {fmt(res.get('ratio_p95'), 3)}",
            ]
    return "\n".join(lines)


def section_index_throughput(doc: dict[str, Any]) -> str:
    res = doc["results"]
    rows = [
        [
            r.get("arch"),
            r.get("precision"),
            r.get("n_images"),
            r.get("image_size"),
            r.get("max_side"),
            fmt(r.get("seconds"), 1),
            fmt(r.get("images_per_s"), 2),
            fmt(r.get("ms_per_image"), 1),
        ]
        for r in res
    ]
    return table(
        ["arch", "precision", "images", "image size", "longest side", "seconds", "images/s", "ms/image"], rows
    )


def section_accuracy(doc: dict[str, Any]) -> str:
    res = doc["results"]
    p = doc["params"]
    lines = [f"Models: {p.get('models_note', '')}", ""]
    rows = [
        [
            r["dataset"],
            r["model"],
            r["engine"],
            r.get("n_queries"),
            fmt(r.get("recall@1"), 3),
            fmt(r.get("recall@5"), 3),
            fmt(r.get("recall@10"), 3),
            r.get("note", ""),
        ]
        for r in res.get("rows", [])
    ]
    lines.append(table(["dataset", "model", "engine", "queries", "R@1", "R@5", "R@10", "note"], rows))
    diffs = res.get("engine_diffs", [])
    if diffs:
        lines += [
            "",
            "Deployment engines against torch (same model): Recall@1 difference and descriptor cosine:",
            "",
        ]
        rows = [
            [
                d["dataset"],
                d["model"],
                d["engine"],
                fmt(d.get("recall1_diff"), 3),
                fmt(d.get("cosine_mean"), 5),
                fmt(d.get("cosine_min"), 5),
            ]
            for d in diffs
        ]
        lines.append(
            table(["dataset", "model", "engine", "R@1 - R@1 torch", "cosine mean", "cosine min"], rows)
        )
    return "\n".join(lines)


def section_footprint(doc: dict[str, Any]) -> str:
    res = doc["results"]
    lines = ["Model directories of 6 bins (each bin's specific blocks distinct), bytes on disk:", ""]
    rows = [
        [
            r["arch"],
            r["n_specific"],
            f"{r['network_bytes'] / 1e6:.1f} MB",
            f"{r['specific_bytes_per_bin'] / 1e6:.2f} MB",
            f"{r['self_contained_bytes'] / 1e6:.1f} MB",
            f"{r['shared_bytes'] / 1e6:.1f} MB",
            f"{r['ratio_self_contained']:.2f} -> {r['ratio_shared']:.2f}",
            fmt(r["goal_ratio"], 2),
        ]
        for r in res["disk"]
    ]
    lines.append(
        table(
            [
                "backbone",
                "N_S",
                "one network",
                "own blocks per bin",
                "self-contained",
                "shared",
                "x one network",
                "goal 1 + N_c x own",
            ],
            rows,
        )  # fmt: skip
    )
    lines += ["", "RSS of a runtime process with k branches loaded (RobotCar query, 1024 px, 3 scales):", ""]
    rows = [
        [
            r["arch"],
            r["n_specific"],
            r["config"],
            r["k"],
            mib(r["rss_bytes"]),
            mib(r["peak_rss_bytes"]),
            fmt(r.get("rss_ratio_to_k1"), 2),
            r["pooled_tensors"],
            fmt(r["first_describes_s"], 1),
        ]
        for r in res["memory"]
    ]
    lines.append(
        table(
            [
                "backbone",
                "N_S",
                "config",
                "k",
                "RSS MiB",
                "peak RSS MiB",
                "RSS / k=1",
                "pooled tensors",
                "first k describes s",
            ],
            rows,
        )  # fmt: skip
    )
    sp = res["speed"]
    lines += [
        "",
        f"Activation memory modes (`NIGHTLOC_ORT_ARENA`), one branch, side by side; numpy float32 GEMM "
        f"{fmt(sp['gemm_gflops'], 1)} GFLOP/s on these cores (the bound for fp32 convolutions):",
        "",
    ]
    rows = []
    for arch, m in sp["models"].items():
        for mode, lat in m["latency_multiscale_1024"].items():
            rows.append(
                [
                    arch,
                    mode,
                    fmt(lat["p50_ms"], 0),
                    fmt(m["p50_vs_session"][mode], 3),
                    mib(m["nightloc_run_peak_rss_bytes"][mode]),
                ]  # fmt: skip
            )
    lines.append(
        table(["backbone", "arena", "p50 ms (3 scales)", "p50 / session", "nightloc-run peak RSS MiB"], rows)
    )
    lines += ["", "One fp32 graph run at 1024x1024 against the GEMM bound:", ""]
    rows = [
        [
            arch,
            fmt(m["single_scale_1024"]["gmac"], 2),
            fmt(m["single_scale_1024"]["seconds"] * 1000, 0),
            fmt(m["single_scale_1024"]["bound_s"] * 1000, 0),
            fmt(m["single_scale_1024"]["gflops"], 1),
            f"{m['single_scale_1024']['fraction_of_gemm']:.0%}",
        ]  # fmt: skip
        for arch, m in sp["models"].items()
    ]
    lines.append(table(["backbone", "GMAC", "ms", "bound ms", "GFLOP/s", "of GEMM"], rows))
    return "\n".join(lines)


def section_int8_recovery(doc: dict[str, Any]) -> str:
    p = doc["params"]
    lines = [
        f"Model: {p.get('model')}; sides {p.get('sides')}; whitened {p.get('whitened')}; "
        f"{p.get('n_queries')} night queries of places {p.get('test_places')} (database places "
        f"{p.get('database_places', p.get('test_places'))}); calibration places "
        f"{p.get('calibration_places')} ({p.get('per_condition')} per condition).",
        "",
    ]
    rows = [
        [
            r["recipe"],
            fmt(r["night->day_left"], 3),
            fmt(r.get("delta_night->day_left"), 3),
            fmt(r["night->day_right"], 3),
            fmt(r.get("delta_night->day_right"), 3),
            fmt(r.get("night_cosine_mean"), 4),
            fmt(r["p50_ms"], 1),
            fmt(r.get("speedup_vs_fp32"), 2),
        ]
        for r in doc["results"]
    ]
    lines.append(
        table(
            [
                "recipe",
                "night->day_left R@1",
                "vs fp32",
                "night->day_right R@1",
                "vs fp32",
                "cosine to fp32",
                "night graph p50 ms",
                "speed-up",
            ],
            rows,
        )  # fmt: skip
    )
    return "\n".join(lines)


def section_int8_float_layers(doc: dict[str, Any]) -> str:
    p = doc["params"]
    lines = [
        f"Model: {p.get('model')} (night graph), {p.get('side')} px single scale; whitened "
        f"{p.get('whitened')}; calibrated on night places {p.get('calibration_places')}, checked "
        f"on night places {p.get('test_places')}.",
        "",
    ]
    rows = [
        [r["fp32_first"], r["bias_correction"], fmt(r["cosine_error"], 5), fmt(r["float_mac_share"], 3),
         fmt(r["quantise_s"], 1)]
        for r in doc["results"]
    ]  # fmt: skip
    headers = ["first Convs in float", "bias correction", "1 - cosine to fp32", "share of MACs in float",
               "quantise s"]  # fmt: skip
    lines.append(table(headers, rows))
    return "\n".join(lines)


def _confusion(conf: dict[str, dict[str, int]]) -> str:
    cols = list(next(iter(conf.values())))
    return table(["true \\ chosen", *cols], [[t, *(row.get(c, 0) for c in cols)] for t, row in conf.items()])


def section_condition_auto(doc: dict[str, Any]) -> str:
    r = doc["results"]
    lines: list[str] = []
    real = r.get("real_day_night")
    if real:
        lines += [
            "Built-in day/night classifier on real images no part of its training saw:",
            "",
            table(
                ["source", "images", "accuracy"],
                [[k, v["n"], fmt(v["accuracy"], 3)] for k, v in real.items()],
            ),
            "",
            _confusion(real["all"]["confusion"]),
            "",
        ]
    own = r.get("real_model_classifier")
    if own:
        rows = [[k, v["n"], fmt(v["accuracy"], 3)] for k, v in own.items() if k != "train_images"]
        lines += [
            f"A model's own classifier (train/classifier.py) trained on Gardens Point places 100..169 "
            f"({own['train_images']} images, bins day = day_left + day_right, night = night_right):",
            "",
            table(["tested on", "images", "accuracy"], rows),
            "",
        ]
    syn = r.get("synthetic_bins")
    if syn:
        lines += [
            f"A model's own classifier, trained on synthetic world seed 0 ({syn['train_images']} images), on "
            f"the {syn['test_queries']} test queries of world seed 1: accuracy {fmt(syn['accuracy'], 3)}",
            "",
            _confusion(syn["confusion"]),
            "",
        ]
    loc = r.get("localization")
    if loc:
        rows = [
            [k, v["n"], *(" / ".join(fmt(x, 1) for x in v.get(c, [])) for c in ("day-all", "night-all"))]
            for k, v in loc["rows"].items()
        ]
        lines += [
            f"nightloc-demo ({loc['demo']}), held-out rear test queries, % at (0.25 m, 2°) / (0.5 m, 5°) "
            "/ (5 m, 10°):",
            "",
            table(["model", "queries", "day-all", "night-all"], rows),
            "",
        ]
    c = r.get("cost")
    if c:
        rows = [[k, fmt(v, 2), fmt(c["fraction_of_describe"].get(k), 4)] for k, v in c["p50_ms"].items()]
        lines += [f"Cost on {c['image']}, {c['reps']} interleaved runs ({c['describe']}):", ""]
        lines += [table(["step", "p50 ms", "fraction of describe"], rows)]
    return "\n".join(lines)


def section_train_speed(doc: dict[str, Any]) -> str:
    """Training step speed: weight layout x forward passes, ms per image side by side."""
    p = doc["params"]
    rows = []
    for name, r in doc["results"].items():
        speed = next(v for k, v in r.items() if k.startswith("speedup_vs_"))
        per = r["per_image"]
        rows.append([name, fmt(per["p50_ms"], 1), fmt(per["p95_ms"], 1), f"{speed:.2f}x"])
    head = (
        f"{p['arch']} N_S={p['n_specific']}, {p['side']} px, {p['batch_tuples']} tuple(s) of "
        f"{p['tuple_images']} images per optimiser step, {p['steps']} steps per way, {p['cores']} cores: "
        "ms per image of forward + backward (p50, p95) and the speed against the first row.\n\n"
    )
    return head + table(["weights, passes", "p50 ms/image", "p95 ms/image", "speed"], rows)


def _round_range(row: dict[str, Any]) -> str:
    """The lowest and highest of a cost row's per-round p50s (one round: its p50)."""
    got = row.get("online_round_p50_ms") or [row["online_ms"]["p50_ms"]]
    return fmt(min(got), 3) if len(got) == 1 else f"{fmt(min(got), 3)}-{fmt(max(got), 3)}"


def _offline_cost(row: dict[str, Any]) -> str:
    """A cost row's offline ms per frame, with the same pass without the hub discount beside
    it (rows stored before that: the smoothing and fallback after the forward pass only)."""
    if "offline_ms_per_frame" not in row:
        return fmt(row["offline_extra_ms_per_frame"], 3) + " (smoothing and fallback only)"
    plain = row.get("offline_plain_ms_per_frame")
    return fmt(row["offline_ms_per_frame"], 3) + ("" if plain is None else f" ({fmt(plain, 3)})")


def section_sequence(doc: dict[str, Any]) -> str:
    """Sequences and rigs: the route matrix on place sets, the synthetic world's routes, cost, sizes."""
    res = doc["results"]
    out = []

    def runs(part: str) -> list[dict[str, Any]]:
        return (res.get(part) or {}).get("runs", [])

    def load_of(run: dict[str, Any]) -> str:
        """The load sentence of a run: its own (stored with it), else the file's when the file's
        command made it, else none (an earlier run merged in, its load not kept)."""
        start, end = run.get("loadavg_start"), run.get("loadavg_end")
        if start is None and run.get("command") == doc.get("command"):
            start, end = (doc.get("machine") or {}).get("loadavg"), doc.get("loadavg_end")
        if not (start and end):
            return ""
        return (
            f" The machine's 1-minute load average was {start[0]:.1f} at the start of the run and "
            f"{end[0]:.1f} at its end, on {(doc.get('machine') or {}).get('logical_cpus', 2)} CPUs"
            + ("; other work was running, so these times are high." if max(start[0], end[0]) > 3 else ".")
        )

    def matrix(rows: list[dict[str, Any]], tol: int) -> str:
        strides = list(dict.fromkeys(r["db_stride"] for r in rows))
        head = ["route"] + [f"every {s}: {m}" for s in strides for m in ("single", "online", "offline")]
        body = []
        for route in dict.fromkeys(r["route"] for r in rows):
            cells: list[Any] = [route]
            for s in strides:
                r = next(x for x in rows if x["route"] == route and x["db_stride"] == s)
                cells += [fmt(r[f"{m}_r1_pm{tol}"], 1) for m in ("single", "online", "offline")]
            body.append(cells)
        return table(head, body)

    def worst(rows: list[dict[str, Any]], tol: int) -> str:
        gaps = [
            (r[f"{m}_r1_pm{tol}"] - r[f"single_r1_pm{tol}"], r["route"], r["db_stride"], m)
            for r in rows
            for m in ("online", "offline")
        ]
        g, route, stride, m = min(gaps)
        return f"lowest against one image: {g:+.1f} points ({route}, database every {stride}, {m})"

    for run in runs("gardens_point"):
        for db in dict.fromkeys(r["db"] for r in run["rows"]):
            mine = [r for r in run["rows"] if r["db"] == db]
            out.append(
                f"Gardens Point night_right -> {db}, {run['model']}: R@1 (%) within ±2 frames, per route "
                f"(queries: {mine[0]['queries']} on the forward walk; the detour's off-map frames are not "
                f"counted); {worst(mine, 2)}. Command: `{run['command']}`\n\n" + matrix(mine, 2)
            )
    for run in runs("cold_start"):
        rows = run["rows"]
        a, b = rows[0]["places"]
        labels = ("forward from the start", "forward from there", "reverse")
        body = [
            [r["db"], r["db_stride"], fmt(r["forward from the start: single"], 1)]
            + [fmt(r[f"{w}: online"], 1) for w in labels]
            for r in rows
        ]
        out.append(
            f"The cold start, Gardens Point night_right, {run['model']}: online R@1 (%) within ±2 frames "
            f"on places {a}..{b} of the walk (single images score the same on each walk), reached by the "
            f"forward walk from the start, by a forward walk that starts at {a}, and by the reverse walk "
            f"(which starts at {b}). Command: `{run['command']}`\n\n"
            + table(
                [
                    "database",
                    "every",
                    "single",
                    "online: forward from the start",
                    "forward from there",
                    "reverse",
                ],
                body,
            )
        )
    for run in runs("nordland"):
        n_lo, n_hi = run.get("places", [1788, 2287])
        out.append(
            f"Nordland winter -> summer, places {n_lo}..{n_hi}, {run['model']}: R@1 (%) within ±2 frames "
            f"(±1 in the JSON), per route; {worst(run['rows'], 2)}. Command: `{run['command']}`\n\n"
            + matrix(run["rows"], 2)
        )
    for run in runs("synthetic"):
        seeds = list(dict.fromkeys(r.get("seed", 0) for r in run["rows"]))
        syn = [r for r in run["rows"] if r.get("seed", 0) == seeds[0]]
        for route in dict.fromkeys(r.get("route", "drive") for r in syn):
            mine = [r for r in syn if r.get("route", "drive") == route]
            rows = [
                [
                    r["queries"],
                    r["variant"],
                    *("/".join(f"{x:.0f}" for x in r[c]) for c in ("left", "rear", "right")),
                ]
                for r in mine
            ]
            counts = ", ".join(f"{r['queries']}: {r['left_n']}" for r in mine if r["variant"] == "single")
            out.append(
                f"Synthetic world (seed {seeds[0]}, `--route {route}`), {run['model']}: % localized at "
                f"(0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°) per camera ({counts} per camera). "
                f"Command: `{run['command']}`\n\n"
                + table(["queries", "variant", "left", "rear", "right"], rows)
            )
        if len(seeds) > 1:
            out.append(_synthetic_seeds(run, seeds))
    for run in runs("cost"):
        c = run["rows"][0]
        rows = [
            [
                f"{r['n']:,}",
                r["graph"],
                r.get("evidence", "lost"),
                fmt(r["online_ms"]["p50_ms"], 3),
                fmt(r["online_ms"]["p95_ms"], 3),
                _round_range(r),
                fmt(get(r, "filter_ms", "p50_ms"), 3),
                _offline_cost(r),
            ]
            for r in c["filter"]
        ]
        out.append(
            f"Cost of the sequence model per query (ms; top-50 candidates; online: the filter and the "
            f"fallback, and the filter's step alone; offline: its forward pass (the hubs read from the "
            f"whole sequence), smoothing and the fallback, per frame, and in brackets the same pass "
            f"without the hub discount, timed beside it; "
            f"p50 and p95 over every round's frames, and the lowest and highest round's p50)."
            f"{load_of(run)} "
            f"Command: `{run['command']}`\n\n"
            + table(
                [
                    "database",
                    "chart",
                    "evidence",
                    "online p50",
                    "online p95",
                    "online p50 per round",
                    "the filter alone, p50",
                    "offline per frame"
                    + (
                        " (without the hub discount)"
                        if "offline_plain_ms_per_frame" in c["filter"][0]
                        else ""
                    ),
                ],
                rows,
            )
        )
    for run in runs("sizes"):
        rows = [
            [
                r["side"],
                r["precision"],
                fmt(r["describe_ms"], 1),
                fmt(r["fps"], 1),
                *(fmt(r[f"{db}_{m}"], 1) for db in ("day_left", "day_right") for m in ("single", "online")),
            ]
            for r in run["rows"]
        ]
        out.append(
            f"Deployment sizes for a stream, {run['model']}: describe time per frame (ms, 2 cores, three "
            f"scales) and Gardens Point R@1 (%) within ±2 frames on the forward walk, database every frame."
            f"{load_of(run)} Command: `{run['command']}`\n\n"
            + table(
                [
                    "side",
                    "precision",
                    "ms/frame",
                    "frames/s",
                    "day_left single",
                    "online",
                    "day_right single",
                    "online",
                ],
                rows,
            )
        )
    return "\n\n".join(out)


def _synthetic_seeds(run: dict[str, Any], seeds: list[Any]) -> str:
    """Each sequence variant against its base (single images; ``--rig`` for the rig's), and the
    rig against single images, summed over the synthetic worlds of every seed and route: queries
    gained (lost) per camera at the three thresholds, and the (seed, route, camera, threshold)
    cells below the base."""
    at = {(r.get("seed", 0), r["route"], r["queries"], r["variant"]): r for r in run["rows"]}
    body = []
    for group in dict.fromkeys(k[2] for k in at):
        for variant in ("online", "offline", "rig", "rig+online", "rig+offline"):
            base = "rig" if variant.startswith("rig+") else "single"
            mine = [(k, r) for k, r in at.items() if k[2] == group and k[3] == variant]
            if not mine:
                continue
            n = sum(r["left_n"] for _, r in mine)
            cells: list[Any] = [f"{group} ({n} per camera)", f"{variant} vs {base}"]
            below = total = 0
            for cam in ("left", "rear", "right"):
                net = [0.0, 0.0, 0.0]
                for k, r in mine:
                    b = at[(k[0], k[1], group, base)]
                    for t in range(3):
                        d = (r[cam][t] - b[cam][t]) * r[f"{cam}_n"] / 100
                        net[t] += d
                        below += d < -1e-6
                        total += 1
                cells.append("/".join(f"{x:+.0f}" for x in net))
            body.append([*cells, f"{below} of {total}"])
    return (
        f"Synthetic worlds of seeds {', '.join(str(x) for x in seeds)}, every route, {run['model']}: "
        "queries a variant localizes more (fewer) than its base at (0.25 m, 2°) / (0.5 m, 5°) / "
        "(5 m, 10°), summed over seeds and routes, and the (seed, route, camera, threshold) cells below "
        f"the base. Command: `{run['command']}`\n\n"
        + table(["queries", "variant", "left", "rear", "right", "cells below"], body)
    )


SECTIONS: dict[str, Callable[[dict[str, Any]], str]] = {
    "condition_auto": section_condition_auto,
    "footprint": section_footprint,
    "int8_float_layers": section_int8_float_layers,
    **{name: section_int8_recovery for name in TITLES if name.startswith("int8_recovery")},
    "index_scale": section_index_scale,
    "latency": section_latency,
    "constant_cost": section_constant_cost,
    "index_throughput": section_index_throughput,
    "accuracy": section_accuracy,
}


def machine_block(m: dict[str, Any]) -> str:
    v = m.get("versions", {})
    th = m.get("threads", {})
    return "\n".join(
        [
            f"- CPU: {m.get('cpu_model')} ({', '.join(m.get('cpu_flags') or [])}); "
            f"{m.get('logical_cpus')} logical "
            f"CPUs, benchmarks pinned to {th.get('cores')} (affinity {th.get('affinity')}, "
            f"{', '.join(f'{k}={val}' for k, val in (th.get('env') or {}).items())})",
            f"- RAM: {m.get('ram_total_gib')} GiB; load average at start {m.get('loadavg')}",
            f"- {m.get('os')}, Python {m.get('python')}; "
            + ", ".join(f"{k} {val}" for k, val in v.items() if val),
            f"- nightloc {m.get('nightloc')} at git {m.get('git')}",
        ]
    )


def _faiss_block(results_dir: Path) -> list[str]:
    """Section 3b from index_scale_faiss.json, or a line saying it is absent."""
    p = results_dir / FAISS_FILE
    out = [f"## {FAISS_TITLE}", ""]
    if not p.is_file():
        return [*out, f"_No faiss rows ({FAISS_FILE}) in this results folder._", ""]
    doc = json.loads(p.read_text(encoding="utf-8"))
    out += [f"Command: `{doc.get('command')}` ({fmt(doc.get('duration_s'), 0)} s)", ""]
    try:
        out += [section_index_scale_faiss(doc), ""]
    except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
        out += [f"_Could not render {FAISS_FILE}: {type(e).__name__}: {e}_", ""]
    return out


def render(results_dir: str | Path, run_info: dict[str, Any] | None = None) -> str:
    """The whole RESULTS.md text from the JSON files in ``results_dir``."""
    results_dir = Path(results_dir)
    docs: dict[str, dict[str, Any]] = {}
    for name, fname in FILES.items():
        p = results_dir / fname
        if p.is_file():
            docs[name] = json.loads(p.read_text(encoding="utf-8"))
    if run_info is None and (results_dir / "run_all.json").is_file():
        run_info = json.loads((results_dir / "run_all.json").read_text(encoding="utf-8"))
    quick = any(get(d, "params", "quick") for d in docs.values())
    out = [
        "# nightloc benchmarks",
        "",
        "Generated by `benchmarks/report.py` from the JSON in "
        f"`{results_dir.as_posix()}`; do not edit by hand. Machines are noisy and shared: compare the "
        "ratios measured side by side in one run, not single absolute times.",
        "",
    ]
    if quick:
        out += [
            "> **Quick mode**: tiny sizes and few queries (a smoke run); the numbers are not the "
            "benchmark. Run without `--quick` for the real tables.",
            "",
        ]
    if run_info:
        out += [
            "Produced by:",
            "",
            "```",
            run_info.get("command", ""),
            "```",
            "",
            f"total {fmt(run_info.get('duration_s'), 0)} s; "
            + "; ".join(
                f"{b['name']}: {'ok' if b.get('rc') == 0 else 'FAILED rc=' + str(b.get('rc'))} "
                f"({fmt(b.get('duration_s'), 0)} s"
                + (f", cpu steal {b['cpu_steal']:.0%}" if b.get("cpu_steal") is not None else "")
                + ")"
                for b in run_info.get("benchmarks", [])
            ),
            "",
        ]
    if docs:
        first = docs[next(iter(docs))]
        out += ["## Machine", "", machine_block(first.get("machine", {})), ""]
    for name in ORDER:
        out += [f"## {TITLES[name]}", ""]
        doc = docs.get(name)
        if doc is None:
            why = ""
            for b in (run_info or {}).get("benchmarks", []):
                if b.get("name") == name and b.get("rc") not in (0, None):
                    why = f" (it failed: {b.get('error') or 'rc=' + str(b.get('rc'))})"
            out += [f"_Not run in this results folder{why}._", ""]
            continue
        out += [f"Command: `{doc.get('command')}` ({fmt(doc.get('duration_s'), 0)} s)", ""]
        try:
            out += [SECTIONS[name](doc), ""]
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
            out += [f"_Could not render {FILES[name]}: {type(e).__name__}: {e}_", ""]
        if name == "index_scale":
            out += _faiss_block(results_dir)
    return portable("\n".join(out).rstrip() + "\n")


# ----------------------------------------------------------------------------- docs/ pages
def section_nordland_finetune(doc: dict[str, Any]) -> str:
    """Nordland winter -> summer Recall@k of the fine-tuning study (``nordland_finetune.json``)."""
    cols = [f"{s}/R@{k}/+-{t}" for s in ("all", "no_tunnel") for t in (1, 2) for k in (1, 5)]
    head = ["model", "whitening"] + [c.replace("no_tunnel", "no tunnels").replace("/", " ") for c in cols]
    rows = []
    for name, res in doc["models"].items():
        for w in ("raw", "whitened"):
            cells = [
                f"{100 * res[w][c][0]:.1f}" + (f" ± {100 * res[w][c][1]:.1f}" if res[w][c][1] else "")
                for c in cols
            ]
            rows.append([name, w == "whitened", *cells])
    d, a = doc["data"], doc["args"]
    return (
        table(head, rows)
        + f"\n\n{d['test_queries']} winter queries against {d['test_places']} summer places (places "
        f"{d['train_places'] + 1}..{d['train_places'] + d['test_places']}), seeds {a['seeds']}, "
        f"{a['epochs']} epochs of {a['tuples']} tuples, lr {a['lr']:g}, {a['max_side']} px; "
        f"{doc['seconds_total'] / 60:.1f} min in all."
    )


def section_footprint_peak(doc: dict[str, Any]) -> str:
    """Peak RSS of ``nightloc-run`` per arena mode (``footprint.py --peak-only``)."""
    modes = ("session", "shared", "none")
    rows = [[arch, *(mib(r[m]) for m in modes)] for arch, r in doc["results"].items()]
    return table(["backbone", *(f"`{m}` peak RSS MiB" for m in modes)], rows)


#: the pair sets of the whitening-from-augmented-pairs study, in table order
_PAIR_SETS = ("base", "+night twins", "+crops", "+both")


def section_gardens_point_whitening_pairs(doc: dict[str, Any]) -> str:
    """Whitening learned on augmented positive pairs (``gardens_point_whitening_pairs.json``)."""
    cols = [f"{w} night->{t}" for w in ("validation", "test") for t in ("day_right", "day_left")]
    rows = []
    for r in doc["runs"]:
        run = Path(r["model"]).parent
        label = f"{run.parent.name}/{run.name}" if run.name.startswith("seed") else run.name
        for name in _PAIR_SETS:
            rows.append([label, f"{name} ({r[name]['pairs']})", *(f"{100 * r[name][c]:.1f}" for c in cols)])
    head = ["model", "pairs", *(c.replace("night->", "") + " R@1" for c in cols)]
    return table(head, rows)


def _gardens_point(doc: dict[str, Any]) -> str:
    from benchmarks.gardens_point import markdown  # imported when asked: it pins the process's cores

    return markdown(doc)


#: generated blocks of docs/*.md beyond RESULTS.md's sections (block name = results file stem)
DOC_SECTIONS: dict[str, Callable[[dict[str, Any]], str]] = {
    "gardens_point": _gardens_point,
    "gardens_point_train512": _gardens_point,
    "gardens_point_whitening_pairs": section_gardens_point_whitening_pairs,
    "nordland_finetune": section_nordland_finetune,
    "footprint_peak": section_footprint_peak,
    "index_scale_faiss": section_index_scale_faiss,
    "sequence": section_sequence,
    "train_speed": section_train_speed,
    "train_speed_362": section_train_speed,
}
#: ``<!-- generated: NAME -->`` ... ``<!-- /generated -->`` in a docs page: NAME's tables
DOC_BLOCK = re.compile(r"(<!-- generated: ([A-Za-z0-9_]+) -->\n)(.*?)(<!-- /generated -->)", re.S)


def doc_renderer(name: str) -> Callable[[dict[str, Any]], str]:
    """The function that renders ``benchmarks/results/<name>.json`` for a docs block."""
    fn = DOC_SECTIONS.get(name) or SECTIONS.get(name)
    if fn is None and name.startswith("int8_recovery"):
        fn = section_int8_recovery  # every int8_recovery* file is a run of int8_recovery.py
    if fn is None:
        known = sorted({*DOC_SECTIONS, *SECTIONS})
        raise ValueError(
            f"no renderer for generated block {name!r} (known: {', '.join(known)}, int8_recovery*)"
        )
    return fn


def doc_block(name: str, results_dir: str | Path) -> str:
    """The text of a docs block: the command and machine of ``<name>.json``, then its tables."""
    fn = doc_renderer(name)
    path = Path(results_dir) / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"{path}: no such results file for generated block {name!r}")
    doc = json.loads(path.read_text(encoding="utf-8"))
    head = [f"Stored results: `benchmarks/results/{name}.json`."]
    if doc.get("command"):
        took = f" ({fmt(doc['duration_s'], 0)} s)" if doc.get("duration_s") else ""
        if _merged(doc):  # parts written by several runs: each table names its own command
            head.append(f"Each table names the command of its run; the last run: `{doc['command']}`{took}.")
        else:
            head.append(f"Command: `{doc['command']}`{took}.")
    m = doc.get("machine") or {}
    if m.get("cpu_model"):
        head.append(f"Machine: {m['cpu_model']}, {m.get('logical_cpus', '?')} logical CPUs.")
    return portable(" ".join(head) + "\n\n" + fn(doc).strip() + "\n")


def _merged(doc: dict[str, Any]) -> bool:
    """Whether a results file's parts carry runs of their own commands (``--merge``)."""
    parts = doc.get("results")
    if not isinstance(parts, dict) or not parts:
        return False
    return all(
        isinstance(v, dict)
        and v.get("runs")
        and all(isinstance(r, dict) and r.get("command") for r in v["runs"])
        for v in parts.values()
    )


def fill_docs(text: str, results_dir: str | Path, where: str = "docs page") -> str:
    """``text`` with every generated block replaced by what the stored results give now."""

    def one(m: re.Match[str]) -> str:
        try:
            return m.group(1) + doc_block(m.group(2), results_dir) + m.group(4)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None

    return DOC_BLOCK.sub(one, text)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--results",
    "results_dir",
    default="benchmarks/results",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Folder with the benchmark JSON files.",
)
@click.option("--out", default="benchmarks/RESULTS.md", show_default=True, type=click.Path(dir_okay=False))
@click.option(
    "--docs",
    "docs_dir",
    type=click.Path(file_okay=False, exists=True),
    help="Instead: refill the generated blocks of every DIR/*.md from the results.",
)
def main(results_dir: str, out: str, docs_dir: str | None) -> None:
    """Write the markdown report of the JSON files in RESULTS_DIR (or refill the docs' tables)."""
    from nightloc.runtime.core import write_text_atomic

    if not Path(results_dir).is_dir():
        raise click.UsageError(f"{results_dir}: no such results folder")
    if docs_dir is None:
        write_text_atomic(out, render(results_dir))
        click.echo(f"wrote {out}")
        return
    pages = {}
    for page in sorted(Path(docs_dir).glob("*.md")):  # every page checked before any is written
        text = page.read_text(encoding="utf-8")
        try:
            pages[page] = (text, fill_docs(text, results_dir, str(page)))
        except ValueError as e:
            raise click.ClickException(str(e)) from None
    for page, (text, new) in pages.items():
        if new != text:
            write_text_atomic(page, new)
            click.echo(f"wrote {page}")


if __name__ == "__main__":
    main()
