"""``nightloc-train daynight``: train the runtime's built-in day/night classifier.

An ensemble of five small MLPs (60-8-1, class-balanced, full-batch Adam, seeds 0..4) over
:func:`nightloc.runtime.condition.image_stats`, trained on every labelled day and night image
at hand and checked on real images that no part of training saw:

* train: Gardens Point places 100..169 (day_left, day_right = day; night_right = night), the
  SPED pairs whose day/night sides are labelled with an even index, 400 Nordland frames
  (summer and winter: grey day images), and a synthetic world (night and night-rain = night,
  the other conditions = day);
* held out: Gardens Point places 170..199, the RobotCar frames (robotcar-day-night-unpaired,
  robotcar-night-demo), the labelled SPED pairs with an odd index.

Writes ``runtime/daynight.json`` (or ``-o``) with the weights, the feature version, what it
was trained on and its held-out accuracy per source. Deterministic.
"""

from __future__ import annotations

import csv
import os
import tempfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import click
import numpy as np

from nightloc.runtime.cli_common import friendly_errors
from nightloc.runtime.condition import BUILTIN_FILE, NightHead, write_builtin
from nightloc.runtime.errors import NightlocError
from nightloc.runtime.image_stats import image_stats
from nightloc.runtime.images import list_images, read_image
from nightloc.runtime.progress import progress_bar

DEFAULT_DATA = Path(
    os.environ.get("NIGHTLOC_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)
NIGHT_WORDS = ("night",)

Sample = tuple[Path, str, str]  # path, "day" | "night", source


def _gardens_point(root: Path) -> Iterator[tuple[Sample, bool]]:
    gp = root / "gardens-point-100-199"
    for folder in ("day_left", "day_right", "night_right"):
        for p in sorted((gp / folder).glob("Image*.jpg")):
            place = int(p.stem.removeprefix("Image"))
            label = "night" if "night" in folder else "day"
            yield (p, label, "gardens-point"), place >= 170


def _robotcar(root: Path) -> Iterator[tuple[Sample, bool]]:
    for sub, label in (("day", "day"), ("night", "night")):
        for p in list_images(root / "robotcar-day-night-unpaired" / sub):
            yield (p, label, "robotcar"), True
    demo = root / "robotcar-night-demo"
    for sub, label in (("db", "day"), ("query", "night")):
        for p in list_images(demo / sub):
            yield (p, label, "robotcar"), True


def _sped(root: Path) -> Iterator[tuple[Sample, bool]]:
    sped = root / "sped-thumbs"
    path = sped / "night_pairs_visual.csv"
    with open(path, encoding="utf-8") as f:
        for row in csv.DictReader(f):
            i, cat = int(row["index"]), row["category"]
            q = "night" if cat.startswith("query_night") else "day"
            r = "night" if cat.endswith("ref_night") else "day"
            for sub, label in (("query", q), ("ref", r)):
                p = sped / sub / f"{i:04d}.png"
                if p.is_file():
                    yield (p, label, "sped"), i % 2 == 1


def _nordland(root: Path, n: int = 400) -> Iterator[tuple[Sample, bool]]:
    files = []
    for season in ("summer", "winter"):
        files += list_images(root / "nordland-64x32" / season)
    rng = np.random.default_rng(7)
    for k in sorted(rng.choice(len(files), min(n, len(files)), replace=False)):
        yield (files[k], "day", "nordland"), False


def _synthetic(world: Path) -> Iterator[tuple[Sample, bool]]:
    for p in sorted((world / "images").glob("*/*/*.jpg")):
        cond = p.parts[-3]
        yield (p, "night" if any(w in cond for w in NIGHT_WORDS) else "day", "synthetic"), False


def collect(root: Path, world: Path | None) -> tuple[list[Sample], list[Sample]]:
    """(training samples, held-out samples) of the sets found under ``root``."""
    train: list[Sample] = []
    held: list[Sample] = []
    sources = [_gardens_point, _robotcar, _sped, _nordland]
    for source in sources:
        try:
            for sample, is_held in source(root):
                (held if is_held else train).append(sample)
        except (FileNotFoundError, NotADirectoryError, NightlocError):
            click.echo(f"note: {source.__name__.strip('_')} data not found under {root}; left out", err=True)
    if world is not None:
        train += [s for s, _ in _synthetic(world)]
    if not train or not held:
        raise NightlocError(f"{root}: no labelled day/night images found (set --data)")
    return train, held


def features(samples: list[Sample], label: str) -> np.ndarray:
    out = []
    with progress_bar(len(samples), label) as bar:
        for p, _, _ in samples:
            out.append(image_stats(read_image(p)))
            bar.update(1)
    return np.asarray(out, np.float64)


def _fit_mlp(Z: np.ndarray, y: np.ndarray, sw: np.ndarray, hidden: int, l2: float, steps: int, seed: int):
    """One MLP f -> hidden -> 1 on standardised features: full-batch Adam on weighted BCE + L2."""
    rng = np.random.default_rng(seed)
    n, f = Z.shape
    P = {
        "W1": rng.standard_normal((hidden, f)) / np.sqrt(f),
        "b1": np.zeros(hidden),
        "w2": rng.standard_normal(hidden) / np.sqrt(hidden),
        "b2": np.zeros(1),
    }
    m1 = {k: np.zeros_like(v) for k, v in P.items()}
    m2 = {k: np.zeros_like(v) for k, v in P.items()}
    for t in range(1, steps + 1):
        H = Z @ P["W1"].T + P["b1"]
        A = np.maximum(H, 0.0)
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ P["w2"] + P["b2"][0], -50, 50)))
        go = sw * (p - y) / n
        gA = np.outer(go, P["w2"]) * (H > 0)
        G = {"W1": gA.T @ Z, "b1": gA.sum(0), "w2": A.T @ go, "b2": np.array([go.sum()])}
        for k in P:
            g = G[k] + l2 * P[k]
            m1[k] = 0.9 * m1[k] + 0.1 * g
            m2[k] = 0.999 * m2[k] + 0.001 * g * g
            P[k] -= 1e-2 * (m1[k] / (1 - 0.9**t)) / (np.sqrt(m2[k] / (1 - 0.999**t)) + 1e-8)
    return P


def fit_night_head(
    X: np.ndarray, y: np.ndarray, hidden: int = 8, l2: float = 1e-2, members: int = 5, steps: int = 500
) -> NightHead:
    """An ensemble of ``members`` small MLPs (seeds 0..members-1), class-balanced; y = 1 for night.
    Returned as stored (rounded), so what is measured is what ships."""
    mean, scale = X.mean(0), X.std(0) + 1e-6
    Z = (X - mean) / scale
    sw = np.where(y == 1, 0.5 / max(1, y.sum()), 0.5 / max(1, (1 - y).sum())) * len(y)
    nets = [_fit_mlp(Z, y, sw, hidden, l2, steps, seed) for seed in range(members)]
    head = NightHead(
        mean,
        scale,
        np.stack([p["W1"] for p in nets]),
        np.stack([p["b1"] for p in nets]),
        np.stack([p["w2"] for p in nets]),
        np.array([p["b2"][0] for p in nets]),
    )
    return NightHead.from_json(head.to_json())


def accuracy_by_source(head: NightHead, X: np.ndarray, samples: list[Sample]) -> dict[str, dict]:
    pred = np.array(["night" if head.night_probability(x) > 0.5 else "day" for x in X])
    out: dict[str, dict] = {}
    for src in sorted({s for _, _, s in samples}) + ["all"]:
        idx = [i for i, (_, _, s) in enumerate(samples) if src in ("all", s)]
        labels = np.array([samples[i][1] for i in idx])
        ok = pred[idx] == labels
        out[src] = {
            "n": len(idx),
            "accuracy": round(float(ok.mean()), 4),
            "day": round(float(ok[labels == "day"].mean()), 4) if (labels == "day").any() else None,
            "night": round(float(ok[labels == "night"].mean()), 4) if (labels == "night").any() else None,
        }
    return out


@click.command("daynight", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--data", "data_root", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATA)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=BUILTIN_FILE)
@click.option("--l2", default=1e-2, show_default=True, help="L2 penalty on the weights")
@click.option("--hidden", default=8, show_default=True, help="hidden units of each MLP")
@click.option("--members", default=5, show_default=True, help="MLPs in the ensemble (seeds 0..N-1)")
@friendly_errors
def daynight_command(data_root: Path, output: Path, l2: float, hidden: int, members: int) -> None:
    """Train the runtime's built-in day/night classifier (numpy; no GPU, about a minute)."""
    from nightloc.runtime.synth import SynthConfig, synthesize

    with tempfile.TemporaryDirectory(prefix="nightloc-daynight-") as td:
        world = synthesize(
            Path(td) / "world", config=SynthConfig(seed=5, image_size=160, n_reference=30, n_queries=12)
        )
        train, held = collect(data_root, world)
        Xt = features(train, "training images")
    Xh = features(held, "held-out images")
    yt = np.array([1.0 if lab == "night" else 0.0 for _, lab, _ in train])
    head = fit_night_head(Xt, yt, hidden=hidden, l2=l2, members=members)
    acc = accuracy_by_source(head, Xh, held)
    counts = Counter(f"{s}:{lab}" for _, lab, s in train)
    info = {
        "trained_on": ", ".join(f"{k} {v}" for k, v in sorted(counts.items())),
        "held_out_accuracy": acc,
        "command": "nightloc-train daynight",
        "model": f"{members} MLPs {Xt.shape[1]}-{hidden}-1, L2 {l2}, full-batch Adam 500 steps",
    }
    write_builtin(output, head, info)
    for src, a in acc.items():
        click.echo(
            f"held out {src}: {a['accuracy']:.3f} on {a['n']} images (day {a['day']}, night {a['night']})"
        )
    click.echo(f"wrote {output} ({sum(counts.values())} training images)")
