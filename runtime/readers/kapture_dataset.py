"""kapture datasets (the optional ``[kapture]`` extra: the ``kapture`` package from PyPI).

Any dataset kapture converts (Aachen, CMU, RobotCar, 7-Scenes, ...) can be indexed and trained
on. A root is one kapture folder (``sensors/sensors.txt``) or a folder of parts
(``mapping/`` or ``training/`` for the database, ``query/`` for the queries), each read with
``kapture.io.csv.kapture_from_dir``:

* records: ``sensors/records_camera.txt`` -> one image each, named by its image path, found
  under ``<part>/sensors/records_data/`` (or under ``images`` when given: kapture's own tools
  take the images folder as an option, ``nightloc-index/run --images DIR``);
* result-file names: as kapture's ``kapture_export_LTVL2020`` writes them (:func:`ltvl_names`);
* poses: ``sensors/trajectories.txt`` (world-to-device, as the benchmark; rigs are resolved to
  their cameras), none when absent;
* co-visibility: ``reconstruction/observations.txt`` (the 3D points each image observes).

The database takes ``db_condition`` (default ``overcast-reference``); a query's condition is
``query_condition`` when given, else the first folder of its path that is a known condition
(``query/night/...`` -> ``night``; RobotCar's ``night-rain/rear/...``), else ``query``.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..core.conditions import DAY, REFERENCE_CONDITION, ROBOTCAR_CONDITIONS
from ..core.errors import FormatError, NightlocError
from ..core.pose import Pose
from ..core.records import Dataset, ImageRecord

log = logging.getLogger(__name__)

DB_PARTS = ("mapping", "training")
QUERY_PARTS = ("query",)
RECORDS_DATA = Path("sensors") / "records_data"
RECORDS_CAMERA = Path("sensors") / "records_camera.txt"
KNOWN_CONDITIONS = (*ROBOTCAR_CONDITIONS, DAY)


def _is_kapture(d: Path) -> bool:
    return (d / "sensors" / "sensors.txt").is_file()


def is_kapture_root(path: str | os.PathLike) -> bool:
    p = Path(path)
    return _is_kapture(p) or any(_is_kapture(p / part) for part in (*DB_PARTS, *QUERY_PARTS))


def parts_of(root: Path) -> list[tuple[Path, str]]:
    """(kapture folder, "db" or "query") of a root."""
    if _is_kapture(root):
        return [(root, "db")]
    parts = [(root / p, "db") for p in DB_PARTS if _is_kapture(root / p)]
    parts += [(root / p, "query") for p in QUERY_PARTS if _is_kapture(root / p)]
    if not parts:
        where = ", ".join((*DB_PARTS, *QUERY_PARTS))
        raise FormatError(root, f"not a kapture dataset: no sensors/sensors.txt here or in {where}")
    return parts


def dataset_name(rel: str) -> str:
    """``query/sensors/records_data/query/night/1.jpg`` -> ``query/night/1.jpg``."""
    parts = rel.split("/")
    for i in range(len(parts) - 2):
        if parts[i : i + 2] == ["sensors", "records_data"]:
            return "/".join(parts[i + 2 :])
    raise FormatError(rel, "not under <kapture>/sensors/records_data/")


def ltvl_names(records: Iterable[tuple[str, str]]) -> dict[str, str]:
    """The result-file name of each ``(image name, sensor id)`` of one kapture part, as kapture's
    ``kapture_export_LTVL2020`` writes it: the file name (its default) when the part's file
    names are unique; else ``<sensor>/<file name>`` (its ``-p``, kapture-localization's
    RobotCar_Seasons style, whose sensors are ``left``/``rear``/``right``) when those are;
    else the full name (``--full_file_name``)."""
    recs = list(records)
    out: dict[str, str] = {}
    for style in (
        lambda n, s: n.rsplit("/", 1)[-1],
        lambda n, s: f"{s}/{n.rsplit('/', 1)[-1]}",
        lambda n, s: n,
    ):
        out = {n: style(n, s) for n, s in recs}
        if len(set(out.values())) == len(out):
            break
    return out


def query_name(
    path: str | os.PathLike, root: str | os.PathLike, images: str | os.PathLike | None = None
) -> tuple[str, str]:
    """(record name, result-file name) of the image at ``path`` of the kapture dataset at
    ``root`` (its images under ``images`` when given); FormatError when no record names it."""
    r = Path(os.path.abspath(root))
    base = Path(os.path.abspath(images)) if images is not None else None
    stamp = tuple(_stamp(k / RECORDS_CAMERA) for k, _ in parts_of(r))
    names = _names_by_path(r, base, stamp)
    p = Path(os.path.abspath(path))
    if p not in names:
        where = f"under --images {images}" if images is not None else f"under {RECORDS_DATA}/"
        raise FormatError(path, f"no record of the kapture dataset {root} names this image ({where})")
    return names[p]


def _stamp(f: Path) -> tuple[str, int, int]:
    try:
        st = f.stat()
    except OSError:
        return (str(f), -1, -1)
    return (str(f), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _names_by_path(
    root: Path, images: Path | None, stamp: tuple[tuple[str, int, int], ...]
) -> dict[Path, tuple[str, str]]:
    """{absolute image path: (record name, result-file name)} of every record of ``root``
    (``stamp``: the records files' mtime and size, so a rewritten dataset is read again)."""
    kapture = _kapture()
    out: dict[Path, tuple[str, str]] = {}
    for kdir, _ in parts_of(root):
        f = kdir / RECORDS_CAMERA
        try:
            recs = kapture.io.csv.records_camera_from_file(str(f))
        except Exception as e:  # kapture raises plain ValueError/KeyError on malformed files
            raise FormatError(f, f"kapture could not read it ({type(e).__name__}: {e})") from None
        flat = [(name, sensor) for _, sensor, name in kapture.flatten(recs, is_sorted=True)]
        subs = ltvl_names(flat)
        base = images if images is not None else kdir / RECORDS_DATA
        for name, _ in flat:
            out.setdefault(Path(os.path.abspath(base / name)), (name, subs[name]))
    return out


def condition_of(name: str) -> str:
    return next((c for c in name.split("/")[:-1] if c in KNOWN_CONDITIONS), "query")


def _kapture() -> Any:
    try:
        import kapture
        import kapture.io.csv
    except ImportError:
        raise NightlocError(
            "kapture datasets need the kapture package: pip install 'nightloc[kapture]'"
        ) from None
    return kapture


def load_kapture(
    root: str | os.PathLike,
    images: str | os.PathLike | None = None,
    with_points: bool = True,
    db_condition: str = REFERENCE_CONDITION,
    query_condition: str | None = None,
    missing: str = "error",
) -> Dataset:
    """Read a kapture dataset (see the module docstring)."""
    kapture = _kapture()
    root = Path(root)
    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', not {missing!r}")
    database: list[ImageRecord] = []
    queries: list[ImageRecord] = []
    for kdir, role in parts_of(root):
        try:
            kd = kapture.io.csv.kapture_from_dir(str(kdir))
        except Exception as e:  # kapture raises plain ValueError/KeyError on malformed files
            raise FormatError(kdir, f"kapture could not read it ({type(e).__name__}: {e})") from None
        if kd.records_camera is None:
            raise FormatError(kdir / "sensors" / "records_camera.txt", "no camera records")
        traj = kd.trajectories
        if traj is not None and kd.rigs:
            traj = kapture.rigs_remove(traj, kd.rigs)
        seen: dict[str, set[int]] = {}
        if with_points and kd.observations is not None:
            for point_id, per_type in kd.observations.items():
                for pairs in per_type.values():
                    for image, _ in pairs:
                        seen.setdefault(image, set()).add(int(point_id))
        base = Path(images) if images is not None else kdir / RECORDS_DATA
        if images is not None and not base.is_dir():
            raise FormatError(base, "--images: not a folder (the kapture dataset's images folder)")
        flat = list(kapture.flatten(kd.records_camera, is_sorted=True))
        subs = ltvl_names((name, sensor) for _, sensor, name in flat)
        for ts, sensor, name in flat:
            path = base / name
            if not path.is_file():
                if missing == "error":
                    raise FormatError(
                        path,
                        f"image {name} of {kdir / 'sensors' / 'records_camera.txt'} not found "
                        "(--skip-missing leaves such images out)",
                    )
                log.warning("%s: image %s not found; skipped", kdir, name)
                continue
            pose = None
            if traj is not None and (ts, sensor) in traj:
                p = traj[ts, sensor]
                pose = Pose.from_list([*p.r_raw, *p.t_raw])
            pts = frozenset(seen.get(name, ())) if with_points and kd.observations is not None else None
            cond = db_condition if role == "db" else query_condition or condition_of(name)
            rec = ImageRecord(name, path, cond, sensor, pose, None, pts, submission=subs[name])
            (database if role == "db" else queries).append(rec)
    if not database and not queries:
        raise FormatError(root, "no image of the kapture records exists")
    return Dataset(root.name, root, database, queries)
