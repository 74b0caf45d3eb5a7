"""Resizing and tensor layout shared by training, export and the runtime.

Training, ONNX parity and the runtime all feed images through these two functions, so a
descriptor computed in torch and one computed by onnxruntime see identical pixels.
"""

from __future__ import annotations

import cv2
import numpy as np


def resize_max_side(img: np.ndarray, max_side: int) -> np.ndarray:
    """Resize so the longest side is ``max_side`` (area filter when shrinking)."""
    h, w = img.shape[:2]
    s = max_side / max(h, w)
    if abs(s - 1.0) < 1e-9:
        return img
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(img, (nw, nh), interpolation=interp)


def to_input(img: np.ndarray) -> np.ndarray:
    """RGB uint8 ``(H, W, 3)`` -> float32 ``(1, 3, H, W)`` in [0, 1] (the graph input)."""
    x = img.astype(np.float32) * (1.0 / 255.0)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def scale_sides(max_side: int, scales: list[float]) -> list[int]:
    """Longest side at each scale of a multi-scale descriptor."""
    return [max(16, round(max_side * s)) for s in scales]


def power_mean(descs: list[np.ndarray], p: float) -> np.ndarray:
    """Combine L2-normalised non-negative descriptors of several scales, then L2 again."""
    d = np.mean([np.power(np.clip(x, 0.0, None), p) for x in descs], axis=0) ** (1.0 / p)
    return l2n(d)


def l2n(x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """L2-normalise the last axis."""
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + eps)
