"""Descriptors in torch for a list of image records (training, mining, validation, whitening).

Pixels go through exactly the runtime's steps (``runtime.images.read_image``,
``preprocess.resize_max_side`` at ``preprocess.scale_sides(max_side, scales)``,
``preprocess.to_input``), the scales are combined by ``preprocess.power_mean`` with the
network's GeM p, and whitening, when given, is ``runtime.whitening.apply_whitening``: a descriptor from here
and one from the exported ONNX runtime see identical inputs.
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np
import torch

from nightloc.runtime.core.errors import ImageError
from nightloc.runtime.core.progress import progress_bar
from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.describe.whitening import apply_whitening
from nightloc.runtime.imaging.images import header_size, read_image
from nightloc.runtime.imaging.preprocess import power_mean, resize_max_side, scale_sides, to_input

#: cache key "side" of an image kept at its own size (see :meth:`ImageLoader.load`)
SOURCE = 0
#: pixels (longest side squared, summed over a batch) one no-grad forward pass takes at most,
#: whatever ``optim.eval_batch`` says: one image at 1024 px, 8 at 362 px, 32 at 181 px or less.
#: EfficientNet-Lite0 on 1 CPU thread (torch 2.13): 4 x 1024 px peaked at 1.71 GB RSS, 1 x 1024
#: px at 0.63 GB; 32 x 362 px at 1.73 GB (0.77 s/image), 8 x 362 px at 0.71 GB (0.38 s/image).
EVAL_BATCH_PIXELS = 1024 * 1024
#: bytes of a file read for its image size (:func:`largest_side`; the whole file when the header is later)
HEADER_BYTES = 1 << 16


class ImageLoader:
    """Read + resize images, keeping the resized pixels in an LRU cache of ``cache_mib`` MiB."""

    def __init__(self, cache_mib: int = 1024) -> None:
        self.capacity = int(cache_mib) << 20
        self.size = 0
        self._cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        #: path -> problem, for every image that failed once (not retried)
        self.bad: dict[str, str] = {}

    def load(self, record: ImageRecord, side: int) -> np.ndarray:
        """RGB uint8 with longest side ``side``; raises ImageError (remembered) when unreadable.

        An image asked for above its own size (a 96-px image at a 1024-px test side) is kept
        at its own size and enlarged on every load: the cache never holds enlarged pixels.
        """
        key = (str(record.path), int(side))
        if key[0] in self.bad:
            raise ImageError(self.bad[key[0]])
        img = self._get(key)
        if img is not None:
            return img
        src = self._get((key[0], SOURCE))
        fresh = src is None
        if src is None:
            try:
                src = read_image(record.path)
            except ImageError as e:
                self.bad[key[0]] = str(e)
                raise
        img = resize_max_side(src, side)
        if max(img.shape[:2]) <= max(src.shape[:2]):
            self._put(key, img)
        elif fresh:
            self._put((key[0], SOURCE), src)
        return img

    def _get(self, key: tuple[str, int]) -> np.ndarray | None:
        img = self._cache.get(key)
        if img is not None:
            self._cache.move_to_end(key)
        return img

    def _put(self, key: tuple[str, int], img: np.ndarray) -> None:
        if self.capacity and img.nbytes <= self.capacity:
            self._cache[key] = img
            self.size += img.nbytes
            while self.size > self.capacity:
                _, old = self._cache.popitem(last=False)
                self.size -= old.nbytes


@dataclass
class Extracted:
    """Descriptors of the records that could be read.

    ``descriptors[k]`` belongs to ``records[index[k]]``; ``failed`` lists
    ``(record name, problem)`` of the skipped ones.
    """

    descriptors: np.ndarray
    index: np.ndarray
    failed: list[tuple[str, str]] = field(default_factory=list)

    def full(self, n: int, fill: float = np.nan) -> np.ndarray:
        """(n, D) array with ``fill`` in the rows of failed records."""
        out = np.full((n, self.descriptors.shape[1]), fill, dtype=np.float32)
        out[self.index] = self.descriptors
        return out


def largest_side(records: Sequence[ImageRecord]) -> int | None:
    """The longest image side among ``records``, read from their headers (no decoding);
    unreadable files are left out (None: none could be read)."""
    best: int | None = None
    for r in records:
        try:
            with open(r.path, "rb") as f:
                head = f.read(HEADER_BYTES)
            try:
                w, h = header_size(head, r.path)
            except ImageError:  # a header beyond the first bytes (a JPEG with a large EXIF block)
                w, h = header_size(Path(r.path).read_bytes(), r.path)
        except (OSError, ImageError):
            continue
        best = max(best or 0, w, h)
    return best


def batch_tensor(images: Sequence[np.ndarray]) -> torch.Tensor:
    """Same-shaped RGB uint8 images -> float32 (B, 3, H, W) in [0, 1] via ``to_input``."""
    return torch.from_numpy(np.concatenate([to_input(im) for im in images], axis=0))


def forward_images(
    model: torch.nn.Module,
    images: Sequence[np.ndarray],
    bin_idx: Sequence[int],
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Descriptors (B, D) of images of any sizes: same-sized ones run as one batch."""
    groups: dict[tuple[int, ...], list[int]] = defaultdict(list)
    for k, im in enumerate(images):
        groups[im.shape].append(k)
    parts: list[torch.Tensor] = []
    order: list[int] = []
    for ks in groups.values():
        x = batch_tensor([images[k] for k in ks]).to(device)
        b = torch.as_tensor([bin_idx[k] for k in ks], dtype=torch.long, device=device)
        parts.append(model(x, b))
        order.extend(ks)
    out = torch.cat(parts, 0)
    if order != sorted(order):
        inv = torch.as_tensor(np.argsort(order), device=out.device)
        out = out.index_select(0, inv)
    return out


def progress(length: int, label: str, show: bool = True) -> contextlib.AbstractContextManager:
    """A progress bar on stderr, lines when it is not a terminal (a no-op when ``show`` is False)."""
    return progress_bar(length, label, show)


def extract_descriptors(
    model: torch.nn.Module,
    records: Sequence[ImageRecord],
    max_side: int,
    scales: Sequence[float] = (1.0,),
    whitening: dict | None = None,
    device: torch.device | str = "cpu",
    batch_size: int = 32,
    bin_name: str | None = None,
    loader: ImageLoader | None = None,
    bin_of: Callable[[ImageRecord], int] | None = None,
    strict: bool = False,
    show_progress: bool = True,
    label: str = "descriptors",
) -> Extracted:
    """Multi-scale descriptors of ``records`` in eval mode without gradients.

    Each record runs through the branch of its condition's bin (or ``bin_name`` for all, or
    the bin position ``bin_of(record)`` gives);
    the per-scale GeM + L2 descriptors are combined by a power mean with the model's GeM
    p. Unreadable images are reported on stderr and skipped (``strict``: raised).
    ``batch_size`` images run per forward pass, fewer at large sides (:data:`EVAL_BATCH_PIXELS`).
    """
    loader = loader or ImageLoader(cache_mib=0)
    sides = scale_sides(int(max_side), list(scales))
    batch_size = max(1, min(int(batch_size), EVAL_BATCH_PIXELS // (max(sides) ** 2)))
    p = float(model.gem.p.detach().cpu())
    bins = model.bins
    was_training = model.training
    model.eval()
    descs: list[np.ndarray] = []
    index: list[int] = []
    failed: list[tuple[str, str]] = []
    try:
        with torch.no_grad(), progress(len(records), label, show_progress) as bar:
            for start in range(0, len(records), batch_size):
                chunk = list(range(start, min(start + batch_size, len(records))))
                imgs: dict[int, list[np.ndarray]] = {}
                for i in chunk:
                    try:
                        imgs[i] = [loader.load(records[i], s) for s in sides]
                    except ImageError as e:
                        if strict:
                            raise
                        failed.append((records[i].name, str(e)))
                        click.echo(f"Warning: skipped {e}", err=True)
                ok = [i for i in chunk if i in imgs]
                if ok:
                    if bin_of is not None:
                        bidx = [bin_of(records[i]) for i in ok]
                    else:
                        bidx = [bins.index_of(bin_name or records[i].condition) for i in ok]
                    per_scale = [
                        forward_images(model, [imgs[i][s] for i in ok], bidx, device).float().cpu().numpy()
                        for s in range(len(sides))
                    ]
                    d = power_mean(per_scale, p)
                    descs.append(d.astype(np.float32))
                    index.extend(ok)
                bar.update(len(chunk))
    finally:
        model.train(was_training)
    dim = int(getattr(model, "out_dim", 0))
    D = np.concatenate(descs, 0) if descs else np.zeros((0, dim), np.float32)
    if whitening is not None and len(D):
        D = apply_whitening(D, whitening)
    return Extracted(D, np.asarray(index, dtype=np.int64), failed)
