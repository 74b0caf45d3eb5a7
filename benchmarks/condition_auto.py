"""``--condition auto``: how well the condition classifiers choose the branch, and what it costs.

    .venv/bin/python benchmarks/condition_auto.py --json benchmarks/results/condition_auto.json

1. **Real day/night** — the built-in classifier (``runtime/describe/daynight.onnx``) on the real images
   that no part of its training saw (Gardens Point places 170..199, the RobotCar frames, the
   odd-indexed SPED pairs), per source, with the confusion matrix; and a model's own
   classifier trained on Gardens Point places 100..169 alone, on places 170..199 and on the
   RobotCar frames.
2. **Synthetic bins** — a model's own classifier (``train/classifier.py``) trained on the
   images of one synthetic world (seed 0) and scored on the test queries of another (seed 1):
   the per-bin confusion matrix over the paper's six bins.
3. **Localization, auto vs the true condition** — from ``nightloc-demo``'s outputs (``--demo``;
   the demo is run when its ``demo.json`` is missing): the trained N_S=1 model on the held-out
   rear test queries, % at (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°), with each query's condition
   given and with ``--condition auto``.
4. **Cost at 1024 px** — one RobotCar 1024x1024 night query on ``--cores`` cores, interleaved
   side by side: describing it (EfficientNet-Lite0, 1024 px at scales 1, 1/sqrt2, 1/2) and
   classifying it (built-in; the model's own ``condition.onnx``), p50 of ``--reps`` runs.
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
from collections.abc import Sequence  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import DATA, log, machine_info, machine_line, result_doc, summarize, write_result  # noqa: E402
from nightloc.runtime.core import (  # noqa: E402
    BinChoice,
    BinTable,
)
from nightloc.runtime.describe import BuiltinDayNight, load_classifier  # noqa: E402
from nightloc.runtime.imaging import read_image  # noqa: E402


def tally(rows: list[tuple[str, str, str]], classes: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``(source, true class, chosen class)`` rows -> per source, then ``all``: the number of
    images, the accuracy and the confusion matrix (true -> chosen)."""
    out: dict[str, dict[str, Any]] = {}
    for src in [*sorted({r[0] for r in rows}), "all"]:
        conf = {t: dict.fromkeys(classes, 0) for t in classes}
        for s, true, said in rows:
            if src in ("all", s):
                conf[true][said] += 1
        n = sum(sum(c.values()) for c in conf.values())
        out[src] = {"n": n, "accuracy": round(sum(conf[c][c] for c in classes) / n, 4), "confusion": conf}
    return out


def real_day_night() -> dict[str, Any]:
    """The built-in classifier on the held-out real images, per source."""
    from nightloc.train.daynight import collect

    _, held = collect(DATA, None)
    clf = BuiltinDayNight(BinTable.from_mapping({"day": ["day"], "night": ["night"]}))
    rows = [(s, lab, BinChoice(clf.classify(read_image(p))).top) for p, lab, s in held]
    return tally(rows, ("day", "night"))


def synthetic_bins(tmp: Path) -> dict[str, Any]:
    """A classifier trained on world seed 0, confusion per bin on world seed 1's test queries."""
    from nightloc.runtime.readers import open_dataset, split_names
    from nightloc.synth import SynthConfig, synthesize
    from nightloc.train.classifier import classify_image, train_classifier, unpack

    bins = BinTable.paper()
    train = synthesize(tmp / "train", config=SynthConfig(seed=0))
    test = synthesize(tmp / "test", config=SynthConfig(seed=1))
    entry = train_classifier(open_dataset(train).all_records(), bins, per_bin=1000, seed=0)
    graph, info = unpack(entry, bins, "classifier")
    names = split_names(test)["test"]
    queries = [r for r in open_dataset(test).queries if r.name in names]
    said = [bins.names[int(np.argmax(classify_image(graph, read_image(r.path))))] for r in queries]
    rows = [("synthetic", bins.bin_of(r.condition), b) for r, b in zip(queries, said, strict=True)]
    scored = tally(rows, bins.names)["all"]
    return {
        "train_images": info["images"],
        "train_per_bin": info["per_bin"],
        "test_queries": len(queries),
        "accuracy": scored["accuracy"],
        "confusion": scored["confusion"],
    }


def real_model_classifier() -> dict[str, Any]:
    """A model's own classifier on real photos: trained on Gardens Point places 100..169 (bins
    day = day_left + day_right, night = night_right), scored on places 170..199 and on the
    RobotCar frames (another city, camera and season)."""
    from nightloc.runtime.readers import open_dataset
    from nightloc.train.classifier import classify_image, train_classifier, unpack

    bins = BinTable.from_mapping({"day": ["day_left", "day_right"], "night": ["night_right"]})
    recs = open_dataset(DATA / "gardens-point-100-199").all_records()
    train = [r for r in recs if int(Path(r.path).stem.removeprefix("Image")) < 170]
    test = [(r.path, bins.bin_of(r.condition), "gardens-point") for r in recs if r not in train]
    rc = DATA / "robotcar-day-night-unpaired"
    test += [(p, s, "robotcar") for s in ("day", "night") for p in sorted((rc / s).glob("*.jpg"))]
    graph, info = unpack(train_classifier(train, bins, seed=0, show_progress=False), bins, "classifier")
    rows = [
        (src, true, bins.names[int(np.argmax(classify_image(graph, read_image(p))))]) for p, true, src in test
    ]
    return {"train_images": info["images"], **tally(rows, bins.names)}


def localization(demo_dir: Path) -> dict[str, Any]:
    """The demo's trained model with the true condition and with --condition auto."""
    path = demo_dir / "demo.json"
    if not path.is_file():
        from nightloc.train.demo import main as demo_main

        log(f"running nightloc-demo {demo_dir} (no demo.json there)")
        demo_main.main(args=[str(demo_dir)], standalone_mode=False)
    rep = json.loads(path.read_text(encoding="utf-8"))
    rows = {}
    for label in ("off-the-shelf", "trained", "trained, auto"):
        summ = rep[label]["poses"]["summary"]
        rows[label] = {k: summ[k]["localized_pct"] for k in ("day-all", "night-all", "all") if k in summ}
        rows[label]["n"] = summ["all"]["n"]
    return {"demo": str(demo_dir), "rows": rows, "auto_bins": rep.get("auto_bins")}


def cost(tmp: Path, reps: int, demo_dir: Path) -> dict[str, Any]:
    """Describe vs classify one 1024x1024 RobotCar night query, interleaved."""
    from benchmarks.models import export_dir, offtheshelf_checkpoint
    from nightloc.runtime.describe import Describer, load_manifest

    img = read_image(DATA / "robotcar-night-demo" / "query" / "query1.jpg")
    model = export_dir(offtheshelf_checkpoint(tmp / "m.pt", "efficientnet_lite0"), tmp / "onnx")
    describer = Describer(model)
    builtin = BuiltinDayNight(describer.manifest.bin_table)
    own_dir = demo_dir / "train" / "onnx"
    own = load_classifier(own_dir, load_manifest(own_dir)) if (own_dir / "condition.onnx").is_file() else None
    fns = {
        "describe": lambda: describer.describe_bin(img, "night"),
        "built-in": lambda: builtin.classify(img),
    }
    if own is not None:
        fns["model condition.onnx"] = lambda: own.classify(img)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for f in fns.values():
        f()  # warm-up
    for _ in range(reps):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    stats = {k: summarize(v) for k, v in times.items()}
    d = stats["describe"]["p50_ms"]
    return {
        "image": "robotcar-night-demo/query/query1.jpg (1024x1024)",
        "describe": "EfficientNet-Lite0 fp32, 1024 px at scales 1, 0.7071, 0.5",
        "reps": reps,
        "p50_ms": {k: round(s["p50_ms"], 2) for k, s in stats.items()},
        "fraction_of_describe": {k: round(s["p50_ms"] / d, 4) for k, s in stats.items() if k != "describe"},
    }


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None)
@click.option(
    "--demo", "demo_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/demo")
)
@click.option("--reps", default=20, show_default=True, help="timed runs per measurement")
@click.option("--cores", type=int, default=2, show_default=True, help="CPU cores used")
@click.option("--skip", multiple=True, type=click.Choice(["real", "synthetic", "localization", "cost"]))
def main(json_path: Path | None, demo_dir: Path, reps: int, cores: int, skip: tuple[str, ...]) -> None:
    """Condition classifiers: accuracy on real and synthetic images, localization, cost."""
    started = time.time()
    machine = machine_info()
    log(machine_line(machine))
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="nightloc-auto-") as td:
        tmp = Path(td)
        if "real" not in skip:
            results["real_day_night"] = real_day_night()
            acc = {k: v["accuracy"] for k, v in results["real_day_night"].items()}
            log(f"real day/night: {json.dumps(acc)}")
            results["real_model_classifier"] = real_model_classifier()
            acc = {
                k: v["accuracy"] for k, v in results["real_model_classifier"].items() if k != "train_images"
            }
            log(f"model classifier trained on Gardens Point 100..169: {json.dumps(acc)}")
        if "synthetic" not in skip:
            results["synthetic_bins"] = synthetic_bins(tmp / "worlds")
            log(f"synthetic bins: accuracy {results['synthetic_bins']['accuracy']}")
        if "localization" not in skip:
            results["localization"] = localization(demo_dir)
            log(f"localization: {json.dumps(results['localization']['rows'])}")
        if "cost" not in skip:
            results["cost"] = cost(tmp, reps, demo_dir)
            log(f"cost: {json.dumps(results['cost']['p50_ms'])}")
    params = {"reps": reps, "cores": cores, "demo": str(demo_dir), "skip": list(skip), "core_info": CORE_INFO}
    doc = result_doc("condition_auto", params, results, started, machine)
    if json_path is not None:
        write_result(json_path, doc)
        log(f"wrote {json_path}")
    else:
        click.echo(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
