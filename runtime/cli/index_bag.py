"""nightloc-index on a ROS bag: the posed database of ``nightloc-index --db BAG --topic T --pose-topic P``."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from ..core.conditions import REFERENCE_CONDITION
from ..core.errors import NightlocError
from ..core.progress import progress_bar
from ..core.records import ImageRecord
from ..readers.rosbag import image_topic_list, image_topics, is_bag


def check_bag_db(
    dataset: Path, topics: Sequence[str], pose_topic: str | None, given: dict[str, object]
) -> bool:
    """Whether ``--db`` is a bag; one-line errors for a bag without ``--topic`` or
    ``--pose-topic`` (listing its topics) and for the bag options without a bag."""
    if not is_bag(dataset):
        used = [
            flag for flag, value in {"--topic": topics, "--pose-topic": pose_topic, **given}.items() if value
        ]
        if used:
            raise NightlocError(f"{', '.join(used)} go(es) with a ROS bag --db; {dataset} is none")
        return False
    if not topics:
        listed = image_topic_list(image_topics(dataset))
        raise NightlocError(f"{dataset}: a bag --db needs --topic (its image topics: {listed or 'none'})")
    if not pose_topic:
        raise NightlocError(
            f"{dataset}: a bag --db needs --pose-topic (nav_msgs/Odometry, geometry_msgs/PoseStamped, "
            "or /tf with --frames WORLD,VEHICLE) for the database poses"
        )
    return True


def parse_frames(text: str | None) -> tuple[str, str] | None:
    """``--frames map,base_link`` -> ("map", "base_link")."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise NightlocError(f"--frames must be WORLD,VEHICLE (e.g. map,base_link), got {text!r}")
    return parts[0], parts[1]


def bag_records(
    bag: Path,
    topics: Sequence[str],
    pose_topic: str,
    condition: str | None,
    opts: dict[str, object],
    progress: bool,
    log: Callable[[str], None],
) -> list[ImageRecord]:
    """The bag's posed frames as database records (path the bag, name ``topic/stamp``), each
    camera pose the vehicle pose at its stamp composed with its mount; frames without a pose
    are reported through ``log`` and left out. ``opts``: frames, mounts (a rig file),
    max_pose_gap, every, hz, as :class:`~nightloc.runtime.readers.rosbag_pose.PosedFrames`."""
    from ..readers.rosbag_pose import PosedFrames

    cond = condition or REFERENCE_CONDITION
    if condition is None:
        log(f"note: the frames of {bag} are taken as condition {cond!r} (pass --condition to choose another)")
    pf = PosedFrames(bag, topics, pose_topic, decode=False, **opts)  # type: ignore[arg-type]
    with progress_bar(pf.images.total, f"reading {bag.name}", progress) as bar:
        pf.images.progress = bar.update
        recs = [f.record(cond, pose) for f, pose in pf]
    for name, why in pf.skipped[:5]:
        log(f"skipped {bag}:{name}: {why}")
    if len(pf.skipped) > 5:
        log(f"skipped {len(pf.skipped) - 5} more frames of {bag} (no pose, or stamps out of order)")
    log(f"{bag}: {len(recs)} posed frames on {', '.join(pf.images.topics)} ({len(pf.skipped)} skipped)")
    return recs
