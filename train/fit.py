"""``nightloc-train fit``: siamese contrastive training of a condition-expert network.

One epoch (cirtorch / the paper): resample ``n_ref_per_epoch`` reference anchors and query
anchors equally per condition, each with up to ``n_pos`` positives; embed the anchors and a
fresh negative pool in eval mode and mine ``n_neg`` hard negatives per anchor (one per
place); then train on the tuples with the contrastive loss, Adam and frozen BatchNorm, one
optimiser step per ``batch_tuples`` tuples; decay the learning rate exponentially.
Every epoch writes ``last.pt`` (a checkpoint) and ``train_state.pt`` (model, optimiser and
scheduler state, for ``--resume``); randomness is drawn from ``(seed, epoch)``, so a resumed
run continues exactly as an uninterrupted one. After the last epoch learned whitening is
fitted on multi-scale descriptors of positive pairs and stored in the final checkpoint.
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click
import numpy as np
import torch

from nightloc.runtime.cli_common import friendly_errors
from nightloc.runtime.conditions import ROBOTCAR_CONDITIONS, BinTable
from nightloc.runtime.errors import FormatError, ImageError, NightlocError, UnknownConditionError
from nightloc.runtime.io_utils import atomic_open, write_json_atomic
from nightloc.runtime.records import Dataset, ImageRecord

from .checkpoint import save_checkpoint
from .config import TrainConfig, load_config
from .extract import ImageLoader, extract_descriptors, forward_images, progress
from .loss import contrastive_loss, pair_distances
from .model import ConditionExpertNet, build_model, freeze_batchnorm
from .tuples import TrainTuple, TupleMiner, recall_at_k, retrieval_ground_truth, split_dataset
from .whitening import learn_whitening

STATE_NAME = "train_state.pt"
LAST_NAME = "last.pt"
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
}


# -- setup helpers ------------------------------------------------------------------------------
def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise NightlocError(f"device {name!r} requested but CUDA is not available (use --device cpu)")
    return dev


def resolve_bins(spec: str, conditions: Sequence[str]) -> BinTable:
    """The bin table named by ``model.bins`` for data with these conditions (in order)."""
    conds = list(dict.fromkeys(conditions))
    if spec == "auto":
        spec = "paper" if all(c in ROBOTCAR_CONDITIONS for c in conds) else "conditions"
    if spec == "paper":
        bins = BinTable.paper()
    elif spec == "single":
        bins = BinTable.single("all", conds)
    elif spec == "conditions":
        bins = BinTable.from_mapping({c: [c] for c in conds})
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
    return {
        "max_side": cfg.model.max_side,
        "scales": list(cfg.model.scales),
        "pretrained": cfg.model.pretrained,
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


class Trainer:
    """State of one training run (built by :func:`fit`)."""

    def __init__(
        self,
        cfg: TrainConfig,
        dataset: Dataset,
        out_dir: Path,
        log: Callable[[str], None],
        show_progress: bool,
    ) -> None:
        self.cfg, self.out_dir, self.log, self.show = cfg, out_dir, log, show_progress
        self.device = resolve_device(cfg.optim.device)
        torch.set_num_threads(cfg.optim.threads)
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
        self.miner = TupleMiner(
            self.split.train_db, self.split.train_queries, cfg.tuples, dataset.place_tolerance
        )
        self.loader = ImageLoader(cfg.data.cache_mib)
        torch.manual_seed(cfg.optim.seed)
        self.model = build_model(cfg.model.arch, cfg.model.n_specific, self.bins, cfg.model.pretrained)
        freeze_batchnorm(self.model)
        self.model.to(self.device)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
        self.sched = torch.optim.lr_scheduler.ExponentialLR(self.opt, gamma=math.exp(-cfg.optim.lr_decay))
        self.epoch = 0
        self.history: list[dict[str, Any]] = []
        self._val = self._validation_set()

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

    def validate(self) -> dict[str, float] | None:
        """Recall@1/5 of the validation queries against the validation database (scale 1)."""
        if self._val is None:
            return None
        queries, db, gt = self._val
        kw = dict(
            max_side=self.cfg.model.max_side,
            scales=[1.0],
            device=self.device,
            batch_size=self.cfg.optim.eval_batch,
            loader=self.loader,
            show_progress=self.show,
        )
        q = extract_descriptors(self.model, queries, label="validation queries", **kw)
        d = extract_descriptors(self.model, db, label="validation database", **kw)
        if not len(q.index) or not len(d.index):
            return None
        sims = q.descriptors @ d.descriptors.T
        ranks = d.index[np.argsort(-sims, axis=1, kind="stable")[:, :5]]
        return recall_at_k(ranks, [gt[i] for i in q.index], (1, 5))

    # -- one epoch ----------------------------------------------------------------------------
    def mine(self, rng: np.random.Generator) -> list[TrainTuple]:
        """This epoch's tuples with hard negatives from a pool embedded by the current model."""
        m = self.miner
        anchors = m.sample_anchors(rng)
        positives = [m.sample_positives(a, rng) for a in anchors]
        pool = m.sample_pool(rng)
        need = sorted(set(anchors) | set(pool.tolist()))
        ex = extract_descriptors(
            self.model,
            [m.records[i] for i in need],
            self.cfg.model.max_side,
            [1.0],
            device=self.device,
            batch_size=self.cfg.optim.eval_batch,
            loader=self.loader,
            show_progress=self.show,
            label="mining negatives",
        )
        row = {need[k]: j for j, k in enumerate(ex.index)}
        ok = [k for k, a in enumerate(anchors) if a in row]
        pool_ok = np.array([i for i in pool.tolist() if i in row], dtype=np.int64)
        pool_desc = ex.descriptors[[row[i] for i in pool_ok]] if len(pool_ok) else None
        anchor_desc = ex.descriptors[[row[anchors[k]] for k in ok]]
        return m.tuples(
            [anchors[k] for k in ok],
            [positives[k] for k in ok],
            anchor_desc,
            pool_ok if len(pool_ok) else None,
            pool_desc,
            rng,
        )

    def train_epoch(self, tuples: list[TrainTuple]) -> dict[str, float]:
        cfg = self.cfg
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        losses, dps, dns = [], [], []
        skipped = in_batch = 0
        with progress(len(tuples), f"epoch {self.epoch + 1}/{cfg.optim.epochs}", self.show) as bar:
            for t in tuples:
                recs = [self.miner.records[i] for i in t.indices]
                try:
                    images = [self.loader.load(r, cfg.model.max_side) for r in recs]
                except ImageError as e:
                    skipped += 1
                    click.echo(f"Warning: tuple skipped: {e}", err=True)
                    bar.update(1)
                    continue
                bidx = [self.bins.index_of(r.condition) for r in recs]
                loss, dp, dn = tuple_loss(
                    self.model, images, bidx, len(t.positives), cfg.optim.margin, self.device
                )
                loss.backward()
                losses.append(float(loss.detach()))
                dps.append(dp)
                dns.append(dn)
                in_batch += 1
                if in_batch == cfg.optim.batch_tuples:
                    self.opt.step()
                    self.opt.zero_grad(set_to_none=True)
                    in_batch = 0
                bar.update(1)
            if in_batch:
                self.opt.step()
                self.opt.zero_grad(set_to_none=True)
        self.sched.step()
        return {
            "loss": float(np.mean(losses)) if losses else float("nan"),
            "d_pos": float(np.mean(dps)) if dps else float("nan"),
            "d_neg": float(np.mean(dns)) if dns else float("nan"),
            "tuples": len(losses),
            "skipped": skipped,
        }

    # -- state ------------------------------------------------------------------------------------
    def save(self) -> None:
        cfg = self.cfg
        ck_cfg = _checkpoint_config(cfg)
        save_checkpoint(self.out_dir / LAST_NAME, self.model, ck_cfg, None)
        if cfg.output.keep_every_epoch:
            save_checkpoint(self.out_dir / f"epoch_{self.epoch:03d}.pt", self.model, ck_cfg, None)
        state = {
            "format": STATE_FORMAT,
            "epoch": self.epoch,
            "config": json.dumps(cfg.to_dict()),
            "history": json.dumps(self.history),
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
        }
        _torch_save_atomic(state, self.out_dir / STATE_NAME)
        write_json_atomic(self.out_dir / LOG_NAME, {"config": cfg.to_dict(), "history": self.history})

    def restore(self) -> None:
        path = self.out_dir / STATE_NAME
        if not path.is_file():
            raise FormatError(path, "nothing to resume: no training state in this output folder")
        try:
            st = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unreadable state is one clear error
            raise FormatError(path, f"unreadable training state ({str(e).splitlines()[0][:120]})") from None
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
        self.model.load_state_dict(st["model"])
        self.model.to(self.device)
        self.opt.load_state_dict(st["optimizer"])
        self.sched.load_state_dict(st["scheduler"])
        self.epoch = int(st["epoch"])
        self.history = json.loads(st["history"])

    # -- whitening ------------------------------------------------------------------------------
    def fit_whitening(self) -> dict | None:
        wc = self.cfg.whitening
        if not wc.enable:
            return None
        rng = np.random.default_rng([self.cfg.optim.seed, 104729])
        pairs = self.miner.pairs(rng, wc.n_pairs)
        images = sorted({i for p in pairs for i in p})
        ex = extract_descriptors(
            self.model,
            [self.miner.records[i] for i in images],
            self.cfg.model.max_side,
            self.cfg.model.scales,
            device=self.device,
            batch_size=self.cfg.optim.eval_batch,
            loader=ImageLoader(self.cfg.data.cache_mib),
            show_progress=self.show,
            label="whitening",
        )
        row = {images[k]: j for j, k in enumerate(ex.index)}
        pairs = [(a, b) for a, b in pairs if a in row and b in row]
        if not pairs:
            self.log("whitening skipped: no readable positive pair")
            return None
        q = np.array([row[a] for a, _ in pairs])
        p = np.array([row[b] for _, b in pairs])
        white = learn_whitening(ex.descriptors, q, p, wc.dim, wc.shrinkage)
        self.log(
            f"whitening: {len(pairs)} positive pairs, "
            f"{ex.descriptors.shape[1]} -> {white['proj'].shape[0]} dims"
        )
        return white


def _fmt(rec: dict[str, Any]) -> str:
    parts = [f"epoch {rec['epoch']}"]
    if "loss" in rec:
        parts.append(f"loss {rec['loss']:.4f}  d+ {rec['d_pos']:.3f}  d- {rec['d_neg']:.3f}")
        parts.append(f"lr {rec['lr']:.2e}")
        parts.append(f"{rec['tuples']} tuples")
    if rec.get("val"):
        v = rec["val"]
        parts.append(f"val R@1 {v['R@1']:.3f} R@5 {v['R@5']:.3f} ({int(v['n'])} queries)")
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
    refused unless ``overwrite``.
    """
    from nightloc.runtime.readers import open_dataset

    log = log or (lambda s: click.echo(s, err=True))
    config.validate()
    out_dir = Path(config.output.dir)
    if not resume and (out_dir / STATE_NAME).exists() and not overwrite:
        raise NightlocError(
            f"{out_dir}: already holds a training run (use --resume, --overwrite or another -o)"
        )
    if dataset is None:
        if not config.data.path:
            raise NightlocError("no dataset: set [data] path in the config or pass --data")
        dataset = open_dataset(config.data.path, kind=config.data.kind)
    out_dir.mkdir(parents=True, exist_ok=True)
    tr = Trainer(config, dataset, out_dir, log, show_progress)
    log(f"{tr.miner.summary()}; device {tr.device}; bins {', '.join(tr.bins.names)}")
    if resume:
        tr.restore()
        log(f"resumed after epoch {tr.epoch}")
    if not tr.history:
        rec: dict[str, Any] = {"epoch": 0, "val": tr.validate()}
        tr.history.append(rec)
        log(_fmt(rec))
    while tr.epoch < config.optim.epochs:
        t0 = time.time()
        rng = seed_all(config.optim.seed, tr.epoch)
        lr = tr.opt.param_groups[0]["lr"]
        tuples = tr.mine(rng)
        stats = tr.train_epoch(tuples)
        tr.epoch += 1
        rec = {"epoch": tr.epoch, **stats, "lr": lr, "val": tr.validate(), "seconds": time.time() - t0}
        tr.history.append(rec)
        tr.save()
        log(_fmt(rec))
    white = tr.fit_whitening()
    final = out_dir / config.output.name
    save_checkpoint(final, tr.model, _checkpoint_config(config), white)
    write_json_atomic(out_dir / LOG_NAME, {"config": config.to_dict(), "history": tr.history})
    log(f"wrote {final} ({tr.epoch} epochs)")
    return final


@click.command("fit")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="training config (TOML)")
@click.option("--data", "data_path", help="dataset folder (overrides [data] path)")
@click.option("--resume", is_flag=True, help="continue the run in the output folder")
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
    resume: bool,
    epochs: int | None,
    lr: float | None,
    seed: int | None,
    device: str | None,
    output_dir: str | None,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Train a condition-expert network (contrastive tuples, hard negatives, whitening)."""
    cfg = load_config(config_path).override(
        {
            "data.path": data_path,
            "optim.epochs": epochs,
            "optim.lr": lr,
            "optim.seed": seed,
            "optim.device": device,
            "output.dir": output_dir,
        }
    )
    path = fit(cfg, resume=resume, overwrite=overwrite, show_progress=not quiet)
    click.echo(str(path))
