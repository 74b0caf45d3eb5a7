"""The model's own condition classifier for ``--condition auto`` (``condition.onnx``).

Features of an image: the first three blocks of a fixed ImageNet EfficientNet-Lite0 at
:data:`SIDE` px (stride 16, mean and std pooled: 224 numbers) and the 60
:func:`~nightloc.runtime.imaging.image_stats.image_stats`; a linear softmax head over the model's bins,
class-balanced, L2-regularised, fitted full-batch (L-BFGS) on the images' condition bins.
Stored in ``model.pt`` as tensors (``classifier``) and exported as one small ONNX graph:
inputs ``image`` (1, 3, H, W) in [0, 1] at ``SIDE`` px and ``stats`` (1, 60), output
``probabilities`` (1, N_c).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click
import numpy as np
import torch
from torch import nn

from nightloc.runtime.cli.common import friendly_errors
from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError, NightlocError, UnknownConditionError
from nightloc.runtime.core.outputs import Output, check_outputs
from nightloc.runtime.core.progress import progress_bar
from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.imaging.image_stats import STATS_VERSION, classifier_inputs
from nightloc.runtime.imaging.images import read_image

from .backbones import efficientnet

SIDE = 128
FILE = "condition.onnx"
#: EfficientNet-Lite0 blocks kept (of 4): stem + stages up to stride 16
BLOCKS = 3


class ConditionFeatures(nn.Module):
    """Fixed ImageNet EfficientNet-Lite0 blocks 0..2; mean and std over H, W of the map."""

    def __init__(self, pretrained: bool = True) -> None:
        super().__init__()
        net = efficientnet.efficientnet_lite0(pretrained)
        self.norm = efficientnet.normalization()
        self.body = nn.Sequential(*net.blocks()[:BLOCKS])
        self.eval()

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        f = self.body(self.norm(image))
        mean = f.mean(dim=(2, 3))
        std = ((f - mean[:, :, None, None]) ** 2).mean(dim=(2, 3)).clamp_min(1e-12).sqrt()
        return torch.cat([mean, std], dim=1)


class ConditionGraph(nn.Module):
    """What ``condition.onnx`` computes: features, standardisation, linear head, softmax."""

    def __init__(self, features: ConditionFeatures, head: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.features = features
        for k in ("mean", "scale", "weight", "bias"):
            self.register_buffer(k, head[k].float())

    def forward(self, image: torch.Tensor, stats: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.features(image), stats], dim=1)
        return torch.softmax(((x - self.mean) / self.scale) @ self.weight.T + self.bias, dim=1)


def image_features(features: ConditionFeatures, img: np.ndarray) -> np.ndarray:
    """The head's input for one RGB uint8 image: network features then image_stats."""
    x, stats = classifier_inputs(img, SIDE)
    with torch.no_grad():
        net = features(torch.from_numpy(x))[0].numpy()
    return np.concatenate([net, stats[0]]).astype(np.float64)


def classify_image(graph: ConditionGraph, img: np.ndarray) -> np.ndarray:
    """Bin probabilities of one RGB uint8 image: what ``condition.onnx`` computes, in torch."""
    x, stats = classifier_inputs(img, SIDE)
    with torch.no_grad():
        return graph(torch.from_numpy(x), torch.from_numpy(stats))[0].numpy()


def labelled_records(
    records: Sequence[ImageRecord], bins: BinTable, per_bin: int, seed: int
) -> tuple[list[ImageRecord], list[int], dict[str, int]]:
    """Up to ``per_bin`` records of each bin (seeded), their bin indices, and the count of
    records left out because their condition is in no bin."""
    by_bin: dict[int, list[ImageRecord]] = {}
    unknown: dict[str, int] = {}
    for r in records:
        try:
            by_bin.setdefault(bins.index_of(r.condition), []).append(r)
        except UnknownConditionError:
            unknown[r.condition] = unknown.get(r.condition, 0) + 1
    if len(by_bin) < 2:
        found = ", ".join(bins.names[i] for i in by_bin) or "none"
        raise NightlocError(
            f"a condition classifier needs images of at least two of the model's bins "
            f"({bins.describe()}); the data has images of: {found}"
        )
    rng = np.random.default_rng(seed)
    chosen: list[ImageRecord] = []
    labels: list[int] = []
    for b in sorted(by_bin):
        recs = by_bin[b]
        keep = sorted(rng.choice(len(recs), min(per_bin, len(recs)), replace=False))
        chosen += [recs[i] for i in keep]
        labels += [b] * len(keep)
    return chosen, labels, unknown


def fit_head(X: np.ndarray, y: np.ndarray, n_classes: int, l2: float = 1e-3) -> dict[str, torch.Tensor]:
    """Class-balanced multinomial logistic regression on standardised features (L-BFGS)."""
    mean, scale = X.mean(0), X.std(0) + 1e-6
    Z = torch.tensor((X - mean) / scale, dtype=torch.float64)
    t = torch.tensor(y)
    counts = np.bincount(y, minlength=n_classes).astype(np.float64)
    cw = torch.tensor(
        np.where(counts > 0, len(y) / (max(1, (counts > 0).sum()) * np.maximum(counts, 1)), 0.0)
    )
    W = torch.zeros(n_classes, Z.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros(n_classes, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([W, b], lr=1.0, max_iter=500, tolerance_grad=1e-9, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        penalty = 0.5 * l2 * ((W * W).sum() + (b * b).sum())
        loss = nn.functional.cross_entropy(Z @ W.T + b, t, weight=cw) + penalty
        loss.backward()
        return loss

    opt.step(closure)
    return {
        "mean": torch.tensor(mean, dtype=torch.float32),
        "scale": torch.tensor(scale, dtype=torch.float32),
        "weight": W.detach().float(),
        "bias": b.detach().float(),
    }


def _predict(head: dict[str, torch.Tensor], X: np.ndarray) -> np.ndarray:
    z = (X - head["mean"].double().numpy()) / head["scale"].double().numpy()
    return np.argmax(z @ head["weight"].double().numpy().T + head["bias"].double().numpy(), axis=1)


def train_classifier(
    records: Sequence[ImageRecord],
    bins: BinTable,
    *,
    per_bin: int = 1000,
    held_out: float = 0.2,
    seed: int = 0,
    l2: float = 1e-3,
    log: Callable[[str], None] = lambda _m: None,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Fit the classifier on ``records`` (their conditions mapped to ``bins``).

    A seeded ``held_out`` fraction of each bin's images measures accuracy (recorded with the
    per-bin confusion matrix); the stored head is then refitted on all of them. Unreadable
    images are skipped with a count. Returns the checkpoint entry (:func:`pack`).
    """
    chosen, labels, unknown = labelled_records(records, bins, per_bin, seed)
    if unknown:
        log(
            f"classifier: left out {sum(unknown.values())} images of conditions in no bin ({sorted(unknown)})"
        )
    features = ConditionFeatures(pretrained=True)
    rows, ys, bad = [], [], 0
    with progress_bar(len(chosen), "condition classifier features", show=show_progress) as bar:
        for r, y in zip(chosen, labels, strict=True):
            try:
                rows.append(image_features(features, read_image(r.path)))
                ys.append(y)
            except (NightlocError, OSError):
                bad += 1
            bar.update(1)
    if bad:
        log(f"classifier: skipped {bad} unreadable images")
    X, y = np.asarray(rows), np.asarray(ys, np.int64)
    rng = np.random.default_rng(seed + 1)
    test = np.zeros(len(y), bool)
    for c in np.unique(y):
        idx = np.flatnonzero(y == c)
        n_test = int(round(held_out * len(idx))) if len(idx) >= 5 else 0
        test[rng.choice(idx, n_test, replace=False)] = True
    info: dict[str, Any] = {
        "images": int(len(y)),
        "per_bin": {bins.names[c]: int((y == c).sum()) for c in np.unique(y)},
    }
    if test.any() and len(np.unique(y[~test])) >= 2:
        pred = _predict(fit_head(X[~test], y[~test], len(bins), l2), X[test])
        conf = np.zeros((len(bins), len(bins)), np.int64)
        for t_, p_ in zip(y[test], pred, strict=True):
            conf[t_, p_] += 1
        info["held_out"] = {
            "images": int(test.sum()),
            "accuracy": round(float(np.mean(pred == y[test])), 4),
            "confusion": conf.tolist(),
        }
        log(f"classifier: held-out accuracy {info['held_out']['accuracy']:.3f} on {int(test.sum())} images")
    head = fit_head(X, y, len(bins), l2)
    return pack(features, head, bins, info)


def pack(
    features: ConditionFeatures, head: dict[str, torch.Tensor], bins: BinTable, info: dict
) -> dict[str, Any]:
    """The ``classifier`` entry of a checkpoint: tensors and a JSON string only."""
    config = {
        "bins": list(bins.names),
        "side": SIDE,
        "stats_version": STATS_VERSION,
        "features": f"efficientnet_lite0 ImageNet blocks 0..{BLOCKS - 1}, mean+std pooled",
        **info,
    }
    return {
        "config": json.dumps(config),
        "head": {k: v.contiguous() for k, v in head.items()},
        "features": {k: v.detach().cpu().contiguous() for k, v in features.state_dict().items()},
    }


def unpack(entry: Any, bins: BinTable, source: object) -> tuple[ConditionGraph, dict[str, Any]]:
    """The graph and config of a checkpoint's ``classifier`` entry, checked against its bins."""
    try:
        config = json.loads(entry["config"])
        features = ConditionFeatures(pretrained=False)
        features.load_state_dict(entry["features"], strict=True)
        graph = ConditionGraph(features, entry["head"]).eval()
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        first = (str(e).splitlines() or [type(e).__name__])[0][:120]
        raise FormatError(source, f"checkpoint's condition classifier is malformed ({first})") from None
    if config.get("bins") != list(bins.names) or graph.weight.shape[0] != len(bins):
        raise FormatError(
            source, f"condition classifier is for bins {config.get('bins')}, the model has {list(bins.names)}"
        )
    return graph, config


@click.command("classifier", context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("checkpoint", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--data",
    "datasets",
    multiple=True,
    required=True,
    help="a dataset the readers accept (repeatable); labels: each image's condition mapped to its bin",
)
@click.option("--kind", default="auto", show_default=True, help="reader kind of every --data")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--per-bin", default=1000, show_default=True, help="training images per bin at most")
@click.option(
    "--held-out", default=0.2, show_default=True, help="fraction of each bin held out to measure it"
)
@click.option("--seed", default=0, show_default=True)
@click.option(
    "--overwrite", is_flag=True, help="replace an existing OUTPUT (CHECKPOINT itself: update it in place)"
)
@click.option("--quiet", is_flag=True, help="no progress bar")
@friendly_errors
def classifier_command(
    checkpoint: Path,
    datasets: tuple[str, ...],
    kind: str,
    output: Path,
    per_bin: int,
    held_out: float,
    seed: int,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Add (or retrain) CHECKPOINT's condition classifier for ``--condition auto``; write -o.

    ``-o`` CHECKPOINT itself updates it in place (with ``--overwrite``, like any existing output).
    """
    from nightloc.runtime.readers import open_dataset

    from .checkpoint import read_checkpoint, replace_classifier

    if per_bin < 2 or not 0.0 <= held_out < 1.0:
        raise NightlocError("--per-bin must be >= 2 and --held-out in [0, 1)")
    in_place = output.resolve() == checkpoint.resolve()  # read whole, then replaced atomically
    inputs = [("--data", d) for d in datasets] + ([] if in_place else [("CHECKPOINT", checkpoint)])
    check_outputs([Output(output, "-o/--output")], inputs, overwrite)  # before any work
    raw = read_checkpoint(checkpoint)
    bins = BinTable.from_dict(raw["config"]["bins"])
    records = [r for d in datasets for r in open_dataset(d, kind=kind).all_records()]
    say = lambda m: click.echo(m, err=True)  # noqa: E731
    entry = train_classifier(
        records, bins, per_bin=per_bin, held_out=held_out, seed=seed, log=say, show_progress=not quiet
    )
    replace_classifier(raw, output, entry)
    info = json.loads(entry["config"])
    acc = info.get("held_out", {}).get("accuracy")
    click.echo(
        f"wrote {output}: condition classifier over {', '.join(bins.names)} on {info['images']} images"
        + (f" (held-out accuracy {acc:.3f})" if acc is not None else "")
    )
