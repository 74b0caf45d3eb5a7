"""Accuracy on the shared real images: Recall@1/5/10, and torch vs ONNX fp32 vs int8.

Sets (from ../shared/data, never copied):
* Nordland 64x32: summer database, winter queries, on the held-out places (file order >=
  ``--nordland-split``, default 1788, so models trained on places < 1788 never saw them);
  frame tolerance +-1 and +-2; with and without near-black tunnel / blank frames.
* SPED thumbs: database = all ref/, queries = all query/ (606 pairs), and the day<->night
  subset of ``night_pairs_visual.csv`` (query_night_ref_day / query_day_ref_night).
* RobotCar night demo: the 3 night queries against the 5 day images (top-1 = the paired image).

Models: the off-the-shelf ImageNet EfficientNet-Lite0 + GeM always; trained checkpoints by
path: ``--trained-ns0 PATH`` (N_S = 0) and ``--trained PATH`` (N_S >= 1; repeatable). Each
model runs in torch eager and, exported, in onnxruntime fp32 and int8 (the Recall@1 difference
and descriptor cosine to torch are reported). Queries use the branch of their condition:
winter -> ``snow``, SPED queries -> ``overcast-summer`` (night ones -> ``night``), RobotCar
queries -> ``night``; databases -> ``overcast-reference`` (mapped onto each model's bins; for a
model with season bins, ``snow`` -> ``winter`` and the overcast ones -> ``summer``; a condition
the model has no bin for uses its first bin).

    python benchmarks/accuracy.py --json benchmarks/results/accuracy.json \\
        --trained-ns0 runs/ns0/model.pt --trained runs/ns1/model.pt
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import models as bm  # noqa: E402
from benchmarks.common import DATA, log, machine_info, machine_line, result_doc, write_result  # noqa: E402
from nightloc.runtime.core import (  # noqa: E402
    UnknownConditionError,
    write_json_atomic,
)
from nightloc.runtime.describe import MANIFEST_NAME, load_manifest  # noqa: E402
from nightloc.runtime.imaging import read_image  # noqa: E402
from nightloc.runtime.readers import read_sped_night_pairs, sped_day_night, sped_night_sides  # noqa: E402

DARK_MEAN = 12.0  # mean grey level (0..255) under which a Nordland frame counts as tunnel / blank
DB_COND = "overcast-reference"


@dataclass
class EvalSet:
    """Database and queries with place ids; per-query condition; named query subsets."""

    name: str
    db: list[Path]
    db_place: np.ndarray
    queries: list[Path]
    q_place: np.ndarray
    q_cond: list[str]
    max_side: int
    tolerances: tuple[int, ...] = (0,)
    subsets: dict[str, np.ndarray] = field(default_factory=dict)  # name -> query mask
    db_mask: dict[str, np.ndarray] = field(default_factory=dict)  # subset name -> db mask
    notes: dict[str, str] = field(default_factory=dict)


def nordland(split: int, limit: int | None, max_side: int) -> EvalSet:
    root = DATA / "nordland-64x32"
    names = sorted(p.name for p in (root / "summer").glob("*.png"))
    held = [n for i, n in enumerate(names) if i >= split][:limit]
    place = np.array([names.index(n) for n in held])
    db = [root / "summer" / n for n in held]
    q = [root / "winter" / n for n in held if (root / "winter" / n).is_file()]
    qp = np.array([names.index(p.name) for p in q])
    dark_db = np.array([read_image(p).mean() < DARK_MEAN for p in db])
    dark_q = np.array([read_image(p).mean() < DARK_MEAN for p in q])
    dark_place = set(place[dark_db]) | set(qp[dark_q])
    keep_q = np.array([p not in dark_place for p in qp])
    keep_db = np.array([p not in dark_place for p in place])
    note = (
        f"held-out places {split}..{split + len(held) - 1}; {int((~keep_q).sum())} queries at "
        f"tunnel/blank places (mean grey < {DARK_MEAN:g} in either season)"
    )
    return EvalSet(
        "Nordland winter->summer",
        db,
        place,
        q,
        qp,
        ["snow"] * len(q),
        max_side,
        (1, 2),
        {"all": np.ones(len(q), bool), "no tunnels": keep_q},
        {"no tunnels": keep_db},
        {"all": note, "no tunnels": "tunnel/blank places removed from queries and database"},
    )


def sped(max_side: int, limit: int | None) -> EvalSet:
    root = DATA / "sped-thumbs"
    import csv

    with open(root / "ground_truth.csv", encoding="utf-8") as f:
        pairs = [(r["query"], r["ref"]) for r in csv.DictReader(f)]
    cats = read_sped_night_pairs(root)
    refs = sorted((root / "ref").glob("*.png"))
    ref_place = np.array([int(p.stem) for p in refs])
    qs = [(root / q, int(Path(r).stem)) for q, r in pairs]
    dn = {i for i, c in cats.items() if sped_day_night(c)}
    if limit:  # quick: the first pairs plus every day<->night pair, database = their refs only
        qs = [x for i, x in enumerate(qs) if i < limit or x[1] in dn]
        keep = {p for _, p in qs}
        refs = [r for r in refs if int(r.stem) in keep]
        ref_place = np.array([int(p.stem) for p in refs])
    qp = np.array([p for _, p in qs])
    cond = ["night" if sped_night_sides(cats.get(p, ""))[0] else "overcast-summer" for p in qp]
    return EvalSet(
        "SPED",
        refs,
        ref_place,
        [q for q, _ in qs],
        qp,
        cond,
        max_side,
        (0,),
        {"all": np.ones(len(qs), bool), "day<->night": np.array([p in dn for p in qp])},
        {},
        {"all": f"{len(qs)} query/ref pairs", "day<->night": "night_pairs_visual.csv day<->night pairs"},
    )


def robotcar_demo(max_side: int) -> EvalSet:
    d = bm.demo()
    db_place = np.arange(len(d.db))
    names = [p.name for p in d.db]
    qp = np.array([names.index(d.pairs[q.name]) for q in d.queries])
    return EvalSet(
        "RobotCar night demo",
        d.db,
        db_place,
        d.queries,
        qp,
        ["night"] * len(d.queries),
        max_side,
        (0,),
        {"all": np.ones(len(d.queries), bool)},
        {},
        {"all": "3 night queries -> their day image"},
    )


def recalls(qd: np.ndarray, dd: np.ndarray, qp: np.ndarray, dp: np.ndarray, tol: int) -> dict[str, float]:
    s = qd @ dd.T
    order = np.argsort(-s, axis=1)[:, :10]
    ok = np.abs(dp[order] - qp[:, None]) <= tol
    return {f"recall@{k}": float(ok[:, :k].any(1).mean()) for k in (1, 5, 10)}


#: season names of models trained with their own bins (e.g. Nordland's summer | winter)
ALIASES = {"snow": ("winter",), "overcast-reference": ("summer", "day"), "overcast-summer": ("summer", "day")}


def _bin(bins: Any, cond: str) -> str:
    """The model's bin for ``cond``, else for a season alias of it, else its first bin."""
    for name in (cond, *ALIASES.get(cond, ())):
        try:
            return bins.bin_of(name)
        except UnknownConditionError:
            continue
    return bins.names[0]


def _variant(model_dir: Path, dst: Path, max_side: int) -> Path:
    out = bm.with_scales(model_dir, dst, load_manifest(model_dir).scales)
    raw = json.loads((out / MANIFEST_NAME).read_text())
    raw["max_side"] = int(max_side)
    write_json_atomic(out / MANIFEST_NAME, raw)
    return out


def describe_set(es: EvalSet, engines: dict[str, Any], bins: Any) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Descriptors (db, queries) of ``es`` per engine; images decoded once."""
    db_imgs = [read_image(p) for p in es.db]
    q_imgs = [read_image(p) for p in es.queries]
    out = {}
    for name, eng in engines.items():
        t0 = time.perf_counter()
        dbb = _bin(bins, DB_COND)
        dd = np.stack([eng(im, dbb) for im in db_imgs])
        qd = np.stack([eng(im, _bin(bins, c)) for im, c in zip(q_imgs, es.q_cond, strict=True)])
        out[name] = (dd, qd)
        log(f"  {es.name} / {name}: {len(db_imgs) + len(q_imgs)} images in {time.perf_counter() - t0:.0f} s")
    return out


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--quick", is_flag=True, help="Subsampled sets, smaller images, fp32 + int8 of the off-the-shelf model."
)
@click.option(
    "--trained-ns0",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Trained checkpoint with N_S = 0.",
)
@click.option(
    "--trained",
    "trained",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Trained checkpoint(s) with N_S >= 1.",
)
@click.option("--arch", default="efficientnet_lite0", show_default=True, help="Off-the-shelf backbone.")
@click.option("--nordland-split", default=1788, show_default=True, help="First held-out Nordland place.")
@click.option("--nordland-limit", default=None, type=int, help="First N held-out places [all; quick 150].")
@click.option("--small-side", default=None, type=int, help="Longest side for Nordland/SPED [224; quick 96].")
@click.option(
    "--robotcar-side", default=None, type=int, help="Longest side for the RobotCar demo [1024; quick 256]."
)
@click.option(
    "--sped-limit",
    default=None,
    type=int,
    help="First N SPED pairs (+ all day<->night), database = their refs [all; quick 60].",
)
@click.option("--int8/--no-int8", default=True, show_default=True)
@click.option("--cores", default=2, show_default=True)
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None)
def main(
    quick,
    trained_ns0,
    trained,
    arch,
    nordland_split,
    nordland_limit,
    small_side,
    robotcar_side,
    sped_limit,
    int8,
    cores,
    json_out,
) -> None:
    """Recall@1/5/10 of off-the-shelf vs trained models, in torch, ONNX fp32 and ONNX int8."""
    from nightloc.runtime.describe import Describer

    started = time.time()
    machine = machine_info()
    print(machine_line(machine), flush=True)
    small = small_side or (96 if quick else 224)
    rside = robotcar_side or (256 if quick else 1024)
    nlimit = nordland_limit or (150 if quick else None)
    sets = [
        nordland(nordland_split, nlimit, small),
        sped(small, sped_limit or (60 if quick else None)),
        robotcar_demo(rside),
    ]
    rows, diffs = [], []
    with tempfile.TemporaryDirectory(prefix="nightloc-accuracy-") as td:
        work = Path(td)
        sources = [
            (
                f"off-the-shelf ImageNet GeM ({arch})",
                bm.offtheshelf_checkpoint(work / "offtheshelf.pt", arch, 0, max_side=small, scales=[1.0]),
            )
        ]
        if trained_ns0:
            sources.append(("trained N_S=0", Path(trained_ns0)))
        for t in trained:
            sources.append((f"trained {Path(t).parent.name or Path(t).name}", Path(t)))
        for si, (label, ck) in enumerate(sources):
            ck1 = bm.rewrite_checkpoint(ck, work / f"m{si}.pt", max_side=small, scales=[1.0])
            tdesc = bm.TorchDescriber.from_checkpoint(ck1)
            if si > 0:
                label = f"{label} (N_S={tdesc.model.n_specific})"
            log(f"exporting {label}")
            mdir = bm.export_dir(
                ck1, work / f"m{si}", int8=int8, calibration=DATA / "sped-thumbs" / "ref", max_calibration=16
            )
            for es in sets:
                mvar = _variant(mdir, work / f"m{si}_{es.max_side}", es.max_side)
                torch_d = bm.TorchDescriber(tdesc.model, es.max_side, [1.0], tdesc.whitening)
                engines: dict[str, Any] = {"torch": torch_d.describe_bin}
                for prec in ["fp32", "int8"] if int8 else ["fp32"]:
                    engines[f"onnx {prec}"] = Describer(mvar, precision=prec, threads=cores).describe_bin
                descs = describe_set(es, engines, tdesc.model.bins)
                for eng, (dd, qd) in descs.items():
                    for sub, qmask in es.subsets.items():
                        dmask = es.db_mask.get(sub, np.ones(len(es.db), bool))
                        for tol in es.tolerances:
                            r = recalls(qd[qmask], dd[dmask], es.q_place[qmask], es.db_place[dmask], tol)
                            ds = f"{es.name} {sub}" + (f" (+-{tol})" if len(es.tolerances) > 1 or tol else "")
                            rows.append(
                                {
                                    "dataset": ds,
                                    "model": label,
                                    "engine": eng,
                                    "n_queries": int(qmask.sum()),
                                    "n_db": int(dmask.sum()),
                                    "tolerance": tol,
                                    "max_side": es.max_side,
                                    **r,
                                    "note": es.notes.get(sub, ""),
                                }
                            )
                t_all = np.concatenate(descs["torch"])
                for eng in descs:
                    if eng == "torch":
                        continue
                    cos = bm.cosines(np.concatenate(descs[eng]), t_all)
                    base = [
                        x
                        for x in rows
                        if x["model"] == label and x["engine"] == "torch" and x["dataset"].startswith(es.name)
                    ]
                    mine = [
                        x
                        for x in rows
                        if x["model"] == label and x["engine"] == eng and x["dataset"].startswith(es.name)
                    ]
                    for b, m in zip(base, mine, strict=True):
                        diffs.append(
                            {
                                "dataset": m["dataset"],
                                "model": label,
                                "engine": eng,
                                "recall1_diff": m["recall@1"] - b["recall@1"],
                                "cosine_mean": float(cos.mean()),
                                "cosine_min": float(cos.min()),
                            }
                        )
    for r in rows:
        print(
            f"{r['dataset']:<40} {r['model']:<44} {r['engine']:<9} n={r['n_queries']:<5} "
            f"R@1 {r['recall@1']:.3f} R@5 {r['recall@5']:.3f} R@10 {r['recall@10']:.3f}",
            flush=True,
        )
    for d in diffs:
        print(
            f"{d['dataset']:<40} {d['model']:<44} {d['engine']:<9} R@1 diff {d['recall1_diff']:+.3f} "
            f"cosine mean {d['cosine_mean']:.5f} min {d['cosine_min']:.5f}",
            flush=True,
        )
    params = {
        "quick": quick,
        "arch": arch,
        "trained_ns0": trained_ns0,
        "trained": list(trained),
        "nordland_split": nordland_split,
        "nordland_limit": nlimit,
        "small_side": small,
        "robotcar_side": rside,
        "sped_limit": sped_limit or (60 if quick else None),
        "int8": int8,
        "cores": cores,
        "int8_calibration": str(DATA / "sped-thumbs" / "ref") + " (16 images)",
        "models_note": "off-the-shelf = ImageNet EfficientNet-Lite0 + GeM (p=3), no whitening, single scale"
        + (
            "; trained: " + ", ".join([*([trained_ns0] if trained_ns0 else []), *trained])
            if (trained_ns0 or trained)
            else "; no trained checkpoint given (--trained-ns0 / --trained)"
        ),
    }
    if json_out:
        write_result(
            json_out, result_doc("accuracy", params, {"rows": rows, "engine_diffs": diffs}, started, machine)
        )
        log(f"wrote {json_out}")


if __name__ == "__main__":
    main()
