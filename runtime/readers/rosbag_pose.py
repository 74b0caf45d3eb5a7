"""Camera poses from a bag: the vehicle's track, the camera mounts, and each frame's pose.

* Track (:func:`read_track`): ``nav_msgs/Odometry`` (the pose of ``child_frame_id`` in
  ``header.frame_id``), ``geometry_msgs/PoseStamped``, or a ``tf2_msgs/TFMessage`` topic
  (``/tf``) with a (parent, child) frame pair, e.g. ``("map", "base_link")``: vehicle-to-world
  transforms at their header stamps (the log time where the stamp is zero), sorted by time.
* Mounts (:func:`read_mounts`): camera-to-vehicle transforms composed along ``/tf_static`` from
  the vehicle frame down to each camera's ``header.frame_id`` (``base_link -> rear_link ->
  rear_optical``; the optical frame is x right, y down, z forward, nightloc's camera).
* Poses (:class:`PosedFrames`): the vehicle pose at the image stamp, interpolated between the
  track's samples on either side (position linear, rotation slerp), composed with the mount:
  camera-to-world, returned as nightloc's world-to-camera :class:`~nightloc.runtime.core.pose.Pose`.
  A frame with no track sample within ``max_pose_gap`` seconds before and after it is skipped
  and reported; when no frame at all has one, the track does not cover the images: an error.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import FormatError, NightlocError
from ..core.pose import Pose, quat_to_rot, rot_to_quat
from ..core.records import ImageRecord
from ..imaging.images import MAX_PIXELS
from .rosbag import (
    BagFrame,
    BagImages,
    check_topics,
    deserialize,
    first_frame_ids,
    open_bag,
    read_messages,
    stamp_ns,
)

log = logging.getLogger(__name__)

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"
#: tf messages: tf2's, and ROS 1's older ``tf/tfMessage`` (the same fields)
TF_TYPES = (TF, "tf/msg/tfMessage")
POSE_TYPES = (ODOMETRY, POSE_STAMPED, *TF_TYPES)
TF_STATIC = "/tf_static"
#: seconds: how far the nearest track sample on each side of a frame may be
DEFAULT_MAX_POSE_GAP = 0.5
#: the vehicle frame where the track does not name one (PoseStamped without frames)
DEFAULT_VEHICLE_FRAME = "base_link"


def _T(p: Any, q: Any) -> np.ndarray | None:
    """4x4 from a ROS position/translation and (x, y, z, w) quaternion; None when either is not
    finite or the quaternion is zero (an unset orientation)."""
    v = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(t))) or np.linalg.norm(v) < 1e-9:
        return None
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(v)
    T[:3, 3] = t
    return T


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (the shorter arc), ``u`` in [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 1 - 1e-12:
        q = q0 + u * (q1 - q0)
    else:
        a = np.arccos(min(d, 1.0))
        q = (np.sin((1 - u) * a) * q0 + np.sin(u * a) * q1) / np.sin(a)
    return q / np.linalg.norm(q)


@dataclass(frozen=True)
class Track:
    """Vehicle-to-world transforms over time: ``times`` (ns, increasing), ``positions`` (N, 3),
    ``quats`` (N, 4) w-first; ``source`` the topic, ``frames`` (world, vehicle)."""

    times: np.ndarray
    positions: np.ndarray
    quats: np.ndarray
    source: str
    frames: tuple[str, str]

    def __len__(self) -> int:
        return len(self.times)

    def span(self) -> str:
        """``t0 .. t1 s, N poses`` for messages."""
        return f"{self.times[0] * 1e-9:.3f} .. {self.times[-1] * 1e-9:.3f} s, {len(self)} poses"

    def at(self, t_ns: int, max_gap: float = DEFAULT_MAX_POSE_GAP) -> np.ndarray | None:
        """The vehicle-to-world 4x4 at ``t_ns``, None when no sample lies within ``max_gap``
        seconds on each side (a sample at ``t_ns`` itself is enough)."""
        i = int(np.searchsorted(self.times, t_ns))
        if i < len(self) and self.times[i] == t_ns:
            return self._T(self.positions[i], self.quats[i])
        if i == 0 or i == len(self):
            return None
        t0, t1 = int(self.times[i - 1]), int(self.times[i])
        gap = max_gap * 1e9
        if t_ns - t0 > gap or t1 - t_ns > gap:
            return None
        u = (t_ns - t0) / (t1 - t0)
        p = (1 - u) * self.positions[i - 1] + u * self.positions[i]
        return self._T(p, slerp(self.quats[i - 1], self.quats[i], u))

    def why_not(self, t_ns: int, max_gap: float) -> str:
        """Why :meth:`at` gives no pose at ``t_ns`` (for the skip report)."""
        i = int(np.searchsorted(self.times, t_ns))
        before = f"{(t_ns - int(self.times[i - 1])) * 1e-9:.3f} s before" if i > 0 else "none before"
        after = f"{(int(self.times[i]) - t_ns) * 1e-9:.3f} s after" if i < len(self) else "none after"
        return f"no {self.source} pose within {max_gap:g} s on both sides (nearest: {before}, {after})"

    @staticmethod
    def _T(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(q)
        T[:3, 3] = p
        return T


Sample = tuple[int, np.ndarray | None, str, str]


def _samples(msg: Any, msgtype: str, frames: tuple[str, str] | None) -> list[Sample]:
    """(stamp, 4x4 or None (unusable), parent, child) of the poses one message holds."""
    if msgtype == ODOMETRY:
        pose = msg.pose.pose
        return [(stamp_ns(msg), _T(pose.position, pose.orientation), msg.header.frame_id, msg.child_frame_id)]
    if msgtype == POSE_STAMPED:
        child = frames[1] if frames else DEFAULT_VEHICLE_FRAME
        return [(stamp_ns(msg), _T(msg.pose.position, msg.pose.orientation), msg.header.frame_id, child)]
    out = []
    for tf in msg.transforms:
        parent, child = tf.header.frame_id.strip("/"), tf.child_frame_id.strip("/")
        out.append((stamp_ns(tf), _T(tf.transform.translation, tf.transform.rotation), parent, child))
    return out


def read_track(bag: str | os.PathLike, topic: str, frames: tuple[str, str] | None = None) -> Track:
    """The vehicle track of a pose topic (see the module docstring). ``frames`` = (world,
    vehicle) selects the transforms of a ``/tf`` topic (required there) and names the vehicle
    of a PoseStamped topic (default ``base_link``). FormatError naming the bag when the topic is
    missing, not a pose type, or holds no usable pose; repeated stamps keep the first pose."""
    bag = Path(bag)
    (topic,) = check_topics(bag, [topic], POSE_TYPES, "pose")
    frames = None if frames is None else (frames[0].strip("/"), frames[1].strip("/"))
    rows: list[tuple[int, np.ndarray]] = []
    pairs: set[tuple[str, str]] = set()
    names: tuple[str, str] | None = None
    with open_bag(bag) as r:
        cons = [c for c in r.connections if c.topic == topic]
        if cons[0].msgtype in TF_TYPES and frames is None:
            raise FormatError(
                bag, f"{topic} is a tf topic: give its (world, vehicle) frames, e.g. map,base_link"
            )
        for con, log_ns, raw in read_messages(r, cons, bag):
            for st, T, parent, child in _samples(deserialize(r, raw, con, bag, log_ns), con.msgtype, frames):
                parent, child = parent.strip("/"), child.strip("/")
                pairs.add((parent, child))
                if con.msgtype in TF_TYPES and (parent, child) != frames:
                    continue
                if T is not None:
                    rows.append((st or int(log_ns), T))
                    names = names or (parent, child)
    if not rows:
        seen = ", ".join(f"{p}->{c}" for p, c in sorted(pairs)[:12]) or "none"
        if frames:
            raise FormatError(
                bag, f"{topic} holds no pose of {frames[0]}->{frames[1]} (frame pairs in it: {seen})"
            )
        raise FormatError(bag, f"{topic} holds no usable pose (none, or only unset or non-finite ones)")
    rows.sort(key=lambda x: x[0])
    times = np.array([t for t, _ in rows], np.int64)
    keep = np.concatenate([[True], np.diff(times) > 0])
    Ts = np.stack([T for (_, T), k in zip(rows, keep, strict=True) if k])
    quats = np.stack([rot_to_quat(T[:3, :3]) for T in Ts])
    for i in range(1, len(quats)):  # one hemisphere, so neighbours interpolate the short way
        if np.dot(quats[i - 1], quats[i]) < 0:
            quats[i] = -quats[i]
    return Track(times[keep], Ts[:, :3, 3].copy(), quats, topic, names or ("", ""))


def read_mounts(
    bag: str | os.PathLike, vehicle: str, camera_frames: Iterable[str], topic: str = TF_STATIC
) -> dict[str, np.ndarray]:
    """Camera frame -> camera-to-vehicle 4x4, composed along the static transforms of ``topic``
    from ``vehicle`` down to the camera frame (a camera frame that is the vehicle frame: the
    identity). NightlocError naming the bag, the frames and what ``/tf_static`` holds when a
    camera has no chain to the vehicle (a rig without mounts)."""
    bag = Path(bag)
    vehicle = vehicle.strip("/")
    cams = [c.strip("/") for c in camera_frames]
    parent_of: dict[str, tuple[str, np.ndarray]] = {}
    with open_bag(bag) as r:
        cons = [c for c in r.connections if c.topic == topic and c.msgtype in TF_TYPES]
        for con, log_ns, raw in read_messages(r, cons, bag):
            for _, T, parent, child in _samples(deserialize(r, raw, con, bag, log_ns), TF, None):
                if T is not None:
                    parent_of[child] = (parent, T)
    out = {}
    for cam in cams:
        T, f, chain = np.eye(4), cam, [cam]
        while f != vehicle and f in parent_of and len(chain) <= len(parent_of) + 1:
            parent, Tp = parent_of[f]
            T, f = Tp @ T, parent
            chain.append(f)
        if f != vehicle:
            held = ", ".join(f"{p}->{c}" for c, (p, _) in sorted(parent_of.items())[:12])
            what = f"{topic} holds {held}" if parent_of else f"the bag has no {topic} transforms"
            raise NightlocError(
                f"{bag}: no camera mount: no {topic} chain from {vehicle} to camera frame {cam} ({what}); "
                "give the mounts in a rig file"
            )
        out[cam] = T
    return out


class PosedFrames:
    """Frames of image ``topics`` with their camera poses (iterate: ``(BagFrame, Pose)``).

    The track is read first (pose topics are small), then the images are streamed
    (:class:`~.rosbag.BagImages`; ``every``, ``hz``, ``decode``, ``progress`` as there).
    ``mounts``: camera-to-vehicle 4x4 by topic (a rig file); None reads them from ``/tf_static``
    for each topic's ``header.frame_id``. :attr:`skipped` holds ``(name, reason)`` of frames
    without a pose (and those :class:`BagImages` skipped); NightlocError when no frame has one.
    """

    def __init__(
        self,
        bag: str | os.PathLike,
        topics: Iterable[str],
        pose_topic: str,
        frames: tuple[str, str] | None = None,
        mounts: dict[str, np.ndarray] | None = None,
        max_pose_gap: float = DEFAULT_MAX_POSE_GAP,
        every: int = 1,
        hz: float | None = None,
        decode: bool = True,
        max_pixels: int = MAX_PIXELS,
        progress: Callable[[int], None] | None = None,
    ) -> None:
        if not (np.isfinite(max_pose_gap) and max_pose_gap > 0):
            raise ValueError(f"max_pose_gap must be a positive number of seconds, got {max_pose_gap}")
        self.images = BagImages(bag, topics, every, hz, decode, max_pixels, progress)
        self.bag, self.max_pose_gap = self.images.bag, max_pose_gap
        self.track = read_track(self.bag, pose_topic, frames)
        vehicle = self.track.frames[1] or DEFAULT_VEHICLE_FRAME
        if mounts is not None:
            given = {"/" + t.strip("/"): np.asarray(T, np.float64) for t, T in mounts.items()}
            missing = [t for t in self.images.topics if t not in given]
            if missing:
                raise NightlocError(f"the rig has no mount for topic(s) {', '.join(missing)} of {self.bag}")
            self.mounts = given
        else:
            ids = first_frame_ids(self.bag, self.images.topics)
            by_frame = read_mounts(self.bag, vehicle, set(ids.values()))
            self.mounts = {t: by_frame[f] for t, f in ids.items()}
        self.skipped: list[tuple[str, str]] = []

    def __iter__(self) -> Iterator[tuple[BagFrame, Pose]]:
        self.skipped = []
        n = 0
        for f in self.images:
            V = self.track.at(f.stamp_ns, self.max_pose_gap)
            if V is None:
                self.skipped.append((f.name, self.track.why_not(f.stamp_ns, self.max_pose_gap)))
                continue
            n += 1
            yield f, Pose.from_cam_to_world(V @ self.mounts[f.topic])
        self.skipped += self.images.skipped
        if n == 0 and self.skipped:
            raise NightlocError(
                f"{self.bag}: the poses on {self.track.source} ({self.track.span()}) do not "
                f"cover the images of {', '.join(self.images.topics)} within {self.max_pose_gap:g} s "
                f"(max_pose_gap): no frame has a pose ({self.skipped[0][0]}: {self.skipped[0][1]})"
            )
        unposed = len(self.skipped) - len(self.images.skipped)
        if unposed:
            first = self.skipped[0]
            log.warning("%s: %d frames without a pose skipped (first: %s: %s)", self.bag, unposed, *first)


def bag_database(
    bag: str | os.PathLike, topics: Iterable[str], pose_topic: str, condition: str, **opts: Any
) -> tuple[list[ImageRecord], list[tuple[str, str]]]:
    """(posed image records, skipped ``(name, reason)``) of a bag, without decoding its pixels:
    the records a database index plans with (``opts`` as :class:`PosedFrames`)."""
    pf = PosedFrames(bag, topics, pose_topic, decode=False, **opts)
    recs = [f.record(condition, pose) for f, pose in pf]
    return recs, pf.skipped
