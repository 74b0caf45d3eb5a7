"""Image + condition -> the final global descriptor (contract 4 of the export)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.errors import ImageArrayError, MismatchError
from ..imaging.images import check_array
from ..imaging.preprocess import power_mean, resize_max_side, scale_sides, to_input
from .manifest import Manifest, load_manifest, manifest_sha256
from .session import BranchSessions
from .whitening import apply_whitening, load_whitening

__all__ = ["Describer", "load_whitening"]


class Describer:
    """Turns RGB uint8 images into descriptors with the branch of their condition's bin.

    Single scale: the graph's ``descriptor`` output. Several scales: one run per side of
    ``scale_sides(max_side, scales)``, ``power_mean`` of the ``pooled`` outputs with
    ``gem_p``, then ``whitening.npz`` and L2.
    """

    def __init__(
        self,
        model_dir: str | os.PathLike,
        precision: str = "fp32",
        threads: int | None = None,
        verify: bool = True,
        share_weights: bool | None = None,
    ) -> None:
        """``share_weights``: see :class:`BranchSessions` (None = when the model allows it)."""
        self.model_dir = Path(model_dir)
        self.manifest: Manifest = load_manifest(self.model_dir, verify=verify)
        self.manifest_hash: str = manifest_sha256(self.model_dir)
        self.sessions = BranchSessions(self.model_dir, self.manifest, precision, threads, share_weights)
        m = self.manifest
        self.sides: list[int] = scale_sides(m.max_side, list(m.scales))
        self.whitening: dict[str, np.ndarray] | None = None
        if m.whitening:
            self.whitening = load_whitening(
                self.model_dir / m.whitening["file"], m.pooled_dim, m.descriptor_dim
            )

    @property
    def dim(self) -> int:
        return int(self.manifest.descriptor_dim)

    @property
    def precision(self) -> str:
        return self.sessions.precision

    def bin_for(self, condition: str) -> str:
        """Bin of a condition or bin name; UnknownConditionError lists the valid names."""
        return self.manifest.bin_for(condition)

    def describe(self, img: np.ndarray, condition: str) -> np.ndarray:
        """Descriptor ``(d,)`` float32, L2-normalised, of an RGB uint8 ``(H, W, 3)`` image."""
        return self.describe_bin(img, self.bin_for(condition))

    def describe_bin(self, img: np.ndarray, bin_name: str) -> np.ndarray:
        """As :meth:`describe`, for a bin name."""
        check_array(img, max_pixels=None)  # shape, type, empty: ImageArrayError (a ValueError)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ImageArrayError(
                f"<array>: expected an RGB uint8 (H, W, 3) image, got {img.dtype} {img.shape}"
            )
        if len(self.sides) == 1:
            x = to_input(resize_max_side(img, self.sides[0]))
            (d,) = self.sessions.run(bin_name, x, ["descriptor"])
            out = np.asarray(d[0], dtype=np.float32)
        else:
            pooled = []
            for side in self.sides:
                x = to_input(resize_max_side(img, side))
                (p,) = self.sessions.run(bin_name, x, ["pooled"])
                pooled.append(np.asarray(p[0], dtype=np.float32))
            out = power_mean(pooled, float(self.manifest.gem_p))
            if self.whitening is not None:  # checked by load_whitening
                out = apply_whitening(out, self.whitening, check=False)
            out = out.astype(np.float32)
        if out.shape != (self.dim,):
            raise MismatchError(
                f"{self.sessions.file_of(bin_name)}: descriptor has shape {out.shape}, "
                f"the manifest says ({self.dim},)"
            )
        return out
