"""The synthetic world in the RobotCar Seasons layout (``nightloc-synth``, the default layout).

Writes, under the output folder::

    images/<condition>/{left,rear,right}/<16-digit ts>.jpg
    3D-models/all-merged/all.nvm         reference images of the three cameras, named
                                         ./overcast-reference/<cam>/<ts>.png, with 3D points
                                         and the images that see each of them
    3D-models/individual/queries_per_location/queries_location_NNN.txt
    intrinsics/<cam>_intrinsics.txt      the real RobotCar intrinsics scaled to the image size
    extrinsics/<cam>_extrinsics.txt      [R c; 0 1] camera-to-car
    robotcar_v2_train.txt                rear queries of the train split, camera-to-world 4x4
    robotcar_v2_test.txt                 rear/<ts>.png of the test split
    robotcar_v2_test_gt.txt              (synthetic only) the test split's poses, train format
    synth.json                           parameters and counts

The other layouts (:mod:`.aachen`, :mod:`.cmu`) are laid out from this one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from nightloc.runtime.core.conditions import REFERENCE_CONDITION
from nightloc.runtime.core.io_utils import write_json_atomic, write_text_atomic
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.readers.nvm import write_nvm

from .world import (
    CAMERAS,
    LOOKS,
    Frame,
    SynthConfig,
    World,
    camera_rays,
    extrinsics,
    intrinsics,
    make_points,
    render,
    visibility,
)


def _c2w_line(name: str, T: np.ndarray) -> str:
    return name + " " + " ".join(f"{v:.10g}" for v in T.reshape(-1)) + "\n"


def write_robotcar(
    root: Path, cfg: SynthConfig, world: World, frames: list[Frame], progress: Callable[[int], None] | None
) -> None:
    """Render ``frames`` of ``world`` and write them in the RobotCar Seasons layout under ``root``;
    ``progress(n)`` after every n images."""
    size = cfg.image_size
    rays = {cam: camera_rays(cam, size) for cam in CAMERAS}
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality]
    for cond in {f.condition for f in frames}:
        for cam in CAMERAS:
            (root / "images" / cond / cam).mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(frames):
        for j, cam in enumerate(CAMERAS):
            rng = np.random.default_rng([cfg.seed, 4, k, j])
            img = render(world, cam, f.cam_to_world(cam), size, LOOKS[f.condition], rng, rays[cam])
            path = root / "images" / f.condition / cam / f"{f.ts}.jpg"
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params)
            if not ok:
                raise OSError(f"{path}: JPEG encoding failed")
            path.write_bytes(buf.tobytes())  # an OSError with errno (disk full) names the file
        if progress:
            progress(len(CAMERAS))

    for cam in CAMERAS:
        fx, fy, cx, cy = intrinsics(cam, size)
        write_text_atomic(
            root / "intrinsics" / f"{cam}_intrinsics.txt",
            f"fx: {fx:.6f}\nfy: {fy:.6f}\ncx: {cx:.6f}\ncy: {cy:.6f}\n",
        )
        E = extrinsics(cam)
        write_text_atomic(
            root / "extrinsics" / f"{cam}_extrinsics.txt",
            "".join(",".join(f"{v:.6f}" for v in row) + "\n" for row in E),
        )

    # reference model: cameras of the reference traversal, points and their visibility
    P, colors, N = make_points(cfg, world)
    rng = np.random.default_rng([cfg.seed, 5])
    cams, obs = [], [[] for _ in range(len(P))]
    for f in (f for f in frames if f.condition == REFERENCE_CONDITION):
        for cam in CAMERAS:
            T = f.cam_to_world(cam)
            idx, xy = visibility(cfg, P, N, T, cam, rng)
            im = len(cams)
            cams.append(
                (
                    f"./{REFERENCE_CONDITION}/{cam}/{f.ts}.png",
                    intrinsics(cam, size)[0],
                    Pose.from_cam_to_world(T),
                )
            )
            for i, (x, y) in zip(idx, xy, strict=True):
                obs[i].append((im, float(x), float(y)))
    keep = [i for i in range(len(P)) if len(obs[i]) >= 2]
    nvm = root / "3D-models" / "all-merged" / "all.nvm"
    write_nvm(nvm, cams, P[keep], colors[keep], [obs[i] for i in keep])

    queries = [f for f in frames if f.condition != REFERENCE_CONDITION]
    train = "".join(
        _c2w_line(f"{f.condition}/rear/{f.ts}.jpg", f.cam_to_world("rear"))
        for f in queries
        if f.split == "train"
    )
    test = [f for f in queries if f.split == "test"]
    write_text_atomic(root / "robotcar_v2_train.txt", train)
    write_text_atomic(root / "robotcar_v2_test.txt", "".join(f"rear/{f.ts}.png\n" for f in test))
    gt = "".join(_c2w_line(f"{f.condition}/rear/{f.ts}.jpg", f.cam_to_world("rear")) for f in test)
    write_text_atomic(root / "robotcar_v2_test_gt.txt", gt)
    n_loc = max(1, min(4, cfg.n_reference // 8))
    loc_dir = root / "3D-models" / "individual" / "queries_per_location"
    for loc in range(n_loc):
        lo, hi = world.length * loc / n_loc, world.length * (loc + 1) / n_loc
        names = [
            f"{f.condition}/{cam}/{f.ts}.jpg"
            for f in queries
            for cam in CAMERAS
            if lo <= f.car[0, 3] < hi or (loc == n_loc - 1 and f.car[0, 3] >= hi)
        ]
        write_text_atomic(loc_dir / f"queries_location_{loc + 1:03d}.txt", "".join(n + "\n" for n in names))
    info = asdict(cfg)
    info["conditions"] = list(cfg.conditions)
    if not cfg.extra_night_test:  # the default world's synth.json stays as it was
        del info["extra_night_test"]
    info.update(
        format="nightloc-synth",
        reference_images=sum(1 for f in frames if f.condition == REFERENCE_CONDITION) * len(CAMERAS),
        query_images=len(queries) * len(CAMERAS),
        train_queries=train.count("\n"),
        test_queries=len(test),
        points=len(keep),
        route_length_m=world.length,
    )
    write_json_atomic(root / "synth.json", info)
