"""Cheap statistics of an image that tell day from night across cameras (torch-free).

:func:`image_stats` feeds both condition classifiers of ``--condition auto``
(:mod:`nightloc.runtime.describe.classifier`); ``STATS_VERSION`` changes whenever its features do, and
classifiers record the version they were trained on.
"""

from __future__ import annotations

import cv2
import numpy as np

from .preprocess import resize_max_side, to_input

STATS_VERSION = 2
#: image_stats works on the image resized to these longest sides
STATS_SIDE, DETAIL_SIDE = 64, 128
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
_LOG_LO, _LOG_HI = float(np.log(0.02)), float(np.log(1.02))


def image_stats(img: np.ndarray) -> np.ndarray:
    """:data:`N_STATS` cheap statistics of an RGB uint8 image that tell day from night.

    At 64 px (36): a 16-bin luminance histogram; mean and std of R, G, B; mean saturation and
    colourfulness (R-B, G-B); dark (< 0.1, < 0.25), bright (> 0.9) and clipped fractions; mean
    luminance of the top and bottom halves; luminance percentiles 5/50/95; relative
    high-frequency energy overall and in the dark pixels.
    At 128 px (24): the top third's mean, 10th/90th percentile and dark fraction (sky); point
    lights (bright pixels in a dark neighbourhood) and the bright fraction; the blue and red
    share of the brightest decile and the blue share overall and in the top third; mean and
    std of log luminance and an 8-bin log-luminance histogram; the p99 - p50 spread; gradient
    energy and edge density; the luminance spread in dark surroundings.
    """
    detail = resize_max_side(img, DETAIL_SIDE).astype(np.float32) / 255.0
    return np.concatenate([_coarse_stats(resize_max_side(detail, STATS_SIDE)), _detail_stats(detail)])


def _coarse_stats(small: np.ndarray) -> np.ndarray:
    lum = small @ _LUMA
    hist = np.histogram(lum, bins=16, range=(0.0, 1.0))[0].astype(np.float32) / lum.size
    mx, mn = small.max(axis=2), small.min(axis=2)
    h = lum.shape[0]
    lap = np.abs(cv2.Laplacian(lum, cv2.CV_32F, ksize=1))
    dark = lum < 0.25
    rest = [
        *small.reshape(-1, 3).mean(0),
        *small.reshape(-1, 3).std(0),
        float(np.mean((mx - mn) / (mx + 1e-3))),
        float(np.mean(small[..., 0] - small[..., 2])),
        float(np.mean(small[..., 1] - small[..., 2])),
        float(np.mean(lum < 0.1)),
        float(np.mean(dark)),
        float(np.mean(lum > 0.9)),
        float(np.mean(mx > 0.98)),
        float(lum[: max(1, h // 2)].mean()),
        float(lum[h // 2 :].mean()) if h > 1 else float(lum.mean()),
        *np.percentile(lum, [5, 50, 95]),
        float(lap.mean() / (lum.mean() + 0.05)),
        float(lap[dark].mean() / (lum[dark].mean() + 0.05)) if dark.any() else 0.0,
    ]
    return np.concatenate([hist, np.asarray(rest, np.float32)])


def _mean_or_zero(x: np.ndarray) -> float:
    return float(x.mean()) if x.size else 0.0


def _detail_stats(s: np.ndarray) -> np.ndarray:
    lum = s @ _LUMA
    h = lum.shape[0]
    top = lum[: max(1, h // 3)]
    local = cv2.blur(lum, (15, 15))
    bright = lum > 0.75
    brightest = lum >= np.percentile(lum, 90)
    share = s / (s.sum(axis=2, keepdims=True) + 1e-3)
    log_lum = np.log(lum + 0.02)
    gx, gy = cv2.Sobel(lum, cv2.CV_32F, 1, 0), cv2.Sobel(lum, cv2.CV_32F, 0, 1)
    grad = np.sqrt(gx * gx + gy * gy)
    log_hist = np.histogram(log_lum, bins=8, range=(_LOG_LO, _LOG_HI))[0] / lum.size
    dark_around = local < 0.3
    return np.asarray(
        [
            float(top.mean()),
            *np.percentile(top, [10, 90]),
            float(np.mean(top < 0.2)),
            float(np.mean(bright & (local < 0.45))),
            float(np.mean(bright)),
            _mean_or_zero(share[..., 2][brightest]),
            _mean_or_zero(share[..., 0][brightest]),
            float(share[..., 2].mean()),
            float(share[: max(1, h // 3), :, 2].mean()),
            float(log_lum.mean()),
            float(log_lum.std()),
            float(np.percentile(lum, 99) - np.percentile(lum, 50)),
            float(grad.mean() / (lum.mean() + 0.05)),
            float(np.mean(grad > 0.3)),
            float(lum[dark_around].std()) if dark_around.any() else 0.0,
            *log_hist,
        ],
        np.float32,
    )


N_STATS = 60


def classifier_inputs(img: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """What a model's condition classifier reads from one RGB uint8 image: the network input
    ``(1, 3, h, w)`` at ``side`` px and ``image_stats`` ``(1, N_STATS)``, from one resize when
    ``side`` is the statistics' own size (resizing to it again is a no-op)."""
    small = resize_max_side(img, side)
    stats = image_stats(small if side == DETAIL_SIDE else img)
    return to_input(small), stats[None]
