"""Dataset and format readers (torch-free).

:func:`open_dataset` is the one entry point; it recognises

* ``robotcar``: a RobotCar Seasons root (also the synthetic world): ``images/overcast-reference``
  or ``3D-models/all-merged/all.nvm`` (:mod:`.robotcar`);
* ``aachen``: an Aachen Day-Night root (v1, v1.1): ``images_upright/`` + ``3D-models/`` (:mod:`.aachen`);
* ``cmu``: an Extended CMU Seasons root: ``intrinsics.txt`` + ``sliceN/database/`` (:mod:`.cmu`);
* ``kapture``: a kapture folder or a folder of kapture parts (:mod:`.kapture_dataset`, the
  ``[kapture]`` extra);
* ``sped``: ``query/`` + ``ref/`` (+ ``ground_truth.csv``) (:mod:`.placeset`);
* ``folder``: a folder with ``poses.csv`` (:mod:`.folder`);
* ``bagposes``: a folder with ``camera_poses.csv``, the ground truth of bag frames (:mod:`.bag_poses`);
* ``nordland``: two or more condition folders sharing file names (:mod:`.placeset`);
* ``folder`` again: any other folder holding images (a plain folder, no poses).

Keyword options go to the chosen loader (see :func:`load_robotcar`, :func:`load_folder`,
:func:`load_nordland`, :func:`load_sped`).

The dataset, not the way a query was given, decides its name in the result file:
:func:`query_name` (each kind's own ``dataset_name`` / ``submission_name``) and
:func:`find_layout` (the dataset a query image lies in, when not given).
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..core.errors import FormatError
from ..core.records import Dataset
from ..imaging.images import IMAGE_SUFFIXES
from . import aachen, cmu, kapture_dataset, robotcar
from .aachen import is_aachen_root, load_aachen
from .bag_poses import CAMERA_POSES, is_bag_poses_root, load_bag_poses
from .cmu import is_cmu_root, load_cmu
from .folder import POSES_CSV, load_folder
from .kapture_dataset import is_kapture_root, load_kapture
from .nvm import NvmModel, read_nvm
from .placeset import (
    is_nordland,
    is_sped,
    load_nordland,
    load_sped,
    read_sped_night_pairs,
    sped_day_night,
    sped_night_sides,
)
from .robotcar import is_robotcar_root, load_robotcar, split_names
from .rosbag import BagImages, image_topics, is_bag, open_bag

LOADERS: dict[str, Callable[..., Dataset]] = {
    "robotcar": load_robotcar,
    "aachen": load_aachen,
    "cmu": load_cmu,
    "kapture": load_kapture,
    "folder": load_folder,
    "nordland": load_nordland,
    "sped": load_sped,
    "bagposes": load_bag_poses,
}
KINDS = ("auto", *LOADERS)
#: kind -> (path relative to the root -> dataset name, dataset name -> result-file name);
#: the place-aligned and folder kinds name an image by its path under the root
NAMES: dict[str, tuple[Callable[[str], str], Callable[[str], str]]] = {
    "robotcar": (robotcar.dataset_name, robotcar.submission_name),
    "aachen": (aachen.dataset_name, aachen.submission_name),
    "cmu": (cmu.dataset_name, cmu.submission_name),
    "kapture": (kapture_dataset.dataset_name, str),
    "folder": (str, str),
    "nordland": (str, str),
    "sped": (str, str),
    "bagposes": (str, str),
}
LAYOUT_LABEL = {
    "robotcar": "RobotCar Seasons",
    "aachen": "Aachen Day-Night",
    "cmu": "Extended CMU Seasons",
    "kapture": "kapture",
    "folder": "poses.csv folder",
    "nordland": "Nordland-style place set",
    "sped": "SPED-style place set",
    "bagposes": "camera_poses.csv of bag frames",
}
#: how far above a query image :func:`find_layout` looks for its dataset root
LAYOUT_LEVELS = 4
#: options that any caller may pass; kinds whose loader does not take them ignore them
GENERIC_OPTIONS = frozenset({"test_poses", "missing", "with_points"})

__all__ = [
    "BagImages",
    "KINDS",
    "NvmModel",
    "detect_kind",
    "find_layout",
    "image_topics",
    "is_bag",
    "open_ground_truth",
    "query_name",
    "load_aachen",
    "load_bag_poses",
    "load_cmu",
    "load_kapture",
    "load_folder",
    "load_nordland",
    "load_robotcar",
    "load_sped",
    "open_bag",
    "open_dataset",
    "read_nvm",
    "read_sped_night_pairs",
    "split_names",
    "sped_day_night",
    "sped_night_sides",
]


def detect_kind(path: str | os.PathLike) -> str:
    """The dataset kind of a folder, or FormatError saying what was expected."""
    p = Path(path)
    if not p.exists():
        raise FormatError(p, "dataset folder not found")
    if not p.is_dir():
        raise FormatError(p, "not a folder (a dataset is a folder)")
    if is_robotcar_root(p):
        return "robotcar"
    if is_aachen_root(p):
        return "aachen"
    if is_cmu_root(p):
        return "cmu"
    if is_kapture_root(p):
        return "kapture"
    if is_sped(p):
        return "sped"
    if (p / POSES_CSV).is_file():
        return "folder"
    if is_bag_poses_root(p):
        return "bagposes"
    if is_nordland(p):
        return "nordland"
    if any(f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES for f in p.rglob("*")):
        return "folder"
    raise FormatError(
        p,
        "not a known dataset: expected a RobotCar Seasons root (images/overcast-reference, "
        "3D-models/all-merged/all.nvm), an Aachen Day-Night root (images_upright/, 3D-models/), "
        "an Extended CMU Seasons root (intrinsics.txt, sliceN/database/), "
        "a kapture dataset (sensors/sensors.txt, or mapping/ training/ query/ parts), "
        f"a folder with poses.csv (or {CAMERA_POSES} of bag frames), condition folders with the same "
        "file names (Nordland), query/ + ref/ (SPED), or a folder of images",
    )


def open_dataset(path: str | os.PathLike, kind: str = "auto", **opts: Any) -> Dataset:
    """Read a dataset of any supported kind (``auto`` detects it).

    Options a loader does not take are an error (so typos do not pass silently), except
    that ``None`` values are dropped (handy for CLIs passing unset options) and the generic
    options ``test_poses`` (ground truth of test queries, where a dataset has it) and
    ``missing`` (``"error"``/``"skip"``) are ignored by kinds that do not use them.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; expected one of {', '.join(KINDS)}")
    if kind == "auto":
        kind = detect_kind(path)
    loader = LOADERS[kind]
    opts = {k: v for k, v in opts.items() if v is not None}
    params = inspect.signature(loader).parameters
    opts = {k: v for k, v in opts.items() if k in params or k not in GENERIC_OPTIONS}
    bad = [k for k in opts if k not in params or k == "root"]
    if bad:
        allowed = ", ".join(k for k in params if k != "root")
        raise ValueError(f"option(s) {', '.join(bad)} do not apply to a {kind} dataset (it takes {allowed})")
    return loader(path, **opts)


def query_name(
    path: str | os.PathLike, root: str | os.PathLike, kind: str, images: str | os.PathLike | None = None
) -> tuple[str, str]:
    """(dataset name, result-file name) of the image at ``path`` in the ``kind`` dataset at
    ``root``; FormatError when the image is not inside the root or not where the layout keeps
    images. A kapture image is named by its record (its images under ``images`` when given),
    its result name as kapture's LTVL export writes it (:func:`.kapture_dataset.ltvl_names`)."""
    if kind == "kapture":
        return kapture_dataset.query_name(path, root, images)
    if images is not None:
        raise ValueError(f"--images (a kapture dataset's images folder) does not apply to a {kind} dataset")
    p, r = Path(os.path.abspath(path)), Path(os.path.abspath(root))
    try:
        rel = p.relative_to(r).as_posix()
    except ValueError:
        raise FormatError(path, f"not inside the dataset {root}") from None
    to_name, to_submission = NAMES[kind]
    name = to_name(rel)
    return name, to_submission(name)


def open_ground_truth(root: str | os.PathLike, kind: str = "auto") -> Dataset:
    """A dataset with every query pose it has (``test_poses``), without co-visibility."""
    return open_dataset(root, kind, test_poses=True, with_points=False)


def find_layout(path: str | os.PathLike, levels: int = LAYOUT_LEVELS) -> tuple[Path, str] | None:
    """(root, kind) of the dataset an image lies in, by where each layout keeps its images:
    ``ROOT/images/<condition>/<camera>/<file>`` under a RobotCar Seasons root,
    ``ROOT/images_upright/...`` under an Aachen Day-Night root,
    ``ROOT/[<part>/]sensors/records_data/...`` of a kapture dataset,
    ``ROOT/sliceN/{database,query}/<file>`` of Extended CMU Seasons,
    ``ROOT/{query,ref,db}/<file>`` of a SPED set, ``ROOT/<condition>/<file>`` of a Nordland
    set, or any file under a folder (at most ``levels`` up) that holds ``poses.csv``; None
    when there is none (a plain folder of images)."""
    p = Path(os.path.abspath(path))
    ups = list(p.parents)
    if len(ups) > 3 and ups[2].name == "images" and is_robotcar_root(ups[3]):
        return ups[3], "robotcar"
    for i, d in enumerate(ups[:-1]):
        if d.name == aachen.IMAGES and is_aachen_root(ups[i + 1]):
            return ups[i + 1], "aachen"
        if d.name in ("database", "query") and i + 2 < len(ups) and is_cmu_root(ups[i + 2]):
            return ups[i + 2], "cmu"
        if d.name == "records_data" and d.parent.name == "sensors" and i + 2 < len(ups):
            kdir = ups[i + 2]
            part = kdir.name in (*kapture_dataset.DB_PARTS, *kapture_dataset.QUERY_PARTS)
            return (kdir.parent if part and is_kapture_root(kdir.parent) else kdir), "kapture"
    if len(ups) > 1 and p.parent.name in ("query", "ref", "db") and is_sped(ups[1]):
        return ups[1], "sped"
    for d in ups[:levels]:
        if (d / POSES_CSV).is_file():
            return d, "folder"
        if is_bag_poses_root(d):  # a bag beside the ground truth of its frames
            return d, "bagposes"
    if len(ups) > 1 and is_nordland(ups[1]):
        return ups[1], "nordland"
    return None
