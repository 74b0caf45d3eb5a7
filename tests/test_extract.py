"""Descriptor extraction for training: the image cache and the memory of no-grad batches."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.imaging.images import read_image
from nightloc.runtime.imaging.preprocess import resize_max_side
from nightloc.train.extract import EVAL_BATCH_PIXELS, ImageLoader, extract_descriptors, largest_side
from tiny_model import make_images, write_rgb


def _records(tmp_path: Path, n: int, size: tuple[int, int] = (96, 96)) -> list[ImageRecord]:
    return [
        ImageRecord(name=f"{i}.png", path=write_rgb(tmp_path / f"{i}.png", im), condition="night")
        for i, im in enumerate(make_images(n, size, seed=3))
    ]


def test_loader_never_caches_enlarged_pixels(tmp_path):
    (r,) = _records(tmp_path, 1)
    src = read_image(r.path)
    loader = ImageLoader(cache_mib=64)
    big = loader.load(r, 1024)
    assert big.shape == (1024, 1024, 3)
    np.testing.assert_array_equal(big, resize_max_side(src, 1024))
    assert loader.size == 96 * 96 * 3  # the source, not the 3 MiB enlargement
    r.path.unlink()  # served from the cached source from now on
    np.testing.assert_array_equal(loader.load(r, 1024), big)
    np.testing.assert_array_equal(loader.load(r, 512), resize_max_side(src, 512))
    # a smaller side is cached as it is
    np.testing.assert_array_equal(loader.load(r, 48), resize_max_side(src, 48))
    assert loader.size == 96 * 96 * 3 + 48 * 48 * 3


class _MeanNet(torch.nn.Module):
    """Stands in for ConditionExpertNet: the L2-normalised mean colour, batch sizes recorded."""

    def __init__(self) -> None:
        super().__init__()
        self.gem = SimpleNamespace(p=torch.tensor(3.0))
        self.bins, self.out_dim, self.batches = None, 3, []

    def forward(self, x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        self.batches.append(int(x.shape[0]))
        return torch.nn.functional.normalize(x.mean((2, 3)) + 0.1, dim=1)


@pytest.mark.parametrize("side, per_batch", [(1024, EVAL_BATCH_PIXELS // 1024**2), (96, 32)])
def test_large_sides_run_in_smaller_batches_with_the_same_descriptors(tmp_path, side, per_batch):
    recs = _records(tmp_path, 10)
    net = _MeanNet()
    ex = extract_descriptors(net, recs, side, [1.0], bin_of=lambda r: 0, show_progress=False)
    assert max(net.batches) == min(per_batch, 10) and sum(net.batches) == 10
    one = [extract_descriptors(net, [r], side, [1.0], bin_of=lambda r: 0, show_progress=False) for r in recs]
    np.testing.assert_allclose(ex.descriptors, np.concatenate([o.descriptors for o in one]), atol=1e-6)


def test_largest_side_reads_headers_and_skips_unreadable(tmp_path):
    recs = _records(tmp_path / "a", 2, (40, 70)) + _records(tmp_path / "b", 1, (90, 30))
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    missing = ImageRecord(name="gone.png", path=tmp_path / "gone.png", condition="night")
    assert largest_side([*recs, ImageRecord(name="bad.png", path=bad, condition="night"), missing]) == 90
    assert largest_side([missing]) is None
