"""Users' own data: a folder of images, optionally described by ``poses.csv``.

``poses.csv`` (comma-separated, a header line, ``#`` lines are comments)::

    name,condition,qw,qx,qy,qz,tx,ty,tz[,camera][,place][,role]
    day/0001.jpg,overcast-reference,1,0,0,0,0,0,0,front,,db
    night/0001.jpg,night,0.99,0.01,0.1,0,1.5,0,-2,front,,query

* ``name``: image path relative to the folder (``/`` separators);
* ``condition``: any name; RobotCar names map onto the paper's bins, other names need a
  bin table (``--bins``) that lists them;
* ``qw..tz``: world-to-camera pose ``X_c = R(q) X_w + t`` as in the benchmark (q w first,
  a unit quaternion within 1e-3, t the translation, not the centre); leave all seven empty
  when unknown;
* ``camera`` (optional): a camera label; ``place`` (optional): an integer place id;
* ``role`` (optional): ``db`` or ``query``. Without a role column (or with an empty cell) an
  image goes to the database when its condition is ``db_condition`` (default
  ``overcast-reference``), otherwise to the queries.

Images under the folder that ``poses.csv`` does not list are ignored (and counted in the
log). A folder without ``poses.csv`` becomes records of condition ``condition`` (default
``overcast-reference``, hence a database) with no poses.
"""

from __future__ import annotations

import csv
import logging
import math
import os
from pathlib import Path

from ..core.conditions import REFERENCE_CONDITION, BinTable
from ..core.errors import FormatError, UnknownConditionError
from ..core.pose import Pose, quaternion_problem
from ..core.records import Dataset, ImageRecord
from ..imaging.images import list_images

log = logging.getLogger(__name__)

POSES_CSV = "poses.csv"
REQUIRED = ("name", "condition", "qw", "qx", "qy", "qz", "tx", "ty", "tz")
OPTIONAL = ("camera", "place", "role")
ROLES = {"db": "db", "database": "db", "ref": "db", "query": "query", "q": "query"}


def load_folder(
    root: str | os.PathLike,
    db_condition: str = REFERENCE_CONDITION,
    condition: str = REFERENCE_CONDITION,
    bins: BinTable | None = None,
    missing: str = "error",
) -> Dataset:
    """Read a user folder (see the module docstring).

    ``bins``: when given, every condition must be known to it (error naming file and line).
    ``missing``: ``"error"`` (default) or ``"skip"`` for rows whose image file is absent.
    """
    root = Path(root)
    if not root.is_dir():
        raise FormatError(root, "folder not found")
    csv_path = root / POSES_CSV
    if csv_path.is_file():
        return read_poses_csv(root, csv_path, db_condition, bins, missing)
    if bins is not None:
        _check(bins, condition, root, None)
    images = list_images(root)
    if not images:
        raise FormatError(root, "no images found (and no poses.csv)")
    recs = [ImageRecord(p.relative_to(root).as_posix(), p, condition) for p in images]
    db, q = (recs, []) if condition == db_condition else ([], recs)
    return Dataset(root.name, root, db, q)


def _check(bins: BinTable, cond: str, path: object, line: int | None) -> None:
    try:
        bins.bin_of(cond)
    except UnknownConditionError as e:
        raise FormatError(path, str(e), line) from None


def read_poses_csv(
    root: Path,
    path: Path,
    db_condition: str = REFERENCE_CONDITION,
    bins: BinTable | None = None,
    missing: str = "error",
    need_images: bool = True,
) -> Dataset:
    """The records of a ``poses.csv``-style file; ``need_images=False``: the names are not files
    under ``root`` (bag frames, :mod:`.bag_poses`), their paths are ``root / name``."""
    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', got {missing!r}")
    db: list[ImageRecord] = []
    queries: list[ImageRecord] = []
    seen: dict[str, int] = {}
    skipped = 0
    with open(path, encoding="utf-8-sig", newline="") as f:
        header = None
        for lineno, line in enumerate(f, 1):
            if line.lstrip().startswith("#"):
                continue
            row = next(csv.reader([line]), [])
            if header is None:
                if not any(c.strip() for c in row):
                    continue
                header = [c.strip().lower() for c in row]
                miss = [c for c in REQUIRED if c not in header]
                if miss:
                    raise FormatError(
                        path,
                        f"header lacks column(s) {', '.join(miss)}; expected "
                        f"{','.join(REQUIRED)}[,{','.join(OPTIONAL)}]",
                        lineno,
                    )
                unknown = [c for c in header if c not in REQUIRED + OPTIONAL]
                if unknown:
                    raise FormatError(path, f"unknown column(s) {', '.join(unknown)}", lineno)
                col = {c: header.index(c) for c in header}
                continue
            if not any(c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise FormatError(path, f"expected {len(header)} fields, got {len(row)}", lineno)
            cell = {c: row[i].strip() for c, i in col.items()}
            name = cell["name"].replace("\\", "/")
            if not name:
                raise FormatError(path, "empty name", lineno)
            if name in seen:
                raise FormatError(path, f"{name} listed twice (first on line {seen[name]})", lineno)
            seen[name] = lineno
            cond = cell["condition"]
            if not cond:
                raise FormatError(path, "empty condition", lineno)
            if bins is not None:
                _check(bins, cond, path, lineno)
            pose = _pose(cell, path, lineno)
            place = None
            if cell.get("place"):
                try:
                    place = int(cell["place"])
                except ValueError:
                    raise FormatError(
                        path, f"place must be an integer, got {cell['place']!r}", lineno
                    ) from None
            role = cell.get("role", "")
            if role:
                if role.lower() not in ROLES:
                    raise FormatError(path, f"role must be db or query, got {role!r}", lineno)
                role = ROLES[role.lower()]
            else:
                role = "db" if cond == db_condition else "query"
            img = root / name
            if need_images and not img.is_file():
                if missing == "error":
                    raise FormatError(
                        path,
                        f"image {img} not found ("
                        f"nightloc-index --skip-missing or [data] missing = 'skip' leaves such images out)",
                        lineno,
                    )
                skipped += 1
                continue
            rec = ImageRecord(name, img, cond, cell.get("camera", ""), pose, place)
            (db if role == "db" else queries).append(rec)
    if header is None:
        raise FormatError(path, "empty file (expected a header line " + ",".join(REQUIRED) + ")")
    if not db and not queries:
        raise FormatError(path, "no image rows")
    if skipped:
        log.warning("%s: %d listed images not found; skipped", path, skipped)
    listed = list_images(root) if need_images else []
    unlisted = sum(1 for p in listed if p.relative_to(root).as_posix() not in seen)
    if unlisted:
        log.info("%s: %d images in the folder are not listed; ignored", path, unlisted)
    return Dataset(root.name, root, db, queries)


def _pose(cell: dict[str, str], path: Path, lineno: int) -> Pose | None:
    vals = [cell[c] for c in REQUIRED[2:]]
    if not any(vals):
        return None
    if not all(vals):
        raise FormatError(path, "pose needs all of qw,qx,qy,qz,tx,ty,tz (or none)", lineno)
    try:
        v = [float(x) for x in vals]
    except ValueError:
        raise FormatError(path, f"bad number in pose {vals}", lineno) from None
    if not all(math.isfinite(x) for x in v):
        raise FormatError(path, "non-finite number in pose", lineno)
    why = quaternion_problem(v[:4])
    if why is not None:
        raise FormatError(path, why, lineno)
    return Pose.from_list(v)
