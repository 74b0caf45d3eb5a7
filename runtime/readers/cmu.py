"""Extended CMU Seasons reader (``../shared/specs/datasets.md``).

Layout under the root::

    intrinsics.txt                               c0 OPENCV 1024 768 fx fy cx cy k1 k2 p1 p2 ('#' comments)
    sliceN/database/<name>.jpg                   database images
    sliceN/query/<name>.jpg                      query images
    sliceN/ground-truth-database-images-sliceN.txt   name qw qx qy qz cx cy cz  (centre, not t)
    sliceN/test-images-sliceN.txt                query names
    query_conditions.txt                         (optional) YYYY-MM-DD condition, one per line

Names look like ``img_00122_c0_1303398474779439us.jpg``: camera ``c0``/``c1`` and the capture
time in microseconds. The database (condition ``overcast-reference``, the reference traversal)
takes its poses from the ground-truth files; a query's condition comes from its capture date
through ``query_conditions.txt`` (transcribe the benchmark README's date table there), else it
is ``query``. Query poses are not published; ``sliceN/nightloc-test-gt-sliceN.txt`` (same
format as the database ground truth) gives them with ``test_poses=True`` (only the synthetic
world writes it). Names in the dataset are ``sliceN/query/<name>``; the result file, one for
all slices, names a query by its file name (:func:`submission_name`).
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import re
from pathlib import Path

from ..core.conditions import REFERENCE_CONDITION
from ..core.errors import FormatError
from ..core.pose import Pose
from ..core.records import Dataset, ImageRecord
from ..core.results import read_pose_lines

log = logging.getLogger(__name__)

INTRINSICS = "intrinsics.txt"
CONDITIONS_FILE = "query_conditions.txt"
QUERY_CONDITION = "query"
_SLICE = re.compile(r"^slice(\d+)$")
_NAME = re.compile(r"_(c\d+)_(\d+)us\.\w+$")


def slices(root: str | os.PathLike) -> list[Path]:
    """The ``sliceN`` folders of a root, by N."""
    root = Path(root)
    found = [p for p in root.iterdir() if p.is_dir() and _SLICE.match(p.name)] if root.is_dir() else []
    return sorted(found, key=lambda p: int(_SLICE.match(p.name).group(1)))  # type: ignore[union-attr]


def is_cmu_root(path: str | os.PathLike) -> bool:
    p = Path(path)
    return (p / INTRINSICS).is_file() and any((s / "database").is_dir() for s in slices(p))


def dataset_name(rel: str) -> str:
    parts = rel.split("/")
    if len(parts) != 3 or not _SLICE.match(parts[0]) or parts[1] not in ("database", "query"):
        raise FormatError(rel, "not under sliceN/database/ or sliceN/query/ of the CMU Seasons root")
    return rel


def submission_name(name: str) -> str:
    """The result-file name of a CMU image: its file name."""
    return name.rsplit("/", 1)[-1]


def camera_and_time(name: str) -> tuple[str, dt.datetime | None]:
    """``img_00122_c0_1303398474779439us.jpg`` -> ("c0", its UTC capture time)."""
    m = _NAME.search(name)
    if not m:
        return "", None
    return m.group(1), dt.datetime.fromtimestamp(int(m.group(2)) / 1e6, tz=dt.timezone.utc)


def read_intrinsics(path: str | os.PathLike) -> dict[str, list[float]]:
    """``{camera: [w, h, fx, fy, cx, cy, k1, k2, p1, p2]}`` of the root ``intrinsics.txt``."""
    path = Path(path)
    out = {}
    for i, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
        toks = line.split()
        if not toks or toks[0].startswith("#"):
            continue
        if len(toks) != 12 or toks[1] != "OPENCV":
            raise FormatError(path, "expected 'camera OPENCV w h fx fy cx cy k1 k2 p1 p2'", i)
        try:
            out[toks[0]] = [float(v) for v in toks[2:]]
        except ValueError:
            raise FormatError(path, "bad number", i) from None
    return out


def read_ground_truth(path: Path) -> dict[str, tuple[Pose, int]]:
    """``name qw qx qy qz cx cy cz`` (the camera centre) -> {name: (Pose, line)}."""
    return {name: (Pose.from_center(v[:4], v[4:]), i) for name, v, i in read_pose_lines(path, "ground truth")}


def read_conditions(path: Path) -> dict[dt.date, str]:
    """``YYYY-MM-DD condition`` lines -> {date: condition}."""
    out = {}
    for i, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
        toks = line.split("#", 1)[0].split()
        if not toks:
            continue
        if len(toks) != 2:
            raise FormatError(path, "expected 'YYYY-MM-DD condition'", i)
        try:
            out[dt.date.fromisoformat(toks[0])] = toks[1]
        except ValueError:
            raise FormatError(path, f"{toks[0]!r} is not a date YYYY-MM-DD", i) from None
    return out


def load_cmu(
    root: str | os.PathLike,
    test_poses: bool = False,
    missing: str = "error",
    query_condition: str | None = None,
) -> Dataset:
    """Read an Extended CMU Seasons root (all its slices)."""
    root = Path(root)
    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', not {missing!r}")
    if not (root / INTRINSICS).is_file():
        raise FormatError(root / INTRINSICS, "not found (the CMU Seasons root holds intrinsics.txt)")
    cams = read_intrinsics(root / INTRINSICS)
    table = read_conditions(root / CONDITIONS_FILE) if (root / CONDITIONS_FILE).is_file() else {}
    database, queries = [], []
    for s in slices(root):
        n = _SLICE.match(s.name).group(1)  # type: ignore[union-attr]
        gt_path = s / f"ground-truth-database-images-{s.name}.txt"
        if not gt_path.is_file():
            raise FormatError(gt_path, "database ground truth not found")
        for name, (pose, line) in read_ground_truth(gt_path).items():
            rec = _record(s, "database", name, REFERENCE_CONDITION, pose, cams, gt_path, line, missing)
            if rec is not None:
                database.append(rec)
        test_path = s / f"test-images-{s.name}.txt"
        gt_q = s / f"nightloc-test-gt-slice{n}.txt"
        qposes = read_ground_truth(gt_q) if test_poses and gt_q.is_file() else {}
        if not test_path.is_file():
            continue
        for i, line in enumerate(test_path.read_text(encoding="utf-8-sig").splitlines(), 1):
            name = line.strip()
            if not name or name.startswith("#"):
                continue
            _, when = camera_and_time(name)
            cond = query_condition or (table.get(when.date(), QUERY_CONDITION) if when else QUERY_CONDITION)
            pose = qposes[name][0] if name in qposes else None
            rec = _record(s, "query", name, cond, pose, cams, test_path, i, missing)
            if rec is not None:
                queries.append(rec)
    if not database:
        raise FormatError(root, "no database image in any sliceN/ (not an Extended CMU Seasons root?)")
    return Dataset("cmu-seasons", root, database, queries)


def _record(
    s: Path,
    part: str,
    name: str,
    cond: str,
    pose: Pose | None,
    cams: dict[str, list[float]],
    src: Path,
    line: int,
    missing: str,
) -> ImageRecord | None:
    path = s / part / name
    if not path.is_file():
        if missing == "error":
            where = f"{s.name}/{part}/{name}"
            raise FormatError(src, f"image {where} not found (--skip-missing leaves it out)", line)
        log.warning("%s:%d: image %s/%s/%s not found; skipped", src, line, s.name, part, name)
        return None
    cam, _ = camera_and_time(name)
    if cam and cam not in cams:
        raise FormatError(src, f"{name}: camera {cam!r} is not in {INTRINSICS} ({', '.join(cams)})", line)
    return ImageRecord(f"{s.name}/{part}/{name}", path, cond, cam, pose, submission=submission_name(name))
