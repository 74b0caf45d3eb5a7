"""The synthetic world in the Aachen Day-Night layout (``nightloc-synth --layout aachen``).

The street of :mod:`nightloc.synth.world` is rendered in its RobotCar Seasons layout, then
laid out as Aachen Day-Night (:mod:`nightloc.runtime.readers.aachen`)::

    images_upright/db/<k>.jpg                         the reference traversal (3 cameras)
    images_upright/query/{day,night}/synth-<camera>/<ts>_<camera>.jpg
    3D-models/aachen_cvpr2018_db.nvm                  the reference model, cameras renamed
    queries/{day,night}_time_queries_with_intrinsics.txt
    queries/nightloc_query_poses.txt                  poses of the train half of the queries
    queries/nightloc_test_gt.txt                      (synthetic only) poses of the test half

Day queries are the seven RobotCar day conditions, night queries night and night-rain.
Query file names are unique (the result file names a query by its file name alone).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from nightloc.runtime.core.conditions import NIGHT_CONDITIONS, REFERENCE_CONDITION
from nightloc.runtime.core.io_utils import write_text_atomic
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.readers import aachen
from nightloc.runtime.readers.robotcar import NVM_PATH, load_robotcar

from .world import intrinsics


def _pose_line(name: str, pose: Pose) -> str:
    return name + " " + " ".join(f"{v:.10g}" for v in pose.to_list()) + "\n"


def write_aachen(world: Path, out: Path, image_size: int) -> dict[str, int]:
    """Lay the RobotCar-layout world at ``world`` out as Aachen Day-Night under ``out``;
    returns the counts for ``synth.json``."""
    train = load_robotcar(world, with_points=False)
    full = load_robotcar(world, with_points=False, test_poses=True)
    known = {q.name for q in train.queries if q.pose is not None}
    images = out / aachen.IMAGES
    (images / "db").mkdir(parents=True)

    # the reference model: the same text with the cameras renamed db/<k>.jpg
    db_name: dict[str, str] = {}
    lines = (world / NVM_PATH).read_text(encoding="utf-8").splitlines(keepends=True)
    n_cams = int(lines[2])
    for i in range(3, 3 + n_cams):
        raw, rest = lines[i].split(" ", 1)
        name = f"db/{i - 2}.jpg"
        db_name[raw.removeprefix("./").removesuffix(".png") + ".jpg"] = name
        lines[i] = f"{name} {rest}"
    write_text_atomic(out / aachen.NVM_PATHS[1], "".join(lines))
    for r in full.database:
        shutil.copyfile(r.path, images / db_name[r.name])

    lists: dict[str, list[str]] = {"day": [], "night": []}
    poses, test_gt = [], []
    for q in full.queries:
        if q.condition == REFERENCE_CONDITION:
            continue
        cond = "night" if q.condition in NIGHT_CONDITIONS else "day"
        ts = q.name.rsplit("/", 1)[1].removesuffix(".jpg")
        name = f"query/{cond}/synth-{q.camera}/{ts}_{q.camera}.jpg"
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(q.path, images / name)
        fx, _, cx, cy = intrinsics(q.camera, image_size)
        lists[cond].append(f"{name} SIMPLE_RADIAL {image_size} {image_size} {fx:.6f} {cx:.6f} {cy:.6f} 0\n")
        if q.pose is not None:
            (poses if q.name in known else test_gt).append(_pose_line(name, q.pose))
    for cond, rows in lists.items():
        write_text_atomic(out / "queries" / aachen.QUERY_LISTS[0].format(cond), "".join(rows))
    write_text_atomic(out / aachen.POSES_FILE, "".join(poses))
    write_text_atomic(out / aachen.TEST_GT_FILE, "".join(test_gt))
    return {
        "reference_images": len(full.database),
        "query_images": sum(map(len, lists.values())),
        "day_queries": len(lists["day"]),
        "night_queries": len(lists["night"]),
        "train_queries": len(poses),
        "test_queries": len(test_gt),
    }
