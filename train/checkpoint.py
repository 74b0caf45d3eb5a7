"""``model.pt``: tensors plus a JSON config, loadable with ``weights_only=True``.

Layout (contract 3)::

    {"format": "nightloc-checkpoint", "format_version": 1, "config": <json str>,
     "state_dict": {...tensors}, "whitening": {"mean": T, "proj": T} | None,
     "classifier": {"config": <json str>, "head": {...}, "features": {...}} (optional)}
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import os
import pickle
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.io_utils import atomic_open

from .model import ConditionExpertNet, build_model

FORMAT = "nightloc-checkpoint"
FORMAT_VERSION = 1
DEFAULT_SCALES = [1.0, 0.7071, 0.5]
DEFAULT_MAX_SIDE = 1024
REQUIRED_KEYS = ("arch", "n_specific", "bins")


def nightloc_version() -> str:
    try:
        return metadata.version("nightloc")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "0.0.0"


def make_config(model: ConditionExpertNet, **fields: Any) -> dict[str, Any]:
    """A complete checkpoint config for ``model``; ``fields`` override the defaults."""
    cfg: dict[str, Any] = {
        "arch": model.arch,
        "n_specific": model.n_specific,
        "bins": model.bins.to_dict(),
        "max_side": DEFAULT_MAX_SIDE,
        "scales": list(DEFAULT_SCALES),
        "gem_p": float(model.gem.p.detach()),
        "pretrained": True,
        #: the named recipe of the training config (``[recipe] name``); None: not trained by one
        "recipe": None,
        "train": None,
        "nightloc_version": nightloc_version(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    cfg.update(fields)
    return cfg


def _whitening_tensors(whitening: dict | None) -> dict[str, torch.Tensor] | None:
    if whitening is None:
        return None
    mean = torch.as_tensor(np.asarray(whitening["mean"], dtype=np.float32))
    proj = torch.as_tensor(np.asarray(whitening["proj"], dtype=np.float32))
    if mean.ndim != 1 or proj.ndim != 2 or proj.shape[1] != mean.shape[0]:
        shapes = f"mean {tuple(mean.shape)} / proj {tuple(proj.shape)}"
        raise ValueError(f"whitening shapes {shapes}: need (D,) and (d, D)")
    return {"mean": mean.contiguous(), "proj": proj.contiguous()}


def save_checkpoint(
    path: str | os.PathLike,
    model: ConditionExpertNet,
    config: dict[str, Any],
    whitening: dict | None = None,
    classifier: dict | None = None,
) -> Path:
    """Write ``model.pt`` atomically. ``config`` is completed from the model (arch, bins, gem_p...);
    ``classifier``: the condition classifier entry (:func:`nightloc.train.classifier.pack`)."""
    cfg = make_config(model, **{k: v for k, v in config.items() if k not in ("arch", "n_specific", "bins")})
    cfg["gem_p"] = float(model.gem.p.detach())
    white = _whitening_tensors(whitening)
    if white is not None and white["mean"].shape[0] != model.out_dim:
        raise ValueError(f"whitening is for D={white['mean'].shape[0]}, the model gives D={model.out_dim}")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(cfg),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
        "whitening": white,
    }
    if classifier is not None:
        payload["classifier"] = classifier
    return _write(path, payload)


def _write(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    with atomic_open(path, "wb") as f:
        f.write(buf.getvalue())
    return path


def replace_classifier(src: str | os.PathLike | dict, out: str | os.PathLike, classifier: dict) -> Path:
    """Copy checkpoint ``src`` (a path, or what :func:`read_checkpoint` read from one) to ``out``
    (atomically; may be the same file) with a new classifier."""
    raw = dict(read_checkpoint(src) if not isinstance(src, dict) else src)
    raw["config"] = json.dumps(raw["config"])
    raw["classifier"] = classifier
    return _write(out, raw)


def load_tensors(path: Path, what: str = "torch checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` with one-line errors naming the file: a file that
    carries pickled code or objects is refused, a corrupt one says so (``what`` names the kind)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        lines = [ln.strip() for ln in str(e).splitlines()]
        glob = next((ln for ln in lines if "GLOBAL" in ln or "global" in ln), None)
        if glob is not None:
            raise FormatError(
                path,
                f"refusing to load: it carries pickled code or objects, not plain tensors ({glob[:120]})",
            ) from None
        raise FormatError(path, f"corrupt or not a {what} (unreadable pickle data)") from None
    except (RuntimeError, EOFError, ValueError, OSError, KeyError, AttributeError, IndexError) as e:
        first = (str(e).splitlines() or [type(e).__name__])[0][:100]
        raise FormatError(path, f"corrupt or not a {what} ({first})") from None


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw checkpoint dict, validated; ``config`` parsed to a dict. Never runs pickled code."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "checkpoint not found" if not path.exists() else "not a file")
    raw = load_tensors(path, "torch checkpoint")
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        what = (
            "a bare state_dict"
            if isinstance(raw, dict) and raw and all(isinstance(v, torch.Tensor) for v in raw.values())
            else type(raw).__name__
        )
        raise FormatError(path, f"not a nightloc checkpoint (found {what}; make one with nightloc-train)")
    if raw.get("format_version") != FORMAT_VERSION:
        raise FormatError(path, f"unsupported checkpoint format_version {raw.get('format_version')!r}")
    try:
        cfg = json.loads(raw["config"])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise FormatError(path, "checkpoint config is missing or not valid JSON") from None
    missing = [k for k in REQUIRED_KEYS if k not in cfg]
    if missing:
        raise FormatError(path, f"checkpoint config lacks {', '.join(missing)}")
    if not isinstance(raw.get("state_dict"), dict):
        raise FormatError(path, "checkpoint has no state_dict")
    raw["config"] = cfg
    return raw


def load_checkpoint(path: str | os.PathLike) -> tuple[ConditionExpertNet, dict[str, Any], dict | None]:
    """``(model in eval mode, config, whitening {"mean", "proj"} as float32 numpy or None)``."""
    return checkpoint_parts(read_checkpoint(path), path)


def checkpoint_parts(
    raw: dict[str, Any], path: str | os.PathLike
) -> tuple[ConditionExpertNet, dict[str, Any], dict | None]:
    """:func:`load_checkpoint` of an already read checkpoint (``raw`` from :func:`read_checkpoint`)."""
    cfg = raw["config"]
    try:
        bins = BinTable.from_dict(cfg["bins"])
        model = build_model(cfg["arch"], int(cfg["n_specific"]), bins, pretrained=False)
        model.load_state_dict(raw["state_dict"], strict=True)
    except (ValueError, RuntimeError, TypeError, AttributeError) as e:
        first = (str(e).splitlines() or [type(e).__name__])[0][:160]
        raise FormatError(path, f"checkpoint does not match its config ({first})") from None
    white = raw.get("whitening")
    if white is not None:
        try:
            white = {k: white[k].numpy().astype(np.float32) for k in ("mean", "proj")}
        except (KeyError, TypeError, AttributeError):
            raise FormatError(path, "checkpoint whitening must be {'mean': tensor, 'proj': tensor}") from None
    return model.eval(), cfg, white
