"""Synthetic night: darker, noisier, lamp-lit twins of real day photos, routed to the night bin."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_dir
from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.imaging.images import read_image
from nightloc.runtime.imaging.preprocess import resize_max_side
from nightloc.runtime.readers import open_dataset
from nightloc.train.augment import (
    SYNTHETIC_NIGHT,
    AugmentingLoader,
    find_night_bin,
    night_twins,
    synthetic_night,
)
from nightloc.train.extract import ImageLoader

GP_BINS = BinTable.from_mapping({"day": ["day_left", "day_right"], "night": ["night_right"]})


@pytest.fixture(scope="module")
def day_photo() -> np.ndarray:
    return resize_max_side(read_image(data_dir("gardens-point-100-199") / "day_right" / "Image120.jpg"), 320)


def _highpass_energy(img: np.ndarray) -> float:
    g = img.astype(np.float64).mean(2)
    return float(np.abs(np.diff(g, axis=1)).mean() / (g.mean() + 1.0))


def test_synthetic_night_is_darker_tinted_and_noisier_in_the_dark(day_photo):
    outs = [synthetic_night(day_photo, np.random.default_rng(s)) for s in range(12)]
    assert all(o.shape == day_photo.shape and o.dtype == np.uint8 for o in outs)
    # darker on average, with the top of the frame (the sky and the canopy) darkest
    assert np.mean([o.mean() for o in outs]) < 0.75 * day_photo.mean()
    top = np.mean([o[: o.shape[0] // 4].mean() / (o.mean() + 1) for o in outs])
    assert top < day_photo[: day_photo.shape[0] // 4].mean() / day_photo.mean()
    # some are grey sensors, others carry a colour cast
    spread = [np.abs(o[..., 0].astype(int) - o[..., 2]).mean() for o in outs]
    assert min(spread) < 2.0 and max(spread) > 20.0
    # noise: relative high-frequency energy rises
    assert np.mean([_highpass_energy(o) for o in outs]) > _highpass_energy(day_photo)
    # the images differ between draws but keep the scene: correlated with the day photo
    assert not np.array_equal(outs[0], outs[1])
    for o in outs:
        a, b = o.astype(np.float64).mean(2).ravel(), day_photo.astype(np.float64).mean(2).ravel()
        assert np.corrcoef(a, b)[0, 1] > 0.3


def test_synthetic_night_is_deterministic_by_generator(day_photo):
    a = synthetic_night(day_photo, np.random.default_rng(5))
    b = synthetic_night(day_photo, np.random.default_rng(5))
    assert np.array_equal(a, b)


def test_night_bin_is_found_by_name_or_condition():
    assert find_night_bin(GP_BINS) == "night"
    assert find_night_bin(BinTable.paper()) == "night"
    assert find_night_bin(BinTable.from_mapping({"dark": ["night", "night-rain"], "day": ["sun"]})) == "dark"
    assert find_night_bin(BinTable.from_mapping({"summer": ["summer"], "winter": ["winter"]})) is None
    assert find_night_bin(BinTable.from_mapping({"a": ["x"], "b": ["y"]}), "y") == "b"


def test_twins_of_day_records_keep_place_and_join_the_night_bin():
    ds = open_dataset(data_dir("gardens-point-100-199"), places=(0, 10))
    recs = ds.all_records()
    twins = night_twins(recs, GP_BINS, "night", 1.0, np.random.default_rng(0))
    day = [r for r in recs if r.condition != "night_right"]
    assert len(twins) == len(day) == 20
    for t, d in zip(twins, day, strict=True):
        assert t.condition == SYNTHETIC_NIGHT and t.name == f"{SYNTHETIC_NIGHT}/{d.name}"
        assert (t.path, t.place, t.pose) == (d.path, d.place, d.pose)
    half = night_twins(recs, GP_BINS, "night", 0.5, np.random.default_rng(0))
    assert len(half) == 10 and {t.name for t in half} < {t.name for t in twins}


def test_augmenting_loader_renders_twins_per_epoch_and_passes_real_images():
    ds = open_dataset(data_dir("gardens-point-100-199"), places=(0, 3))
    rec = next(r for r in ds.all_records() if r.condition == "day_left")
    twin = night_twins([rec], GP_BINS, "night", 1.0, np.random.default_rng(0))[0]
    base = ImageLoader(64)
    loader = AugmentingLoader(base, seed=3)
    plain = loader.load(rec, 160)
    assert np.array_equal(plain, base.load(rec, 160))
    e0 = loader.load(twin, 160)
    assert np.array_equal(e0, loader.load(twin, 160))  # mining and training see the same pixels
    assert e0.shape == plain.shape and e0.mean() < plain.mean()
    loader.epoch = 1
    assert not np.array_equal(e0, loader.load(twin, 160))  # a new rendering every epoch
