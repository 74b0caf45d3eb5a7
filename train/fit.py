"""``nightloc-train fit``: siamese contrastive training of a condition-expert network.

One epoch (cirtorch / the paper): resample ``n_ref_per_epoch`` reference anchors and query
anchors equally per condition, each with up to ``n_pos`` positives drawn equally from every
condition that has them; embed the anchors and a fresh negative pool in eval mode and mine
``n_neg`` hard negatives per anchor (one per place, no visual overlap); then train on the
tuples in a shuffled order with the contrastive loss, Adam (GeM p in its own group: 10x lr,
no weight decay) and frozen BatchNorm statistics, one optimiser step per ``batch_tuples``
tuples; decay the learning rate exponentially.

Validation measures the descriptor that is deployed: the ``[test]`` recipe (multi-scale,
``test.val_max_side``, else ``test.max_side`` capped at the validation images' own size)
with whitening learned on training pairs by the same code as the final whitening.
``optim.keep = "best"`` keeps the epoch with the best validation R@1 (epoch 0, the untrained
network, included: when it is kept, the summary says so and the checkpoint records
``kept_untrained``), ``optim.patience`` stops early.

Every epoch writes ``last.pt`` (a checkpoint), ``best.pt`` when validation improved, and
``train_state.pt`` (model, optimiser and scheduler state, for ``--resume``); randomness is
drawn from ``(seed, epoch)``, so a resumed run continues exactly as an uninterrupted one.
After the last epoch learned whitening is fitted on multi-scale descriptors of positive
pairs (balanced across conditions, from held-out places where the data allows) at the test
recipe and stored in the final checkpoint, with the test recipe as its descriptor config.

Under ``torchrun`` (train/distributed.py) every process draws the same tuples; each embeds its
share of the images to mine, validate and whiten, and the descriptors are all-gathered, so
every rank mines the same negatives and fits the same whitening. Each optimiser step's
``batch_tuples`` tuples are split across the ranks and the model is wrapped in
DistributedDataParallel; the loss is scaled by the world size so that the averaged gradient
is the 1-process gradient of the same global batch. Rank 0 alone logs and writes files.
"""

from __future__ import annotations

import io
import json
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import click
import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from nightloc.runtime.cli.common import friendly_errors
from nightloc.runtime.core.conditions import DAY, REFERENCE_CONDITION, ROBOTCAR_CONDITIONS, BinTable
from nightloc.runtime.core.errors import FormatError, ImageError, NightlocError, UnknownConditionError
from nightloc.runtime.core.io_utils import atomic_open, write_json_atomic
from nightloc.runtime.core.outputs import Output, check_outputs
from nightloc.runtime.core.records import Dataset, ImageRecord

from .augment import SYNTHETIC_NIGHT, AugmentingLoader, find_night_bin, night_twins
from .check import Setup, data_plan, plan
from .checkpoint import load_checkpoint, load_tensors, save_checkpoint
from .config import TrainConfig, load_config
from .distributed import Dist, from_env, shutdown
from .extract import Extracted, ImageLoader, extract_descriptors, forward_images, largest_side, progress
from .loss import contrastive_loss, pair_distances
from .model import ConditionExpertNet, build_model, freeze_batchnorm
from .tuples import TrainTuple, TupleMiner, recall_at_k, retrieval_ground_truth, split_dataset
from .whitening import apply_whitening, learn_whitening

STATE_NAME = "train_state.pt"
LAST_NAME = "last.pt"
BEST_NAME = "best.pt"
LOG_NAME = "train_log.json"
STATE_FORMAT = "nightloc-train-state"
#: config keys that may change between a run and its --resume
RESUMABLE = {
    "optim.epochs",
    "optim.device",
    "optim.threads",
    "optim.eval_batch",
    "data.path",
    "data.cache_mib",
    "output.dir",
    "optim.patience",
    "recipe.name",
    "recipe.description",
}
#: the summary's words when ``optim.keep = "best"`` keeps epoch 0
KEPT_UNTRAINED = "kept the untrained network (no epoch beat it on validation)"


# -- setup helpers ------------------------------------------------------------------------------
def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise NightlocError(f"optim.device = {name!r}: unknown device (use auto, cpu or cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise NightlocError(f"device {name!r} requested but CUDA is not available (use --device cpu)")
    return dev


def resolve_bins(spec: str, conditions: Sequence[str]) -> BinTable:
    """The bin table named by ``model.bins`` for data with these conditions (in order)."""
    conds = list(dict.fromkeys(conditions))
    if spec == "auto":
        if all(c in ROBOTCAR_CONDITIONS for c in conds):
            spec = "paper"
        elif set(conds) <= {REFERENCE_CONDITION, DAY, "night"}:  # Aachen Day-Night
            spec = "day-night"
        else:
            spec = "conditions"
    if spec == "paper":
        bins = BinTable.paper()
    elif spec == "single":
        bins = BinTable.single("all", conds)
    elif spec == "conditions":
        bins = BinTable.from_mapping({c: [c] for c in conds})
    elif spec == "day-night":
        night = [c for c in conds if "night" in c.lower()]
        day = [c for c in conds if c not in night]
        if not night or not day:
            raise NightlocError(
                f"bins = 'day-night' needs conditions named *night* and others; the data has {conds}"
            )
        bins = BinTable.from_mapping({"day": day, "night": night})
    else:
        bins = BinTable.from_toml(spec)
    unknown = [c for c in conds if c not in bins.conditions and c not in bins.names]
    if unknown:
        raise UnknownConditionError(
            f"the data has condition(s) {unknown} that no bin holds; {bins.describe()}"
        )
    return bins


def seed_all(seed: int, epoch: int) -> np.random.Generator:
    """Seed torch for ``(seed, epoch)`` and return the epoch's numpy generator."""
    torch.manual_seed(seed * 1_000_003 + epoch)
    return np.random.default_rng([seed, epoch])


def _flat(d: dict[str, Any]) -> dict[str, Any]:
    return {f"{s}.{k}": v for s, sec in d.items() for k, v in sec.items()}


def _torch_save_atomic(obj: Any, path: Path) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    with atomic_open(path, "wb") as f:
        f.write(buf.getvalue())


def _checkpoint_config(cfg: TrainConfig) -> dict[str, Any]:
    """The checkpoint's descriptor recipe is the deployed one (``[test]``), not the training size."""
    return {
        "max_side": cfg.test.max_side,
        "scales": list(cfg.test.scales),
        "train_max_side": cfg.model.max_side,
        "pretrained": cfg.backbone_weights,
        "recipe": cfg.recipe.name or None,
        "train": cfg.to_dict(),
    }


# -- one training step --------------------------------------------------------------------------
def tuple_loss(
    model: ConditionExpertNet,
    images: Sequence[np.ndarray],
    bin_idx: Sequence[int],
    n_pos: int,
    margin: float,
    device: torch.device,
) -> tuple[torch.Tensor, float, float]:
    """Contrastive loss of one tuple (anchor, n_pos positives, negatives), with mean d+ and d-."""
    d = forward_images(model, images, bin_idx, device)
    a, pos, neg = d[0], d[1 : 1 + n_pos], d[1 + n_pos :]
    loss = contrastive_loss(a, pos, neg, margin)
    with torch.no_grad():
        dp = float(pair_distances(a, pos).mean()) if n_pos else float("nan")
        dn = float(pair_distances(a, neg).mean()) if len(neg) else float("nan")
    return loss, dp, dn


class TupleLoss(nn.Module):
    """:func:`tuple_loss` as one module call: what DistributedDataParallel wraps (one forward
    per tuple, however many image sizes the tuple has)."""

    def __init__(self, model: ConditionExpertNet) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        images: Sequence[np.ndarray],
        bin_idx: Sequence[int],
        n_pos: int,
        margin: float,
        device: torch.device,
    ) -> tuple[torch.Tensor, float, float]:
        return tuple_loss(self.model, images, bin_idx, n_pos, margin, device)


class Trainer:
    """State of one training run (built by :func:`fit`)."""

    def __init__(
        self,
        cfg: TrainConfig,
        dataset: Dataset,
        out_dir: Path,
        log: Callable[[str], None],
        show_progress: bool,
        dist: Dist | None = None,
    ) -> None:
        self.dist = dist or Dist()
        self.cfg, self.out_dir = cfg, out_dir
        self.log = log if self.dist.is_main else (lambda s: None)
        self.show = show_progress and self.dist.is_main
        self.device = resolve_device(cfg.optim.device)
        if self.dist.enabled and self.device.type == "cuda":
            self.device = torch.device("cuda", self.dist.local_rank)
        torch.set_num_threads(self.dist.threads() if self.dist.enabled else cfg.optim.threads)
        # denormal activations slow CPU training >10x once Adam has moved the weights
        torch.set_flush_denormal(True)
        if self.device.type == "cuda":
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False
        self.dataset = dataset
        self.split = split_dataset(
            dataset, cfg.data.val_fraction, cfg.data.val_split, cfg.optim.seed, gap_m=cfg.tuples.neg_min_m
        )
        self.bins = resolve_bins(cfg.model.bins, [r.condition for r in dataset.all_records()])
        train_db, train_q = self.split.train_db, self.split.train_queries
        twins = self._night_twins([*train_db, *train_q])
        self.miner = TupleMiner(train_db, [*train_q, *twins], cfg.tuples, dataset.place_tolerance)
        self.loader = AugmentingLoader(ImageLoader(cfg.data.cache_mib), cfg.optim.seed)
        torch.manual_seed(cfg.optim.seed)
        self.model = build_model(cfg.model.arch, cfg.model.n_specific, self.bins, cfg.backbone_weights)
        with torch.no_grad():
            self.model.gem.p.fill_(cfg.model.gem_p)
        self.model.gem.p.requires_grad_(cfg.model.gem_learnable)
        freeze_batchnorm(self.model, train_specific_affine=cfg.optim.train_bn_affine)
        self.model.to(self.device)
        if self.device.type == "cpu":  # oneDNN convolutions train 1.3-1.5x faster on NHWC weights
            self.model.to(memory_format=torch.channels_last)  # (benchmarks/train_speed.py)
        self.step_module: nn.Module = TupleLoss(self.model)
        if self.dist.enabled:
            # branches a tuple does not use get no gradient: find_unused_parameters
            self.step_module = DistributedDataParallel(
                self.step_module,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True,
                forward_sync_buffers=False,  # BatchNorm statistics are frozen (synced once, at init)
            )
            self.log(
                f"distributed: {self.dist.world} processes ({self.dist.backend}), "
                f"{torch.get_num_threads()} threads each"
            )
            if cfg.optim.batch_tuples < self.dist.world:
                self.log(
                    f"note: optim.batch_tuples {cfg.optim.batch_tuples} < {self.dist.world} processes: "
                    "the ranks without a tuple in a step compute a zero-weight stand-in"
                )
        gem = [self.model.gem.p] if self.model.gem.p.requires_grad else []
        rest = [p for p in self.model.parameters() if p.requires_grad and p is not self.model.gem.p]
        self.opt = torch.optim.Adam(
            [
                {"params": rest, "lr": cfg.optim.lr, "weight_decay": cfg.optim.weight_decay},
                {"params": gem, "lr": cfg.optim.lr * cfg.optim.gem_lr_mult, "weight_decay": 0.0},
            ]
        )
        self.sched = torch.optim.lr_scheduler.ExponentialLR(self.opt, gamma=math.exp(-cfg.optim.lr_decay))
        self.epoch = 0
        self.history: list[dict[str, Any]] = []
        self._val = self._validation_set()
        self._val_side: int | None = None  # validation_side(), once known

    # -- data --------------------------------------------------------------------------------------
    def bin_of(self, record: ImageRecord) -> int:
        """Branch of a training record (synthetic night twins go to the night bin)."""
        if record.condition == SYNTHETIC_NIGHT:
            return self.bins.index_of(self.night_bin or "")
        return self.bins.index_of(record.condition)

    def _night_twins(self, records: list[ImageRecord]) -> list[ImageRecord]:
        """Synthetic night twins of the day training images, when ``[augment]`` asks for them."""
        ac = self.cfg.augment
        self.night_bin = find_night_bin(self.bins, ac.night_bin)
        if ac.synthetic_night == "off":
            return []
        if self.night_bin is None:
            if ac.synthetic_night == "on":
                raise NightlocError(
                    f"augment.synthetic_night = 'on' but no bin is a night bin; {self.bins.describe()} "
                    "(set augment.night_bin)"
                )
            return []
        n_night = sum(self.bins.bin_of(r.condition) == self.night_bin for r in records)
        if ac.synthetic_night == "auto" and n_night >= ac.auto_below:
            self.log(f"synthetic night off: bin {self.night_bin!r} has {n_night} training images")
            return []
        rng = np.random.default_rng([self.cfg.optim.seed, 31337])
        twins = night_twins(records, self.bins, self.night_bin, ac.fraction, rng)
        self.log(
            f"synthetic night: {len(twins)} day images get a night twin in bin {self.night_bin!r} "
            f"(it has {n_night} real training images)"
        )
        return twins

    # -- validation -------------------------------------------------------------------------
    def _validation_set(self) -> tuple[list[ImageRecord], list[ImageRecord], list[np.ndarray]] | None:
        s = self.split
        if not s.val_db or not s.val_queries:
            return None
        gt = retrieval_ground_truth(s.val_queries, s.val_db, self.cfg.tuples, self.dataset.place_tolerance)
        keep = [i for i, g in enumerate(gt) if len(g)]
        by: dict[str, list[int]] = {}
        for i in keep:
            by.setdefault(s.val_queries[i].condition, []).append(i)
        rng = np.random.default_rng([self.cfg.optim.seed, 7919])
        per = max(1, self.cfg.data.val_max_queries // max(1, len(by)))
        pick = sorted(int(i) for v in by.values() for i in rng.choice(v, min(per, len(v)), replace=False))
        if not pick:
            return None
        return [s.val_queries[i] for i in pick], s.val_db, [gt[i] for i in pick]

    def validation_side(self) -> int:
        """The longest side validation describes images at: ``test.val_max_side``, else
        ``test.max_side`` but never above the validation images' own longest side (a 96-px
        world is not validated, nor its whitening learned, at 1024 px; the final whitening and
        the exported recipe keep ``test.max_side``)."""
        tc = self.cfg.test
        if tc.val_max_side:
            return int(tc.val_max_side)
        if self._val_side is None:
            queries, db, _ = self._val or ([], [], [])
            own = largest_side([*queries, *db])
            self._val_side = int(tc.max_side if own is None else min(tc.max_side, max(16, own)))
            if self._val_side < tc.max_side:
                self.log(
                    f"validation at {self._val_side} px, the validation images' own size (test.max_side "
                    f"{tc.max_side} would enlarge them; [test] val_max_side sets it)"
                )
        return self._val_side

    def validate(self) -> dict[str, float] | None:
        """Recall@1/5 of the validation queries against the validation database with the deployed
        descriptor: the test recipe's scales at :meth:`validation_side`, whitened by a whitening
        learned now on the training pairs (``raw R@k``: before whitening)."""
        if self._val is None:
            return None
        queries, db, gt = self._val
        tc = self.cfg.test
        side = self.validation_side()
        kw = dict(
            max_side=side,
            scales=tc.scales,
            device=self.device,
            batch_size=self.cfg.optim.eval_batch,
            loader=self.loader,
            show_progress=self.show,
        )
        q = self.extract(queries, label="validation queries", **kw)
        d = self.extract(db, label="validation database", **kw)
        if not len(q.index) or not len(d.index):
            return None
        white = self.fit_whitening(side, quiet=True)
        out: dict[str, float] = {}
        for tag, w in (("raw ", None), ("", white)):
            if tag == "" and w is None:
                continue
            qd = apply_whitening(q.descriptors, w) if w is not None else q.descriptors
            dd = apply_whitening(d.descriptors, w) if w is not None else d.descriptors
            ranks = d.index[np.argsort(-(qd @ dd.T), axis=1, kind="stable")]
            r = recall_at_k(ranks, [gt[i] for i in q.index], (1, 5))
            out.update({f"{tag}{k}": v for k, v in r.items() if k != "n"})
            out["n"] = r["n"]
        if white is None:
            out = {k.removeprefix("raw "): v for k, v in out.items()}
        return out

    def best_epoch(self) -> tuple[int, dict[str, float]] | None:
        return best_epoch(self.history)

    def extract(self, records: Sequence[ImageRecord], *args: Any, **kw: Any) -> Extracted:
        """:func:`extract_descriptors` of ``records``; under torchrun each rank describes its share
        and every rank gets all of them (all-gathered, in record order)."""
        if not self.dist.enabled:
            return extract_descriptors(self.model, records, *args, **kw)
        mine = self.dist.part(range(len(records)))
        ex = extract_descriptors(self.model, [records[i] for i in mine], *args, **kw)
        parts = self.dist.all_gather((np.asarray(mine, np.int64)[ex.index], ex.descriptors, ex.failed))
        index = np.concatenate([p[0] for p in parts])
        order = np.argsort(index, kind="stable")
        desc = np.concatenate([p[1] for p in parts], 0)[order]
        return Extracted(desc, index[order], [f for p in parts for f in p[2]])

    # -- one epoch ----------------------------------------------------------------------------
    def mine(self, rng: np.random.Generator) -> list[TrainTuple]:
        """This epoch's tuples with hard negatives from a pool embedded by the current model."""
        m = self.miner
        anchors = m.sample_anchors(rng)
        positives = [m.sample_positives(a, rng) for a in anchors]
        pool = m.sample_pool(rng)
        need = sorted(set(anchors) | set(pool.tolist()))
        ex = self.extract(
            [m.records[i] for i in need],
            self.cfg.model.max_side,
            [1.0],
            device=self.device,
            batch_size=self.cfg.optim.eval_batch,
            loader=self.loader,
            show_progress=self.show,
            label="mining negatives",
            bin_of=self.bin_of,
        )
        row = {need[k]: j for j, k in enumerate(ex.index)}
        desc = ex.descriptors
        ok = [k for k, a in enumerate(anchors) if a in row]
        pool_ok = np.array([i for i in pool.tolist() if i in row], dtype=np.int64)
        pool_desc = desc[[row[i] for i in pool_ok]] if len(pool_ok) else None
        anchor_desc = desc[[row[anchors[k]] for k in ok]]
        return m.tuples(
            [anchors[k] for k in ok],
            [positives[k] for k in ok],
            anchor_desc,
            pool_ok if len(pool_ok) else None,
            pool_desc,
            rng,
        )

    def _learn_on_pairs(
        self, desc: np.ndarray, row: dict[int, int], pairs: Sequence[tuple[int, int]]
    ) -> tuple[dict | None, list[tuple[int, int]]]:
        """Learned whitening of the ``pairs`` whose both records have a descriptor (``desc`` rows
        by record in ``row``), fitted on rank 0 and broadcast; None without such a pair. Also
        the pairs it used."""
        wc = self.cfg.whitening
        pairs = [(a, b) for a, b in pairs if a in row and b in row]
        if not pairs:
            return None, pairs
        q = np.array([row[a] for a, _ in pairs])
        p = np.array([row[b] for _, b in pairs])
        white = self.dist.broadcast(
            learn_whitening(desc, q, p, wc.dim, wc.shrinkage) if self.dist.is_main else None
        )
        return white, pairs

    def _load(self, t: TrainTuple) -> tuple[list[np.ndarray], list[int]] | None:
        """The images and branches of a tuple, or None (with a warning) when one cannot be read."""
        recs = [self.miner.records[i] for i in t.indices]
        try:
            images = [self.loader.load(r, self.cfg.model.max_side) for r in recs]
        except ImageError as e:
            click.echo(f"Warning: tuple skipped: {e}", err=True)
            return None
        return images, [self.bin_of(r) for r in recs]

    def train_step(self, batch: Sequence[TrainTuple], stats: dict[str, list[float]]) -> int:
        """One optimiser step on ``batch`` (this rank's share of it); the number of tuples skipped.

        Gradients of a rank's tuples accumulate locally (``no_sync``) and are all-reduced with
        the last one. A rank whose share is empty or unreadable runs a readable tuple of the
        step with weight 0, so that every rank joins the all-reduce and no parameter gets a
        gradient that the 1-process step would not give it.
        """
        cfg, world = self.cfg, self.dist.world
        share = self.dist.part(batch)
        work = [(t, x) for t in share if (x := self._load(t)) is not None]
        skipped = len(share) - len(work)
        weight = 1.0
        if not work and self.dist.enabled:
            stand_in = next(((t, x) for t in batch if (x := self._load(t)) is not None), None)
            work, weight = ([stand_in], 0.0) if stand_in is not None else ([], 0.0)
        if not work:  # no tuple of the step is readable, on any rank
            return skipped
        for j, (t, (images, bidx)) in enumerate(work):
            sync = j == len(work) - 1 or not self.dist.enabled
            with nullcontext() if sync else self.step_module.no_sync():
                loss, dp, dn = self.step_module(images, bidx, len(t.positives), cfg.optim.margin, self.device)
                (loss * (weight * world)).backward()
            if weight:
                stats["loss"].append(float(loss.detach()))
                stats["d_pos"].append(dp)
                stats["d_neg"].append(dn)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        return skipped

    def train_epoch(self, tuples: list[TrainTuple]) -> dict[str, float]:
        """One pass over the tuples, ``batch_tuples`` per optimiser step (split across ranks)."""
        cfg = self.cfg
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        stats: dict[str, list[float]] = {"loss": [], "d_pos": [], "d_neg": []}
        skipped, step = 0, cfg.optim.batch_tuples
        with progress(len(tuples), f"epoch {self.epoch + 1}/{cfg.optim.epochs}", self.show) as bar:
            for start in range(0, len(tuples), step):
                batch = tuples[start : start + step]
                skipped += self.train_step(batch, stats)
                bar.update(len(batch))
        self.sched.step()
        if self.dist.enabled:
            parts = self.dist.all_gather((stats, skipped))
            stats = {k: [v for p in parts for v in p[0][k]] for k in stats}
            skipped = sum(p[1] for p in parts)
        return {
            **{k: float(np.mean(v)) if v else float("nan") for k, v in stats.items()},
            "tuples": len(stats["loss"]),
            "skipped": skipped,
        }

    # -- state ------------------------------------------------------------------------------------
    def save(self, best: bool = False) -> None:
        """``last.pt``, ``best.pt`` when ``best``, and the resumable ``train_state.pt`` (rank 0)."""
        if not self.dist.is_main:
            return
        cfg = self.cfg
        ck_cfg = {**_checkpoint_config(cfg), "epoch": self.epoch}
        save_checkpoint(self.out_dir / LAST_NAME, self.model, ck_cfg, None)
        if best:
            save_checkpoint(self.out_dir / BEST_NAME, self.model, ck_cfg, None)
        if cfg.output.keep_every_epoch:
            save_checkpoint(self.out_dir / f"epoch_{self.epoch:03d}.pt", self.model, ck_cfg, None)
        state = {
            "format": STATE_FORMAT,
            "epoch": self.epoch,
            "config": json.dumps(cfg.to_dict()),
            "history": json.dumps(self.history),
            "model": {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()},
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
        }
        _torch_save_atomic(state, self.out_dir / STATE_NAME)
        write_json_atomic(
            self.out_dir / LOG_NAME, {"config": cfg.to_dict(), "kernels": kernels(), "history": self.history}
        )

    def restore(self) -> None:
        """Continue from ``train_state.pt`` (read by rank 0, sent to the other ranks)."""
        if not self.dist.enabled:
            st = self._read_state()
        else:
            got: tuple[dict | None, str | None] = (None, None)
            if self.dist.is_main:
                try:
                    got = (self._read_state(), None)
                except NightlocError as e:
                    got = (None, str(e))
            st, err = self.dist.broadcast(got)
            if err is not None:
                raise NightlocError(err)  # on every rank, not only on rank 0
        self.model.load_state_dict(st["model"])
        self.model.to(self.device)
        self.opt.load_state_dict(st["optimizer"])
        self.sched.load_state_dict(st["scheduler"])
        self.epoch = int(st["epoch"])
        self.history = json.loads(st["history"])

    def _read_state(self) -> dict:
        path = self.out_dir / STATE_NAME
        if not path.is_file():
            raise FormatError(path, "nothing to resume: no training state in this output folder")
        st = load_tensors(path, "nightloc training state")
        if not isinstance(st, dict) or st.get("format") != STATE_FORMAT:
            raise FormatError(path, "not a nightloc training state")
        old = _flat(json.loads(st["config"]))
        new = _flat(self.cfg.to_dict())
        diff = [k for k in new if k not in RESUMABLE and old.get(k) != new[k]]
        if diff:
            k = diff[0]
            raise FormatError(
                path, f"config differs from the run being resumed: {k} = {old.get(k)!r} there, {new[k]!r} now"
            )
        return st

    # -- whitening ------------------------------------------------------------------------------
    def fit_classifier(self) -> dict | None:
        """The condition classifier on the training images' bins (``[classifier]``), or None
        when it is off or the training images span one bin only."""
        c = self.cfg.classifier
        if not c.enable:
            return None
        from .classifier import train_classifier

        # the images training uses: with a pose or a place (unposed queries are test queries)
        recs = [
            r
            for r in (*self.split.train_db, *self.split.train_queries)
            if r.pose is not None or r.place is not None
        ]
        if len({self.bins.bin_of(r.condition) for r in recs}) < 2:
            self.log("classifier: the training images span one bin; no condition classifier")
            return None
        return train_classifier(
            recs,
            self.bins,
            per_bin=c.per_bin,
            held_out=c.held_out,
            seed=self.cfg.optim.seed,
            l2=c.l2,
            log=self.log,
            show_progress=self.show,
        )

    def fit_whitening(self, max_side: int | None = None, quiet: bool = False) -> dict | None:
        """Learned whitening on descriptors of the test recipe (at ``max_side`` when given) of
        positive pairs balanced across conditions (synthetic night twins left out)."""
        wc, tc = self.cfg.whitening, self.cfg.test
        if not wc.enable:
            return None
        rng = np.random.default_rng([self.cfg.optim.seed, 104729])
        miner = self.miner
        pairs = miner.pairs(rng, wc.n_pairs, exclude_conditions=[SYNTHETIC_NIGHT])
        images = sorted({i for p in pairs for i in p})
        ex = self.extract(
            [miner.records[i] for i in images],
            max_side or tc.max_side,
            tc.scales,
            device=self.device,
            batch_size=self.cfg.optim.eval_batch,
            loader=self.loader,
            show_progress=self.show,
            label="whitening",
        )
        # fitted once, on rank 0, from the descriptors every rank described a share of
        row = {images[k]: j for j, k in enumerate(ex.index)}
        white, pairs = self._learn_on_pairs(ex.descriptors, row, pairs)
        if white is None:
            self.log("whitening skipped: no readable positive pair")
            return None
        if not quiet:
            kinds = Counter(
                "-".join(sorted((miner.records[a].condition, miner.records[b].condition))) for a, b in pairs
            )
            top = ", ".join(f"{k} {v}" for k, v in kinds.most_common(6))
            self.log(
                f"whitening: {len(pairs)} positive pairs ({top}), "
                f"{ex.descriptors.shape[1]} -> {white['proj'].shape[0]} dims, "
                f"shrinkage {white['shrinkage']:.3f}" + (" (Ledoit-Wolf)" if wc.shrinkage == "auto" else "")
            )
        return white


#: the environment that picks the numeric kernels of training (nightloc-demo pins them)
KERNEL_ENV = ("ATEN_CPU_CAPABILITY", "DNNL_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES")


def kernels() -> dict[str, Any]:
    """The numeric kernels this process trains with (the same settings train the same weights):
    torch's CPU capability, threads, and the variables of :data:`KERNEL_ENV` as set."""
    return {
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        **{k: os.environ.get(k) for k in KERNEL_ENV},
    }


def best_epoch(history: Sequence[dict[str, Any]]) -> tuple[int, dict[str, float]] | None:
    """``(epoch, validation)`` of the best validation: R@1, then R@5, then the mean reciprocal
    rank (ties in R@k are common on small validation sets); the earlier epoch on full ties."""
    scored = [(h["epoch"], h["val"]) for h in history if h.get("val")]
    if not scored:
        return None
    return max(scored, key=lambda ev: (ev[1]["R@1"], ev[1]["R@5"], ev[1].get("MRR", 0.0), -ev[0]))


def _fmt(rec: dict[str, Any]) -> str:
    parts = [f"epoch {rec['epoch']}"]
    if "loss" in rec:
        parts.append(f"loss {rec['loss']:.4f}  d+ {rec['d_pos']:.3f}  d- {rec['d_neg']:.3f}")
        parts.append(f"lr {rec['lr']:.2e}")
        parts.append(f"{rec['tuples']} tuples")
    if rec.get("val"):
        v = rec["val"]
        parts.append(f"val R@1 {v['R@1']:.3f} R@5 {v['R@5']:.3f} MRR {v.get('MRR', float('nan')):.3f}")
        parts.append(f"({int(v['n'])} queries)")
        if "raw R@1" in v:
            parts.append(f"unwhitened R@1 {v['raw R@1']:.3f}")
    if "seconds" in rec:
        parts.append(f"{rec['seconds']:.0f}s")
    return "  ".join(parts)


def fit(
    config: TrainConfig,
    resume: bool = False,
    dataset: Dataset | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    show_progress: bool = True,
) -> Path:
    """Train as configured and return the final checkpoint (``output.dir/output.name``).

    ``dataset`` replaces reading ``config.data.path`` (e.g. a Nordland place range).
    ``resume`` continues the run in ``output.dir``; without it an existing run there is
    refused unless ``overwrite``. Under ``torchrun`` this process joins the others (gloo on
    CPU, nccl on CUDA) and rank 0 writes the files.
    """
    config.validate()
    d = from_env(resolve_device(config.optim.device).type)
    try:
        tr = train_run(config, resume, dataset, overwrite, log, show_progress, d)
        return tr.out_dir / config.output.name
    finally:
        shutdown(d)


def run_files(config: TrainConfig) -> tuple[str, ...]:
    """The files fit writes in its output folder."""
    return (config.output.name, LAST_NAME, BEST_NAME, STATE_NAME, LOG_NAME)


def check_fit_outputs(config: TrainConfig, dataset: Dataset | None = None, replace: bool = True) -> None:
    """Before any work: the output folder must not be, lie inside or contain the dataset (fit
    never writes into its data), and the files fit writes there must not be its bin table or
    backbone weights; its parent must be a writable folder (OutputError otherwise).
    ``replace=False`` (no ``--overwrite`` or ``--resume``) also refuses a file fit would
    write that exists already (a ``model.pt`` put there by ``nightloc-train init``)."""
    out_dir = Path(config.output.dir)
    data = dataset.root if dataset is not None else config.data.path
    flag = "-o/--output ([output] dir)"
    check_outputs(
        [Output(out_dir, flag, is_dir=True, reusable=True)], [("[data] path", data)] if data else [], True
    )
    m = config.model
    used = [("[model] bins", m.bins if m.bins != "auto" else ""), ("[model] weights", m.weights)]
    used.append(("[model] pretrained", m.pretrained if isinstance(m.pretrained, str) else ""))
    files = [Output(out_dir / n, f"{flag}/{n}", reusable=replace) for n in run_files(config)]
    check_outputs(files, [(label, p) for label, p in used if p], replace)


def open_training_data(config: TrainConfig) -> Dataset:
    """The dataset ``[data]`` names (NightlocError when it names none)."""
    from nightloc.runtime.readers import open_dataset

    if not config.data.path:
        raise NightlocError("no dataset: set [data] path in the config or pass --data")
    return open_dataset(config.data.path, kind=config.data.kind, missing=config.data.missing)


def check_config(
    config: TrainConfig,
    config_path: str | os.PathLike | None = None,
    dataset: Dataset | None = None,
    resume: bool = False,
) -> list[str]:
    """``fit --check``: set up what training sets up before its first epoch (outputs, dataset,
    bins, split, anchors with positives, the network from its weights), train and write
    nothing, and return the plan's lines (:mod:`.check`); NightlocError when it cannot train."""
    config.validate()
    check_fit_outputs(config, dataset)
    dataset = dataset if dataset is not None else open_training_data(config)
    head = data_plan(config, config_path, dataset)
    notes: list[str] = []
    tr = Trainer(config, dataset, Path(config.output.dir), notes.append, show_progress=False)
    setup = Setup(
        bins=tr.bins,
        miner=tr.miner,
        bin_of=tr.bin_of,
        white_miner=tr.miner,
        out_dim=tr.model.out_dim,
        device=str(tr.device),
        validation=None if tr._val is None else (len(tr._val[0]), len(tr._val[1])),
        val_side=None if tr._val is None else tr.validation_side(),
        notes=notes,
    )
    has_run = any((Path(config.output.dir) / n).exists() for n in run_files(config))
    return head + plan(config, setup, has_run, resume)


def train_run(
    config: TrainConfig,
    resume: bool = False,
    dataset: Dataset | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    show_progress: bool = True,
    dist: Dist | None = None,
) -> Trainer:
    """:func:`fit` in a process group that the caller manages; the finished :class:`Trainer`."""
    dist = dist or Dist()
    log = log or (lambda s: click.echo(s, err=True))
    config.validate()
    out_dir = Path(config.output.dir)
    if not resume and (out_dir / STATE_NAME).exists() and not overwrite:
        raise NightlocError(
            f"{out_dir}: already holds a training run (use --resume, --overwrite or another -o)"
        )
    check_fit_outputs(config, dataset, replace=resume or overwrite)
    dataset = dataset if dataset is not None else open_training_data(config)
    # bad bins, data or weights: nothing written
    tr = Trainer(config, dataset, out_dir, log, show_progress, dist)
    log = tr.log
    if dist.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    log(f"{tr.miner.summary()}; device {tr.device}; bins {', '.join(tr.bins.names)}")
    if resume:
        tr.restore()
        log(f"resumed after epoch {tr.epoch}")
    if not tr.history:
        rec: dict[str, Any] = {"epoch": 0, "val": tr.validate()}
        tr.history.append(rec)
        tr.save(best=rec["val"] is not None)
        log(_fmt(rec))
    while tr.epoch < config.optim.epochs:
        best = tr.best_epoch()
        if config.optim.patience and best is not None and tr.epoch - best[0] >= config.optim.patience:
            log(f"early stop: no better validation R@1 for {config.optim.patience} epochs")
            break
        t0 = time.time()
        rng = seed_all(config.optim.seed, tr.epoch)
        tr.loader.epoch = tr.epoch
        lr = tr.opt.param_groups[0]["lr"]
        tuples = tr.mine(rng)
        stats = tr.train_epoch(tuples)
        tr.epoch += 1
        dist.check_same(tr.model, f"epoch {tr.epoch}")
        rec = {"epoch": tr.epoch, **stats, "lr": lr, "val": tr.validate(), "seconds": time.time() - t0}
        tr.history.append(rec)
        tr.save(best=tr.best_epoch() is not None and tr.best_epoch()[0] == tr.epoch)
        log(_fmt(rec))
    best = tr.best_epoch()
    kept = best[0] if config.optim.keep == "best" and best is not None else tr.epoch
    untrained = kept == 0 and tr.epoch > 0  # trained epochs ran, none beat the starting network
    if kept != tr.epoch:
        state = load_checkpoint(out_dir / BEST_NAME)[0].state_dict() if dist.is_main else None
        tr.model.load_state_dict(dist.broadcast(state))
        assert best is not None
        log(f"keeping epoch {kept} (best validation R@1 {best[1]['R@1']:.3f}; last epoch {tr.epoch})")
    white = tr.fit_whitening()
    final = out_dir / config.output.name
    ck = _checkpoint_config(config)
    ck["epoch"] = kept
    ck["kept_untrained"] = untrained
    classifier = tr.fit_classifier() if dist.is_main else None
    if dist.is_main:
        save_checkpoint(final, tr.model, ck, white, classifier)
        log_doc = {
            "config": config.to_dict(),
            "kernels": kernels(),
            "history": tr.history,
            "kept_epoch": kept,
            "kept_untrained": untrained,
        }
        write_json_atomic(out_dir / LOG_NAME, log_doc)
    dist.barrier()  # every rank returns once the checkpoint exists
    log(f"wrote {final} (epoch {kept} of {tr.epoch}" + (f": {KEPT_UNTRAINED})" if untrained else ")"))
    return tr


@click.command("fit", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="training config (TOML)")
@click.option("--data", "data_path", help="dataset folder (overrides [data] path)")
@click.option(
    "--weights",
    help="backbone weights file (overrides [model] weights; a torchvision resnet50 state_dict for ResNet-50)",
)
@click.option(
    "--check",
    is_flag=True,
    help="validate the config against its data and print the plan (images, bins, anchors, tuples per "
    "epoch, whitening pairs); train nothing",
)
@click.option("--resume", is_flag=True, help="continue the run in the output folder")
@click.option(
    "--n-specific",
    type=click.IntRange(0, 4),
    help="override [model] n_specific: N_S, the condition-specific blocks (the paper compares 0, 2, 3, 4)",
)
@click.option("--epochs", type=int, help="override [optim] epochs")
@click.option("--lr", type=float, help="override [optim] lr")
@click.option("--seed", type=int, help="override [optim] seed")
@click.option("--device", help="auto | cpu | cuda | cuda:N")
@click.option("-o", "--output", "output_dir", help="output folder (overrides [output] dir)")
@click.option("--overwrite", is_flag=True, help="replace a finished or unfinished run in the output folder")
@click.option("--quiet", is_flag=True, help="no progress bars")
@friendly_errors
def fit_command(
    config_path: str | None,
    data_path: str | None,
    weights: str | None,
    check: bool,
    resume: bool,
    n_specific: int | None,
    epochs: int | None,
    lr: float | None,
    seed: int | None,
    device: str | None,
    output_dir: str | None,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Train a condition-expert network (contrastive tuples, hard negatives, whitening).

    Named recipes: ``--config configs/paper-resnet50.toml`` (the paper's) or
    ``configs/cpu-efficientnet.toml``; ``--check`` prints the plan without training."""
    overrides = {
        "data.path": data_path,
        "model.weights": weights,
        "model.n_specific": n_specific,
        "optim.epochs": epochs,
        "optim.lr": lr,
        "optim.seed": seed,
        "optim.device": device,
        "output.dir": output_dir,
    }
    cfg = load_config(config_path, overrides)
    if check:
        click.echo("\n".join(check_config(cfg, config_path, resume=resume)))
        return
    path = fit(cfg, resume=resume, overwrite=overwrite, show_progress=not quiet)
    if os.environ.get("RANK", "0") == "0":  # under torchrun, one line, from rank 0
        click.echo(str(path))
