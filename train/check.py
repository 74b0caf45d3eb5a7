"""``nightloc-train fit --check``: the plan of a training config against its data.

:func:`nightloc.train.fit.check_config` sets up everything training sets up before its first
epoch (the dataset read, the bins resolved, the training/validation split, anchors and their
positives, the network built from its weights) and hands it here as a :class:`Setup`; the
lines below say what the run would do. Nothing is trained and nothing is written.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.records import Dataset, ImageRecord
from nightloc.runtime.imaging.preprocess import scale_sides

from .augment import SYNTHETIC_NIGHT
from .config import TrainConfig
from .tuples import TupleMiner


@dataclass
class Setup:
    """What a training run has set up before its first epoch, as the plan reads it."""

    bins: BinTable
    #: the training images' anchors, positives and negative pool
    miner: TupleMiner
    #: a training record's branch (synthetic night twins: the night bin)
    bin_of: Callable[[ImageRecord], int]
    #: the records whose positive pairs fit the whitening (the training images)
    white_miner: TupleMiner
    #: the network's descriptor dimension and the device it trains on
    out_dim: int
    device: str
    #: (queries, database images) of the validation set, or None
    validation: tuple[int, int] | None
    #: the side validation describes images at (:meth:`~nightloc.train.fit.Trainer.validation_side`)
    val_side: int | None = None
    #: what the set-up logged (synthetic night, whitening pairs...)
    notes: list[str] = field(default_factory=list)


def _counts(counter: Counter[str]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counter.items())) or "none"


def _weights(cfg: TrainConfig) -> str:
    w = cfg.backbone_weights
    if isinstance(w, str):
        return f"weights {w}"
    if w is True:
        return "the offline ImageNet weights"
    return "random init (model.pretrained = false)"


def data_plan(cfg: TrainConfig, config_path: str | os.PathLike | None, dataset: Dataset) -> list[str]:
    """The recipe and data lines; NightlocError when an image the dataset lists is missing."""
    where = f" ({config_path})" if config_path is not None else ""
    about = f": {cfg.recipe.description}" if cfg.recipe.description else ""
    records = dataset.all_records()
    missing = [r for r in records if not Path(r.path).is_file()]  # the readers check; some may not
    if missing:
        raise NightlocError(f"{missing[0].path}: image not found ({len(missing)} of {len(records)} listed)")
    return [
        f"recipe    {cfg.recipe.name or '(unnamed)'}{where}{about}",
        f"data      {dataset.root}: {len(dataset.database)} database + {len(dataset.queries)} query images, "
        f"all found; by condition: {_counts(Counter(r.condition for r in records))}",
    ]


def plan(cfg: TrainConfig, setup: Setup, has_run: bool = False, resume: bool = False) -> list[str]:
    """The plan of training ``cfg`` as set up: bins, network, anchors, tuples per epoch,
    validation, deployed descriptor, whitening pairs, output (lines to print)."""
    bins, m = setup.bins, setup.miner
    lines = []
    per_bin = Counter(bins.names[setup.bin_of(r)] for r in m.records)
    table = " | ".join(f"{b} = {' + '.join(bins.members(b))}" for b in bins.names)
    lines.append(f"bins      {len(bins)} ({cfg.model.bins}): {table}")
    lines.append(
        f"          training images per bin: {_counts(per_bin)}"
        + "".join(f"; {b} none" for b in bins.names if b not in per_bin)
    )
    mc, tc, oc, tu = cfg.model, cfg.test, cfg.optim, cfg.tuples
    gem = f"GeM p {mc.gem_p:g} " + ("learned" if mc.gem_learnable else "fixed")
    lines.append(
        f"model     {mc.arch}, N_S={mc.n_specific}, {_weights(cfg)}; {gem}; {setup.out_dim}-D descriptors"
    )
    lines.append(
        f"training  {oc.epochs} epochs at {mc.max_side} px, lr {oc.lr:g} (decay {oc.lr_decay:g}/epoch), "
        f"margin {oc.margin:g}, {oc.batch_tuples} tuples per step, device {setup.device}"
    )
    refs = set(m.reference_anchors.tolist())
    by_cond = Counter({c: len(v) for c, v in m.query_anchors.items()})
    lines.append(f"anchors   with positives: {len(refs)} reference; queries by condition: {_counts(by_cond)}")
    anchors = m.sample_anchors(np.random.default_rng([oc.seed, 0]))
    kinds = Counter("reference" if a in refs else m.records[a].condition for a in anchors)
    lines.append(
        f"tuples    {len(anchors)} per epoch ({_counts(kinds)}), each 1 anchor + up to {tu.n_pos} positives "
        f"+ {tu.n_neg} hard negatives mined from a pool of {min(tu.neg_pool_size, int(m.has_loc.sum()))}"
    )
    if setup.validation is None:
        lines.append("validation none (data.val_fraction = 0 or no held-out query has a match)")
    else:
        q, db = setup.validation
        side = setup.val_side or tc.val_max_side or tc.max_side
        lines.append(f"validation {q} queries against {db} database images at {side} px, keep {oc.keep}")
    sides = "/".join(str(s) for s in scale_sides(tc.max_side, tc.scales))
    lines.append(
        f"deployed  {tc.max_side} px at scales {', '.join(f'{s:g}' for s in tc.scales)} ({sides} px)"
    )
    lines.extend(_whitening_plan(cfg, setup))
    lines.extend(f"note      {n}" for n in setup.notes)
    out = Path(cfg.output.dir)
    if has_run:
        lines.append(
            f"output    {out / cfg.output.name}: {out} holds a run"
            + ("" if resume else " (training needs --resume or --overwrite)")
        )
    else:
        lines.append(f"output    {out / cfg.output.name}")
    lines.append("ok: the config fits its data (nothing trained; run without --check to train)")
    return lines


def _whitening_plan(cfg: TrainConfig, setup: Setup) -> list[str]:
    """Where the whitening's positive pairs come from, how many, and the exact-Lw caveat."""
    wc = cfg.whitening
    if not wc.enable:
        return ["whitening off"]
    source = "the training images"
    pairs = setup.white_miner.pairs(
        np.random.default_rng(0), wc.n_pairs, exclude_conditions=[SYNTHETIC_NIGHT]
    )
    dim = setup.out_dim
    if wc.shrinkage == "auto":
        kind = "learned, Ledoit-Wolf shrinkage"
    elif wc.shrinkage == 0:
        kind = "learned, exact Lw (no shrinkage)"
    else:
        kind = f"learned, shrinkage {wc.shrinkage:g}"
    lines = [
        f"whitening {kind}, on {len(pairs)} positive pairs of {source} (at most {wc.n_pairs}), "
        f"{dim} -> {wc.dim or dim} dims"
    ]
    if not pairs:
        raise NightlocError("whitening.enable = true but the training data gives no positive pair")
    if wc.shrinkage == 0 and len(pairs) <= dim:
        lines.append(
            f"note      exact Lw from {len(pairs)} pairs for {dim} dimensions: the pair covariance is "
            'singular (its smallest eigenvalues are floored); more pairs or shrinkage = "auto" are safer'
        )
    return lines
