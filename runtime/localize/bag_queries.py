"""Queries from a ROS bag, and a run's poses back as one (``nightloc-run BAG --topic T``).

A bag's frames become :class:`~.queries.QueryItem` s in one pass that decodes no pixels (names,
stamps, cameras: :class:`~nightloc.runtime.readers.rosbag.BagImages` with ``decode=False``); the
localizer then streams their pixels from the bag (:func:`~nightloc.runtime.readers.sources.decode_sources`).
Each item's ``path`` is the bag, its name the frame's ``topic/stamp`` (the result file, the JSONL
and ``--kapture`` use it as it is), its ``camera`` the topic's camera (for ``--rig``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from ..core.errors import NightlocError
from ..core.localization import Localization
from ..core.pose import Pose
from ..core.progress import progress_bar
from ..formats.bag_out import VEHICLE, PoseMessage
from ..readers.rosbag import BagImages, parse_frame_name
from ..sequence.rig import Rig
from .queries import QueryItem


def bag_items(
    bag: str | os.PathLike,
    topics: Sequence[str],
    every: int = 1,
    hz: float | None = None,
    progress: bool = False,
) -> tuple[list[QueryItem], list[str]]:
    """(the frames of ``topics`` as query items, in the bag's order; notes for the log: zero
    stamps, frames skipped for their stamps). FormatError names the bag and a missing topic."""
    images = BagImages(bag, topics, every, hz, decode=False)
    with progress_bar(images.total, f"reading {Path(bag).name}", progress) as bar:
        images.progress = bar.update
        items = [QueryItem(f.bag, f.name, camera=f.camera) for f in images]
    if not items:
        raise NightlocError(f"{bag}: no frame on {', '.join(images.topics)} (after --every / --hz)")
    return items, images.notes


def frame_score(loc: Localization) -> float:
    """A result's score for the bag: the sequence posterior (rig: its support), else the top-1
    similarity."""
    seq = loc.sequence or {}
    for key in ("rig_support", "posterior"):
        if isinstance(seq.get(key), (int, float)):
            return float(seq[key])
    return float(loc.topk_scores[0]) if loc.topk_scores else float("nan")


def pose_messages(
    items: Sequence[QueryItem], locs: Sequence[Localization], rig: Rig | None = None
) -> list[PoseMessage]:
    """The localized bag frames as pose messages: one per camera frame on its camera's topic,
    stamped with its stamp; with ``rig`` also the vehicle pose of each stamp (from its first
    localized camera through the rig's mount)."""
    out: list[PoseMessage] = []
    vehicles: dict[int, PoseMessage] = {}
    for it, loc in zip(items, locs, strict=True):
        parsed = parse_frame_name(it.name)
        if loc.pose is None or parsed is None:
            continue
        stamp = parsed[1]
        out.append(PoseMessage(it.camera or "camera", stamp, loc.pose, frame_score(loc)))
        if rig is not None and stamp not in vehicles:
            v2w = loc.pose.cam_to_world() @ rig.to_vehicle(it.camera, it.where)
            vehicles[stamp] = PoseMessage(VEHICLE, stamp, Pose.from_cam_to_world(v2w), frame_score(loc))
    return out + sorted(vehicles.values(), key=lambda m: m.stamp_ns)
