"""Ground truth of bag frames: a folder with ``camera_poses.csv`` (what ``nightloc-synth --layout
rosbag`` writes beside its bags), for ``nightloc-eval`` and ``--report`` of a bag run.

``camera_poses.csv`` has the columns of ``poses.csv`` (:mod:`.folder`): ``name,condition,qw,qx,
qy,qz,tx,ty,tz[,camera][,place][,role]``, the pose world-to-camera, but ``name`` is a bag frame's
``topic/stamp`` (``cam/rear/image_raw/compressed/1417781692553810000``), so no image file is
needed. Rows of the reference condition (``overcast-reference``) are the database, the others the
queries.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..core.conditions import REFERENCE_CONDITION
from ..core.errors import FormatError
from ..core.records import Dataset
from .folder import read_poses_csv

CAMERA_POSES = "camera_poses.csv"


def is_bag_poses_root(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder holding ``camera_poses.csv``."""
    return (Path(path) / CAMERA_POSES).is_file()


def load_bag_poses(root: str | os.PathLike, db_condition: str = REFERENCE_CONDITION) -> Dataset:
    """The frames ``camera_poses.csv`` lists, posed (see the module docstring)."""
    root = Path(root)
    if not is_bag_poses_root(root):
        raise FormatError(root / CAMERA_POSES, "not found (a bag world's ground truth)")
    return read_poses_csv(root, root / CAMERA_POSES, db_condition, need_images=False)
