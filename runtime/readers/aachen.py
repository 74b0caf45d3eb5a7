"""Aachen Day-Night (v1 and v1.1) reader (``../shared/specs/datasets.md``).

Layout under the root::

    images_upright/db/<n>.jpg                        database (day) images
    images_upright/query/{day,night}/<device>/<file> query images
    3D-models/aachen_v_1_1/aachen_v_1_1.nvm          v1.1 model, or
    3D-models/aachen_cvpr2018_db.nvm                 v1 model (database poses, 3D points)
    queries/{day,night}_time_queries_with_intrinsics.txt   ``path SIMPLE_RADIAL w h f cx cy k``
                                                     (or ``..._without_intrinsics.txt``)

:func:`load_aachen` builds a :class:`~nightloc.runtime.core.records.Dataset`: the database is
every camera of the NVM model (condition ``overcast-reference``, the day database as in
RobotCar Seasons, so every bin table maps it to its day bin), with its pose and the ids of
the 3D points it sees (co-visibility); the queries are the images of the query lists,
condition ``day`` or ``night`` by list, camera = the device folder. Query poses are not
published (the benchmark scores online); two nightloc files may give them, ``name qw qx qy
qz tx ty tz`` (world-to-camera) per line: ``queries/nightloc_query_poses.txt`` (read always:
query poses a user has, e.g. for training) and ``queries/nightloc_test_gt.txt`` (read with
``test_poses=True``; only the synthetic world writes it).

Names are paths under ``images_upright/`` (``query/night/nexus5x/IMG_1.jpg``); the result
file names a query by its file name alone (:func:`submission_name`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from ..core.conditions import REFERENCE_CONDITION
from ..core.errors import FormatError
from ..core.pose import Pose
from ..core.records import Dataset, ImageRecord
from ..core.results import read_results
from .nvm import read_nvm

log = logging.getLogger(__name__)

IMAGES = "images_upright"
NVM_PATHS = (Path("3D-models/aachen_v_1_1/aachen_v_1_1.nvm"), Path("3D-models/aachen_cvpr2018_db.nvm"))
QUERY_CONDITIONS = ("day", "night")
QUERY_LISTS = ("{}_time_queries_with_intrinsics.txt", "{}_time_queries_without_intrinsics.txt")
POSES_FILE = Path("queries/nightloc_query_poses.txt")
TEST_GT_FILE = Path("queries/nightloc_test_gt.txt")


def is_aachen_root(path: str | os.PathLike) -> bool:
    p = Path(path)
    return (p / IMAGES).is_dir() and (p / "3D-models").is_dir()


def dataset_name(rel: str) -> str:
    """``images_upright/query/night/x/1.jpg`` -> ``query/night/x/1.jpg``."""
    parts = rel.split("/")
    if parts[0] != IMAGES or len(parts) < 3:
        raise FormatError(rel, f"not under {IMAGES}/ of the Aachen Day-Night root")
    return "/".join(parts[1:])


def submission_name(name: str) -> str:
    """The result-file name of an Aachen image: its file name (``IMG_20140520_182846.jpg``)."""
    return name.rsplit("/", 1)[-1]


def nvm_path(root: str | os.PathLike) -> Path:
    """The model file of an Aachen root (v1.1 first), or FormatError naming those tried."""
    root = Path(root)
    for p in NVM_PATHS:
        if (root / p).is_file():
            return root / p
    raise FormatError(root, f"no Aachen Day-Night model: expected {' or '.join(map(str, NVM_PATHS))}")


def read_query_list(path: str | os.PathLike) -> list[tuple[str, int]]:
    """(image path as listed, line number) of a query list; the camera columns are checked."""
    path = Path(path)
    out = []
    for i, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
        toks = line.split()
        if not toks or toks[0].startswith("#"):
            continue
        if len(toks) not in (1, 8):
            raise FormatError(path, f"expected 'path [MODEL w h f cx cy k]', got {len(toks)} tokens", i)
        out.append((toks[0].replace("\\", "/"), i))
    return out


def load_aachen(
    root: str | os.PathLike, with_points: bool = True, test_poses: bool = False, missing: str = "error"
) -> Dataset:
    """Read an Aachen Day-Night root (v1 or v1.1, or ``nightloc-synth --layout aachen``)."""
    root = Path(root)
    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', not {missing!r}")
    images = root / IMAGES
    model_path = nvm_path(root)
    model = read_nvm(model_path, with_points=with_points)
    database = []
    for i, (cam, pts) in enumerate(zip(model.cameras, model.points, strict=True)):
        name = cam.raw_name.replace("\\", "/")
        while name.startswith("./"):
            name = name[2:]
        path = images / name
        if not path.is_file():
            _missing(missing, model_path, None, f"image {IMAGES}/{name} of camera {i + 1} not found")
            continue
        database.append(
            ImageRecord(name, path, REFERENCE_CONDITION, "", cam.pose, None, pts if with_points else None)
        )
    poses: dict[str, Pose] = {}
    for f, wanted in ((POSES_FILE, True), (TEST_GT_FILE, test_poses)):
        if wanted and (root / f).is_file():
            poses.update(read_results(root / f))  # the result file's line format
    queries = []
    for cond in QUERY_CONDITIONS:
        lists = [root / "queries" / n.format(cond) for n in QUERY_LISTS]
        lst = next((f for f in lists if f.is_file()), None)
        if lst is None:
            continue
        for name, line in read_query_list(lst):
            path = images / name
            if not path.is_file():
                _missing(missing, lst, line, f"image {IMAGES}/{name} not found")
                continue
            parts = name.split("/")
            camera = parts[2] if len(parts) > 3 else ""
            queries.append(
                ImageRecord(name, path, cond, camera, poses.get(name), submission=submission_name(name))
            )
    if not database:
        raise FormatError(model_path, "the model has no database image that exists under images_upright/")
    return Dataset("aachen-day-night", root, database, queries)


def _missing(mode: str, path: Path, line: int | None, what: str) -> None:
    if mode == "error":
        raise FormatError(path, f"{what} (--skip-missing / [data] missing = 'skip' leaves it out)", line)
    log.warning("%s:%s: %s; skipped", path, line, what)
