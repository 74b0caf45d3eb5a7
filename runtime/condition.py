"""``--condition auto``: choose the branch from the image itself (torch-free).

Two classifiers share one interface, ``classify(img) -> {bin: probability}``:

* :class:`ModelClassifier`: the model's own ``condition.onnx`` (trained by ``nightloc-train``
  on its training images' bins): a small fixed ImageNet network at 128 px, mean and std
  pooled, plus :func:`image_stats`, into a linear softmax head over the model's bins.
* :class:`BuiltinDayNight`: shipped with the runtime (``daynight.json``, about 30 kB): an
  ensemble of small MLPs over :func:`image_stats` alone, trained by ``nightloc-train daynight`` on
  real and synthetic day and night images. Night goes to the bin holding ``night``, day to
  the bin holding ``overcast-reference`` (or the bins named ``night`` / ``day``).

:func:`load_classifier` picks the model's own when it has one, else the built-in one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .conditions import REFERENCE_CONDITION, BinTable
from .errors import FormatError, NightlocError
from .image_stats import N_STATS, STATS_VERSION, classifier_inputs, image_stats
from .io_utils import read_json
from .manifest import Manifest

BUILTIN_FILE = Path(__file__).with_name("daynight.json")


def _sig(x: float) -> float:
    """``x`` rounded to 7 significant digits (the built-in file stays a few tens of kB)."""
    return float(f"{x:.7g}")


@dataclass
class NightHead:
    """P(night) = mean over an ensemble of small MLPs of ``sigmoid(w2 . relu(W1 z + b1) + b2)``,
    with ``z = (x - mean) / scale`` the standardised :func:`image_stats`."""

    mean: np.ndarray  # (f,)
    scale: np.ndarray  # (f,)
    W1: np.ndarray  # (m, h, f)
    b1: np.ndarray  # (m, h)
    w2: np.ndarray  # (m, h)
    b2: np.ndarray  # (m,)

    def night_probability(self, x: np.ndarray) -> float:
        z = (np.asarray(x, np.float64) - self.mean) / self.scale
        hidden = np.maximum(self.W1 @ z + self.b1, 0.0)
        logits = np.clip((hidden * self.w2).sum(axis=1) + self.b2, -50.0, 50.0)
        return float(np.mean(1.0 / (1.0 + np.exp(-logits))))

    def to_json(self) -> dict[str, Any]:
        return {
            k: np.vectorize(_sig)(getattr(self, k)).tolist()
            for k in ("mean", "scale", "W1", "b1", "w2", "b2")
        }

    @classmethod
    def from_json(cls, d: dict[str, Any], source: object = "<head>") -> NightHead:
        try:
            head = cls(*(np.asarray(d[k], np.float64) for k in ("mean", "scale", "W1", "b1", "w2", "b2")))
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(source, f"not a day/night classifier head ({e})") from None
        f = head.mean.shape
        if head.W1.ndim != 3 or head.scale.shape != f or head.W1.shape[2:] != f:
            raise FormatError(source, f"classifier head shapes do not fit {f} features")
        m, h = head.W1.shape[:2]
        if head.b1.shape != (m, h) or head.w2.shape != (m, h) or head.b2.shape != (m,):
            raise FormatError(source, f"classifier head shapes do not fit {m} networks of {h} units")
        if f != (N_STATS,):
            raise FormatError(source, f"classifier head takes {f[0]} features, image_stats gives {N_STATS}")
        return head


#: the ``--condition`` value that asks the classifier
AUTO = "auto"


class ConditionClassifier(Protocol):
    """Anything that maps an RGB uint8 image to ``{bin: probability}``."""

    name: str

    def classify(self, img: np.ndarray) -> dict[str, float]: ...


def day_night_bins(table: BinTable) -> tuple[str, str] | None:
    """(day bin, night bin) of a model: the bin holding overcast-reference (else the bin named
    day or overcast) and :meth:`BinTable.night_bin`; None when a model has no such pair."""
    if REFERENCE_CONDITION in table.conditions:
        day: str | None = table.bin_of(REFERENCE_CONDITION)
    else:
        day = next((n for n in ("day", "overcast") if n in table.names), None)
    night = table.night_bin()
    if day is None or night is None or day == night:
        return None
    return day, night


class BuiltinDayNight:
    """The runtime's own day/night classifier, mapped onto a model's day and night bins."""

    def __init__(self, table: BinTable, path: str | os.PathLike = BUILTIN_FILE) -> None:
        pair = day_night_bins(table)
        if pair is None:
            raise NightlocError(no_classifier_message(table))
        self.day_bin, self.night_bin = pair
        raw = read_json(Path(path), "built-in day/night classifier missing (reinstall nightloc)")
        if raw.get("stats_version") != STATS_VERSION:
            raise FormatError(
                path, f"made for image_stats v{raw.get('stats_version')}, this is v{STATS_VERSION}"
            )
        self.head = NightHead.from_json(raw.get("head", {}), path)
        self.name = (
            f"built-in day/night classifier (this model has none of its own): night -> bin "
            f"{self.night_bin!r}, day -> bin {self.day_bin!r}"
        )

    def classify(self, img: np.ndarray) -> dict[str, float]:
        night = self.head.night_probability(image_stats(img))
        return {self.day_bin: 1.0 - night, self.night_bin: night}


class ModelClassifier:
    """A model's own ``condition.onnx``: image at ``side`` px and image_stats -> bin probabilities."""

    def __init__(self, model_dir: str | os.PathLike, manifest: Manifest, threads: int | None = None) -> None:
        from .session import open_session

        spec = manifest.classifier or {}
        self.bins: list[str] = list(spec["bins"])
        names = list(manifest.bin_table.names)
        if sorted(self.bins) != sorted(names):
            where = Path(model_dir) / "manifest.json"
            raise FormatError(
                where, f"the condition classifier's bins {self.bins} are not the model's {names}"
            )
        self.side = int(spec["side"])
        if spec.get("stats_version") != STATS_VERSION:
            raise FormatError(
                model_dir, f"condition classifier uses image_stats v{spec.get('stats_version')}"
            )
        self.session = open_session(Path(model_dir) / spec["file"], threads)
        self.name = f"the model's condition classifier ({spec['file']}) over bins {', '.join(self.bins)}"

    def classify(self, img: np.ndarray) -> dict[str, float]:
        x, stats = classifier_inputs(img, self.side)
        (p,) = self.session.run(["probabilities"], {"image": x, "stats": stats})
        return {b: float(v) for b, v in zip(self.bins, p[0], strict=True)}


def no_classifier_message(table: BinTable) -> str:
    return (
        f"--condition auto: this model has no condition classifier and no day/night bins "
        f"({table.describe()}); add one with `nightloc-train classifier MODEL.pt --data DATASET -o "
        f"MODEL.pt` and export again, or give --condition"
    )


def load_classifier(
    model_dir: str | os.PathLike, manifest: Manifest, threads: int | None = None
) -> ConditionClassifier:
    """The model's own classifier when its manifest has one, else the built-in day/night one."""
    if manifest.classifier:
        return ModelClassifier(model_dir, manifest, threads)
    return BuiltinDayNight(manifest.bin_table)


@dataclass(frozen=True)
class BinChoice:
    """What the classifier said about one image: every bin's probability, best first."""

    probabilities: dict[str, float]

    @property
    def ranked(self) -> list[str]:
        return sorted(self.probabilities, key=lambda b: -self.probabilities[b])

    @property
    def top(self) -> str:
        return self.ranked[0]

    def to_search(self, fallback: float | None) -> list[str]:
        """The bins to describe with: the top one, and the second when the top one's
        probability is below ``fallback``."""
        ranked = self.ranked
        if fallback is not None and self.probabilities[ranked[0]] < fallback and len(ranked) > 1:
            return ranked[:2]
        return ranked[:1]


def check_fallback(p: float | None) -> float | None:
    """``--auto-fallback`` must be a probability in (0, 1]."""
    if p is not None and not 0.0 < p <= 1.0:
        raise NightlocError(f"--auto-fallback must be a probability in (0, 1], got {p}")
    return p


def write_builtin(path: str | os.PathLike, head: NightHead, info: dict[str, Any]) -> None:
    """Write a day/night classifier file in the format :class:`BuiltinDayNight` reads."""
    from .io_utils import write_json_atomic

    write_json_atomic(
        Path(path),
        {"format": "nightloc-daynight", "stats_version": STATS_VERSION, **info, "head": head.to_json()},
    )
