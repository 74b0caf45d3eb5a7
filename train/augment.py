"""Synthetic night: day training images turned into night-like ones for a bin with few images.

Night data is scarce in every real dataset. :func:`synthetic_night` maps a day photo to a
plausible night exposure of the same place: darkening gamma and exposure, a colour cast
(sodium, LED or a grey sensor), street-lamp glare, optical blur, shot and read noise, and
the camera's gain (contrast stretch that amplifies the noise). The twins are training
records of their own condition, :data:`SYNTHETIC_NIGHT`, routed to the night bin; each
epoch draws new parameters per image (seeded), so a run is reproducible.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.records import ImageRecord

#: condition of the synthetic night twins (a training-only condition, never in a bin table)
SYNTHETIC_NIGHT = "synthetic-night"

_CASTS = np.array(
    [
        [1.00, 0.72, 0.40],  # sodium vapour
        [1.00, 0.85, 0.65],  # warm halogen
        [0.85, 0.92, 1.00],  # cold LED
    ]
)


def synthetic_night(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A night-like version of an RGB uint8 day image (same shape, uint8)."""
    h, w = img.shape[:2]
    lin = (img.astype(np.float32) / 255.0) ** 2.2
    lum = lin @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # the sun is gone: a dim ambient level and a few pools of lamp light
    illum = np.full((h, w), rng.uniform(0.01, 0.08), np.float32)
    for _ in range(int(rng.integers(1, 5))):
        cy, cx = rng.uniform(0.3, 1.0) * h, rng.uniform(0, 1) * w
        r = rng.uniform(0.15, 0.5) * w
        illum += rng.uniform(0.1, 0.6) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (r * r))
    # the sky goes dark: bright pixels towards the top of the frame
    sky = np.clip((lum - 0.35) / 0.4, 0, 1) * np.clip(1.2 - 1.8 * yy / h, 0, 1)
    lin = lin * (illum * (1 - 0.95 * sky))[..., None]
    lin = lin ** rng.uniform(1.0, 1.3)
    # colour cast, or a grey sensor
    if rng.random() < 0.4:
        lin = np.repeat((lin @ np.array([0.299, 0.587, 0.114], np.float32))[..., None], 3, axis=2)
    else:
        cast = _CASTS[rng.integers(len(_CASTS))] * rng.uniform(0.9, 1.1, 3)
        lin = lin * cast.astype(np.float32)
    lin = lin + 0.3 * _lamps(h, w, rng)
    lin = cv2.GaussianBlur(lin, (0, 0), rng.uniform(0.2, 1.0) * max(h, w) / 512)
    # sensor noise on the dark frame (shot noise grows with the signal; mostly luminance)
    sigma = np.sqrt(np.clip(lin, 0, None) * rng.uniform(2e-5, 3e-4) + rng.uniform(2e-4, 1.5e-3) ** 2)
    luma = rng.standard_normal((h, w, 1)).astype(np.float32)
    chroma = 0.3 * rng.standard_normal((h, w, 3)).astype(np.float32)
    lin = lin + sigma * (luma + chroma)
    # auto exposure: the camera's gain lifts the frame (and its noise); often contrast-stretched
    p99 = float(np.percentile(lin, 99)) + 1e-6
    lin = lin * min(rng.uniform(0.4, 1.0) / p99, rng.uniform(2.0, 10.0))
    out = np.clip(lin, 0.0, 1.0) ** (1 / 2.2)
    return (out * 255.0 + 0.5).astype(np.uint8)


def _lamps(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Additive street-lamp glare: a few bright warm spots with halos in the upper image."""
    out = np.zeros((h, w, 3), np.float32)
    n = int(rng.integers(0, 5))
    if not n:
        return out
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(n):
        cy, cx = rng.uniform(0.05, 0.6) * h, rng.uniform(0, 1) * w
        r = rng.uniform(0.01, 0.05) * max(h, w)
        d2 = ((yy - cy) ** 2 + (xx - cx) ** 2) / (r * r)
        glow = rng.uniform(0.5, 1.5) * np.exp(-d2) + rng.uniform(0.02, 0.1) * np.exp(-d2 / 25.0)
        out += glow[..., None] * _CASTS[rng.integers(2)].astype(np.float32)
    return out


def find_night_bin(bins: BinTable, name: str = "") -> str | None:
    """The bin synthetic night joins: :meth:`BinTable.night_bin` (``name``, else ``night``, else
    the bin holding the condition ``night``, else the only bin whose name contains "night")."""
    return bins.night_bin(name)


def night_twins(
    records: Sequence[ImageRecord], bins: BinTable, night_bin: str, fraction: float, rng: np.random.Generator
) -> list[ImageRecord]:
    """Synthetic night twins of ``fraction`` of the records outside ``night_bin`` that have a
    location (pose, place or 3D points): same pose, place and points; name
    ``synthetic-night/<name>``; condition :data:`SYNTHETIC_NIGHT`."""
    day = [
        r
        for r in records
        if bins.bin_of(r.condition) != night_bin and (r.pose is not None or r.place is not None or r.points)
    ]
    k = int(round(len(day) * fraction))
    pick = sorted(rng.choice(len(day), k, replace=False)) if k < len(day) else range(len(day))
    return [replace(day[i], name=f"{SYNTHETIC_NIGHT}/{day[i].name}", condition=SYNTHETIC_NIGHT) for i in pick]


class AugmentingLoader:
    """An :class:`~nightloc.train.extract.ImageLoader` that renders synthetic-night records.

    The source image is read (and cached) by the wrapped loader; the night rendering is drawn
    from ``(seed, epoch, name)``, so mining and training in one epoch see the same pixels.
    """

    def __init__(self, loader, seed: int) -> None:
        self.loader = loader
        self.seed = int(seed)
        self.epoch = 0
        self.bad = loader.bad

    def load(self, record: ImageRecord, side: int) -> np.ndarray:
        img = self.loader.load(record, side)
        if record.condition != SYNTHETIC_NIGHT:
            return img
        rng = np.random.default_rng([self.seed, self.epoch, zlib.crc32(record.name.encode())])
        return synthetic_night(img, rng)
