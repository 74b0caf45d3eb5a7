"""Learned whitening, numpy form: the one function every numpy path applies it with.

A whitening is ``{"mean": (D,), "proj": (d, D)}`` (float32; ``whitening.npz`` of an exported
model, ``white`` of a checkpoint); a descriptor ``x`` becomes ``l2n(proj @ (x - mean))``.
The runtime (:class:`nightloc.runtime.describe.describer.Describer`, multi-scale), training
(:mod:`nightloc.train.whitening`, :mod:`nightloc.train.extract`) and the benchmarks use
:func:`apply_whitening`; the torch form is :func:`nightloc.train.functional.whiten` and the
exported graph folds the same affine map into one MatMul plus bias.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.errors import FormatError, MismatchError
from ..imaging.preprocess import l2n


def check_whitening(whitening: dict) -> None:
    """Raise ValueError unless ``whitening`` is a finite ``{"mean": (D,), "proj": (d, D)}``."""
    if not isinstance(whitening, dict) or not {"mean", "proj"} <= set(whitening):
        raise ValueError("whitening must be a dict with 'mean' and 'proj'")
    mean, proj = np.asarray(whitening["mean"]), np.asarray(whitening["proj"])
    if mean.ndim != 1 or proj.ndim != 2 or proj.shape[1] != mean.shape[0]:
        raise ValueError(f"whitening shapes do not fit: mean {mean.shape}, proj {proj.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(proj))):
        raise ValueError("whitening contains NaN or inf")


def apply_whitening(x: np.ndarray, whitening: dict[str, np.ndarray], check: bool = True) -> np.ndarray:
    """``l2n(proj @ (x - mean))`` for one descriptor (D,) or a batch (N, D), float32.

    ``check=False`` skips :func:`check_whitening` (for a whitening checked once on loading,
    as :func:`load_whitening` does); the dimension of ``x`` is always checked.
    """
    if check:
        check_whitening(whitening)
    x = np.asarray(x, dtype=np.float32)
    mean = np.asarray(whitening["mean"], dtype=np.float32)
    proj = np.asarray(whitening["proj"], dtype=np.float32)
    if x.shape[-1] != mean.shape[0]:
        raise ValueError(f"descriptor dimension {x.shape[-1]} does not match whitening {mean.shape[0]}")
    return l2n((x - mean) @ proj.T).astype(np.float32)


def load_whitening(path: str | os.PathLike, pooled_dim: int, descriptor_dim: int) -> dict[str, np.ndarray]:
    """``{"mean": (D,), "proj": (d, D)}`` from ``whitening.npz``, shapes and finiteness checked."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            mean = np.asarray(z["mean"], dtype=np.float32)
            proj = np.asarray(z["proj"], dtype=np.float32)
    except KeyError as e:
        raise FormatError(path, f"whitening file lacks array {e}") from None
    except (OSError, ValueError) as e:
        raise FormatError(path, f"not a readable .npz whitening file ({e})") from None
    if mean.shape != (pooled_dim,) or proj.shape != (descriptor_dim, pooled_dim):
        raise MismatchError(
            f"{path}: whitening shapes mean {mean.shape}, proj {proj.shape} do not match the "
            f"manifest (pooled_dim {pooled_dim}, descriptor_dim {descriptor_dim})"
        )
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(proj))):
        raise FormatError(path, "whitening contains NaN or inf")
    return {"mean": mean, "proj": proj}
