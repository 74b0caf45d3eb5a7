"""Gardens Point: does a whitening learned on more (augmented) positive pairs generalise better?

The learned whitening of ``gardens_point.py`` comes from the positive pairs of 168 training
images (56 places x 3 traversals), so ``S_w`` has rank < 168 in 1,280 dimensions. This adds,
for every training day image, ``--copies`` synthetic-night twins (``train.augment.synthetic_night``,
described with the night branch) and ``--copies`` random crops (70-90 % of each side, day
branch), each paired with its source and with every real image of its place, and learns the
whitening (the trainer's shrinkage) on base / +twins / +crops / +both. R@1 at the deployed size
(fp32) on the validation places 156..169 and on the test places 170..199, night_right ->
day_left and -> day_right, +-2 frames. Models are exported folders of ``gardens_point.py`` runs:

    .venv/bin/python benchmarks/gardens_point_whitening_pairs.py \\
        runs/gardens_point/offtheshelf/onnx runs/gardens_point/N_S_1_patience_6/seed1/onnx \\
        --json benchmarks/results/gardens_point_whitening_pairs.json
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

limit_cores_from_argv()

from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import gardens_point as gp  # noqa: E402
from benchmarks.common import machine_info, portable  # noqa: E402
from nightloc.runtime.images import read_image  # noqa: E402
from nightloc.runtime.io_utils import write_json_atomic  # noqa: E402

#: extra pair sets: which augmented copies join the pairs
SETS = {"base": (), "+night twins": ("night",), "+crops": ("crop",), "+both": ("night", "crop")}


def augmented(model_dir: Path, records: list, copies: int, side: int, seed: int, threads: int):
    """Descriptors of ``copies`` synthetic-night twins (night branch) and crops (day branch) of
    each day record, with the row of the source record and the kind of each copy."""
    from nightloc.train.augment import synthetic_night

    rng = np.random.default_rng([seed, 7])
    src: list[int] = []
    kind: list[str] = []

    def images():
        for j, r in enumerate(records):
            if gp.BIN_OF.get(r.condition) == "night":
                continue
            img = read_image(r.path)
            h, w = img.shape[:2]
            for _ in range(copies):
                yield synthetic_night(img, rng), "night"
                f = rng.uniform(0.7, 0.9)
                ch, cw = int(h * f), int(w * f)
                y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
                yield np.ascontiguousarray(img[y0 : y0 + ch, x0 : x0 + cw]), "day"
                src.extend([j, j])
                kind.extend(["night", "crop"])

    desc = gp.describe_images(model_dir, images(), side, "fp32", threads)
    return desc, np.array(src), np.array(kind)


def extra_pairs(places: np.ndarray, src: np.ndarray, kind: np.ndarray, kinds: tuple, n: int):
    """Pairs (copy row, real row) of each copy of ``kinds`` with every real image of its place
    (its source included); copy rows follow the ``n`` real rows."""
    q, p = [], []
    for k in np.flatnonzero(np.isin(kind, kinds)):
        for t in np.flatnonzero(places == places[src[k]]):
            q.append(n + k)
            p.append(t)
    return np.array(q, np.int64), np.array(p, np.int64)


def run(proto: gp.Protocol, model_dir: Path, seed: int, copies: int) -> dict[str, Any]:
    """R@1 (validation and test places) of each pair set's whitening for one exported model."""
    from nightloc.train.whitening import apply_whitening, learn_whitening

    side, th = proto.args["deploy_side"], proto.args["threads"]
    imgs, qi, pi = gp.pair_rows(proto.pairs(seed))
    records = [proto.pair_records[i] for i in imgs]
    T = gp.describe(model_dir, records, side, "fp32", th)
    A, src, kind = augmented(model_dir, records, copies, side, seed, th)
    X = np.concatenate([T, A])
    places = np.array([r.place for r in records])
    sets = {}  # where: (conditions, places, descriptors)
    for where, recs in [
        ("validation", list(proto.val_miner.records)),
        ("test", [r for group in proto.test.values() for r in group]),
    ]:
        cond, pl = np.array([r.condition for r in recs]), np.array([r.place for r in recs])
        sets[where] = (cond, pl, gp.describe(model_dir, recs, side, "fp32", th))
    out: dict[str, Any] = {"model": str(model_dir), "seed": seed, "side": side, "copies": copies}
    for name, kinds in SETS.items():
        eq, ep = extra_pairs(places, src, kind, kinds, len(T))
        w = learn_whitening(X, np.concatenate([qi, eq]), np.concatenate([pi, ep]), None, proto.shrinkage)
        row: dict[str, Any] = {"pairs": len(qi) + len(eq), "shrinkage": float(w["shrinkage"])}
        for where, (cond, pl, D) in sets.items():
            Dw = apply_whitening(D, w)
            for task, (qc, dc) in gp.TASKS.items():
                qm, dm = cond == qc, cond == dc
                row[f"{where} {task}"] = gp.recalls(Dw[qm], Dw[dm], pl[qm], pl[dm], gp.TOLERANCE)["R@1"]
        out[name] = row
        click.echo(f"  {model_dir}: {name}: {row}", err=True)
    return out


def _label(model: str) -> str:
    """``N_S_1_patience_6/seed1`` for ``runs/gardens_point/N_S_1_patience_6/seed1/onnx``."""
    run = Path(model).parent
    return f"{run.parent.name}/{run.name}" if run.name.startswith("seed") else run.name


def markdown(results: dict) -> str:
    """One row per model and pair set: R@1 in %."""
    cols = [f"{w} {t}" for w in ("validation", "test") for t in gp.TASKS]
    lines = [
        "| model | pairs | " + " | ".join(c.replace("night->", "") + " R@1" for c in cols) + " |",
        "|---|---|" + "---|" * len(cols),
    ]
    for r in results["runs"]:
        for name in SETS:
            row = r[name]
            cells = " | ".join(f"{100 * row[c]:.1f}" for c in cols)
            lines.append(f"| {_label(r['model'])} | {name} ({row['pairs']}) | {cells} |")
    return "\n".join(lines)


@click.command()
@click.argument("models", nargs=-1, required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--seed", default=0, show_default=True, help="seed of the whitening pairs and the copies")
@click.option("--copies", default=2, show_default=True, help="twins and crops per training day image")
@click.option("--deploy-side", "deploy_side", default=1024, show_default=True)
@click.option("--threads", default=1, show_default=True)
@click.option("--cores", default=2, show_default=True, help="CPUs to pin to (read before imports)")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), help="write the results here")
def main(models: tuple[str, ...], seed: int, copies: int, deploy_side: int, threads: int, **kw: Any) -> None:
    """Whitening from more, augmented, positive pairs on Gardens Point (exported MODELS)."""
    args = dict(gp.main.make_context("gardens_point", ["-o", "unused"]).params)
    args.update(seeds=[seed], test_sides=[deploy_side], deploy_side=deploy_side, threads=threads, set={})
    args["out"] = Path("unused")
    proto = gp.Protocol(args)
    results = {
        "machine": machine_info(),
        "runs": [run(proto, Path(m), seed, copies) for m in models],
    }
    if kw["json_out"]:
        write_json_atomic(Path(kw["json_out"]), portable(results))
    click.echo(markdown(results))


if __name__ == "__main__":
    main()
