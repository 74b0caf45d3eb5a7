"""Localization results as a ROS bag (the optional ``[ros]`` extra), for Foxglove, RViz, the
``mcap`` CLI and ``ros2 bag``.

Each result is a ``geometry_msgs/PoseStamped`` on ``/nightloc/<camera>/pose``, stamped with
the image's stamp, in frame ``map``, holding the **camera-to-world** pose (the camera's position
and orientation in the map; nightloc's :class:`~nightloc.runtime.core.pose.Pose` is world-to-camera
and is inverted on the way out), and its score as a ``std_msgs/Float32`` on
``/nightloc/<camera>/score`` at the same log time. A rig's vehicle pose goes on
``/nightloc/vehicle/pose`` (and ``.../score``) the same way (:data:`VEHICLE`).

Formats: ``mcap`` (a ROS 2 bag folder with MCAP storage, or a bare ``.mcap`` file when the path
ends in ``.mcap``; the default), ``sqlite3`` (a ROS 2 bag folder) and ``ros1`` (a ``.bag``
file). The bag is written in a temporary beside its path and renamed into place when complete;
an existing path is replaced only with ``overwrite``.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.errors import NightlocError, OutputError
from ..core.io_utils import atomic_dir, clean_stale_temps
from ..core.outputs import Input, Output, check_outputs
from ..core.pose import Pose

FORMATS = ("mcap", "sqlite3", "ros1")
#: the name of a rig's vehicle in the topics (``/nightloc/vehicle/pose``)
VEHICLE = "vehicle"
FRAME = "map"
PREFIX = "/nightloc"
INSTALL = "pip install 'nightloc[ros]'"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
SCORE_TYPE = "std_msgs/msg/Float32"


@dataclass(frozen=True)
class PoseMessage:
    """One localized image: ``name`` (a camera, or :data:`VEHICLE`) names the topics, ``stamp_ns``
    is the image's stamp, ``pose`` nightloc's world-to-camera (world-to-vehicle) pose."""

    name: str
    stamp_ns: int
    pose: Pose
    score: float


def topic_part(name: str) -> str:
    """``name`` as one ROS topic token: letters, digits and ``_``, not starting with a digit."""
    t = re.sub(r"[^A-Za-z0-9_]", "_", name.strip("/")) or "camera"
    return f"c{t}" if t[0].isdigit() else t


def pose_topic(name: str) -> str:
    """``/nightloc/<name>/pose``."""
    return f"{PREFIX}/{topic_part(name)}/pose"


def score_topic(name: str) -> str:
    """``/nightloc/<name>/score``."""
    return f"{PREFIX}/{topic_part(name)}/score"


def bag_format(path: str | os.PathLike, fmt: str | None = None) -> str:
    """The format of a bag output: ``fmt`` when given (checked against the path), else ``ros1``
    for a ``.bag`` path and ``mcap`` otherwise."""
    p = Path(path)
    if fmt is None:
        return "ros1" if p.suffix.lower() == ".bag" else "mcap"
    if fmt not in FORMATS:
        raise ValueError(f"unknown bag format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt == "ros1" and p.suffix.lower() != ".bag":
        raise OutputError(f"{p} (--bag-out): a ROS 1 bag is a .bag file; name it {p.name}.bag")
    if fmt != "ros1" and p.suffix.lower() == ".bag":
        raise OutputError(f"{p} (--bag-out): a .bag path is a ROS 1 bag, not {fmt}; choose another name")
    if fmt == "sqlite3" and p.suffix.lower() == ".mcap":
        raise OutputError(f"{p} (--bag-out): a .mcap path is an MCAP file, not a sqlite3 bag")
    return fmt


def _is_folder(path: Path, fmt: str) -> bool:
    return fmt == "sqlite3" or (fmt == "mcap" and path.suffix.lower() != ".mcap")


def bag_output(path: str | os.PathLike, fmt: str | None = None, flag: str = "--bag-out") -> Output:
    """The bag as an output for :func:`~nightloc.runtime.core.outputs.check_outputs` (a folder bag
    is replaced only when it holds ``metadata.yaml``)."""
    p = Path(path)
    folder = _is_folder(p, bag_format(p, fmt))
    return Output(p, flag, is_dir=folder, marker="metadata.yaml" if folder else None)


def _rosbags() -> Any:
    try:
        import rosbags.rosbag1
        import rosbags.rosbag2
        import rosbags.typesys
    except ImportError:
        raise NightlocError(f"--bag-out needs the rosbags package: {INSTALL}") from None
    return rosbags


def write_pose_bag(
    path: str | os.PathLike,
    poses: Iterable[PoseMessage],
    fmt: str | None = None,
    overwrite: bool = False,
    inputs: Sequence[Input] = (),
) -> int:
    """Write ``poses`` as a bag at ``path`` (see the module docstring); returns how many poses.

    The path is checked first (:func:`check_outputs`: not an input, not existing unless
    ``overwrite``); the bag appears whole or not at all.
    """
    path = Path(path)
    fmt = bag_format(path, fmt)
    check_outputs([bag_output(path, fmt)], inputs, overwrite)
    rb = _rosbags()
    if _is_folder(path, fmt):
        with atomic_dir(path, overwrite=overwrite) as tmp:
            inner = tmp / path.name
            n = _write(rb, inner, fmt, poses)
            for f in inner.iterdir():  # metadata.yaml and <name>.mcap/.db3 into the bag folder
                os.replace(f, tmp / f.name)
            inner.rmdir()
        return n
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(path)
    work = Path(tempfile.mkdtemp(prefix=f".{path.name}.pid{os.getpid()}.", suffix=".tmp", dir=path.parent))
    try:
        if fmt == "ros1":
            inner = work / path.name
            n = _write(rb, inner, fmt, poses)
            done = inner
        else:  # a bare .mcap: the storage file of a bag folder
            inner = work / "bag"
            n = _write(rb, inner, fmt, poses)
            done = inner / "bag.mcap"
        _fsync(done)
        os.replace(done, path)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return n


def _fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _write(rb: Any, path: Path, fmt: str, poses: Iterable[PoseMessage]) -> int:
    """Write the messages with rosbags' own writer; returns how many poses."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = fmt == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        writer = rb.rosbag1.Writer(path)
    else:
        plugin = rb.rosbag2.StoragePlugin.MCAP if fmt == "mcap" else rb.rosbag2.StoragePlugin.SQLITE3
        writer = rb.rosbag2.Writer(path, version=9, storage_plugin=plugin)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    T = ts.types
    cons: dict[str, tuple[Any, Any]] = {}
    n = 0
    with writer:
        for m in poses:
            if m.name not in cons:
                cons[m.name] = (
                    writer.add_connection(pose_topic(m.name), POSE_TYPE, typestore=ts),
                    writer.add_connection(score_topic(m.name), SCORE_TYPE, typestore=ts),
                )
            if m.stamp_ns < 0:
                raise ValueError(f"{m.name}: negative stamp {m.stamp_ns}")
            sec, nsec = divmod(int(m.stamp_ns), 1_000_000_000)
            hdr = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": FRAME}
            if ros1:
                hdr["seq"] = n
            c2w = m.pose.cam_to_world()
            q = m.pose.q  # world-to-camera (w, x, y, z); its conjugate rotates camera to world
            msg = T[POSE_TYPE](
                header=T["std_msgs/msg/Header"](**hdr),
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=c2w[0, 3], y=c2w[1, 3], z=c2w[2, 3]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=-q[1], y=-q[2], z=-q[3], w=q[0]),
                ),
            )
            pc, sc = cons[m.name]
            writer.write(pc, int(m.stamp_ns), ser(msg, POSE_TYPE))
            writer.write(sc, int(m.stamp_ns), ser(T[SCORE_TYPE](data=float(m.score)), SCORE_TYPE))
            n += 1
    return n
