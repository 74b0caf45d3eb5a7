"""Training configuration: a dataclass tree read from TOML, every field with a default.

```toml
[recipe]                # what the run is called: recorded in the checkpoint and the manifest
name = "my-recipe"      # empty: the config file's stem

[data]
path = "datasets/robotcar-seasons"
val_fraction = 0.1

[model]
arch = "efficientnet_lite0"
n_specific = 1
max_side = 362          # training images

[test]                  # the deployed descriptor, written into the checkpoint
max_side = 1024
scales = [1.0, 0.7071, 0.5]

[optim]
epochs = 30
lr = 1e-6
```

The whole tree is written into every checkpoint (``TrainConfig.to_dict()``), so a model
says how it was trained; ``TrainConfig.from_dict`` reads it back. Named recipes live in the
repository's ``configs/`` (``nightloc-train fit --config configs/cpu-efficientnet.toml``).
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.io_utils import read_toml


@dataclass
class RecipeInfo:
    """The name of the recipe a run follows (``configs/<name>.toml``), stored in the checkpoint
    and the exported manifest."""

    #: the recipe's name ("": the config file's stem, see :func:`load_config`)
    name: str = ""
    #: one line on what the recipe is
    description: str = ""


@dataclass
class DataConfig:
    """Which dataset to train on and how much of it to hold out."""

    #: dataset root given to ``nightloc.runtime.readers.open_dataset``
    path: str = ""
    #: reader kind ("auto", "robotcar", "nordland", ...), passed to open_dataset
    kind: str = "auto"
    #: images that the dataset's lists name but that do not exist: "error" or "skip" (left out)
    missing: str = "error"
    #: fraction of the places held out for validation (0 = no validation)
    val_fraction: float = 0.0
    #: "tail": the last places in route / file order are held out (disjoint segments);
    #: "random": a random set of places (by seed)
    val_split: str = "tail"
    #: validation queries used per epoch at most (sampled equally per condition)
    val_max_queries: int = 500
    #: decoded, resized training images kept in memory (MiB; 0 = no cache)
    cache_mib: int = 1024


@dataclass
class ModelConfig:
    """The network that is trained."""

    arch: str = "efficientnet_lite0"
    #: number of condition-specific blocks N_S (0..4)
    n_specific: int = 1
    #: "auto" (the paper's table when it covers the data, day-night for Aachen Day-Night's
    #: reference/day/night, else one bin per condition),
    #: "paper", "single", "conditions" (one bin per condition), "day-night" (conditions
    #: named *night* in a ``night`` bin, the rest in ``day``) or a TOML bin file
    bins: str = "auto"
    #: True: the offline ImageNet weights (EfficientNet-Lite0 only; resnet50 needs ``weights``);
    #: False: random init (a path here is read like ``weights``)
    pretrained: bool | str = True
    #: a local backbone weights file (torchvision resnet50 / efficientnet-lite0 package layout)
    weights: str = ""
    #: longest image side of the training images (the deployed size is ``[test] max_side``)
    max_side: int = 362
    #: GeM pooling exponent at the start of training
    gem_p: float = 3.0
    #: True: p is learned (its own parameter group, ``optim.gem_lr_mult``); False: fixed at
    #: ``gem_p`` (the paper's parameter-free pooling G)
    gem_learnable: bool = True


@dataclass
class RecipeConfig:
    """The deployed descriptor ("test recipe"): stored in the checkpoint, read by nightloc-export,
    used for validation and for learning the whitening."""

    #: longest image side at scale 1 (the paper: 1024)
    max_side: int = 1024
    #: scales of the multi-scale descriptor, relative to ``max_side``, combined by a power mean
    scales: list[float] = field(default_factory=lambda: [1.0, 0.7071, 0.5])
    #: validate every epoch at this longest side instead of ``max_side`` (None: ``max_side``);
    #: the scales and whitening stay those of the deployed recipe. Lower it when validation
    #: at the deployed size costs too much on a CPU.
    val_max_side: int | None = None


@dataclass
class TupleConfig:
    """How training tuples (anchor, positives, negatives) are mined."""

    n_pos: int = 8
    n_neg: int = 8
    #: relaxed-inlier ratio |P_i & P_j| / |P_i| above which two reference images are positives
    pos_covis: float = 0.6
    #: pose positives: rotation below this (degrees) ...
    pos_max_deg: float = 10.0
    #: ... and camera centres closer than this (metres)
    pos_max_m: float = 8.0
    #: reference images (anchors) resampled each epoch (capped to what exists)
    n_ref_per_epoch: int = 2000
    #: query-condition anchors per epoch, sampled equally per condition (capped)
    n_query_per_epoch: int = 2000
    #: images embedded each epoch to mine hard negatives from (cirtorch: 20,000; capped by the data)
    neg_pool_size: int = 20000
    #: negatives are at least this far from the anchor (metres) and share no 3D point with
    #: the anchor or any of its positives (no visual overlap)
    neg_min_m: float = 25.0
    #: at most one negative per place: negatives closer than this to each other are one place
    neg_place_m: float = 25.0
    #: place-aligned sets: positives are places within this many frames in other conditions
    #: (None: the dataset's own tolerance)
    place_tolerance: int | None = None
    #: place-aligned sets: negatives are more than this many places away
    neg_min_places: int = 10


@dataclass
class OptimConfig:
    """Optimisation, as in cirtorch: Adam, exponential learning-rate decay."""

    lr: float = 1e-6
    weight_decay: float = 1e-6
    #: lr at epoch e is lr * exp(-lr_decay * e)
    lr_decay: float = 0.01
    epochs: int = 30
    #: contrastive margin
    margin: float = 0.7
    #: tuples per optimiser step
    batch_tuples: int = 5
    seed: int = 0
    #: "auto" (CUDA when present), "cpu", "cuda", "cuda:N"
    device: str = "auto"
    #: torch CPU threads
    threads: int = 2
    #: images per forward pass when embedding the negative pool / validation set
    eval_batch: int = 32
    #: the GeM p has its own parameter group: lr x this, no weight decay (cirtorch: 10)
    gem_lr_mult: float = 10.0
    #: BatchNorm running statistics stay frozen; True: the affine weight and bias of the
    #: BatchNorms in the condition-specific copies train (the shared ones stay fixed)
    train_bn_affine: bool = True
    #: the final model: "best" = the epoch with the highest validation R@1 (the last one
    #: without validation), "last" = the last epoch
    keep: str = "best"
    #: stop after this many epochs without a better validation R@1 (0: run every epoch)
    patience: int = 0


@dataclass
class WhiteningConfig:
    """Learned discriminative whitening (Radenovic et al.), fitted on positive pairs."""

    enable: bool = True
    #: output dimension (None: keep all)
    dim: int | None = None
    #: covariance shrinkage towards its mean eigenvalue: 0..1 (0: the exact Lw of Radenovic
    #: et al. / cirtorch whitenlearn) or "auto" (Ledoit-Wolf: ~0 with many more pairs than
    #: dimensions, more with few pairs; docs/gardens-point.md has the measurement behind the default)
    shrinkage: float | str = "auto"
    #: positive pairs used to fit it (at most), drawn equally per condition pair
    n_pairs: int = 5000


@dataclass
class AugmentConfig:
    """Synthetic night: day training images darkened, noised, blurred, tinted and lit by lamps
    join the night bin (``train/augment.py``)."""

    #: "auto": on when the night bin has fewer than ``auto_below`` training images; "on"; "off"
    synthetic_night: str = "auto"
    auto_below: int = 1000
    #: fraction of the day training images that get a synthetic night twin
    fraction: float = 1.0
    #: the bin the twins join ("": the bin named night, else the bin holding a condition
    #: named night, else the one bin whose name contains "night")
    night_bin: str = ""


@dataclass
class ClassifierConfig:
    """The model's own condition classifier for ``--condition auto`` (``train/classifier.py``),
    fitted after training on the training images' condition bins."""

    enable: bool = True
    #: training images per bin at most (sampled by seed)
    per_bin: int = 1000
    #: fraction of each bin's images held out to measure its accuracy (recorded in the model)
    held_out: float = 0.2
    #: L2 penalty of the linear head
    l2: float = 0.001


@dataclass
class OutputConfig:
    dir: str = "runs/train"
    #: final checkpoint name inside ``dir``
    name: str = "model.pt"
    #: also keep ``epoch_NNN.pt`` for every epoch (otherwise only ``last.pt``)
    keep_every_epoch: bool = False


@dataclass
class TrainConfig:
    recipe: RecipeInfo = field(default_factory=RecipeInfo)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    test: RecipeConfig = field(default_factory=RecipeConfig)
    tuples: TupleConfig = field(default_factory=TupleConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    whitening: WhiteningConfig = field(default_factory=WhiteningConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    # -- (de)serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: object = "<config>") -> TrainConfig:
        """Build from nested dicts; unknown sections or keys and wrong types are errors."""
        if not isinstance(d, dict):
            raise FormatError(source, "a training config must be a table")
        sections = {f.name: f for f in fields(cls)}
        unknown = sorted(set(d) - set(sections))
        if unknown:
            raise FormatError(source, f"unknown section(s) {unknown}; known: {sorted(sections)}")
        kwargs = {}
        for name, f in sections.items():
            sub_cls = f.default_factory  # type: ignore[misc]
            kwargs[name] = _section(sub_cls, d.get(name, {}), f"[{name}]", source)
        cfg = cls(**kwargs)
        cfg.validate(source)
        return cfg

    def validate(self, source: object = "<config>") -> None:
        """Refuse values that cannot work, naming the key."""
        checks = [
            (0.0 <= self.data.val_fraction < 1.0, "data.val_fraction must be in [0, 1)"),
            (self.data.val_split in ("tail", "random"), "data.val_split must be 'tail' or 'random'"),
            (self.data.missing in ("error", "skip"), "data.missing must be 'error' or 'skip'"),
            (0 <= self.model.n_specific <= 4, "model.n_specific must be 0..4"),
            (self.model.max_side >= 16, "model.max_side must be >= 16"),
            (self.model.gem_p > 0, "model.gem_p must be > 0"),
            (self.test.max_side >= 16, "test.max_side must be >= 16"),
            (
                len(self.test.scales) > 0 and all(s > 0 for s in self.test.scales),
                "test.scales must be positive numbers",
            ),
            (
                self.test.val_max_side is None or self.test.val_max_side >= 16,
                "test.val_max_side must be >= 16",
            ),
            (self.tuples.n_pos >= 1 and self.tuples.n_neg >= 1, "tuples.n_pos/n_neg must be >= 1"),
            (0.0 < self.tuples.pos_covis <= 1.0, "tuples.pos_covis must be in (0, 1]"),
            (self.optim.epochs >= 0, "optim.epochs must be >= 0"),
            (self.optim.lr > 0, "optim.lr must be > 0"),
            (self.optim.batch_tuples >= 1, "optim.batch_tuples must be >= 1"),
            (self.optim.margin > 0, "optim.margin must be > 0"),
            (self.optim.threads >= 1, "optim.threads must be >= 1"),
            (self.optim.gem_lr_mult > 0, "optim.gem_lr_mult must be > 0"),
            (self.optim.keep in ("best", "last"), "optim.keep must be 'best' or 'last'"),
            (self.optim.patience >= 0, "optim.patience must be >= 0"),
            (self.whitening.dim is None or self.whitening.dim >= 1, "whitening.dim must be >= 1"),
            (
                self.augment.synthetic_night in ("auto", "on", "off"),
                "augment.synthetic_night must be 'auto', 'on' or 'off'",
            ),
            (0.0 < self.augment.fraction <= 1.0, "augment.fraction must be in (0, 1]"),
            (
                self.whitening.shrinkage == "auto"
                or (not isinstance(self.whitening.shrinkage, str) and 0.0 <= self.whitening.shrinkage <= 1.0),
                "whitening.shrinkage must be in [0, 1] or 'auto'",
            ),
            (bool(self.output.name), "output.name must not be empty"),
            (self.classifier.per_bin >= 2, "classifier.per_bin must be >= 2"),
            (0.0 <= self.classifier.held_out < 1.0, "classifier.held_out must be in [0, 1)"),
            (self.classifier.l2 >= 0.0, "classifier.l2 must be >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise FormatError(source, msg)
        from .backbones import ARCHS

        m = self.model
        if m.arch not in ARCHS:
            raise FormatError(source, f"model.arch = {m.arch!r}: unknown; choose one of {', '.join(ARCHS)}")
        if not re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", self.optim.device):
            raise FormatError(source, f"optim.device = {self.optim.device!r}: use auto, cpu, cuda or cuda:N")
        if m.arch == "resnet50" and m.pretrained is True and not m.weights:
            raise FormatError(
                source,
                "model.arch = 'resnet50' has no offline ImageNet weights: set [model] weights = \"PATH\" "
                "or pass --weights PATH (a torchvision resnet50 state_dict), or pretrained = false to "
                "train from random init",
            )

    @property
    def backbone_weights(self) -> bool | str:
        """What ``build_model(pretrained=...)`` gets: a weights path, True (offline ImageNet) or False."""
        if self.model.weights:
            return self.model.weights
        return self.model.pretrained

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> TrainConfig:
        path = Path(path)
        data = read_toml(path, "config file not found")
        return cls.from_dict(data, path)

    def to_toml(self) -> str:
        """The config as TOML text (None values are left out: they are the defaults)."""
        lines: list[str] = []
        for name, sec in self.to_dict().items():
            lines.append(f"[{name}]")
            for k, v in sec.items():
                if v is not None:
                    lines.append(f"{k} = {_toml_value(v)}")
            lines.append("")
        return "\n".join(lines)

    def override(self, dotted: dict[str, Any]) -> TrainConfig:
        """A copy with ``{"optim.epochs": 3, ...}`` replaced (None values are skipped)."""
        d = self.to_dict()
        for key, v in dotted.items():
            if v is None:
                continue
            sec, _, k = key.partition(".")
            if sec not in d or k not in d[sec]:
                raise ValueError(f"unknown config key {key!r}")
            d[sec][k] = v
        return TrainConfig.from_dict(d)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


_TYPES: dict[str, tuple[type, ...]] = {
    "int": (int,),
    "float": (int, float),
    "str": (str,),
    "bool": (bool,),
    "list[int]": (list,),
    "list[float]": (list,),
    "list[str]": (list,),
    "bool | str": (bool, str),
    "float | str": (int, float, str),
    "int | None": (int, type(None)),
}


#: the element types of the list-valued fields (bools are never numbers here)
_ITEM_TYPES: dict[str, tuple[type, ...]] = {
    "list[int]": (int,),
    "list[float]": (int, float),
    "list[str]": (str,),
}


#: options measured as no gain and removed (docs/findings.md has each finding and its last commit)
RETIRED = {
    "[model]": {"train_sides"},
    "[tuples]": {"mixed_positives"},
    "[optim]": {"train_shared", "frozen_bins", "loss_whitening"},
    "[whitening]": {"holdout", "holdout_min_pairs"},
}


def _section(cls: type, values: Any, where: str, source: object) -> Any:
    if not isinstance(values, dict):
        raise FormatError(source, f"{where} must be a table")
    retired = sorted(set(values) & RETIRED.get(where, set()))
    if retired:
        why = "retired, measured as no gain (docs/findings.md)"
        raise FormatError(source, f"{where}: {', '.join(retired)}: {why}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise FormatError(source, f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    out = {}
    for k, v in values.items():
        tname = str(known[k].type)
        ok = _TYPES.get(tname, (object,))
        bad = not isinstance(v, ok) or (isinstance(v, bool) and bool not in ok)
        item = _ITEM_TYPES.get(tname)
        if item is not None and not bad:
            bad = not all(isinstance(x, item) and not isinstance(x, bool) for x in v)
        if tname == "list[float]" and not bad:
            v = [float(x) for x in v]
        if bad:
            raise FormatError(source, f"{where} {k} = {v!r}: expected {tname}")
        if tname in ("float", "float | str") and not isinstance(v, str):
            v = float(v)
        out[k] = v
    return cls(**out)


def load_config(path: str | os.PathLike | None, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The config in a TOML file (all defaults when ``path`` is None) with ``{"optim.epochs": 3,
    ...}`` replaced (None values skipped) before it is validated, so an override can supply what
    the file lacks (``--weights`` for a ResNet-50 recipe). A file whose ``[recipe] name`` is
    empty is named by its stem (``configs/paper-resnet50.toml`` -> ``paper-resnet50``)."""
    raw: dict[str, Any] = {} if path is None else read_toml(Path(path), "config file not found")
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    known = {f.name: {g.name for g in fields(f.default_factory)} for f in fields(TrainConfig)}  # type: ignore[arg-type]
    for key, v in (overrides or {}).items():
        if v is None:
            continue
        sec, _, k = key.partition(".")
        if k not in known.get(sec, ()):
            raise ValueError(f"unknown config key {key!r}")
        section = raw.setdefault(sec, {})
        if isinstance(section, dict):  # a non-table is refused by from_dict, naming the file
            section[k] = v
    cfg = TrainConfig.from_dict(raw, "<config>" if path is None else Path(path))
    if not cfg.recipe.name and path is not None:
        cfg.recipe.name = Path(path).stem
    return cfg
