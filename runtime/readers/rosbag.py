"""ROS bags as image sources (the optional ``[ros]`` extra: the ``rosbags`` package).

A bag is a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml`` with sqlite3 or MCAP
storage), or a bare ``.mcap`` / ``.db3`` file; rosbags' ``AnyReader`` reads them all, message by
message (a bag is never loaded whole). Messages are decoded with the definitions the bag
carries, else (old sqlite3 bags) with ROS 2 Humble's.

Frames (:class:`BagImages`) come from ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage``
topics (:mod:`.rosbag_image`). A frame's stamp is its ``header.stamp``, or its log time where the
header stamp is zero. Its name is ``<topic without the leading slash>/<stamp>``, the stamp in
nanoseconds written with 19 digits (``cam/rear/image_raw/1417176458123456000``): the 19-digit
nanosecond stamp that :func:`nightloc.runtime.sequence.frames.timestamp` reads, so the name alone times the
frame for ``--sequence`` and ``--max-gap``, sorts by time, and stays the same in every output.
Poses from a bag are in :mod:`.rosbag_pose`.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import FormatError, ImageError, NightlocError
from ..core.pose import Pose
from ..core.records import ImageRecord
from ..imaging.images import MAX_PIXELS, to_rgb8
from .rosbag_image import COMPRESSED, IMAGE, decode_image

log = logging.getLogger(__name__)

INSTALL = "pip install 'nightloc[ros]'"
IMAGE_TYPES = (IMAGE, COMPRESSED)
#: file suffixes of bags (a ROS 2 bag folder is recognised by its metadata.yaml)
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
#: last topic parts that name the stream, not the camera (``/cam/rear/image_raw/compressed``)
_STREAM_PARTS = re.compile(r"^(image(_raw|_rect|_color|_mono|_rect_color|_rect_mono)?|compressed|raw)$")
_NAME = re.compile(r"^(.+)/(\d{19})$")


def require_rosbags() -> Any:
    """The ``rosbags.highlevel`` module, or a one-line NightlocError saying how to install it."""
    try:
        import rosbags.highlevel
    except ImportError:
        raise NightlocError(f"ROS bags need the rosbags package: {INSTALL}") from None
    return rosbags.highlevel


def is_bag(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a bag by its shape: a ``.bag``/``.mcap``/``.db3`` file or a folder
    holding ``metadata.yaml`` (contents are checked when it is opened)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.is_file() and p.suffix.lower() in BAG_SUFFIXES


def frame_name(topic: str, stamp_ns: int) -> str:
    """``cam/image_raw/1700000000123456789``: the topic without its leading slash, then the stamp
    in nanoseconds with 19 digits."""
    if stamp_ns < 0 or stamp_ns >= 10**19:
        raise ValueError(f"stamp {stamp_ns} ns is outside 0 .. 10^19")
    return f"{topic.strip('/')}/{stamp_ns:019d}"


def parse_frame_name(name: str) -> tuple[str, int] | None:
    """(topic with its leading slash, stamp in ns) of a :func:`frame_name`, None for other names."""
    m = _NAME.match(name)
    return None if m is None else ("/" + m.group(1), int(m.group(2)))


def camera_of_topic(topic: str) -> str:
    """The camera a topic names: its last part that is not a stream name
    (``/cam/rear/image_raw/compressed`` -> ``rear``; ``/image_raw`` -> ``image_raw``)."""
    parts = [p for p in topic.split("/") if p]
    named = [p for p in parts if not _STREAM_PARTS.match(p)]
    return named[-1] if named else (parts[-1] if parts else "camera")


def stamp_ns(msg: Any) -> int:
    """``header.stamp`` of a message in nanoseconds (0 when it has none)."""
    st = getattr(getattr(msg, "header", None), "stamp", None)
    return 0 if st is None else int(st.sec) * 1_000_000_000 + int(st.nanosec)


@contextlib.contextmanager
def open_bag(path: str | os.PathLike) -> Iterator[Any]:
    """An open ``AnyReader`` on the bag at ``path``; FormatError naming it when it is missing,
    not a bag or cannot be read (corrupt, truncated)."""
    hl = require_rosbags()
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise FormatError(p, "bag not found")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise FormatError(p, "not a ROS 2 bag folder (no metadata.yaml)")
    if p.is_file() and p.suffix.lower() not in BAG_SUFFIXES:
        raise FormatError(p, f"not a bag file (expected a name ending in {', '.join(BAG_SUFFIXES)})")
    try:
        reader = hl.AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # rosbags, struct, zstd, lz4, sqlite: the bag is bad
        raise FormatError(p, f"not a readable ROS bag: corrupt, truncated or not ROS ({_why(e)})") from None
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _why(e: BaseException) -> str:
    text = " ".join(str(a) for a in e.args) if e.args else type(e).__name__
    return text.replace("\n", " ")[:200] or type(e).__name__


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """Topic -> (message type, message count) of a bag (kept per process while its files are
    unchanged: a run reads them several times and each open parses the bag's metadata)."""
    return dict(_topics(Path(path).resolve(), _signature(Path(path))))


def _signature(p: Path) -> tuple[tuple[str, int, int], ...]:
    """(name, size, mtime) of the bag's files: what a changed bag changes."""
    try:
        files = sorted(p.iterdir()) if p.is_dir() else [p]
        return tuple((f.name, (st := f.stat()).st_size, st.st_mtime_ns) for f in files)
    except OSError:
        return ()  # open_bag says what is wrong


@functools.lru_cache(maxsize=32)
def _topics(path: Path, signature: tuple[tuple[str, int, int], ...]) -> dict[str, tuple[str, int]]:
    with open_bag(path) as r:
        return {t: (str(i.msgtype), int(i.msgcount)) for t, i in r.topics.items()}


def image_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """The bag's ``Image`` / ``CompressedImage`` topics: topic -> (message type, count)."""
    return {t: v for t, v in bag_topics(path).items() if v[0] in IMAGE_TYPES}


def image_topic_list(topics: dict[str, tuple[str, int]]) -> str:
    """``/cam/image_raw (120 Image), ...``: the image topics of a :func:`bag_topics`, "" if none."""
    return ", ".join(
        f"{t} ({v[1]} {v[0].rsplit('/', 1)[-1]})" for t, v in sorted(topics.items()) if v[0] in IMAGE_TYPES
    )


def _listing(topics: dict[str, tuple[str, int]]) -> str:
    imgs = image_topic_list(topics)
    return "its image topics: " + imgs if imgs else "it has no Image or CompressedImage topic"


def check_topics(
    path: str | os.PathLike,
    topics: Iterable[str],
    types: tuple[str, ...] = IMAGE_TYPES,
    what: str = "image",
    have: dict[str, tuple[str, int]] | None = None,
) -> list[str]:
    """The topics (leading slash added, each once) when each is in the bag with one of ``types``;
    else a FormatError naming the bag, the topic and listing the bag's image topics. ``have``:
    :func:`bag_topics` when already read."""
    have = bag_topics(path) if have is None else have
    out: list[str] = []
    for t in topics:
        t = "/" + t.strip("/")
        if t in out:
            continue
        if t not in have:
            raise FormatError(path, f"no topic {t} in this bag; {_listing(have)}")
        if have[t][0] not in types:
            raise FormatError(
                path,
                f"topic {t} holds {have[t][0]}, not {what} messages ({', '.join(types)}); {_listing(have)}",
            )
        out.append(t)
    if not out:
        raise ValueError("no topic given")
    return out


@dataclass(frozen=True)
class BagFrame:
    """One image message: its name, where and when it was taken, and its pixels (BGR or gray,
    uint8 or uint16; None when streamed with ``decode=False``)."""

    name: str
    topic: str
    camera: str
    stamp_ns: int
    log_time_ns: int
    #: ``header.frame_id`` (the camera's tf frame)
    frame_id: str
    #: "header" or "log time" (the header stamp was zero)
    stamp_from: str
    bag: Path
    image: np.ndarray | None = None
    #: why the pixels could not be decoded (streamed with ``keep_errors``; ``image`` is None)
    error: str = ""

    @property
    def time(self) -> float:
        """The stamp in seconds."""
        return self.stamp_ns * 1e-9

    def rgb8(self) -> np.ndarray:
        """The pixels as RGB uint8 (as :func:`~nightloc.runtime.imaging.images.read_image` gives)."""
        if self.error:
            raise ImageError(self.error)
        if self.image is None:
            raise ValueError(f"{self.name}: streamed without pixels (decode=False)")
        return to_rgb8(self.image, f"{self.bag}:{self.name}")

    def record(self, condition: str, pose: Pose | None = None) -> ImageRecord:
        """The frame as an image record (``path`` is the bag; the name finds the frame in it)."""
        return ImageRecord(self.name, self.bag, condition, self.camera, pose)


class Subsample:
    """Which frames of a topic to keep: every ``every``-th, or (``hz``) the first of each
    1/hz-second slot of the stamp's clock (slots are absolute, so the cameras of a rig that share
    stamps keep the same ones)."""

    def __init__(self, every: int = 1, hz: float | None = None) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        if hz is not None and not (np.isfinite(hz) and hz > 0):
            raise ValueError(f"hz must be a positive number, got {hz}")
        if hz is not None and every != 1:
            raise ValueError("give every or hz, not both")
        self.every, self.hz = every, hz
        self.period_ns = None if hz is None else max(1, round(1e9 / hz))
        self._seen: dict[str, int] = {}
        self._slot: dict[str, int] = {}

    def keep(self, topic: str, stamp: int) -> bool:
        """Whether the next frame of ``topic`` (at ``stamp`` ns) is kept."""
        if self.period_ns is not None:
            slot = stamp // self.period_ns
            if self._slot.get(topic, -1) >= slot:
                return False
            self._slot[topic] = slot
            return True
        k = self._seen.get(topic, 0)
        self._seen[topic] = k + 1
        return k % self.every == 0


class BagImages:
    """The frames of image ``topics`` of a bag, streamed in log-time order (iterate it; each
    iteration reads the bag again).

    ``every`` / ``hz`` subsample each topic (:class:`Subsample`); ``decode=False`` skips the
    pixels (names, stamps and frame ids only). A frame whose stamp is not after the previous one
    of its topic (out of order, or the same stamp twice) is skipped: :attr:`skipped` holds
    ``(name, reason)`` and :attr:`notes` the counts (zero stamps replaced by the log time too),
    both logged at the end. ``progress(n)`` is called after every ``n`` messages read.
    ``only``: the names of the frames to yield (instead of ``every`` / ``hz``), the others are
    not decoded. Raises FormatError (a topic not in the bag, a corrupt bag) or ImageError (an
    unsupported encoding, a corrupt image) naming the bag and the frame; with ``keep_errors``
    such a frame is yielded with its :attr:`BagFrame.error` instead.
    """

    def __init__(
        self,
        bag: str | os.PathLike,
        topics: Iterable[str],
        every: int = 1,
        hz: float | None = None,
        decode: bool = True,
        max_pixels: int = MAX_PIXELS,
        progress: Callable[[int], None] | None = None,
        only: Collection[str] | None = None,
        keep_errors: bool = False,
    ) -> None:
        self.bag = Path(bag)
        counts = bag_topics(self.bag)
        self.topics = check_topics(self.bag, topics, have=counts)
        Subsample(every, hz)  # checks the options now
        self.every, self.hz, self.decode, self.max_pixels = every, hz, decode, max_pixels
        self.progress = progress
        self.only = None if only is None else frozenset(only)
        self.keep_errors = keep_errors
        #: messages on the topics (what a progress bar counts)
        self.total = sum(counts[t][1] for t in self.topics)
        self.skipped: list[tuple[str, str]] = []
        self.notes: list[str] = []

    def __iter__(self) -> Iterator[BagFrame]:
        self.skipped, self.notes = [], []
        sub = Subsample(self.every, self.hz)
        last: dict[str, int] = {}
        zero: dict[str, int] = {}
        with open_bag(self.bag) as r:
            cons = [c for c in r.connections if c.topic in self.topics]
            for con, log_ns, raw in read_messages(r, cons, self.bag):
                msg = deserialize(r, raw, con, self.bag, log_ns)
                if self.progress is not None:
                    self.progress(1)
                st, source = stamp_ns(msg), "header"
                if st == 0:
                    st, source = int(log_ns), "log time"
                    zero[con.topic] = zero.get(con.topic, 0) + 1
                name = frame_name(con.topic, st)
                prev = last.get(con.topic)
                if prev is not None and st <= prev:
                    how = "the same stamp as the previous frame" if st == prev else "out of order"
                    why = f"stamp {st} ns is not after the previous frame's {prev} ({how})"
                    self.skipped.append((name, why))
                    continue
                last[con.topic] = st
                if (name not in self.only) if self.only is not None else not sub.keep(con.topic, st):
                    continue
                img, error = self._pixels(msg, con.msgtype, f"{self.bag}:{name}")
                yield BagFrame(
                    name, con.topic, camera_of_topic(con.topic), st, int(log_ns),
                    str(getattr(msg.header, "frame_id", "")).strip("/"), source, self.bag, img, error,
                )  # fmt: skip
        self.notes = [
            f"{self.bag}: {t}: {n} frames have a zero header stamp; timed and named by their log time"
            for t, n in zero.items()
        ]
        if self.skipped:
            self.notes.append(
                f"{self.bag}: {len(self.skipped)} frames skipped for stamps out of order or repeated "
                f"(first: {self.skipped[0][0]}: {self.skipped[0][1]})"
            )
        for n in self.notes if self.only is None else ():  # a second pass says nothing new
            log.warning("%s", n)

    def _pixels(self, msg: Any, msgtype: str, where: str) -> tuple[np.ndarray | None, str]:
        """(pixels, "") of a message, (None, why) for a bad image with ``keep_errors``."""
        if not self.decode:
            return None, ""
        try:
            return decode_image(msg, msgtype, where, self.max_pixels), ""
        except ImageError as e:
            if not self.keep_errors:
                raise
            return None, str(e)


def read_messages(reader: Any, cons: list[Any], bag: Path) -> Iterator[tuple[Any, int, bytes]]:
    """``(connection, log time ns, raw bytes)`` of the reader's messages on ``cons``, in log-time
    order; a read error is a FormatError naming the bag."""
    if not cons:  # rosbags reads every message for no connections
        return
    it = reader.messages(connections=cons)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as e:  # rosbags, struct, zstd, lz4, sqlite: the bag is bad
            raise FormatError(bag, f"corrupt or truncated bag ({_why(e)})") from None
        yield item


def deserialize(reader: Any, raw: bytes, con: Any, bag: Path, log_ns: int) -> Any:
    """One message decoded; a FormatError naming the bag, topic and log time when it cannot be."""
    try:
        return reader.deserialize(raw, con.msgtype)
    except Exception as e:  # rosbags, struct, zstd, lz4, sqlite: the bag is bad
        what = f"{con.topic} at log time {log_ns} ns: undecodable message ({_why(e)})"
        raise FormatError(bag, what) from None


def first_frame_ids(bag: str | os.PathLike, topics: Iterable[str]) -> dict[str, str]:
    """Topic -> ``header.frame_id`` of its first message (the camera's tf frame)."""
    out: dict[str, str] = {}
    ts = check_topics(bag, topics)
    with open_bag(bag) as r:
        for t in ts:
            cons = [c for c in r.connections if c.topic == t]
            for con, log_ns, raw in read_messages(r, cons, Path(bag)):
                out[t] = str(deserialize(r, raw, con, Path(bag), log_ns).header.frame_id).strip("/")
                break
    return out
