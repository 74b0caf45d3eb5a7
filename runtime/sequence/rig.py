"""A camera rig: the cameras that share a timestamp are one vehicle observation.

Each camera's top-K database images give candidate vehicle poses through the camera's
extrinsics (camera-to-vehicle ``E_c``: vehicle-to-world = camera-to-world of the database
image @ ``inv(E_c)``). A candidate's support is the mean over the rig's cameras that saw the
frame of the best score among that camera's candidates agreeing with it (within ``distance``
metres and ``angle`` degrees; a camera with none adds 0). The vehicle pose is the candidate
with the most support, and each camera's pose follows from it through its extrinsics.

A camera that sees no database image from a vehicle pose (the car turned round: its rear
camera looks where no database camera looked) is no evidence for or against that pose: with a
:class:`Coverage` of the database, it counts with its typical value there, the mean of what it
adds to the poses it can see, instead of 0, while the sequence's last timestamps say the car
drives the database's route the other way (:class:`Orientation`; the database's way, a pose of
the car turned round must still beat the blind camera's 0).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import FormatError, NightlocError
from ..core.pose import Pose
from ..core.records import ImageRecord
from .ranges import expand_ranges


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
    """When two cameras' vehicle poses agree, and how many timestamps say which way a sequence
    drives (:class:`Orientation`)."""

    distance: float = 5.0
    angle: float = 20.0
    window: int = 10

    def __post_init__(self) -> None:
        if not (self.distance > 0 and self.angle > 0 and self.window >= 1):
            raise ValueError(f"invalid rig parameters {self}: distance and angle > 0, window >= 1")


class Coverage:
    """Which camera poses the database sees: a pose is covered when a database image lies
    within ``distance`` metres and ``angle`` degrees of it (the images' centres on a grid of
    ``distance`` cells; a lookup reads the 27 cells around a pose)."""

    _BITS = 21  # per axis of a cell key

    def __init__(
        self,
        records: Sequence[ImageRecord],
        params: RigParams = RigParams(),  # noqa: B008
        c2w: np.ndarray | None = None,
    ) -> None:
        """``c2w``: the records' camera-to-world poses, when the caller has them."""
        if c2w is None:
            T = [r.pose.cam_to_world() for r in records if r.pose is not None]
            c2w = np.stack(T) if T else np.zeros((0, 4, 4))
        poses: np.ndarray = c2w
        self.params = params
        self.cell = max(float(params.distance), 1e-6)
        cells = np.floor(poses[:, :3, 3] / self.cell).astype(np.int64)
        self.lo = cells.min(axis=0) - 1 if len(cells) else np.zeros(3, np.int64)
        keys = self._keys(cells)
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.centres = poses[order, :3, 3]
        self.rotations = poses[order, :3, :3].astype(np.float32)

    def _keys(self, cells: np.ndarray) -> np.ndarray:
        """Each cell's key (-1: outside the grid)."""
        c = cells - self.lo
        inside = ((c >= 0) & (c < 1 << self._BITS)).all(axis=-1)
        keys = (c[..., 0] << (2 * self._BITS)) | (c[..., 1] << self._BITS) | c[..., 2]
        return np.where(inside, keys, -1)

    def covered(self, poses: np.ndarray) -> np.ndarray:
        """(A,) bool: whether some database image agrees with each of ``poses`` (A, 4, 4)."""
        out = np.zeros(len(poses), bool)
        if not len(poses) or not len(self.keys):
            return out
        cells = np.floor(poses[:, :3, 3] / self.cell).astype(np.int64)
        keys = self._keys(cells[:, None, :] + _AROUND[None]).ravel()  # (A * 27,)
        first = np.searchsorted(self.keys, keys, "left")
        count = np.where(keys >= 0, np.searchsorted(self.keys, keys, "right") - first, 0)
        row, at = expand_ranges(first, count)
        owner = row // len(_AROUND)
        dist = np.linalg.norm(self.centres[at] - poses[owner, :3, 3], axis=1)
        rel = np.einsum("nij,nij->n", self.rotations[at], poses[owner, :3, :3])
        ang = np.degrees(np.arccos(np.clip((rel - 1) / 2, -1, 1)))
        out[owner[(dist <= self.params.distance) & (ang <= self.params.angle)]] = True
        return out


_AROUND = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


@dataclass
class Hypotheses:
    """Every camera's candidates of one timestamp as vehicle poses, with their support."""

    cameras: list[str]  # per hypothesis
    ids: np.ndarray  # database id per hypothesis
    scores: np.ndarray  # the camera's own score
    vehicles: np.ndarray  # (H, 4, 4) vehicle-to-world
    support: np.ndarray  # (H,)
    agree: np.ndarray  # (H, H) bool
    #: per camera: what it adds to a pose it cannot see (its typical value; absent: 0)
    typical: dict[str, float] = field(default_factory=dict)
    #: per camera: (what it adds to each pose, 0 without an agreeing candidate; whether it
    #: cannot see the pose); empty without a coverage, or with the blind rule off
    parts: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    #: cameras that are no evidence for any pose (:meth:`turned`)
    deaf: frozenset[str] = frozenset()

    @property
    def strict(self) -> np.ndarray | None:
        """(H,) the support with 0 for a camera that cannot see (None: no parts)."""
        if not self.parts:
            return None
        return sum(v for v, _ in self.parts.values()) / len(self.parts)  # type: ignore[return-value]

    @property
    def blind(self) -> np.ndarray | None:
        """(H,) whether some camera cannot see the pose (None: no parts)."""
        if not self.parts:
            return None
        return np.any([b for _, b in self.parts.values()], axis=0)

    def blind_margin(self) -> float:
        """How far the best pose some camera cannot see leads the best pose every camera sees
        (0 when either kind is missing)."""
        blind = self.blind
        if blind is None or blind.all() or not blind.any():
            return 0.0
        return float(self.support[blind].max() - self.support[~blind].max())

    def without_blind_rule(self) -> Hypotheses:
        """The same hypotheses with a blind camera's 0 (the database's way of driving)."""
        if not self.parts:
            return self
        return dataclasses.replace(self, support=self.strict, typical={}, parts={})

    def turned(self) -> Hypotheses:
        """Driven the other way: the cameras that cannot see from the best pose some camera
        cannot see (the rear one of a car turned round) are no evidence for any pose, so their
        chance matches to the database's own rear images back no forward-facing pose (their
        typical value everywhere)."""
        blind = self.blind
        if blind is None or not blind.any():
            return self
        best = int(np.flatnonzero(blind)[np.argmax(self.support[blind])])
        deaf = frozenset(c for c, (_, b) in self.parts.items() if b[best])
        return dataclasses.replace(self, support=combine(self.parts, self.typical, deaf), deaf=deaf)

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
    coverage: Coverage | None = None,
) -> np.ndarray:
    """The support of the vehicle poses of database images ``ids`` at this timestamp: the mean
    over its cameras of each camera's best score among its candidates that agree with the pose
    (the support a candidate of that pose would have; a camera that sees no database image
    from it: its typical value)."""
    poses = np.stack([own_vehicle(records[int(j)], rig, hyp.cameras[0]) for j in ids])
    values = camera_values(agreement(poses, hyp.vehicles, params)[1], hyp.cameras, hyp.scores)
    if coverage is None or not hyp.parts:  # the blind rule off: a blind camera adds 0
        return combine({c: (v, np.zeros(len(v), bool)) for c, (v, _) in values.items()}, {})
    parts = {
        c: (v, none if c in hyp.deaf else _blind(poses, none, rig, c, coverage))  # deaf: no lookup
        for c, (v, none) in values.items()
    }
    return combine(parts, hyp.typical, hyp.deaf)


def combine(
    parts: dict[str, tuple[np.ndarray, np.ndarray]],
    typical: dict[str, float],
    deaf: frozenset[str] = frozenset(),
) -> np.ndarray:
    """The support of each pose: the mean over the cameras of what each adds to it (``parts``:
    its value and whether it cannot see the pose), a blind camera its ``typical`` value, a
    ``deaf`` one its typical value everywhere."""
    out = np.zeros(len(next(iter(parts.values()))[0]))
    for c, (v, blind) in parts.items():
        t = typical.get(c, 0.0)
        out += t if c in deaf else np.where(blind, t, v)
    return out / len(parts)


def camera_values(
    agree: np.ndarray, cameras: Sequence[str], scores: np.ndarray
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per camera, per row of ``agree`` (poses x hypotheses): (its best score among the
    hypotheses the pose agrees with, 0 where none; whether there are none)."""
    cams = np.asarray(cameras)
    out = {}
    for c in sorted(set(cameras)):
        mine = cams == c
        best = np.max(np.where(agree[:, mine], scores[mine][None, :], -np.inf), axis=1)
        none = ~np.isfinite(best)
        out[c] = (np.where(none, 0.0, np.maximum(best, 0.0)), none)
    return out


def _blind(poses: np.ndarray, none: np.ndarray, rig: Rig, cam: str, coverage: Coverage) -> np.ndarray:
    """Of the vehicle ``poses`` where camera ``cam`` has no agreeing candidate (``none``), those
    from which it sees no database image."""
    blind = np.zeros(len(poses), bool)
    rows = np.flatnonzero(none)
    if len(rows):
        blind[rows] = ~coverage.covered(poses[rows] @ rig.camera(cam))
    return blind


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
    coverage: Coverage | None = None,
) -> Hypotheses:
    """The vehicle hypotheses of one timestamp from ``{camera: (db ids, scores)}``; with
    ``coverage``, a camera counts with its typical value where it sees no database image."""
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
    values = camera_values(agree, cams, sc)
    hyp_ids = np.asarray(ids, np.int64)
    if coverage is None:
        parts = {c: (val, np.zeros(len(val), bool)) for c, (val, _) in values.items()}
        return Hypotheses(cams, hyp_ids, sc, v, combine(parts, {}), agree)
    parts = {c: (val, _blind(v, none, rig, c, coverage)) for c, (val, none) in values.items()}
    typical = {c: float(val[~b].mean()) if (~b).any() else 0.0 for c, (val, b) in parts.items()}
    return Hypotheses(cams, hyp_ids, sc, v, combine(parts, typical), agree, typical, parts)


class Orientation:
    """Whether a sequence drives the database's way or turned round, from its last ``window``
    timestamps: the sum of their :meth:`Hypotheses.blind_margin`. Turned round, a camera that
    cannot see is no evidence (:meth:`Hypotheses.turned`); the database's way, it adds 0 (a
    pose of the car turned round must then beat the rear camera too)."""

    def __init__(self, window: int = 10) -> None:
        self.margins: collections.deque[float] = collections.deque(maxlen=window)

    def __call__(self, hyp: Hypotheses) -> Hypotheses:
        self.margins.append(hyp.blind_margin())
        return hyp.turned() if sum(self.margins) > 0 else hyp.without_blind_rule()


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
