"""Gardens Point day/night: do trained condition experts beat the off-the-shelf network at night?

Data: ``../shared/data/gardens-point-100-199`` as shipped (``day_left/``, ``day_right/``,
``night_right/``, same file name = same place; bins night = night_right, day = day_left +
day_right). Train on places 100..169 (the last 20 % of them, 156..169, are the validation
places for early stopping), report places 170..199, which no part of training sees:
night_right queries against a day_right database (light change) and against day_left
(light and viewpoint change), Recall@1/5 within +-2 frames.

Models, each through the exported ONNX graphs (fp32; int8 at the deployed size): the
off-the-shelf ImageNet EfficientNet-Lite0 (GeM p=3, unwhitened, and with whitening learned on
the training places), and models trained with ``nightloc-train``'s recipe at N_S = 0, 1, 2 for
each seed; ablations of N_S=1 without synthetic night and with frozen BatchNorm affine. Every
model is described at each ``--test-sides`` (multi-scale 1, 1/sqrt2, 1/2 of it), its whitening
learned at that side on the training places' positive pairs by the trainer's own procedure
(``Trainer.fit_whitening``: balanced pairs, the configured shrinkage). A transfer test on SPED's
day<->night pairs (no SPED image is trained on) closes the table. Each run that left
epoch 0 is also tested with whitening learned on the validation places, which no tuple is made
of (``heldout_whitening``).

    .venv/bin/python benchmarks/gardens_point.py -o runs/gardens_point     # hours on 2 CPU cores

Finished parts are kept in ``<out>`` and skipped when the command is run again; ``<out>/results.json``
holds every number, the markdown tables are printed at the end (``--report`` prints them only;
``--report --results benchmarks/results/gardens_point.json`` prints the tables of docs/gardens-point.md;
``--from-results benchmarks/results/gardens_point.json --variants V --seeds S`` trains only V x S
and takes every other run from the stored file; ``--resume`` continues interrupted training runs
from their ``train_state.pt``, exactly as if uninterrupted).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

limit_cores_from_argv()

import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Iterable  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402

try:  # noqa: E402
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
import numpy as np  # noqa: E402

from benchmarks.common import DATA, cpu_model, machine_info, portable  # noqa: E402
from nightloc.runtime.core import (  # noqa: E402
    Dataset,
    ImageRecord,
    write_json_atomic,  # noqa: E402
)
from nightloc.runtime.describe import (  # noqa: E402
    BranchSessions,
    load_manifest,
)
from nightloc.runtime.imaging import (  # noqa: E402
    l2n,
    power_mean,
    read_image,  # noqa: E402
    resize_max_side,
    scale_sides,
    to_input,
)
from nightloc.runtime.readers import (  # noqa: E402
    open_dataset,  # noqa: E402
    read_sped_night_pairs,
    sped_day_night,
    sped_night_sides,
)

GP = DATA / "gardens-point-100-199"
SPED = DATA / "sped-thumbs"
TRAIN_PLACES = (0, 70)  # file names Image100..Image169
TEST_PLACES = (70, 100)  # Image170..Image199
TOLERANCE = 2
SCALES = [1.0, 0.7071, 0.5]
TASKS = {"night->day_right": ("night_right", "day_right"), "night->day_left": ("night_right", "day_left")}
BIN_OF = {"day_left": "day", "day_right": "day", "night_right": "night"}


# ----------------------------------------------------------------------------- configuration
def train_config(args: dict[str, Any], ns: int, seed: int, out: Path, **override: Any):
    from nightloc.train.config import TrainConfig

    d = {
        "data": {"val_fraction": 0.2, "val_split": "tail"},
        "model": {
            "arch": "efficientnet_lite0",
            "n_specific": ns,
            "bins": "day-night",
            "max_side": args["train_side"],
        },
        "test": {"max_side": args["deploy_side"], "scales": SCALES, "val_max_side": args["val_side"]},
        "tuples": {
            "n_pos": args["n_pos"],
            "n_neg": args["n_neg"],
            "n_ref_per_epoch": args["tuples"] // 3,
            "n_query_per_epoch": args["tuples"] - args["tuples"] // 3,
        },
        "optim": {
            "lr": args["lr"],
            "epochs": args["epochs"],
            "patience": args["patience"],
            "batch_tuples": 5,
            "seed": seed,
            "device": args["device"],
            "threads": args["threads"],
        },
        "output": {"dir": str(out)},
    }
    cfg = TrainConfig.from_dict(d)
    return cfg.override({**args.get("set", {}), **override})


#: the variants of the stored results that are still runnable; the night adapter, multi-scale
#: training, the whitened loss and the whitening hold-out were measured as no gain and their
#: options removed (their
#: runs stay in benchmarks/results/gardens_point.json, the findings in docs/findings.md)
VARIANTS: dict[str, dict[str, Any]] = {
    "N_S=0": {"ns": 0},
    "N_S=1": {"ns": 1},
    "N_S=2": {"ns": 2},
    "N_S=1 (no synthetic night)": {"ns": 1, "augment.synthetic_night": "off"},
    "N_S=1 (BN affine frozen)": {"ns": 1, "optim.train_bn_affine": False},
    # early stopping with more patience: 4 of the 9 main runs stopped at epoch 3 on epoch 0
    "N_S=1 (patience 6)": {"ns": 1, "optim.patience": 6},
    "N_S=0 (patience 6)": {"ns": 0, "optim.patience": 6},
    # a wider contrastive margin: at epoch 1 the mined negatives sit at the 0.7 margin (d- 0.69-0.70,
    # d+ 0.64) so they exert almost no push, and both distances shrink (d+ 0.30, d- 0.43 by epoch 7)
    "N_S=1 (margin 1.0)": {"ns": 1, "optim.margin": 1.0},
    "N_S=1 (margin 1.2)": {"ns": 1, "optim.margin": 1.2},
    "N_S=0 (margin 1.0)": {"ns": 0, "optim.margin": 1.0},
}


# ----------------------------------------------------------------------------- describing
def describe(
    model_dir: Path, records: list[ImageRecord], side: int, precision: str = "fp32", threads: int = 2
) -> np.ndarray:
    """Unwhitened multi-scale descriptors of ``records`` through the exported graphs, each with
    its condition's branch (:func:`describe_images`)."""
    images = ((read_image(r.path), BIN_OF.get(r.condition, "day")) for r in records)
    return describe_images(model_dir, images, side, precision, threads)


def describe_images(
    model_dir: Path,
    images: Iterable[tuple[np.ndarray, str]],
    side: int,
    precision: str = "fp32",
    threads: int = 2,
) -> np.ndarray:
    """Unwhitened multi-scale descriptors of ``(RGB image, branch)`` items, read one at a time
    (the runtime's recipe: one run per side of scale_sides, power mean of ``pooled`` with the
    GeM p, L2)."""
    m = load_manifest(model_dir)
    sess = BranchSessions(model_dir, m, precision, threads=threads)
    sides = scale_sides(side, m.scales)
    out = []
    try:
        for img, branch in images:
            pooled = [sess.run(branch, to_input(resize_max_side(img, s)), ["pooled"])[0][0] for s in sides]
            out.append(power_mean(pooled, float(m.gem_p)) if len(pooled) > 1 else l2n(pooled[0]))
    finally:
        sess.close()
    return np.asarray(out, dtype=np.float32)


def recalls(q: np.ndarray, d: np.ndarray, qp: np.ndarray, dp: np.ndarray, tol: int) -> dict[str, float]:
    top = np.argsort(-(q @ d.T), axis=1, kind="stable")[:, :5]
    ok = np.abs(dp[top] - qp[:, None]) <= tol
    return {"R@1": float(ok[:, 0].mean()), "R@5": float(ok.any(1).mean())}


class Protocol:
    """The fixed data of the benchmark: training pairs for whitening, test sets, SPED pairs."""

    def __init__(self, args: dict[str, Any]) -> None:
        from nightloc.train.augment import SYNTHETIC_NIGHT
        from nightloc.train.tuples import TupleMiner, split_dataset

        self.args = args
        self.train = open_dataset(GP, places=TRAIN_PLACES, place_tolerance=TOLERANCE)
        test = open_dataset(GP, places=TEST_PLACES, place_tolerance=TOLERANCE)
        self.test = {c: [r for r in test.all_records() if r.condition == c] for c in BIN_OF}
        cfg = train_config(args, 0, 0, Path("unused"))
        split = split_dataset(self.train, cfg.data.val_fraction, cfg.data.val_split, 0, cfg.tuples.neg_min_m)
        miner = TupleMiner(split.train_db, split.train_queries, cfg.tuples, TOLERANCE)
        self.val_miner = TupleMiner(split.val_db, split.val_queries, cfg.tuples, TOLERANCE)
        self.shrinkage = cfg.whitening.shrinkage
        self.pair_records = miner.records
        self.pairs_by_seed: dict[int, list[tuple[int, int]]] = {}
        self._miner, self._n_pairs, self._skip = miner, cfg.whitening.n_pairs, [SYNTHETIC_NIGHT]
        self.sped = self._sped()

    def pairs(self, seed: int, n: int | None = None) -> list[tuple[int, int]]:
        """The positive pairs the trainer learns its whitening on for this seed (``n``: at most
        that many, drawn the same balanced way)."""
        if n is not None:
            rng = np.random.default_rng([seed, 104729])
            return self._miner.pairs(rng, n, exclude_conditions=self._skip)
        if seed not in self.pairs_by_seed:
            rng = np.random.default_rng([seed, 104729])
            self.pairs_by_seed[seed] = self._miner.pairs(rng, self._n_pairs, exclude_conditions=self._skip)
        return self.pairs_by_seed[seed]

    def val_pairs(self) -> list[tuple[int, int]]:
        """Positive pairs of the validation places (156..169: early stopping looks at them, no
        tuple is made of them), for a whitening learned on places the network was not fitted to."""
        rng = np.random.default_rng([0, 104729])
        return self.val_miner.pairs(rng, self._n_pairs, exclude_conditions=self._skip)

    def _sped(self) -> dict[str, Any] | None:
        """SPED day<->night pairs with the condition of each side (query or ref) from the visual labels."""
        if not SPED.is_dir():
            return None
        ds: Dataset = open_dataset(SPED)
        labels = read_sped_night_pairs(SPED)
        night_q = {i for i, c in labels.items() if sped_night_sides(c)[0]}
        night_r = {i for i, c in labels.items() if sped_night_sides(c)[1]}
        dn = {i for i, c in labels.items() if sped_day_night(c)}

        def cond(r: ImageRecord, nights: set[int]) -> ImageRecord:
            return ImageRecord(
                r.name, r.path, "night_right" if r.place in nights else "day_right", "", None, r.place
            )

        return {
            "db": [cond(r, night_r) for r in ds.database],
            "queries": [cond(r, night_q) for r in ds.queries if r.place in dn],
        }


# ----------------------------------------------------------------------------- evaluating
def evaluate(proto: Protocol, model_dir: Path, seed: int, int8: bool, sides: list[int]) -> dict[str, Any]:
    """R@1/5 of every task at every test side, unwhitened ("raw") and whitened ("white"): at
    the deployed side of a trained model its own exported whitening.npz (the deployed
    descriptor), elsewhere (and for the off-the-shelf network) whitening learned at that side
    on the training pairs with the configured shrinkage; shrinkage 0 and 0.1 at the deployed
    side; int8 graphs (with the fp32 whitening) at the deployed side; the SPED transfer."""
    from nightloc.train.whitening import apply_whitening, learn_whitening

    args = proto.args
    imgs, qi, pi = pair_rows(proto.pairs(seed))
    manifest = load_manifest(model_dir)
    own = None
    if manifest.whitening:
        with np.load(model_dir / manifest.whitening["file"]) as z:
            own = {"mean": z["mean"], "proj": z["proj"]}
    places = {c: np.array([r.place for r in recs]) for c, recs in proto.test.items()}
    res: dict[str, Any] = {"sides": {}}
    for side in sides:
        deployed = side == args["deploy_side"]
        th = args["threads"]
        T = describe(model_dir, [proto.pair_records[i] for i in imgs], side, "fp32", th)
        shrinks = [proto.shrinkage, *([0.0, 0.1] if deployed else [])]
        whites = {f"white shrinkage {s}": learn_whitening(T, qi, pi, None, s) for s in shrinks[1:]}
        refit = learn_whitening(T, qi, pi, None, shrinks[0])
        whites["white"] = own if deployed and own is not None else refit
        if deployed and own is not None:
            whites["white refit"] = refit
        for prec in ["fp32", "int8"] if int8 and deployed else ["fp32"]:
            t0 = time.time()
            desc = {c: describe(model_dir, recs, side, prec, th) for c, recs in proto.test.items()}
            row: dict[str, Any] = {"shrinkage": float(refit["shrinkage"])}
            for task, (qc, dc) in TASKS.items():
                row[f"{task}/raw"] = recalls(desc[qc], desc[dc], places[qc], places[dc], TOLERANCE)
                for tag, w in whites.items():
                    q, d = apply_whitening(desc[qc], w), apply_whitening(desc[dc], w)
                    row[f"{task}/{tag}"] = recalls(q, d, places[qc], places[dc], TOLERANCE)
            if proto.sped is not None and deployed:
                sq = describe(model_dir, proto.sped["queries"], args["sped_side"], prec, th)
                sd = describe(model_dir, proto.sped["db"], args["sped_side"], prec, th)
                qp = np.array([r.place for r in proto.sped["queries"]])
                dp = np.array([r.place for r in proto.sped["db"]])
                row["sped day<->night/raw"] = recalls(sq, sd, qp, dp, 0)
            row["seconds"] = time.time() - t0
            res["sides"][f"{side}/{prec}"] = row
            click.echo(f"  {model_dir.parent.name} {side} px {prec}: {_brief(row)}", err=True)
    return res


def pair_rows(pairs: list[tuple[int, int]], images: list[int] | None = None):
    """``(images, anchor rows, positive rows)``: the sorted images of ``pairs`` (or ``images``,
    a superset) and each pair's two rows in that list."""
    imgs = images if images is not None else sorted({i for p in pairs for i in p})
    row = {i: k for k, i in enumerate(imgs)}
    return imgs, np.array([row[a] for a, _ in pairs]), np.array([row[b] for _, b in pairs])


def heldout_whitening(proto: Protocol, model_dir: Path, seed: int) -> dict[str, Any]:
    """Test R@1/5 at the deployed side (fp32) with whitening learned on the validation places'
    pairs (no tuple was made of them) beside whitening learned, the same way, on the training
    places' pairs: does a whitening fitted on the places the network was trained on stop
    matching unseen places?"""
    from nightloc.train.whitening import apply_whitening, learn_whitening

    side, th = proto.args["deploy_side"], proto.args["threads"]
    full, vp = proto.pairs(seed), proto.val_pairs()
    few = proto.pairs(seed, len(vp))
    train_imgs = sorted({i for p in [*full, *few] for i in p})  # each training image described once
    T = describe(model_dir, [proto.pair_records[i] for i in train_imgs], side, "fp32", th)
    vimgs, vq, vpos = pair_rows(vp)
    V = describe(model_dir, [proto.val_miner.records[i] for i in vimgs], side, "fp32", th)
    whites = {
        "training places": learn_whitening(T, *pair_rows(full, train_imgs)[1:], None, proto.shrinkage),
        "training places, as many pairs": learn_whitening(
            T, *pair_rows(few, train_imgs)[1:], None, proto.shrinkage
        ),
        "validation places": learn_whitening(V, vq, vpos, None, proto.shrinkage),
    }
    places = {c: np.array([r.place for r in recs]) for c, recs in proto.test.items()}
    desc = {c: describe(model_dir, recs, side, "fp32", th) for c, recs in proto.test.items()}
    n_pairs = {"training places": len(full), "as many": len(few), "validation places": len(vp)}
    out: dict[str, Any] = {"side": side, "pairs": n_pairs}
    for tag, w in whites.items():
        out[f"{tag}/shrinkage"] = float(w["shrinkage"])
        for task, (qc, dc) in TASKS.items():
            q, d = apply_whitening(desc[qc], w), apply_whitening(desc[dc], w)
            out[f"{task}/{tag}"] = recalls(q, d, places[qc], places[dc], TOLERANCE)
    return out


def _brief(row: dict[str, Any]) -> str:
    keys = [k for k in row if k.endswith("/white") or k.endswith("/raw")]
    return ", ".join(f"{k} {100 * row[k]['R@1']:.0f}" for k in keys)


def robotcar_demo(model_dir: Path, side: int) -> dict[str, Any] | None:
    """The RobotCar night demo (3 night queries, 5 day images): rank of each query's day image,
    night queries through the night branch, day images through the day branch (whitened)."""
    from benchmarks.models import demo

    try:
        d = demo()
    except FileNotFoundError:
        return None
    m = load_manifest(model_dir)
    own = None
    if m.whitening:
        with np.load(model_dir / m.whitening["file"]) as z:
            own = {"mean": z["mean"], "proj": z["proj"]}
    recs = [ImageRecord(p.name, p, "day_right") for p in d.db] + [
        ImageRecord(p.name, p, "night_right") for p in d.queries
    ]
    X = describe(model_dir, recs, side)
    if own is not None:
        from nightloc.train.whitening import apply_whitening

        X = apply_whitening(X, own)
    db, q = X[: len(d.db)], X[len(d.db) :]
    names = [p.name for p in d.db]
    ranks = {}
    for k, qp in enumerate(d.queries):
        order = [names[j] for j in np.argsort(-(q[k] @ db.T))]
        ranks[qp.name] = order.index(d.pairs[qp.name]) + 1
    return {"ranks": ranks, "top1": sum(r == 1 for r in ranks.values())}


# ----------------------------------------------------------------------------- models
def offtheshelf(out: Path, deploy_side: int) -> Path:
    from nightloc.runtime.core import BinTable
    from nightloc.train.checkpoint import save_checkpoint
    from nightloc.train.model import build_model

    bins = BinTable.from_mapping({"day": ["day_left", "day_right"], "night": ["night_right"]})
    model = build_model("efficientnet_lite0", 0, bins, True).eval()
    out.mkdir(parents=True, exist_ok=True)
    return save_checkpoint(out / "model.pt", model, {"max_side": deploy_side, "scales": SCALES})


def calibration_dir(proto: Protocol, out: Path) -> Path:
    """Links to training images of all three conditions in turn, for int8 calibration (the
    first 16 are used: 6 day_left, 5 day_right, 5 night_right)."""
    d = out / "calibration"
    if not d.is_dir():
        d.mkdir(parents=True)
        per = {c: [r for r in proto.train.all_records() if r.condition == c][::7] for c in BIN_OF}
        for k in range(max(len(v) for v in per.values())):
            for j, (c, recs) in enumerate(per.items()):
                if k < len(recs):
                    os.symlink(recs[k].path, d / f"{3 * k + j:03d}_{c}_{recs[k].path.name}")
    return d


def export(ckpt: Path, out: Path, int8: bool, calib: Path) -> Path:
    from nightloc.export.onnx_export import export_model

    if not (out / "manifest.json").is_file():
        export_model(
            ckpt, out, int8=int8, calibration=calib if int8 else None, overwrite=True, max_calibration=16
        )
    return out


def run_model(proto: Protocol, name: str, work: Path, seed: int, int8: bool, train: dict | None) -> dict:
    """Train (unless off-the-shelf), export and evaluate one model; cached in ``work/eval.json``.
    Ablations (names with a bracket) are evaluated at the deployed size in fp32 only."""
    from nightloc.train.checkpoint import read_checkpoint
    from nightloc.train.fit import STATE_NAME, fit

    cache = work / "eval.json"
    if cache.is_file():
        info = json.loads(cache.read_text())
        if "robotcar_demo" not in info:  # added after the first runs: computed from the export
            info["robotcar_demo"] = robotcar_demo(work / "onnx", proto.args["deploy_side"])
            write_json_atomic(cache, info)
        # added later: needs the export (off-the-shelf: remade); a run that kept epoch 0 is the
        # untrained network, which the off-the-shelf row stands for
        if "heldout_whitening" not in info and info.get("kept_epoch") != 0:
            if train is None and not (work / "onnx" / "manifest.json").is_file():
                export(offtheshelf(work, proto.args["deploy_side"]), work / "onnx", False, work)
            if (work / "onnx" / "manifest.json").is_file():
                info["heldout_whitening"] = heldout_whitening(proto, work / "onnx", seed)
                write_json_atomic(cache, info)
        return info
    t0 = time.time()
    info: dict[str, Any] = {"name": name, "seed": seed, "cpu": cpu_model()}
    if train is None:
        ckpt = offtheshelf(work, proto.args["deploy_side"])
    else:
        ns = train.pop("ns")
        cfg = train_config(proto.args, ns, seed, work / "train", **train)
        # --resume: continue an interrupted run from its train_state.pt (exact: randomness is
        # drawn from (seed, epoch)); otherwise any earlier run in the folder is replaced
        resume = bool(proto.args.get("resume")) and (work / "train" / STATE_NAME).is_file()
        ckpt = fit(cfg, resume=resume, dataset=proto.train, overwrite=not resume, show_progress=False)
        log = json.loads((ckpt.parent / "train_log.json").read_text())
        info["history"] = log["history"]
        info["kept_epoch"] = read_checkpoint(ckpt)["config"]["epoch"]
        info["config"] = cfg.to_dict()
    info["train_seconds"] = time.time() - t0
    full = "(" not in name
    int8 = int8 and full
    model_dir = export(ckpt, work / "onnx", int8, calibration_dir(proto, proto.args["out"]))
    sides = proto.args["test_sides"] if full else [proto.args["deploy_side"]]
    info.update(evaluate(proto, model_dir, seed, int8, sides))
    info["int8_cosine"] = {b: br.int8_cosine for b, br in load_manifest(model_dir).branches.items()}
    info["robotcar_demo"] = robotcar_demo(model_dir, proto.args["deploy_side"])
    if info.get("kept_epoch") != 0:
        info["heldout_whitening"] = heldout_whitening(proto, model_dir, seed)
    write_json_atomic(cache, info)
    return info


# ----------------------------------------------------------------------------- report
def aggregate(runs: list[dict]) -> dict[str, dict[str, tuple[float, float | None]]]:
    """{side/prec: {metric: (mean, std)}} over seeds (std None for a single seed)."""
    out: dict[str, dict[str, tuple[float, float | None]]] = {}
    for key in runs[0]["sides"]:
        rows = [r["sides"][key] for r in runs if key in r["sides"]]
        out[key] = {}
        for m, v in rows[0].items():
            if isinstance(v, dict):
                for k in ("R@1", "R@5"):
                    xs = np.array([100 * row[m][k] for row in rows])
                    out[key][f"{m}/{k}"] = (float(xs.mean()), float(xs.std(ddof=1)) if len(xs) > 1 else None)
    return out


def _cell(agg: dict, key: str, metric: str) -> str:
    if key not in agg or metric not in agg[key]:
        return "-"
    m, s = agg[key][metric]
    return f"{m:.1f}" if s is None else f"{m:.1f} ± {s:.1f}"


def markdown(results: dict) -> str:
    args = results["args"]
    dep = f"{args['deploy_side']}/fp32"
    lines = [
        f"Trained at {args['train_side']} px (validation {args['val_side']} px, lr {args['lr']:g}, up to "
        f"{args['epochs']} epochs); deployed size {args['deploy_side']} px, scales 1, 0.7071, 0.5; "
        "R@1 / R@5 in % (mean ± std "
        f"over seeds {', '.join(map(str, args['seeds']))}), places 170..199, +-{TOLERANCE} frames; "
        "whitened = learned on the training places' pairs.",
        "",
        "| model | whitening | night->day_left R@1 | R@5 | night->day_right R@1 | R@5 "
        "| int8 night->day_left R@1 | SPED day<->night R@1 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    seeds_of = {n: ",".join(str(r["seed"]) for r in rs) for n, rs in results["runs"].items()}
    for name, agg in results["aggregate"].items():
        for tag in ("raw", "white"):
            if name != "off-the-shelf" and tag == "raw":
                continue
            cells = [
                _cell(agg, dep, f"night->day_left/{tag}/R@1"),
                _cell(agg, dep, f"night->day_left/{tag}/R@5"),
                _cell(agg, dep, f"night->day_right/{tag}/R@1"),
                _cell(agg, dep, f"night->day_right/{tag}/R@5"),
                _cell(agg, f"{args['deploy_side']}/int8", f"night->day_left/{tag}/R@1"),
                _cell(agg, dep, "sped day<->night/raw/R@1")
                if tag == "raw" or name != "off-the-shelf"
                else "",
            ]
            label = name if name == "off-the-shelf" else f"{name} (seeds {seeds_of[name]})"
            lines.append(f"| {label} | {'yes' if tag == 'white' else 'no'} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Test size (multi-scale, whitened; off-the-shelf unwhitened in brackets), night->day_left R@1:",
        "",
    ]
    sides = args["test_sides"]
    lines += ["| model | " + " | ".join(f"{s} px" for s in sides) + " |", "|---|" + "---|" * len(sides)]
    for name, agg in results["aggregate"].items():
        cells = []
        for s in sides:
            c = _cell(agg, f"{s}/fp32", "night->day_left/white/R@1")
            if name == "off-the-shelf":
                c += f" ({_cell(agg, f'{s}/fp32', 'night->day_left/raw/R@1')})"
            cells.append(c)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Whitening shrinkage at {args['deploy_side']} px, night->day_left R@1 (auto: each model's own "
        "exported whitening; 0 and 0.1: refit on the training places' pairs):",
        "",
    ]
    lines += ["| model | auto (Ledoit-Wolf) | 0 (exact Lw) | 0.1 | none |", "|---|---|---|---|---|"]
    for name, agg in results["aggregate"].items():
        cells = [
            _cell(agg, dep, "night->day_left/white/R@1"),
            _cell(agg, dep, "night->day_left/white shrinkage 0.0/R@1"),
            _cell(agg, dep, "night->day_left/white shrinkage 0.1/R@1"),
            _cell(agg, dep, "night->day_left/raw/R@1"),
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Per run: the epoch kept by validation (places 156..169, epoch 0 = the untrained network), its "
        f"validation R@1, and test night->day_left R@1 at {args['deploy_side']} px (whitened):",
        "",
        "| model | seed | epochs run | kept epoch | val R@1 epoch 0 | val R@1 kept | test R@1 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rs in results["runs"].items():
        for r in rs:
            hist = r.get("history") or []
            if not hist:
                continue
            kept = r["kept_epoch"]
            val = {h["epoch"]: h["val"]["R@1"] for h in hist if "val" in h}
            test = r["sides"][dep]["night->day_left/white"]["R@1"]
            v0, vk = (100 * val.get(e, float("nan")) for e in (0, kept))
            lines.append(
                f"| {name} | {r['seed']} | {hist[-1]['epoch']} | {kept} | {v0:.1f} | {vk:.1f} "
                f"| {100 * test:.1f} |"
            )
    lines += heldout_markdown(results)
    lines.append("")
    spent = sum(
        r.get("train_seconds", 0.0) + sum(v.get("seconds", 0.0) for v in r["sides"].values())
        for rs in results["runs"].values()
        for r in rs
    )
    lines.append(
        f"Training and evaluation {spent / 3600:.1f} h in all (each run's own time, summed) on "
        f"{run_machines(results)} ({results['machine'].get('logical_cpus', '?')} logical CPUs, "
        "1 thread per run)."
    )
    return "\n".join(lines)


def run_machines(results: dict) -> str:
    """The CPUs the runs ran on, with counts (a run without its own ``cpu`` is counted as the
    results file's machine)."""
    default = results["machine"].get("cpu_model", "this machine")
    counts = Counter(r.get("cpu", default) for rs in results["runs"].values() for r in rs)
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{c} ({n} run{'' if n == 1 else 's'})" for c, n in counts.most_common())


def run_dir(out: Path, name: str, seed: int) -> Path:
    """Where one run of a variant and seed lives (``off-the-shelf`` has no seed folder)."""
    if name == "off-the-shelf":
        return out / "offtheshelf"
    return out / re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_") / f"seed{seed}"


def seed_cache(stored: Path, out: Path, rerun: set[tuple[str, int]] = frozenset()) -> int:
    """Write each run of a stored results JSON as its ``eval.json`` in ``out`` where none is there
    yet, except the (variant, seed) runs in ``rerun``; returns how many were written."""
    try:
        runs = json.loads(stored.read_text())["runs"]
        items = [(n, r) for n, rs in runs.items() for r in rs if (n, int(r["seed"])) not in rerun]
        written = 0
        for name, r in items:
            cache = run_dir(out, name, int(r["seed"])) / "eval.json"
            if not cache.is_file():
                cache.parent.mkdir(parents=True, exist_ok=True)
                write_json_atomic(cache, r)
                written += 1
    except (json.JSONDecodeError, AttributeError, KeyError, TypeError, ValueError) as e:
        raise click.ClickException(f"{stored}: not a gardens_point results file ({e!r})") from None
    click.echo(f"{stored}: {written} of {len(items)} runs taken as evaluated", err=True)
    return written


def heldout_markdown(results: dict) -> list[str]:
    """Per run with ``heldout_whitening``: test R@1 with whitening learned on the training places
    (all pairs, and as many pairs as the validation places give) and on the validation places."""
    rows = [(n, r) for n, rs in results["runs"].items() for r in rs if "heldout_whitening" in r]
    if not rows:
        return []
    h0 = rows[0][1]["heldout_whitening"]
    tags = ["training places", "training places, as many pairs", "validation places"]
    head = [
        f"{t} ({h0['pairs'][k]} pairs)"
        for t, k in zip(tags, ["training places", "as many", tags[2]], strict=True)
    ]
    lines = [
        "",
        f"Whitening learned on places the network was not trained on (validation places 156..169) "
        f"against the training places, at {h0['side']} px, test R@1 night->day_left / night->day_right:",
        "",
        "| model | seed | " + " | ".join(head) + " |",
        "|---|---|" + "---|" * len(tags),
    ]
    for name, r in rows:
        h = r["heldout_whitening"]
        cells = [
            " / ".join(
                f"{100 * h[f'{task}/{t}']['R@1']:.1f}" for task in ("night->day_left", "night->day_right")
            )
            for t in tags
        ]
        lines.append(f"| {name} | {r['seed']} | " + " | ".join(cells) + " |")
    return lines


def _setting(text: str) -> tuple[str, Any]:
    """``section.key=value`` with the value read as TOML (numbers, booleans, quoted strings)."""
    key, sep, value = text.partition("=")
    if not sep:
        raise click.BadParameter(f"{text!r}: expected section.key=value")
    try:
        return key.strip(), tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value.strip()


@click.command()
@click.option(
    "-o", "--out", default="runs/gardens_point", show_default=True, type=click.Path(file_okay=False)
)
@click.option("--seeds", default="0,1,2", show_default=True)
@click.option("--variants", "variant_names", default=",".join(VARIANTS), show_default=True)
@click.option("--epochs", default=10, show_default=True)
@click.option("--patience", default=3, show_default=True, help="early stop on the validation places")
@click.option("--lr", default=1e-5, show_default=True)
@click.option("--tuples", default=120, show_default=True, help="anchors per epoch (1/3 day_left references)")
@click.option("--n-pos", "n_pos", default=4, show_default=True)
@click.option("--n-neg", "n_neg", default=4, show_default=True)
@click.option("--train-side", "train_side", default=256, show_default=True)
@click.option(
    "--val-side", "val_side", default=362, show_default=True, help="validation side (early stopping)"
)
@click.option("--deploy-side", "deploy_side", default=1024, show_default=True)
@click.option("--test-sides", "test_sides", default="362,512,724,1024", show_default=True)
@click.option("--sped-side", "sped_side", default=224, show_default=True)
@click.option("--int8/--no-int8", default=True, show_default=True)
@click.option("--device", default="cpu", show_default=True)
@click.option("--threads", default=2, show_default=True)
@click.option("--cores", default=2, show_default=True, help="CPUs to pin to (read before imports)")
@click.option(
    "--set",
    "settings",
    multiple=True,
    help="a training config value for every trained model, e.g. --set optim.margin=1.0 (repeatable)",
)
@click.option(
    "--resume",
    is_flag=True,
    help="continue interrupted training runs in --out from their saved state (same config)",
)
@click.option("--report", is_flag=True, help="print the tables of an earlier run in --out")
@click.option(
    "--results",
    "results_file",
    type=click.Path(dir_okay=False),
    help="with --report: a stored results JSON (default <out>/results.json), e.g. benchmarks/results/",
)
@click.option(
    "--from-results",
    "from_results",
    type=click.Path(dir_okay=False, exists=True),
    help="take the runs of a stored results JSON, but those of --variants x --seeds, as already "
    "evaluated (written as their eval.json in --out when missing): only the runs asked for train",
)
@click.option(
    "--cached-only",
    is_flag=True,
    help="tabulate only the models already evaluated in --out (train nothing new)",
)
def main(**args: Any) -> None:
    """Off-the-shelf vs trained condition experts on Gardens Point night -> day (places 170..199)."""
    out = Path(args["out"])
    results_file = args.pop("results_file")
    if args["report"]:
        stored = Path(results_file) if results_file else out / "results.json"
        if not stored.is_file():
            raise click.ClickException(f"{stored}: no results yet (run without --report first)")
        try:
            click.echo(markdown(json.loads(stored.read_text())))
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise click.ClickException(f"{stored}: not a gardens_point results file ({e!r})") from None
        return
    t_start = time.time()
    args["seeds"] = [int(s) for s in str(args["seeds"]).split(",")]
    args["test_sides"] = [int(s) for s in str(args["test_sides"]).split(",")]
    if args["deploy_side"] not in args["test_sides"]:
        args["test_sides"].append(args["deploy_side"])
    names = [v.strip() for v in args["variant_names"].split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise click.BadParameter(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    args["set"] = dict(_setting(s) for s in args.pop("settings"))
    args["out"] = out
    from_results = args.pop("from_results")
    if from_results:
        seed_cache(Path(from_results), out, {(n, s) for n in names for s in args["seeds"]})
    proto = Protocol(args)
    runs: dict[str, list[dict]] = {
        "off-the-shelf": [
            run_model(proto, "off-the-shelf", run_dir(out, "off-the-shelf", 0), 0, args["int8"], None)
        ]
    }
    for name in names:
        for seed in args["seeds"]:
            work = run_dir(out, name, seed)
            if args["cached_only"] and not (work / "eval.json").is_file():
                click.echo(f"{name}, seed {seed}: not run (--cached-only)", err=True)
                continue
            click.echo(f"{name}, seed {seed}", err=True)
            runs.setdefault(name, []).append(
                run_model(proto, name, work, seed, args["int8"], dict(VARIANTS[name]))
            )
    results = {
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in args.items()},
        "machine": machine_info(),
        "runs": runs,
        "aggregate": {n: aggregate(r) for n, r in runs.items()},
        "seconds": time.time() - t_start,
    }
    write_json_atomic(out / "results.json", portable(results))
    click.echo(markdown(results))


if __name__ == "__main__":
    main()
