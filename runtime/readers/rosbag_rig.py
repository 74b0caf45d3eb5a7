"""A bag's camera rig: each image topic's camera-to-vehicle mount, from ``/tf_static`` or a rig file.

Rig file (TOML), one table per image topic, the mount as a 4x4 or as translation + rotation::

    ["/cam/rear/image_raw/compressed"]
    translation = [-2.0, 0.0, 0.0]             # the camera's position in the vehicle frame (m)
    rotation_wxyz = [0.5, -0.5, 0.5, -0.5]     # camera axes in the vehicle frame, w first

    ["/cam/left/image_raw/compressed"]
    matrix = [[-1, 0, 0, 0], [0, 0, -1, 0.8], [0, -1, 0, 0], [0, 0, 0, 1]]

The camera frame is nightloc's (and ROS's optical frame): x right, y down, z forward.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import FormatError
from ..core.io_utils import read_toml
from ..core.pose import quat_to_rot, quaternion_problem
from .rosbag import check_topics, first_frame_ids
from .rosbag_pose import DEFAULT_VEHICLE_FRAME, read_mounts

KEYS = {"matrix", "translation", "rotation_wxyz"}


def read_rig_file(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Topic (leading slash added) -> camera-to-vehicle 4x4 of a rig file; FormatError naming the
    file and the topic for a missing, unknown or malformed entry."""
    path = Path(path)
    data = read_toml(path, "rig file not found")
    if not data:
        raise FormatError(path, 'the rig file lists no topic (one ["/topic"] table per camera)')
    out = {}
    for topic, v in data.items():
        if not isinstance(v, dict):
            raise FormatError(
                path, f"{topic}: expected a table with matrix, or translation and rotation_wxyz"
            )
        out["/" + topic.strip("/")] = _mount(path, topic, v)
    return out


def _mount(path: Path, topic: str, v: dict[str, Any]) -> np.ndarray:
    unknown = sorted(set(v) - KEYS)
    if unknown:
        raise FormatError(
            path, f"{topic}: unknown key(s) {', '.join(unknown)} (expected {', '.join(sorted(KEYS))})"
        )
    try:
        if "matrix" in v:
            if set(v) != {"matrix"}:
                raise ValueError("give matrix alone, or translation and rotation_wxyz")
            T = np.array(v["matrix"], dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"matrix must be 4 rows of 4 finite numbers, got shape {T.shape}")
            R = T[:3, :3]
            if (
                not np.allclose(R.T @ R, np.eye(3), atol=1e-3)
                or np.linalg.det(R) < 0
                or not np.allclose(T[3], [0, 0, 0, 1])
            ):
                raise ValueError("matrix is not a rigid transform [R t; 0 0 0 1] (R a rotation within 1e-3)")
            return T
        if set(v) != {"translation", "rotation_wxyz"}:
            raise ValueError("give translation and rotation_wxyz (or matrix)")
        t = np.array(v["translation"], dtype=np.float64)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError("translation must be 3 finite numbers")
        why = quaternion_problem(v["rotation_wxyz"])
        if why is not None:
            raise ValueError(f"rotation_wxyz: {why}")
    except (TypeError, ValueError) as e:
        raise FormatError(path, f"{topic}: {e}") from None
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(np.asarray(v["rotation_wxyz"], dtype=np.float64))
    T[:3, 3] = t
    return T


def topic_mounts(
    bag: str | os.PathLike, topics: Iterable[str], vehicle: str = DEFAULT_VEHICLE_FRAME
) -> dict[str, np.ndarray]:
    """Topic -> camera-to-vehicle 4x4 from the bag's ``/tf_static``, for each topic's
    ``header.frame_id``; NightlocError (a rig without mounts) as :func:`.rosbag_pose.read_mounts`."""
    ts = check_topics(bag, topics)
    ids = first_frame_ids(bag, ts)
    by_frame = read_mounts(bag, vehicle, set(ids.values()))
    return {t: by_frame[ids[t]] for t in ts if t in ids}
