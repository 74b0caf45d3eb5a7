"""Where an image's pixels are: a file, or a frame of a ROS bag (``path`` the bag, ``name`` the
frame's ``topic/stamp``); :func:`decode_sources` decodes either kind ahead, in order.

Image files are decoded in a background thread (:func:`~nightloc.runtime.imaging.prefetch.prefetch_images`).
A run of consecutive frames of one bag is streamed from it in one pass, only those frames decoded
(:class:`~.rosbag.BagImages` with ``only``): a bag is never loaded whole, nor read once per frame.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np

from ..core.errors import ImageError
from ..imaging.images import MAX_PIXELS, read_image
from ..imaging.prefetch import Decoded, prefetch_images, prefetch_stream
from .rosbag import BAG_SUFFIXES, BagImages, parse_frame_name

#: (where the pixels are, the image's name): a file and any name, or a bag and a frame name
Source = tuple[Path, str]
T = TypeVar("T")


def is_bag_frame(path: str | os.PathLike, name: str) -> bool:
    """Whether (``path``, ``name``) is a frame of a bag: a bag path (by its shape: a
    ``.bag``/``.mcap``/``.db3`` file or a folder with ``metadata.yaml``) and a ``topic/stamp`` name."""
    if parse_frame_name(name) is None:  # a string test first: most sources are files
        return False
    p = Path(path)
    return (p / "metadata.yaml").is_file() if p.is_dir() else p.suffix.lower() in BAG_SUFFIXES


def decode_sources(
    sources: Sequence[Source], maxsize: int = 8, max_pixels: int = MAX_PIXELS
) -> Iterator[Decoded[int]]:
    """Each source's RGB uint8 pixels (``Decoded.item`` its index), in the order given, decoded
    ahead in a background thread. A bag frame that is not in its bag (or not where the order of
    the others puts it) is an :class:`ImageError` of that frame alone."""
    bags = [s[0] if is_bag_frame(*s) else None for s in sources]  # each source's bag, once
    lo = 0
    while lo < len(sources):
        bag = bags[lo]
        hi = lo + 1
        while hi < len(sources) and bags[hi] == bag:
            hi += 1
        if bag is None:
            yield from prefetch_images(range(lo, hi), lambda i: sources[i][0], maxsize, max_pixels)
        else:
            yield from prefetch_stream(_bag_run(sources, lo, hi, max_pixels), maxsize)
        lo = hi


def _bag_run(sources: Sequence[Source], lo: int, hi: int, max_pixels: int) -> Iterator[Decoded[int]]:
    """Frames ``lo:hi`` (all of one bag) streamed from it in one pass, in the order given."""
    bag = Path(sources[lo][0])
    want = {sources[i][1]: i for i in range(lo, hi)}
    topics = list(dict.fromkeys(parse_frame_name(sources[i][1])[0] for i in range(lo, hi)))  # type: ignore[index]
    stream = BagImages(bag, topics, max_pixels=max_pixels, only=want, keep_errors=True)
    nxt = lo
    t0 = time.perf_counter()
    for f in stream:
        i = want[f.name]
        if i < nxt:
            continue  # cannot happen with unique names; never yield one twice
        for j in range(nxt, i):  # frames the order put before this one: not in the bag there
            yield Decoded(j, None, _missing(bag, sources[j][1]), 0.0)
        err = ImageError(f.error) if f.error else None
        img = None
        if err is None:
            try:
                img = f.rgb8()
            except ImageError as e:
                err = e
        yield Decoded(i, img, err, time.perf_counter() - t0)
        nxt = i + 1
        if nxt == hi:  # all found: the rest of the bag is not read
            return
        t0 = time.perf_counter()
    for j in range(nxt, hi):
        yield Decoded(j, None, _missing(bag, sources[j][1]), 0.0)


def _missing(bag: Path, name: str) -> ImageError:
    return ImageError(f"{bag}:{name}: no such frame in the bag (or not in the bag's order)")


def read_many(sources: Sequence[Source], fn: Callable[[np.ndarray], T]) -> dict[Source, T]:
    """``fn`` of each source's RGB uint8 pixels, by source, in any order: files one by one, the
    frames of each bag in one pass over it (keep ``fn``'s results small: thumbnails, sizes).
    An unreadable image or a frame not in its bag is an :class:`ImageError` naming it."""
    out: dict[Source, T] = {}
    bags: dict[Path, dict[str, list[Source]]] = {}
    for s in dict.fromkeys(sources):
        if is_bag_frame(*s):
            bags.setdefault(Path(s[0]), {}).setdefault(s[1], []).append(s)
        else:
            out[s] = fn(read_image(s[0]))
    for bag, by_name in bags.items():
        topics = list(dict.fromkeys(parse_frame_name(n)[0] for n in sorted(by_name)))  # type: ignore[index]
        for f in BagImages(bag, topics, only=by_name):
            value = fn(f.rgb8())
            for s in by_name.pop(f.name):
                out[s] = value
        if by_name:
            raise _missing(bag, min(by_name))
    return out
