"""Pixels of ROS image messages: ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` as
OpenCV arrays (BGR or gray, uint8 or uint16), with the encodings that cv_bridge names.

Raw encodings: ``rgb8 bgr8 rgba8 bgra8 mono8 mono16`` (and ``rgb16 bgr16 rgba16 bgra16``, the
OpenCV aliases ``8UC1 8UC3 8UC4 16UC1``), the Bayer mosaics ``bayer_{rggb,bggr,gbrg,grbg}{8,16}``
(demosaiced by OpenCV). Compressed formats: JPEG and PNG (``format`` as image_transport writes
it: ``jpeg``, ``png``, ``rgb8; jpeg compressed bgr8``). Colour comes back as BGR (alpha dropped),
one channel as a 2-D array; :func:`~nightloc.runtime.imaging.images.to_rgb8` turns either into RGB.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from ..core.errors import ImageError
from ..imaging.images import MAX_PIXELS, header_size, max_pixels_limit

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
#: encoding -> (channels, dtype, OpenCV conversion to BGR or None)
RAW_ENCODINGS: dict[str, tuple[int, type, int | None]] = {
    "rgb8": (3, np.uint8, cv2.COLOR_RGB2BGR),
    "bgr8": (3, np.uint8, None),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2BGR),
    "bgra8": (4, np.uint8, cv2.COLOR_BGRA2BGR),
    "mono8": (1, np.uint8, None),
    "mono16": (1, np.uint16, None),
    "rgb16": (3, np.uint16, cv2.COLOR_RGB2BGR),
    "bgr16": (3, np.uint16, None),
    "rgba16": (4, np.uint16, cv2.COLOR_RGBA2BGR),
    "bgra16": (4, np.uint16, cv2.COLOR_BGRA2BGR),
    "8uc1": (1, np.uint8, None),
    "8uc3": (3, np.uint8, None),
    "8uc4": (4, np.uint8, cv2.COLOR_BGRA2BGR),
    "16uc1": (1, np.uint16, None),
}
#: the mosaic's first 2x2 block (ROS names) -> OpenCV's code (cv_bridge's table: OpenCV names the
#: pattern by the second row's middle pixels)
_BAYER = {
    "rggb": cv2.COLOR_BayerBG2BGR,
    "bggr": cv2.COLOR_BayerRG2BGR,
    "gbrg": cv2.COLOR_BayerGR2BGR,
    "grbg": cv2.COLOR_BayerGB2BGR,
}
for _p, _code in _BAYER.items():
    RAW_ENCODINGS[f"bayer_{_p}8"] = (1, np.uint8, _code)
    RAW_ENCODINGS[f"bayer_{_p}16"] = (1, np.uint16, _code)
COMPRESSED_FORMATS = ("jpeg", "png")


def supported() -> str:
    """The encodings and formats read, for messages."""
    raw = ", ".join(e for e in RAW_ENCODINGS if not e[0].isdigit())
    return f"Image encodings {raw}; CompressedImage formats {', '.join(COMPRESSED_FORMATS)}"


def decode_image(msg: Any, msgtype: str, where: str, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """The pixels of an ``Image`` or ``CompressedImage`` message (BGR or gray); ImageError naming
    ``where`` (the bag and frame) for an unsupported encoding, a wrong size or a corrupt payload."""
    limit = max_pixels_limit(max_pixels)
    if msgtype == COMPRESSED:
        return _compressed(msg, where, limit)
    if msgtype == IMAGE:
        return _raw(msg, where, limit)
    raise ImageError(f"{where}: message type {msgtype} is not an image ({IMAGE} or {COMPRESSED})")


def _raw(msg: Any, where: str, limit: int | None) -> np.ndarray:
    enc = str(msg.encoding).strip().lower()
    if enc not in RAW_ENCODINGS:
        raise ImageError(
            f"{where}: unsupported image encoding {msg.encoding!r} (nightloc reads {supported()})"
        )
    ch, dtype, code = RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h < 1 or w < 1:
        raise ImageError(f"{where}: empty image ({w}x{h})")
    if limit is not None and h * w > limit:
        raise ImageError(f"{where}: {w}x{h} exceeds {limit} pixels")
    item = np.dtype(dtype).itemsize
    row = w * ch * item
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < step * (h - 1) + row:
        raise ImageError(
            f"{where}: {enc} {w}x{h} needs rows of {row} bytes; the message has step {step} and "
            f"{data.size} bytes (truncated or corrupt)"
        )
    if data.size < step * h:  # the last row's padding may be missing
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, :row]
    flat = np.array(rows)  # a copy: the message's buffer is read-only and may be padded
    if item > 1:
        order = ">" if int(msg.is_bigendian) else "<"
        flat = flat.view(np.dtype(dtype).newbyteorder(order)).astype(dtype)
    img = flat.reshape(h, w, ch) if ch > 1 else flat.reshape(h, w)
    return img if code is None else cv2.cvtColor(img, code)


def _compressed(msg: Any, where: str, limit: int | None) -> np.ndarray:
    fmt = str(msg.format).strip().lower()
    if "compresseddepth" in fmt or not any(f in fmt for f in (*COMPRESSED_FORMATS, "jpg")):
        raise ImageError(
            f"{where}: unsupported CompressedImage format {msg.format!r} (nightloc reads {supported()})"
        )
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size == 0:
        raise ImageError(f"{where}: empty CompressedImage")
    w, h = header_size(data, where)
    if limit is not None and w * h > limit:
        raise ImageError(f"{where}: {w}x{h} exceeds {limit} pixels")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError(f"{where}: not a readable {fmt or 'compressed'} image (corrupt or truncated)")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    return img
