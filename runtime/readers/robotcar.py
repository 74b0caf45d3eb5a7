"""RobotCar Seasons (v1/v2) reader; the synthetic world uses the same layout.

Layout under the root (``../shared/specs/datasets.md``)::

    images/<condition>/<camera>/<timestamp>.jpg
    3D-models/all-merged/all.nvm
    3D-models/individual/queries_per_location/queries_location_NNN.txt
    intrinsics/{left,rear,right}_intrinsics.txt     extrinsics/{left,rear,right}_extrinsics.txt
    robotcar_v2_train.txt   robotcar_v2_test.txt     (v2 only)

:func:`load_robotcar` builds a :class:`~nightloc.runtime.core.records.Dataset`:

* database = the ``overcast-reference`` images of ``all.nvm``: pose from the NVM camera,
  ``points`` = ids of the 3D points the image sees (co-visibility);
* queries = every image under ``images/<query condition>/<camera>/``; pose from
  ``robotcar_v2_train.txt`` when listed there (rear camera), the left and right images of
  the same timestamp posed through the rig (:func:`rig_poses`), otherwise ``None``. With
  ``test_poses=True`` the poses of test queries are read from ``robotcar_v2_test_gt.txt``
  when that file exists (only the synthetic world writes it; the real benchmark hides them).

Names are benchmark names ``condition/camera/<ts>.jpg`` whatever the file extension; the
result file names a query ``camera/<ts>.jpg`` (:func:`submission_name`).
Images named by a list (NVM, train or test file) but absent from ``images/`` are an error
naming the list file and line (``missing="skip"`` leaves them out with a logged warning).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.conditions import REFERENCE_CONDITION, ROBOTCAR_CONDITIONS
from ..core.errors import FormatError
from ..core.pose import Pose
from ..core.records import Dataset, ImageRecord
from .nvm import normalize_name, read_nvm

log = logging.getLogger(__name__)

CAMERAS: tuple[str, ...] = ("left", "rear", "right")
NVM_PATH = Path("3D-models/all-merged/all.nvm")
QUERY_LOCATIONS_DIR = Path("3D-models/individual/queries_per_location")
TRAIN_FILE = "robotcar_v2_train.txt"
TEST_FILE = "robotcar_v2_test.txt"
#: synthetic-world extension: camera-to-world poses of the test queries (same format as train)
TEST_GT_FILE = "robotcar_v2_test_gt.txt"
_IMAGE_EXT = (".jpg", ".jpeg", ".png")
#: how far a pose file's 3x3 may be from a rotation (R^T R = I, det R = +1): 6-digit text rounding
ROTATION_TOLERANCE = 1e-3
_TS = re.compile(r"^\d+$")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one camera (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, stripped line) of the non-blank lines of a text file, streamed (a UTF-8
    byte-order mark at its start is dropped)."""
    if not path.is_file():
        raise FormatError(path, "file not found")
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for i, line in enumerate(f, 1):
            s = line.strip()
            if s:
                yield i, s


def read_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """Four ``label value`` lines in the order fx, fy, cx, cy."""
    path = Path(path)
    vals: list[float] = []
    for i, s in _lines(path):
        toks = s.replace(":", " ").split()
        if len(toks) != 2:
            raise FormatError(path, f"expected 'label value', got {len(toks)} tokens", i)
        try:
            vals.append(float(toks[1]))
        except ValueError:
            raise FormatError(path, f"bad number {toks[1]!r}", i) from None
    if len(vals) != 4:
        raise FormatError(path, f"expected 4 lines (fx, fy, cx, cy), got {len(vals)}")
    return Intrinsics(*vals)


def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """A comma-separated 4x4 ``[R c; 0 1]`` (R camera-to-car, c camera position on the car),
    checked like a pose: finite numbers, R a rotation within :data:`ROTATION_TOLERANCE`
    (:func:`rotation_problem`), last row ``0 0 0 1`` (FormatError with file and line)."""
    path = Path(path)
    rows, at = [], []
    for i, s in _lines(path):
        toks = [t for t in re.split(r"[,\s]+", s) if t]
        if len(toks) != 4:
            raise FormatError(path, f"expected 4 comma-separated numbers, got {len(toks)}", i)
        try:
            row = [float(t) for t in toks]
        except ValueError:
            raise FormatError(path, f"bad number in {s!r}", i) from None
        if not all(np.isfinite(row)):
            raise FormatError(path, f"non-finite number in {s!r}", i)
        rows.append(row)
        at.append(i)
    if len(rows) != 4:
        raise FormatError(path, f"expected 4 rows, got {len(rows)}")
    E = np.asarray(rows)
    if not np.allclose(E[3], [0, 0, 0, 1], atol=1e-6):
        raise FormatError(
            path, f"the last row must be 0 0 0 1 (the matrix is [R c; 0 0 0 1]), got {rows[3]}", at[3]
        )
    why = rotation_problem(E[:3, :3])
    if why is not None:
        raise FormatError(path, f"{why} (rows on lines {at[0]}-{at[2]})", at[0])
    return E


def read_calibration(root: str | os.PathLike) -> dict[str, tuple[Intrinsics, np.ndarray | None]]:
    """``{camera: (intrinsics, extrinsics or None)}`` for the cameras whose files exist."""
    root = Path(root)
    out = {}
    for cam in CAMERAS:
        ip = root / "intrinsics" / f"{cam}_intrinsics.txt"
        if not ip.is_file():
            continue
        ep = root / "extrinsics" / f"{cam}_extrinsics.txt"
        out[cam] = (read_intrinsics(ip), read_extrinsics(ep) if ep.is_file() else None)
    return out


# -- the image tree ---------------------------------------------------------------------------------


def _check_condition(cond: str, path: object, line: int | None = None) -> None:
    if cond not in ROBOTCAR_CONDITIONS:
        raise FormatError(path, f"unknown condition {cond!r}; known: {', '.join(ROBOTCAR_CONDITIONS)}", line)


def scan_images(root: str | os.PathLike, cameras: tuple[str, ...] = CAMERAS) -> dict[str, Path]:
    """``{condition/camera/<ts>.jpg: path}`` of every image under ``root/images``."""
    images = Path(root) / "images"
    if not images.is_dir():
        raise FormatError(images, "no images/ folder (not a RobotCar Seasons root)")
    out: dict[str, Path] = {}
    for cdir in sorted(p for p in images.iterdir() if p.is_dir()):
        _check_condition(cdir.name, cdir)
        for cam in cameras:
            camdir = cdir / cam
            if not camdir.is_dir():
                continue
            with os.scandir(camdir) as entries:
                for e in entries:
                    stem, ext = os.path.splitext(e.name)
                    if ext.lower() in _IMAGE_EXT and e.is_file():
                        out[f"{cdir.name}/{cam}/{stem}.jpg"] = Path(e.path)
    return out


def timestamp_conditions(names: dict[str, Path] | list[str]) -> dict[str, str]:
    """``{timestamp: condition}`` from the rear images (a timestamp is in one condition)."""
    out: dict[str, str] = {}
    for name in names:
        cond, cam, file = name.split("/")
        if cam != "rear":
            continue
        ts = file.rsplit(".", 1)[0]
        if out.setdefault(ts, cond) != cond:
            raise FormatError(name, f"timestamp {ts} appears in conditions {out[ts]!r} and {cond!r}")
    return out


def _parse_name(name: str, path: Path, line: int) -> tuple[str, str, str]:
    """``condition/camera/<ts>.ext`` -> (condition, camera, ts)."""
    parts = normalize_name(name).split("/")
    if len(parts) != 3:
        raise FormatError(path, f"expected condition/camera/<timestamp>.jpg, got {name!r}", line)
    cond, cam, file = parts
    _check_condition(cond, path, line)
    if cam not in CAMERAS:
        raise FormatError(path, f"unknown camera {cam!r} (expected one of {', '.join(CAMERAS)})", line)
    ts, _, ext = file.rpartition(".")
    if not _TS.match(ts) or ext.lower() not in ("jpg", "jpeg", "png"):
        raise FormatError(path, f"expected <timestamp>.jpg or .png, got {file!r}", line)
    return cond, cam, ts


# -- lists ------------------------------------------------------------------------------------------


@dataclass
class PoseList:
    """Poses read from a ``robotcar_v2_train.txt``-style file."""

    path: Path
    #: benchmark name (``.jpg``) -> world-to-camera pose
    poses: dict[str, Pose]
    #: line number of each name, for error messages
    lines: dict[str, int]
    #: the image extensions met in the file (``{".jpg"}``, ``{".png"}`` or both)
    extensions: set[str]


def rotation_problem(R: np.ndarray, tol: float = ROTATION_TOLERANCE) -> str | None:
    """Why a 3x3 read from a pose file is not a rotation (not orthonormal, or a reflection,
    beyond ``tol``), or None when it is one (up to text rounding)."""
    R = np.asarray(R, dtype=np.float64)
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > tol:
        return (
            f"invalid rotation: the 3x3 is not orthonormal (R^T R differs from I by {off:.3g}, "
            f"tolerance {tol:g}: scaled or sheared?)"
        )
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        return f"invalid rotation: det R = {det:.6g}, not +1 (a reflection)"
    return None


def read_pose_list(path: str | os.PathLike) -> PoseList:
    """Lines ``name m00 m01 ... m33``: a row-major camera-to-world 4x4 per image, its 3x3 a
    rotation within :data:`ROTATION_TOLERANCE` (:func:`rotation_problem`; FormatError with
    file and line otherwise).

    Names may end in ``.jpg`` or ``.png`` (the spec is unsure which; both are accepted and
    the ones met are reported in ``extensions``); they are returned as ``.jpg`` names.
    """
    path = Path(path)
    poses: dict[str, Pose] = {}
    lines: dict[str, int] = {}
    exts: set[str] = set()
    for i, s in _lines(path):
        toks = s.split()
        if len(toks) != 17:
            raise FormatError(
                path, f"expected a name and 16 numbers (a 4x4 matrix), got {len(toks)} tokens", i
            )
        cond, cam, ts = _parse_name(toks[0], path, i)
        exts.add("." + toks[0].rsplit(".", 1)[1].lower())
        try:
            T = np.asarray([float(x) for x in toks[1:]]).reshape(4, 4)
        except ValueError:
            raise FormatError(path, "bad number in the 4x4 matrix", i) from None
        if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
            raise FormatError(path, "matrix is not [R c; 0 0 0 1]", i)
        why = rotation_problem(T[:3, :3])
        if why is not None:
            raise FormatError(path, why, i)
        try:
            pose = Pose.from_cam_to_world(T)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise FormatError(path, f"invalid rotation ({e})", i) from None
        name = f"{cond}/{cam}/{ts}.jpg"
        if name in poses:
            raise FormatError(path, f"{name} listed twice (first on line {lines[name]})", i)
        poses[name] = pose
        lines[name] = i
    if not poses:
        raise FormatError(path, "empty file (no poses)")
    if len(exts) > 1:
        log.warning("%s: names with both .jpg and .png extensions", path)
    return PoseList(path, poses, lines, exts)


def read_test_list(path: str | os.PathLike, ts_condition: dict[str, str]) -> dict[str, int]:
    """``rear/<ts>.png`` lines -> ``{condition/rear/<ts>.jpg: line}`` (condition from the tree)."""
    path = Path(path)
    out: dict[str, int] = {}
    for i, s in _lines(path):
        toks = s.split()
        if len(toks) != 1:
            raise FormatError(path, f"expected one name per line, got {len(toks)} tokens", i)
        parts = normalize_name(toks[0]).split("/")
        if len(parts) == 3:  # tolerate names that carry the condition
            parts = parts[1:]
        if len(parts) != 2 or parts[0] not in CAMERAS:
            raise FormatError(path, f"expected camera/<timestamp>.png, got {toks[0]!r}", i)
        ts = parts[1].rsplit(".", 1)[0]
        if not _TS.match(ts):
            raise FormatError(path, f"bad timestamp in {toks[0]!r}", i)
        cond = ts_condition.get(ts)
        if cond is None:
            raise FormatError(path, f"timestamp {ts} is under no images/<condition>/rear/ folder", i)
        out[f"{cond}/{parts[0]}/{ts}.jpg"] = i
    if not out:
        raise FormatError(path, "empty file (no names)")
    return out


def read_query_locations(root: str | os.PathLike) -> dict[int, list[str]]:
    """``{location number: [condition/camera/<ts>.jpg, ...]}`` from queries_location_NNN.txt."""
    d = Path(root) / QUERY_LOCATIONS_DIR
    out: dict[int, list[str]] = {}
    if not d.is_dir():
        return out
    for p in sorted(d.glob("queries_location_*.txt")):
        m = re.fullmatch(r"queries_location_(\d+)\.txt", p.name)
        if not m:
            continue
        names = []
        for i, s in _lines(p):
            cond, cam, ts = _parse_name(s.split()[0], p, i)
            names.append(f"{cond}/{cam}/{ts}.jpg")
        out[int(m.group(1))] = names
    return out


# -- the dataset ------------------------------------------------------------------------------------


class _Missing:
    """Collects list entries whose image is absent; raises or warns once at the end."""

    def __init__(self, mode: str) -> None:
        if mode not in ("error", "skip"):
            raise ValueError(f"missing must be 'error' or 'skip', got {mode!r}")
        self.mode = mode
        self.items: list[tuple[Path, int | None, str]] = []

    def add(self, path: Path, line: int | None, name: str) -> None:
        self.items.append((path, line, name))

    def finish(self) -> None:
        if not self.items:
            return
        path, line, name = self.items[0]
        more = f" ({len(self.items) - 1} more missing)" if len(self.items) > 1 else ""
        if self.mode == "error":
            raise FormatError(
                path,
                f"image {name} not found under images/{more}; "
                f"nightloc-index --skip-missing or [data] missing = 'skip' leaves such images out",
                line,
            )
        log.warning("%s:%s: image %s not found under images/%s; skipped", path, line, name, more)


def submission_name(name: str) -> str:
    """The result-file name of a dataset name: ``night/rear/<ts>.jpg`` -> ``rear/<ts>.jpg``."""
    parts = name.split("/")
    if len(parts) != 3 or parts[1] not in CAMERAS:
        raise FormatError(name, "not a RobotCar Seasons name <condition>/<camera>/<timestamp>.jpg")
    return f"{parts[1]}/{parts[2]}"


def dataset_name(rel: str) -> str:
    """The dataset name of an image at ``rel`` under the root: ``images/night/rear/1.png`` ->
    ``night/rear/1.jpg`` (as :func:`scan_images` names it)."""
    parts = rel.split("/")
    if parts[0] == "images":
        parts = parts[1:]
    if len(parts) != 3:
        raise FormatError(rel, "not under images/<condition>/<camera>/ of the RobotCar Seasons root")
    if parts[1] not in CAMERAS:
        raise FormatError(
            rel, f"camera folder {parts[1]!r} is not one of the RobotCar Seasons rig's ({', '.join(CAMERAS)})"
        )
    return f"{parts[0]}/{parts[1]}/{os.path.splitext(parts[2])[0]}.jpg"


def is_robotcar_root(path: str | os.PathLike) -> bool:
    p = Path(path)
    return (p / "images" / REFERENCE_CONDITION).is_dir() or (p / NVM_PATH).is_file()


def load_robotcar(
    root: str | os.PathLike,
    cameras: tuple[str, ...] | list[str] = CAMERAS,
    with_points: bool = True,
    test_poses: bool = False,
    missing: str = "error",
) -> Dataset:
    """Read a RobotCar Seasons root (or the synthetic world) into a Dataset.

    ``cameras`` restricts both database and queries; ``with_points=False`` skips the NVM
    point section (no co-visibility, much faster on the real 1.5 GB file).
    """
    root = Path(root)
    cameras = tuple(cameras)
    for c in cameras:
        if c not in CAMERAS:
            raise ValueError(f"unknown camera {c!r}; expected some of {', '.join(CAMERAS)}")
    miss = _Missing(missing)
    calibration = read_calibration(root)  # validates the calibration files that exist
    tree = scan_images(root, CAMERAS)
    ts_cond = timestamp_conditions(tree)

    nvm_path = root / NVM_PATH
    if not nvm_path.is_file():
        raise FormatError(nvm_path, "reference model not found (the database needs its poses)")
    model = read_nvm(nvm_path, with_points=with_points)
    database: list[ImageRecord] = []
    for i, (cam, pts) in enumerate(zip(model.cameras, model.points, strict=True)):
        parts = cam.name.split("/")
        if len(parts) != 3 or parts[0] != REFERENCE_CONDITION or parts[1] not in CAMERAS:
            raise FormatError(nvm_path, f"camera {cam.raw_name!r} is not {REFERENCE_CONDITION}/<camera>/<ts>")
        if parts[1] not in cameras:
            continue
        path = tree.get(cam.name)
        if path is None:
            miss.add(nvm_path, None, f"{cam.raw_name} (camera {i + 1})")
            continue
        database.append(
            ImageRecord(
                cam.name,
                path,
                REFERENCE_CONDITION,
                parts[1],
                cam.pose,
                None,
                pts if with_points else None,
                submission_name(cam.name),
            )
        )

    poses: dict[str, Pose] = {}
    train_path = root / TRAIN_FILE
    if train_path.is_file():
        pl = read_pose_list(train_path)
        log.info("%s: %d poses, names ending %s", train_path, len(pl.poses), "/".join(sorted(pl.extensions)))
        for name, line in pl.lines.items():
            if name not in tree:
                miss.add(train_path, line, name)
            elif name.startswith(REFERENCE_CONDITION + "/"):
                raise FormatError(train_path, f"{name}: reference images take their pose from all.nvm", line)
        poses.update(pl.poses)
    test_path = root / TEST_FILE
    if test_path.is_file():
        for name, line in read_test_list(test_path, ts_cond).items():
            if name not in tree:
                miss.add(test_path, line, name)
    gt_path = root / TEST_GT_FILE
    if test_poses and gt_path.is_file():
        poses.update(read_pose_list(gt_path).poses)
    miss.finish()
    rig = {cam: E for cam, (_, E) in calibration.items() if E is not None}
    derived = rig_poses(poses, rig, set(tree))
    if derived:
        log.info("%s: %d left/right query poses derived from rear poses and extrinsics", root, len(derived))
    poses.update(derived)

    queries = [
        ImageRecord(name, path, *name.split("/")[:2], poses.get(name), submission=submission_name(name))
        for name, path in sorted(tree.items())
        if not name.startswith(REFERENCE_CONDITION + "/") and name.split("/")[1] in cameras
    ]
    database.sort(key=lambda r: r.name)
    return Dataset("robotcar-seasons", root, database, queries)


def rig_poses(poses: dict[str, Pose], extrinsics: dict[str, np.ndarray], names: set[str]) -> dict[str, Pose]:
    """Poses of the other cameras of every posed rear image, through the camera rig.

    ``extrinsics[cam]`` is camera-to-car ``[R c; 0 1]``, so the car is
    ``T_wc(rear) @ inv(E_rear)`` and another camera ``car @ E_cam`` (camera-to-world).
    Only names in ``names`` (images that exist) without a pose of their own are returned.
    """
    if "rear" not in extrinsics:
        return {}
    rear_to_car_inv = np.linalg.inv(extrinsics["rear"])
    out: dict[str, Pose] = {}
    for name, pose in poses.items():
        cond, cam, file = name.split("/")
        if cam != "rear":
            continue
        car = pose.cam_to_world() @ rear_to_car_inv
        for other, E in extrinsics.items():
            target = f"{cond}/{other}/{file}"
            if other != "rear" and target in names and target not in poses:
                out[target] = Pose.from_cam_to_world(car @ E)
    return out


def split_names(root: str | os.PathLike) -> dict[str, set[str]]:
    """``{"train": names in robotcar_v2_train.txt, "test": names in robotcar_v2_test.txt}``."""
    root = Path(root)
    out: dict[str, set[str]] = {"train": set(), "test": set()}
    if (root / TRAIN_FILE).is_file():
        out["train"] = set(read_pose_list(root / TRAIN_FILE).poses)
    if (root / TEST_FILE).is_file():
        out["test"] = set(read_test_list(root / TEST_FILE, timestamp_conditions(scan_images(root))))
    return out
