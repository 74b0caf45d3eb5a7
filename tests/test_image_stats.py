"""runtime/imaging/image_stats.py: the day/night statistics both condition classifiers read."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_dir
from nightloc.runtime.imaging.image_stats import N_STATS, image_stats
from nightloc.runtime.imaging.images import list_images, read_image


@pytest.mark.parametrize(
    "img",
    [
        np.zeros((1, 1, 3), np.uint8),
        np.full((40, 30, 3), 255, np.uint8),
        np.full((512, 2048, 3), 128, np.uint8),
        np.random.default_rng(0).integers(0, 256, (300, 500, 3), dtype=np.uint8),
    ],
    ids=["1x1-black", "white", "grey-wide", "noise"],
)
def test_image_stats_are_finite_for_any_image(img):
    x = image_stats(img)
    assert x.shape == (N_STATS,) and x.dtype == np.float32 and np.isfinite(x).all()


def test_image_stats_see_night_as_darker_on_real_frames():
    root = data_dir("robotcar-day-night-unpaired")
    mean_lum = {
        s: [image_stats(read_image(p))[16:19].mean() for p in list_images(root / s)] for s in ("day", "night")
    }
    assert max(mean_lum["night"]) < min(mean_lum["day"])
