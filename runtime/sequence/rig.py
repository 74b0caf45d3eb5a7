"""A camera rig: the cameras that share a timestamp are one vehicle observation.

Each camera's top-K database images give candidate vehicle poses through the camera's
extrinsics (camera-to-vehicle ``E_c``: vehicle-to-world = camera-to-world of the database
image @ ``inv(E_c)``). A candidate's support is the mean over the rig's cameras that saw the
frame of the best score among that camera's candidates agreeing with it (within ``distance``
metres and ``angle`` degrees; a camera with none adds 0). The vehicle pose is the candidate
with the most support, and each camera's pose follows from it through its extrinsics.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import FormatError, NightlocError
from ..core.pose import Pose
from ..core.records import ImageRecord


@dataclass(frozen=True)
class Rig:
    """Camera-to-vehicle 4x4 transforms by camera name."""

    extrinsics: dict[str, np.ndarray]
    source: str = ""

    @classmethod
    def from_dataset(cls, root: str | os.PathLike) -> Rig:
        """The rig of a RobotCar Seasons-layout root (``extrinsics/<camera>_extrinsics.txt``)."""
        from ..readers.robotcar import CAMERAS, read_extrinsics

        root = Path(root)
        ext = {
            cam: read_extrinsics(root / "extrinsics" / f"{cam}_extrinsics.txt")
            for cam in CAMERAS
            if (root / "extrinsics" / f"{cam}_extrinsics.txt").is_file()
        }
        if not ext:
            raise FormatError(root / "extrinsics", "no <camera>_extrinsics.txt here: --rig needs the rig")
        return cls(ext, str(root / "extrinsics"))

    def camera(self, cam: str, where: str = "") -> np.ndarray:
        try:
            return self.extrinsics[cam]
        except KeyError:
            raise NightlocError(
                f"{where or 'query'}: camera {cam!r} is not in the rig ({self.source}: "
                f"{', '.join(sorted(self.extrinsics))})"
            ) from None

    def to_vehicle(self, cam: str, where: str = "") -> np.ndarray:
        """``inv(E_cam)``: a camera-to-world pose of ``cam`` @ it = the vehicle-to-world pose."""
        self.camera(cam, where)
        return self._inverses[cam]

    @functools.cached_property
    def _inverses(self) -> dict[str, np.ndarray]:
        return {cam: np.linalg.inv(e) for cam, e in self.extrinsics.items()}


@dataclass(frozen=True)
class RigParams:
    """When two cameras' vehicle poses agree."""

    distance: float = 5.0
    angle: float = 20.0


@dataclass
class Hypotheses:
    """Every camera's candidates of one timestamp as vehicle poses, with their support."""

    cameras: list[str]  # per hypothesis
    ids: np.ndarray  # database id per hypothesis
    scores: np.ndarray  # the camera's own score
    vehicles: np.ndarray  # (H, 4, 4) vehicle-to-world
    support: np.ndarray  # (H,)
    agree: np.ndarray  # (H, H) bool

    def per_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(database ids, best support, hypothesis index) per distinct database id, best first."""
        order = np.argsort(-self.support, kind="stable")
        _, first = np.unique(self.ids[order], return_index=True)
        best = order[np.sort(first)]
        best = best[np.argsort(-self.support[best], kind="stable")]
        return self.ids[best], self.support[best], best


def support_of(
    hyp: Hypotheses,
    ids: np.ndarray,
    records: Sequence[ImageRecord],
    rig: Rig,
    params: RigParams = RigParams(),  # noqa: B008
) -> np.ndarray:
    """The support of the vehicle poses of database images ``ids`` at this timestamp: the mean
    over its cameras of each camera's best score among its candidates that agree with the pose
    (the support a candidate of that pose would have)."""
    poses = np.stack([own_vehicle(records[int(j)], rig, hyp.cameras[0]) for j in ids])
    return camera_mean(agreement(poses, hyp.vehicles, params)[1], hyp.cameras, hyp.scores)


def camera_mean(agree: np.ndarray, cameras: Sequence[str], scores: np.ndarray) -> np.ndarray:
    """Per row of ``agree`` (poses x hypotheses): the mean over the cameras of each camera's
    best score among the hypotheses the pose agrees with (0 for a camera with none)."""
    cams = np.asarray(cameras)
    names = sorted(set(cameras))
    out = np.zeros(len(agree))
    for c in names:
        mine = cams == c
        out += np.max(np.where(agree[:, mine], scores[mine][None, :], 0.0), axis=1)
    return out / len(names)


def agreement(a: np.ndarray, b: np.ndarray, params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """(distances, agree) between the poses ``a`` (A, 4, 4) and ``b`` (B, 4, 4): (A, B) each;
    two poses agree within ``params.distance`` metres and ``params.angle`` degrees."""
    dist = np.linalg.norm(a[:, None, :3, 3] - b[None, :, :3, 3], axis=2)
    rel = np.einsum("aij,bij->ab", a[:, :3, :3], b[:, :3, :3])  # trace(Ra^T Rb)
    ang = np.degrees(np.arccos(np.clip((rel - 1) / 2, -1, 1)))
    return dist, (dist <= params.distance) & (ang <= params.angle)


def hypotheses(
    candidates: dict[str, tuple[np.ndarray, np.ndarray]],
    records: Sequence[ImageRecord],
    rig: Rig,
    params: RigParams = RigParams(),  # noqa: B008
) -> Hypotheses:
    """The vehicle hypotheses of one timestamp from ``{camera: (db ids, scores)}``."""
    cams, ids, scores, vehicles = [], [], [], []
    for cam, (cid, csc) in candidates.items():
        inv_e = rig.to_vehicle(cam)
        for j, s in zip(cid, csc, strict=True):
            pose = records[int(j)].pose
            if pose is None:
                raise NightlocError(
                    f"{records[int(j)].name}: --rig needs database poses, this image has none"
                )
            cams.append(cam)
            ids.append(int(j))
            scores.append(float(s))
            vehicles.append(pose.cam_to_world() @ inv_e)
    v = np.stack(vehicles)
    agree = agreement(v, v, params)[1]
    sc = np.asarray(scores)
    return Hypotheses(cams, np.asarray(ids, np.int64), sc, v, camera_mean(agree, cams, sc), agree)


def vehicle_of(hyp: Hypotheses, db_id: int, records: Sequence[ImageRecord], rig: Rig) -> np.ndarray:
    """The vehicle pose of state ``db_id``: its best hypothesis, or (a state the sequence model
    predicted that no camera retrieved) the database image's own vehicle pose."""
    mine = np.flatnonzero(hyp.ids == db_id)
    if len(mine):
        return hyp.vehicles[mine[np.argmax(hyp.support[mine])]]
    return own_vehicle(records[db_id], rig, hyp.cameras[0])


def own_vehicle(rec: ImageRecord, rig: Rig, default_camera: str) -> np.ndarray:
    """The vehicle pose of a database image, through its own camera's mount (or
    ``default_camera``'s when its camera is not in the rig)."""
    cam = rec.camera if rec.camera in rig.extrinsics else default_camera
    return rec.pose.cam_to_world() @ rig.to_vehicle(cam)  # type: ignore[union-attr]


def camera_answers(
    hyp: Hypotheses,
    vehicle: np.ndarray,
    rig: Rig,
    cameras: Sequence[str],
    params: RigParams = RigParams(),  # noqa: B008
) -> dict[str, tuple[Pose, int, float]]:
    """Each camera's (pose, database id, score) given the vehicle pose: its pose through its
    extrinsics, and its best candidate that agrees with the vehicle (else its candidate
    nearest to it)."""
    dist, agree = agreement(hyp.vehicles, vehicle[None], params)
    d, agree = dist[:, 0], agree[:, 0]
    cams = np.asarray(hyp.cameras)
    out = {}
    for cam in cameras:
        pose = Pose.from_cam_to_world(vehicle @ rig.camera(cam))
        mine = np.flatnonzero(cams == cam)
        if len(mine) == 0:
            continue
        ok = mine[agree[mine]]
        k = ok[np.argmax(hyp.scores[ok])] if len(ok) else mine[np.argmin(d[mine])]
        out[cam] = (pose, int(hyp.ids[k]), float(hyp.scores[k]))
    return out


def rig_of(mounts: dict[str, np.ndarray], source: str = "") -> Rig:
    """The :class:`Rig` of mounts by topic, its cameras named by
    :func:`~nightloc.runtime.readers.rosbag.camera_of_topic` (two topics naming one camera are an error)."""
    from ..readers.rosbag import camera_of_topic

    cams: dict[str, str] = {}
    for t in mounts:
        c = camera_of_topic(t)
        if c in cams:
            raise NightlocError(f"{source or 'rig'}: topics {cams[c]} and {t} both name camera {c!r}")
        cams[c] = t
    return Rig({c: np.asarray(mounts[t], np.float64) for c, t in cams.items()}, source)
