"""int8 on real night images: what each quantisation recipe costs in Recall@1, and its speed.

Gardens Point day/night (``../shared/data/gardens-point-100-199``): int8 graphs are calibrated
on training places 100..169 and tested on places 170..199 (never calibrated on): night_right
queries against day_left and day_right databases, Recall@1 within +-2 frames, next to the
fp32 graphs of the same model. ``--test-from N``: the night queries of every place N..199 not
calibrated on, against the day images of all of them (for a model never trained on them).
Per recipe: calibration set (``mixed`` = every condition in turn for every bin, as
``nightloc-export --calibration FOLDER`` does with a flat folder; ``per-bin`` = each bin's
graph on images of its own conditions), range estimator, layers kept in float, weight
rounding, bias correction. Reported: R@1 (whitened when the model has whitening, else raw),
cosine of int8 to fp32 descriptors on the night queries, p50 of one night-graph run at
``--side`` px (every variant timed round-robin at the end, side by side).

    python benchmarks/int8_recovery.py --json benchmarks/results/int8_recovery.json
    python benchmarks/int8_recovery.py --model runs/gardens_point/N_S_1/seed0/onnx   # a trained model
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

limit_cores_from_argv()

import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import models as bm  # noqa: E402
from benchmarks.common import (  # noqa: E402  # noqa: E402
    DATA,
    cores,
    log,
    machine_info,
    machine_line,
    portable,
    result_doc,
    summarize,
    write_result,
)
from nightloc.export.quantize import Calibration, QuantRecipe, quantize_branch  # noqa: E402
from nightloc.runtime.core import sha256_file, write_json_atomic  # noqa: E402
from nightloc.runtime.describe import (  # noqa: E402
    MANIFEST_NAME,
    BranchSessions,  # noqa: E402
    Describer,  # noqa: E402
    load_manifest,
)
from nightloc.runtime.imaging import (  # noqa: E402
    l2n,
    read_image,  # noqa: E402
    resize_max_side,
    scale_sides,
    to_input,
)

GP = DATA / "gardens-point-100-199"
CONDITIONS = {"day_left": "day", "day_right": "day", "night_right": "night"}
TOLERANCE = 2
RECIPES: list[tuple[str, QuantRecipe]] = [
    ("mixed", QuantRecipe()),
    ("per-bin", QuantRecipe()),
    ("per-bin", QuantRecipe(method="percentile", percentile=99.999)),
    ("per-bin", QuantRecipe(method="entropy")),
    ("per-bin", QuantRecipe(fp32_last=1)),
    ("per-bin", QuantRecipe(fp32_first=1)),
    ("per-bin", QuantRecipe(fp32_depthwise=True)),
    ("per-bin", QuantRecipe(fp32_first=1, fp32_last=1)),
    ("per-bin", QuantRecipe(fp32_last=4)),  # the head conv and the last MBConv block
    ("per-bin", QuantRecipe(fp32_last=16)),  # the whole last block (stride 32: stages 6-7 + head)
    ("per-bin", QuantRecipe(bias_correction="analytic")),
    ("per-bin", QuantRecipe(bias_correction="empirical")),
    ("per-bin", QuantRecipe(weight_rounding="gptq")),
    ("per-bin", QuantRecipe(weight_rounding="gptq", bias_correction="empirical")),
    # the stem and first two MBConv blocks in float (1/8 of EfficientNet-Lite0's MACs): the most
    # sensitive Convs of a trained model, one by one (whitened cosine error on GP night, 512 px)
    ("per-bin", QuantRecipe(fp32_first=6, bias_correction="empirical")),
    ("per-bin", QuantRecipe(fp32_first=6)),
    ("per-bin", QuantRecipe(fp32_first=6, bias_correction="analytic")),
]


def places(lo: int, hi: int, every: int = 1) -> list[int]:
    return list(range(lo, hi, every))


def images(cond: str, place_ids: list[int]) -> list[Path]:
    return [GP / cond / f"Image{p:03d}.jpg" for p in place_ids]


def calibration(paths: list[Path], sides: list[int]) -> Calibration:
    """Every image at every side for calibration; the cosine is measured by this benchmark."""
    c = Calibration()
    for p in paths:
        img = read_image(p)
        c.calibrate.extend(to_input(resize_max_side(img, s)) for s in sides)
    c.held_out = c.calibrate[:1]
    return c


def off_the_shelf(work: Path, side: int) -> Path:
    """EfficientNet-Lite0 (ImageNet) N_S=0 with bins day | night, exported fp32, unwhitened."""
    from nightloc.runtime.core import BinTable

    bins = BinTable.from_mapping({"day": ["overcast-reference"], "night": ["night"]})
    ck = bm.offtheshelf_checkpoint(work / "model.pt", "efficientnet_lite0", 0, bins, side)
    return bm.export_dir(ck, work / "fp32")


def with_int8(fp32_dir: Path, out: Path, calib: dict[str, Calibration], recipe: QuantRecipe) -> Path:
    """A copy of ``fp32_dir`` whose bins have int8 graphs made with ``recipe`` on ``calib[bin]``."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(fp32_dir, out)
    m = load_manifest(out)
    raw = m.to_dict()
    for b, br in m.branches.items():
        name = f"{b}.int8.onnx"
        cos = quantize_branch(out / br.file, out / name, calib[b], recipe)
        raw["branches"][b].update(int8_file=name, int8_sha256=sha256_file(out / name), int8_cosine=cos)
    write_json_atomic(out / MANIFEST_NAME, raw)
    return out


def describe(
    model_dir: Path, paths: list[Path], bin_name: str, precision: str, whiten: bool = True
) -> np.ndarray:
    """The deployed descriptors (the runtime's Describer: multi-scale, whitening) of ``paths``;
    ``whiten=False``: the multi-scale pooled descriptor before the whitening."""
    d = Describer(model_dir, precision=precision, threads=cores())
    if not whiten:
        assert len(d.sides) > 1, "a single-scale graph whitens inside the graph"
        d.whitening = None
    return np.asarray([d.describe_bin(read_image(p), bin_name) for p in paths], np.float32)


def recall1(
    q: np.ndarray, d: np.ndarray, q_places: list[int], d_places: list[int]
) -> tuple[float, np.ndarray]:
    """(Recall@1 within the frame tolerance of the place ids, each query's top-1 database index)."""
    top = np.argmax(q @ d.T, axis=1)
    hit = np.abs(np.asarray(d_places)[top] - np.asarray(q_places)) <= TOLERANCE
    return float(np.mean(hit)), top


def whitening_variant(proj: np.ndarray, variant: str) -> np.ndarray:
    """The model's whitening changed as ``variant`` says (``raw``: none at all, handled by the
    caller): ``kN`` keeps its first N rows;
    ``sA`` shrinks the pair-difference covariance it whitens, ``C = (proj^T proj)^-1``, towards
    its mean eigenvalue by A (``C' = (1 - A) C + A mean(eig C) I``, ``proj' = C'^-1/2``; a
    rotation of the whitened space does not change inner products, so this is the same
    whitening at A = 0)."""
    if variant.startswith("k"):
        return proj[: int(variant[1:])]
    a = float(variant[1:])
    inv_vals, vecs = np.linalg.eigh(proj.astype(np.float64).T @ proj.astype(np.float64))
    lam = 1.0 / np.clip(inv_vals, 1e-30, None)
    lam = (1.0 - a) * lam + a * lam.mean()
    return ((vecs / np.sqrt(lam)) @ vecs.T).astype(np.float32)


def noise_whitening(proj: np.ndarray, noise: np.ndarray, a: float) -> np.ndarray:
    """The whitening relearned with int8's error as part of the positive-pair variation:
    ``proj' = (C + a N)^-1/2`` with ``C = (proj^T proj)^-1`` the pair-difference covariance it
    whitens and ``N`` the second moment of int8-minus-fp32 pooled descriptors (both bins),
    kept in the model's rotation (``proj = R C^-1/2``, ``proj' = R (C + a N)^-1/2``: at a = 0 it
    is ``proj``, so cosines to fp32 stay meaningful)."""
    p = proj.astype(np.float64)
    inv_vals, vecs = np.linalg.eigh(p.T @ p)
    inv_vals = np.clip(inv_vals, 1e-30, None)
    rot = p @ ((vecs / np.sqrt(inv_vals)) @ vecs.T)  # R = proj C^1/2
    vals, vecs = np.linalg.eigh((vecs / inv_vals) @ vecs.T + a * noise)
    vals = np.clip(vals, 1e-12 * vals.max(), None)
    return (rot @ ((vecs / np.sqrt(vals)) @ vecs.T)).astype(np.float32)


def evaluate(
    model_dir: Path,
    precision: str,
    test: list[int],
    database: list[int],
    dims: list[str | None],
    shift: dict[str, np.ndarray] | None = None,
    noise: np.ndarray | None = None,
) -> dict[str, Any]:
    """R@1 and descriptors of the night queries of places ``test`` against the day images of
    places ``database`` for each whitening variant in ``dims``
    (None: the model's own whitening, or none; ``bias``: the model's whitening after
    subtracting ``shift[bin]``, int8's mean offset; ``nA``: :func:`noise_whitening` with
    ``noise`` and A; else see :func:`whitening_variant`), from one pass of multi-scale pooled
    descriptors: the runtime computes ``l2n(proj @ (pooled - mean))``."""
    ids = {"night": test, "day": database}
    pooled = {
        name: describe(model_dir, images(cond, ids[b]), b, precision, whiten=False)
        for name, cond, b in (("night", "night_right", "night"), ("day_left", "day_left", "day"),
                              ("day_right", "day_right", "day"))
    }  # fmt: skip
    m = load_manifest(model_dir)
    white = np.load(model_dir / m.whitening["file"]) if m.whitening else None
    out: dict[Any, Any] = {"night_pooled": pooled["night"]}
    for k in dims:
        if white is None or k == "raw":
            desc = pooled
        elif k == "bias":
            off = shift or {}
            bin_of = {"night": "night", "day_left": "day", "day_right": "day"}
            desc = {
                n: l2n((x - white["mean"] - off.get(bin_of[n], 0.0)) @ white["proj"].T)
                for n, x in pooled.items()
            }
        elif k and k.startswith("n"):
            if noise is None:
                continue
            proj = noise_whitening(white["proj"], noise, float(k[1:]))
            desc = {n: l2n((x - white["mean"]) @ proj.T) for n, x in pooled.items()}
        else:
            proj = whitening_variant(white["proj"], k) if k else white["proj"]
            desc = {n: l2n((x - white["mean"]) @ proj.T) for n, x in pooled.items()}
        res: dict[str, Any] = {"night_desc": desc["night"]}
        for db in ("day_left", "day_right"):
            res[f"night->{db}"], res[f"top_{db}"] = recall1(desc["night"], desc[db], test, database)
        out[k] = res
    return out


def pooled_offsets(
    fp32: dict[str, np.ndarray], model_dir: Path, place_ids: list[int]
) -> dict[str, np.ndarray]:
    """Per bin, the mean of int8 minus fp32 pooled descriptors on images of ``place_ids`` (the
    bin's own conditions; ``fp32`` from :func:`pooled_by_bin` of the fp32 model)."""
    q = pooled_by_bin(model_dir, "int8", place_ids)
    return {b: (q[b] - fp32[b]).mean(axis=0) for b in q}


def pooled_noise(fp32: dict[str, np.ndarray], model_dir: Path, place_ids: list[int]) -> np.ndarray:
    """Second moment of int8 minus fp32 pooled descriptors, summed over the day and night bins
    (a positive pair's two sides come from two branches), on images of ``place_ids``."""
    q = pooled_by_bin(model_dir, "int8", place_ids)
    d = {b: (q[b] - fp32[b]).astype(np.float64) for b in q}
    return sum(x.T @ x / len(x) for x in d.values())


def pooled_by_bin(model_dir: Path, precision: str, place_ids: list[int]) -> dict[str, np.ndarray]:
    out = {}
    for b in ("day", "night"):
        conds = [c for c, bb in CONDITIONS.items() if bb == b]
        out[b] = np.vstack(
            [describe(model_dir, images(c, place_ids), b, precision, whiten=False) for c in conds]
        )
    return out


def _r1(res: dict[str, Any]) -> dict[str, float]:
    return {k: res[k] for k in ("night->day_left", "night->day_right")}


def _versus(res: dict[str, Any], ref: dict[str, Any]) -> dict[str, float]:
    """int8 against fp32 at one whitening: R@1, its change, cosine, top-1 agreement."""
    cos = np.sum(res["night_desc"] * ref["night_desc"], axis=1)
    out: dict[str, float] = {**_r1(res)}
    for db in ("day_left", "day_right"):
        out[f"delta_night->{db}"] = round(res[f"night->{db}"] - ref[f"night->{db}"], 4)
        out[f"top1_as_fp32_{db}"] = round(float(np.mean(res[f"top_{db}"] == ref[f"top_{db}"])), 4)
    out["night_cosine_mean"] = round(float(cos.mean()), 4)
    out["night_cosine_min"] = round(float(cos.min()), 4)
    return out


def graph_p50s(variants: dict[str, tuple[Path, str]], side: int, reps: int) -> dict[str, float]:
    """p50 of one night-graph run at ``side`` px per variant (model dir, precision), measured
    round-robin so machine noise hits every variant alike."""
    x = to_input(resize_max_side(read_image(images("night_right", [170])[0]), side))
    sessions = {}
    for name, (model_dir, precision) in variants.items():
        sessions[name] = BranchSessions(model_dir, load_manifest(model_dir), precision, threads=cores())
        sessions[name].run("night", x, ["descriptor"])
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(reps):
        for name, sess in sessions.items():
            t = time.perf_counter()
            sess.run("night", x, ["descriptor"])
            times[name].append(time.perf_counter() - t)
    return {name: summarize(ts)["p50_ms"] for name, ts in times.items()}


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--model",
    "model_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="an exported fp32 model dir with bins day and night [default: off-the-shelf EfficientNet-Lite0]",
)
@click.option(
    "--side",
    default=640,
    show_default=True,
    help="max side of the off-the-shelf model (scales 1, 0.7071, 0.5)",
)
@click.option("--per-condition", default=8, show_default=True, help="calibration images per GP condition")
@click.option("--only", default=None, help="comma-separated recipe indices to run (0-based)")
@click.option("--reps", default=15, show_default=True, help="timed runs of the night graph per precision")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None)
@click.option("--cores", default=2, show_default=True)
@click.option(
    "--test-from",
    default=170,
    show_default=True,
    help="night queries of places N..199 not calibrated on, against day images of min(N, 170)..199; "
    "below 170 the queries include training places of a trained model (use with the off-the-shelf one)",
)
@click.option(
    "--whiten-dims", default="", help="also score with the whitening's first K rows, K in this list"
)
@click.option(
    "--bias-correction",
    is_flag=True,
    help="also score int8 minus its mean pooled offset to fp32 (per bin, on other training places)",
)
@click.option(
    "--whiten-shrink", default="", help="also score with the whitening shrunk by A, A in this list (0..1)"
)
@click.option(
    "--noise-whitening",
    default="",
    help="also score with the whitening relearned with int8's error covariance x A, A in this list "
    "(error measured on the training places not calibrated on)",
)
def main(model_dir: Path | None, side: int, per_condition: int, only: str | None, reps: int,
         json_path: str | None, cores: int, whiten_dims: str, whiten_shrink: str,
         bias_correction: bool, noise_whitening: str, test_from: int) -> None:  # fmt: skip
    """int8 recipes vs fp32 on Gardens Point night queries (see the module doc)."""
    started = time.time()
    print(f"machine: {machine_line()}", flush=True)
    dims_k = [f"k{int(k)}" for k in whiten_dims.split(",") if k.strip()]
    dims_k += [f"s{float(a):g}" for a in whiten_shrink.split(",") if a.strip()]
    dims_k += [f"n{float(a):g}" for a in noise_whitening.split(",") if a.strip()]
    dims_k += ["raw"]  # the pooled descriptor, unwhitened
    database = places(min(test_from, 170), 200)
    calib_places = places(100, 170, max(1, 70 // per_condition))[:per_condition]
    bias_places = [p for p in places(100, 170) if p not in calib_places][::3][:16]
    noise_places = [p for p in places(100, 170) if p not in calib_places]
    test = [p for p in places(test_from, 200) if p not in calib_places]
    if test_from < 170 and (bias_correction or noise_whitening):
        raise click.UsageError(
            "--test-from below 170 overlaps the places --bias-correction / --noise-whitening use"
        )
    with tempfile.TemporaryDirectory(prefix="nightloc-int8-") as td:
        work = Path(td)
        fp32 = model_dir if model_dir is not None else off_the_shelf(work, side)
        m = load_manifest(fp32)
        sides = scale_sides(m.max_side, m.scales)
        per_bin = {
            b: [p for c, bb in CONDITIONS.items() if bb == b for p in images(c, calib_places)]
            for b in ("day", "night")
        }
        mixed = [p for c in CONDITIONS for p in images(c, calib_places)]
        calib = {
            "mixed": {b: calibration(mixed, sides) for b in ("day", "night")},
            "per-bin": {b: calibration(per_bin[b], sides) for b in ("day", "night")},
        }
        dims: list[str | None] = [None, *dims_k]
        if bias_correction:
            dims.append("bias")
            fp32_bias = pooled_by_bin(fp32, "fp32", bias_places)
        if noise_whitening:
            fp32_noise = pooled_by_bin(fp32, "fp32", noise_places)
        ref = evaluate(fp32, "fp32", test, database, dims)  # ``nA`` is scored per int8 recipe (its own error)
        by_fp32 = {k: _r1(ref[k]) for k in dims[1:] if k in ref}
        rows = [{"recipe": "fp32", **_r1(ref[None]), "by_whiten_dim": by_fp32}]
        variants = {"fp32": (fp32, "fp32")}
        log(f"fp32: {rows[0]}")
        chosen = [int(i) for i in only.split(",")] if only else range(len(RECIPES))
        for i in chosen:
            cal, recipe = RECIPES[i]
            t0 = time.perf_counter()
            d = with_int8(fp32, work / f"int8-{i}", calib[cal], recipe)
            t_q = time.perf_counter() - t0
            shift = pooled_offsets(fp32_bias, d, bias_places) if bias_correction else None
            noise = pooled_noise(fp32_noise, d, noise_places) if noise_whitening else None
            res = evaluate(d, "int8", test, database, dims, shift, noise)
            cos_pooled = np.sum(res["night_pooled"] * ref["night_pooled"], axis=1)
            row = {
                "recipe": f"{cal} {recipe.name()}",
                "calibration": cal,
                **_versus(res[None], ref[None]),
                "night_cosine_pooled_mean": round(float(cos_pooled.mean()), 4),
                # nA against fp32 as deployed (its own whitening): nA exists for int8 only
                "by_whiten_dim": {k: _versus(res[k], ref.get(k, ref[None])) for k in dims[1:] if k in res},
                "quantise_s": round(t_q, 1),
                "excluded_nodes": len(recipe.excluded(d / "night.onnx")),
            }
            same = (row["top1_as_fp32_day_left"], row["top1_as_fp32_day_right"])
            by = row["by_whiten_dim"]
            log(
                f"{row['recipe']}: night->day_left {row['night->day_left']:.3f} "
                f"({row['delta_night->day_left']:+.3f}), "
                f"night->day_right {row['night->day_right']:.3f} ({row['delta_night->day_right']:+.3f}), "
                f"cosine {row['night_cosine_mean']:.4f} (pooled {row['night_cosine_pooled_mean']:.4f}), "
                f"top-1 as fp32 {same[0]:.3f} / {same[1]:.3f}; by whitening dim "
                + json.dumps({k: [v["night->day_left"], v["night->day_right"]] for k, v in by.items()})
            )  # fmt: skip
            rows.append(row)
            variants[row["recipe"]] = (d, "int8")
        p50 = graph_p50s(variants, m.max_side, reps)
        for row in rows:
            row["p50_ms"] = p50[row["recipe"]]
            row["speedup_vs_fp32"] = round(p50["fp32"] / p50[row["recipe"]], 3)
        log("p50 of the night graph: " + ", ".join(f"{k} {v:.1f} ms" for k, v in p50.items()))
    params = {
        "model": portable(str(model_dir))
        if model_dir
        else f"off-the-shelf efficientnet_lite0 N_S=0 {side} px",
        "sides": sides,
        "whitened": bool(m.whitening),
        "test_places": [test[0], test[-1]],
        "database_places": [database[0], database[-1]],
        "calibration_places": calib_places,
        "per_condition": per_condition,
        "n_queries": len(test),
        "whitening_variants": dims_k + (["bias"] if bias_correction else []),
        "bias_places": bias_places if bias_correction else None,
        "noise_places": noise_places if noise_whitening else None,
    }
    if json_path:
        write_result(json_path, result_doc("int8_recovery", params, rows, started, machine_info()))
        print(f"wrote {json_path}")


if __name__ == "__main__":
    main()
