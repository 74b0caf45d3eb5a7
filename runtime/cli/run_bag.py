"""nightloc-run on ROS bags: the queries, the rig and ``--realtime`` of ``nightloc-run BAG --topic T``."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

from ..core.errors import NightlocError
from ..core.io_utils import atomic_open, outputs_or_none
from ..core.outputs import Input, Output, check_outputs
from ..core.pose import Pose
from ..core.results import write_results
from ..formats.bag_out import bag_output, write_pose_bag
from ..localize.bag_queries import bag_items, pose_messages
from ..localize.localizer import Localizer
from ..localize.queries import QueryItem
from ..localize.realtime import ReplayReport, replay
from ..readers.rosbag import BagImages, image_topic_list, image_topics, is_bag
from ..sequence.rig import Rig, rig_of
from ..sequence.runner import SequenceOptions, StreamLocalizer


def bags_of(images: Sequence[str], topics: Sequence[str]) -> list[Path] | None:
    """The bags among IMAGES (None: no bag, images as before); one-line errors for a bag without
    ``--topic`` (listing its image topics), ``--topic`` without a bag, bags mixed with images."""
    bags = [Path(s) for s in images if is_bag(s)]
    if not bags:
        if topics:
            raise NightlocError(
                f"--topic goes with a ROS bag (a .bag, a .mcap or a ROS 2 bag folder); {images[0]} is none"
            )
        return None
    if len(bags) != len(images):
        other = next(s for s in images if not is_bag(s))
        raise NightlocError(f"{other}: give either ROS bags or images, not both ({bags[0]} is a bag)")
    if not topics:
        listed = image_topic_list(image_topics(bags[0]))
        raise NightlocError(f"{bags[0]}: a bag needs --topic (its image topics: {listed or 'none'})")
    return bags


def bag_queries(
    bags: Sequence[Path],
    topics: Sequence[str],
    every: int,
    hz: float | None,
    progress: bool,
    log: Callable[[str], None],
) -> list[QueryItem]:
    """The frames of ``topics`` of every bag, as query items in each bag's order."""
    items: list[QueryItem] = []
    for bag in bags:
        found, notes = bag_items(bag, topics, every, hz, progress)
        items += found
        for line in notes:
            log(f"note: {line}")
        log(f"{bag}: {len(found)} frames on {', '.join(sorted({it.name.rsplit('/', 1)[0] for it in found}))}")
    return items


def bag_rig(bags: Sequence[Path], topics: Sequence[str], rig_file: Path | None) -> Rig:
    """The rig of ``--rig`` on bags: the mounts of ``--rig-file``, else the first bag's ``/tf_static``."""
    from ..readers.rosbag_rig import read_rig_file, topic_mounts

    if rig_file is not None:
        mounts = read_rig_file(rig_file)
        want = ["/" + t.strip("/") for t in topics]
        missing = [t for t in want if t not in mounts]
        if missing:
            raise NightlocError(f"{rig_file}: the rig file has no mount for topic(s) {', '.join(missing)}")
        return rig_of({t: mounts[t] for t in want}, str(rig_file))
    return rig_of(topic_mounts(bags[0], topics), f"{bags[0]}:/tf_static")


def check_bag_options(
    bags: list[Path] | None,
    every: int,
    hz: float | None,
    rig_file: Path | None,
    rig: bool,
    bag_out: Path | None,
    bag_out_format: str | None,
    condition_from_path: bool,
) -> None:
    """The bag options need a bag (and each other): one-line errors before any work."""
    if bags is None:
        given = {"--every": every != 1, "--hz": hz is not None, "--rig-file": rig_file, "--bag-out": bag_out}
        used = [flag for flag, value in given.items() if value]
        if used:
            raise NightlocError(f"{', '.join(used)} go(es) with a ROS bag: give BAG --topic T")
        return
    if condition_from_path:
        raise NightlocError("a bag's frames have no condition in their path: give --condition")
    if every != 1 and hz is not None:
        raise NightlocError("give --every or --hz, not both")
    if hz is not None and not (math.isfinite(hz) and hz > 0):
        raise NightlocError(f"--hz must be a positive number of frames per second, got {hz}")
    if rig_file is not None and not rig:
        raise NightlocError("--rig-file goes with --rig")
    if bag_out_format is not None and bag_out is None:
        raise NightlocError("--bag-out-format goes with --bag-out")


def check_realtime(bags: Sequence[Path] | None, topics: Sequence[str], others: dict[str, object]) -> None:
    """``--realtime`` replays one topic of one bag, online: the options it cannot take are errors."""
    if bags is None:
        raise NightlocError("--realtime replays a ROS bag: give BAG --topic T")
    if len(bags) != 1 or len(topics) != 1:
        raise NightlocError("--realtime replays one bag's one camera topic (one BAG, one --topic)")
    used = [flag for flag, value in others.items() if value]
    if used:
        raise NightlocError(f"--realtime writes -o, --jsonl and --bag-out only; drop {', '.join(used)}")


def run_realtime(
    loc: Localizer,
    bag: Path,
    topic: str,
    condition: str,
    outs: tuple[Path, Path, Path | None],
    seq: SequenceOptions,
    inputs: list[Input],
    fmt: str | None = None,
    overwrite: bool = False,
    subsample: tuple[int, float | None] = (1, None),
) -> ReplayReport:
    """Replay ``topic`` of ``bag`` at its recorded rate into a :class:`StreamLocalizer` (``seq``:
    its model parameters and max gap); write the used frames' results (``outs``: result file,
    JSONL, pose bag (format ``fmt``) or None), atomically. ``subsample``: (every, hz) of the
    camera, as :class:`~nightloc.runtime.readers.rosbag.BagImages`."""
    out, jsonl, bag_out = outs
    files = [Output(out, "-o/--out"), Output(jsonl, "--jsonl")]
    check_outputs(files + ([bag_output(bag_out, fmt)] if bag_out else []), inputs, overwrite)
    stream = StreamLocalizer(loc, condition, seq.params, seq.max_gap)
    frames = BagImages(bag, [topic], *subsample)
    answers, report = replay(stream, frames)
    poses: list[tuple[str, Pose]] = []
    items, locs = [], []
    with outputs_or_none([out, jsonl, bag_out]), atomic_open(jsonl, "w", encoding="utf-8") as fj:
        for f, a in answers:
            row = {
                **a.to_json(),
                "path": str(bag),
                "realtime": {"latency_ms": round(1000 * report.latencies[-1], 3)},
            }
            fj.write(json.dumps(row) + "\n")
            if a.pose is not None:
                poses.append((f.name, a.pose))
                items.append(QueryItem(bag, f.name, camera=f.camera))
                locs.append(a)
        if not poses:
            raise NightlocError(f"{bag}: realtime replay localized no frame ({report.line()})")
        write_results(out, poses)
        if bag_out is not None:
            write_pose_bag(bag_out, pose_messages(items, locs), fmt, overwrite, inputs)
    return report
