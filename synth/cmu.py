"""The synthetic world in the Extended CMU Seasons layout (``nightloc-synth --layout cmu``).

The street of :mod:`nightloc.synth.world` is rendered in its RobotCar Seasons layout, then
laid out as Extended CMU Seasons (:mod:`nightloc.runtime.readers.cmu`): its left and right
cameras become ``c0`` and ``c1``, the route is cut in two slices (``slice2``, ``slice3``)::

    intrinsics.txt
    sliceN/database/img_<k>_<c>_<ts>us.jpg        the reference traversal
    sliceN/query/img_<k>_<c>_<ts>us.jpg           every query condition
    sliceN/ground-truth-database-images-sliceN.txt, sliceN/test-images-sliceN.txt
    sliceN/nightloc-test-gt-sliceN.txt            (synthetic only) the query poses
    query_conditions.txt                          the date of each query condition
"""

from __future__ import annotations

import datetime as dt
import shutil
from pathlib import Path

from nightloc.runtime.core.conditions import REFERENCE_CONDITION
from nightloc.runtime.core.io_utils import write_text_atomic
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.readers import cmu
from nightloc.runtime.readers.robotcar import load_robotcar

from .world import intrinsics

CAMERAS = {"left": "c0", "right": "c1"}
SLICES = ("slice2", "slice3")


def _gt_line(name: str, pose: Pose) -> str:
    return name + " " + " ".join(f"{v:.10g}" for v in [*pose.q, *pose.center]) + "\n"


def write_cmu(world: Path, out: Path, image_size: int) -> dict[str, int]:
    """Lay the RobotCar-layout world at ``world`` out as Extended CMU Seasons under ``out``."""
    ds = load_robotcar(world, with_points=False, test_poses=True)
    recs = [r for r in ds.all_records() if r.camera in CAMERAS and r.pose is not None]
    xs = sorted(r.pose.center[0] for r in recs if r.condition == REFERENCE_CONDITION)
    cut = xs[len(xs) // 2]
    rows: dict[tuple[str, str], list[str]] = {}
    dates: dict[dt.date, str] = {}
    for k, r in enumerate(sorted(recs, key=lambda r: r.name)):
        ts = r.name.rsplit("/", 1)[1].removesuffix(".jpg")
        name = f"img_{k:05d}_{CAMERAS[r.camera]}_{ts}us.jpg"
        sl = SLICES[int(r.pose.center[0] >= cut)]
        part = "database" if r.condition == REFERENCE_CONDITION else "query"
        (out / sl / part).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(r.path, out / sl / part / name)
        rows.setdefault((sl, part), []).append(_gt_line(name, r.pose))
        if part == "query":
            _, when = cmu.camera_and_time(name)
            assert when is not None
            if dates.setdefault(when.date(), r.condition) != r.condition:
                raise ValueError(f"conditions {dates[when.date()]} and {r.condition} share {when.date()}")
    for sl in SLICES:
        n = sl.removeprefix("slice")
        db, q = rows.get((sl, "database"), []), rows.get((sl, "query"), [])
        write_text_atomic(out / sl / f"ground-truth-database-images-{sl}.txt", "".join(db))
        write_text_atomic(out / sl / f"test-images-{sl}.txt", "".join(x.split()[0] + "\n" for x in q))
        write_text_atomic(out / sl / f"nightloc-test-gt-slice{n}.txt", "".join(q))
    lines = ["# camera OPENCV w h fx fy cx cy k1 k2 p1 p2 (synthetic: no distortion)\n"]
    for cam, c in CAMERAS.items():
        fx, fy, cx, cy = intrinsics(cam, image_size)
        lines.append(f"{c} OPENCV {image_size} {image_size} {fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f} 0 0 0 0\n")
    write_text_atomic(out / cmu.INTRINSICS, "".join(lines))
    write_text_atomic(
        out / cmu.CONDITIONS_FILE,
        "# capture date (UTC) -> condition of the queries taken that day\n"
        + "".join(f"{d.isoformat()} {c}\n" for d, c in sorted(dates.items())),
    )
    return {
        "reference_images": sum(len(v) for (s, p), v in rows.items() if p == "database"),
        "query_images": sum(len(v) for (s, p), v in rows.items() if p == "query"),
        "slices": len(SLICES),
    }
