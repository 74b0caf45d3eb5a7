"""Image decoding in a background thread, overlapped with inference (bounded queue).

OpenCV releases the GIL while it decodes, so a decoder thread runs alongside the
onnxruntime session of the main thread; the bounded queue keeps memory constant.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from ..core.errors import ImageError
from .images import MAX_PIXELS, read_image

T = TypeVar("T")
_END = object()


@dataclass
class Decoded(Generic[T]):
    """One item with its pixels, or the error that stopped its decoding."""

    item: T
    image: np.ndarray | None
    error: ImageError | None
    seconds: float


def prefetch_images(
    items: Iterable[T],
    path_of: Callable[[T], str | os.PathLike],
    maxsize: int = 8,
    max_pixels: int = MAX_PIXELS,
) -> Iterator[Decoded[T]]:
    """Yield each item with its decoded RGB uint8 image, in order, decoding ahead in a thread."""

    def decode() -> Iterator[Decoded[T]]:
        for it in items:
            t0 = time.perf_counter()
            try:
                img, err = read_image(path_of(it), max_pixels=max_pixels), None
            except ImageError as e:
                img, err = None, e
            except (OSError, ValueError, MemoryError) as e:  # anything else about one file
                img, err = None, ImageError(f"{path_of(it)}: cannot decode ({e})")
            yield Decoded(it, img, err, time.perf_counter() - t0)

    return prefetch_stream(decode(), maxsize)


def prefetch_stream(decoded: Iterable[Decoded[T]], maxsize: int = 8) -> Iterator[Decoded[T]]:
    """Yield the items of ``decoded`` in order, running it ahead in a background thread (a
    bounded queue of ``maxsize``); an error of the iterator itself is raised in the consumer."""
    q: queue.Queue = queue.Queue(maxsize=max(1, maxsize))
    stop = threading.Event()

    def put(x: object) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for d in decoded:
                if not put(d):
                    return
        except BaseException as e:  # an error of the item iterator itself: re-raise in the consumer
            put(e)
            return
        put(_END)

    thread = threading.Thread(target=work, name="nightloc-decode", daemon=True)
    thread.start()
    try:
        while True:
            x = q.get()
            if x is _END:
                return
            if isinstance(x, BaseException):
                raise x
            yield x
    finally:
        stop.set()
        thread.join(timeout=5)
