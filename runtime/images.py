"""Image decoding with OpenCV: any depth or channel count in, 8-bit RGB out."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError

#: refuse images above this many pixels (a decompression bomb guard); 64 MP by default
MAX_PIXELS = int(os.environ.get("NIGHTLOC_MAX_PIXELS", 64_000_000))
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def to_rgb8(img: np.ndarray, source: object = "<array>") -> np.ndarray:
    """Convert a decoded OpenCV array (gray, BGR, BGRA; 8/16-bit or float) to RGB uint8."""
    if img is None or img.size == 0:
        raise ImageError(f"{source}: empty image")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = (np.clip(img, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"{source}: unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise ImageError(f"{source}: unsupported image shape {img.shape}")


def read_image(path: str | os.PathLike, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read an image file as RGB uint8 ``(H, W, 3)``; raise ImageError naming the file."""
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise ImageError(f"{path}: file not found") from None
    except (IsADirectoryError, PermissionError) as e:
        raise ImageError(f"{path}: cannot read ({e.strerror})") from None
    if data.size == 0:
        raise ImageError(f"{path}: zero-byte file")
    _check_size(data, path, max_pixels)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError(f"{path}: not a readable image (corrupt, truncated or unknown format)")
    if img.shape[0] * img.shape[1] > max_pixels:
        raise ImageError(f"{path}: {img.shape[1]}x{img.shape[0]} exceeds {max_pixels} pixels")
    return to_rgb8(img, path)


def _check_size(data: np.ndarray, path: Path, max_pixels: int) -> None:
    """Refuse oversized PNG/JPEG images from their header, before decoding them."""
    head = data[:64].tobytes()
    w = h = 0
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    elif head[:2] == b"\xff\xd8":
        w, h = _jpeg_size(data)
    if w * h > max_pixels:
        raise ImageError(f"{path}: {w}x{h} exceeds {max_pixels} pixels")


def _jpeg_size(data: np.ndarray) -> tuple[int, int]:
    buf = data.tobytes()
    i = 2
    while i + 9 < len(buf):
        if buf[i] != 0xFF:
            return 0, 0
        marker = buf[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = int.from_bytes(buf[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(buf[i + 7 : i + 9], "big"), int.from_bytes(buf[i + 5 : i + 7], "big")
        i += 2 + seg
    return 0, 0


def list_images(root: str | os.PathLike) -> list[Path]:
    """Image files under ``root`` (recursive), sorted."""
    root = Path(root)
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
