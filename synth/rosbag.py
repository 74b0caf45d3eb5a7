"""The synthetic world as ROS bags (``nightloc-synth OUT --layout rosbag``; the ``[ros]`` extra).

Laid out from the RobotCar Seasons layout (:mod:`.robotcar`) and its frames::

    <condition>/                 a ROS 2 bag folder (MCAP) per drive: overcast-reference (the day
                                 mapping drive) and each query condition (night, ...), holding
      /cam/<camera>/image_raw/compressed   sensor_msgs/CompressedImage: the layout's JPEG bytes,
                                 header.stamp = the frame's timestamp, frame_id <camera>_optical
      /odom                      nav_msgs/Odometry map -> base_link at 100 Hz along the drive
                                 (position linear and heading linear between frames: :func:`car_at`)
      /tf_static                 base_link -> <camera>_link (the mount's position) ->
                                 <camera>_optical (its rotation; x right, y down, z forward)
    camera_poses.csv             every frame's world-to-camera pose, named as nightloc names bag
                                 frames (``cam/rear/image_raw/compressed/<19-digit ns>``)
    intrinsics/ extrinsics/      as in the RobotCar Seasons layout
    synth.json

:class:`BagWriter` and the message builders also write the test bags (ROS 1, sqlite3, raw
``Image`` in any encoding, zero or shuffled stamps).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.io_utils import write_text_atomic
from nightloc.runtime.core.pose import Pose, rot_to_quat

from .world import CAMERAS, Frame, extrinsics

STORAGES = ("mcap", "sqlite3", "ros1")
#: tf2_msgs/TFMessage (ROS 1 and 2 alike)
TF_MSG = "geometry_msgs/TransformStamped[] transforms"
ODOM_HZ = 100.0
#: how long the car stands still before its first frame and after its last (odometry only)
HOLD_NS = 200_000_000


def image_topic(cam: str, compressed: bool = True) -> str:
    """``/cam/<cam>/image_raw`` (``/compressed`` for CompressedImage)."""
    return f"/cam/{cam}/image_raw" + ("/compressed" if compressed else "")


def stamp_of(frame: Frame) -> int:
    """A frame's timestamp (microseconds in its name) in nanoseconds."""
    return int(frame.ts) * 1000


class BagWriter:
    """A bag written with rosbags' own writers: ``storage`` mcap / sqlite3 (ROS 2 folders) or
    ros1 (a ``.bag`` file); ``write(topic, msgtype, log_ns, fields)`` builds, serialises and
    writes one message (a connection per topic)."""

    def __init__(self, path: str | os.PathLike, storage: str = "mcap") -> None:
        try:
            from rosbags.rosbag1 import Writer as Writer1
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise NightlocError("ROS bags need the rosbags package: pip install 'nightloc[ros]'") from None
        if storage not in STORAGES:
            raise ValueError(f"unknown storage {storage!r}; expected one of {', '.join(STORAGES)}")
        self.ros1 = storage == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # rosbags' Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg

            self.ts.register(get_types_from_msg(TF_MSG, "tf2_msgs/msg/TFMessage"))
        if self.ros1:
            self.writer: Any = Writer1(Path(path))
        else:
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(Path(path), version=9, storage_plugin=plugin)
        self.cons: dict[str, Any] = {}
        self.seq = 0

    def __enter__(self) -> BagWriter:
        self.writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.writer.close()

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        T = self.ts.types
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        kw: dict[str, Any] = {
            "stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
            "frame_id": frame_id,
        }
        if self.ros1:
            kw["seq"] = self.seq
            self.seq += 1
        return T["std_msgs/msg/Header"](**kw)

    def write(self, topic: str, msgtype: str, log_ns: int, msg: Any) -> None:
        if topic not in self.cons:
            self.cons[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        ser = self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr
        self.writer.write(self.cons[topic], int(log_ns), ser(msg, msgtype))

    # -- messages ---------------------------------------------------------------------------
    def compressed(self, stamp_ns: int, frame_id: str, data: bytes, fmt: str = "jpeg") -> Any:
        return self.ts.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame_id), format=fmt, data=np.frombuffer(data, np.uint8)
        )

    def raw(
        self, stamp_ns: int, frame_id: str, pixels: np.ndarray, encoding: str, bigendian: bool = False
    ) -> Any:
        """An ``Image`` of ``pixels`` already laid out in ``encoding`` (H, W[, C])."""
        px = np.ascontiguousarray(pixels)
        if px.dtype.itemsize > 1:
            px = px.astype(px.dtype.newbyteorder(">" if bigendian else "<"))
        h, w = px.shape[:2]
        return self.ts.types["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame_id), height=h, width=w, encoding=encoding,
            is_bigendian=int(bigendian), step=px.nbytes // h, data=np.frombuffer(px.tobytes(), np.uint8),
        )  # fmt: skip

    def _pose(self, T: np.ndarray) -> Any:
        t = self.ts.types
        q = rot_to_quat(T[:3, :3])
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )

    def odometry(self, stamp_ns: int, T: np.ndarray, parent: str = "map", child: str = "base_link") -> Any:
        t = self.ts.types
        cov = np.zeros(36, np.float64)
        twist = t["geometry_msgs/msg/Twist"](
            linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        )
        return t["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(T), covariance=cov),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )  # fmt: skip

    def pose_stamped(self, stamp_ns: int, T: np.ndarray, frame: str = "map") -> Any:
        return self.ts.types["geometry_msgs/msg/PoseStamped"](
            header=self.header(stamp_ns, frame), pose=self._pose(T)
        )

    def tf(self, items: Iterable[tuple[int, str, str, np.ndarray]]) -> Any:
        """A TFMessage of ``(stamp_ns, parent, child, child-to-parent 4x4)``."""
        t = self.ts.types
        out = []
        for st, parent, child, T in items:
            p = self._pose(T)
            tr = t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=p.position.x, y=p.position.y, z=p.position.z),
                rotation=p.orientation,
            )
            out.append(
                t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(st, parent), child_frame_id=child, transform=tr
                )
            )
        return t["tf2_msgs/msg/TFMessage"](transforms=out)


def mounts(cameras: Sequence[str] = CAMERAS) -> list[tuple[str, str, np.ndarray]]:
    """The rig's ``/tf_static``: (parent, child, child-to-parent) for base_link -> <cam>_link ->
    <cam>_optical."""
    out = []
    for cam in cameras:
        E = extrinsics(cam)
        link, opt = np.eye(4), np.eye(4)
        link[:3, 3] = E[:3, 3]
        opt[:3, :3] = E[:3, :3]
        out += [("base_link", f"{cam}_link", link), (f"{cam}_link", f"{cam}_optical", opt)]
    return out


def car_at(frames: Sequence[Frame], t_ns: int) -> np.ndarray:
    """The car-to-world pose of a drive at ``t_ns``: position and heading linear in time between
    its frames (the synthetic car turns about z only), held before the first and after the last."""
    ts = np.array([stamp_of(f) for f in frames], np.int64)
    i = int(np.searchsorted(ts, t_ns, side="right"))
    if i == 0 or i == len(frames):
        return frames[0].car.copy() if i == 0 else frames[-1].car.copy()
    a, b = frames[i - 1].car, frames[i].car
    u = (t_ns - ts[i - 1]) / (ts[i] - ts[i - 1])
    ya, yb = np.arctan2(a[1, 0], a[0, 0]), np.arctan2(b[1, 0], b[0, 0])
    yaw = ya + u * ((yb - ya + np.pi) % (2 * np.pi) - np.pi)
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = (1 - u) * a[:3, 3] + u * b[:3, 3]
    return T


def odom_times(frames: Sequence[Frame], hz: float = ODOM_HZ) -> np.ndarray:
    """Odometry stamps: a ``hz`` grid from ``HOLD_NS`` before the first frame to after the last."""
    step = round(1e9 / hz)
    t0, t1 = stamp_of(frames[0]) - HOLD_NS, stamp_of(frames[-1]) + HOLD_NS
    return np.arange((t0 // step + 1) * step, t1, step, dtype=np.int64)


def write_drive(
    path: str | os.PathLike,
    frames: Sequence[Frame],
    jpegs: dict[tuple[str, str], bytes],
    storage: str = "mcap",
    cameras: Sequence[str] = CAMERAS,
    encoding: str | None = None,
    odom_hz: float | None = ODOM_HZ,
) -> None:
    """One drive as a bag: the cameras' images (``jpegs[(camera, ts)]``: CompressedImage as
    given, or with ``encoding`` a raw Image decoded from them: rgb8, bgr8, mono8, ...), ``/odom``
    at ``odom_hz`` (None: none) and the mounts on ``/tf_static``."""
    frames = sorted(frames, key=stamp_of)
    with BagWriter(path, storage) as w:
        t_first = stamp_of(frames[0])
        w.write(
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            t_first - HOLD_NS,
            w.tf((t_first - HOLD_NS, *m) for m in mounts(cameras)),
        )
        events: list[tuple[int, int, Any]] = []  # (log time, order, writer call)
        for f in frames:
            st = stamp_of(f)
            for k, cam in enumerate(cameras):
                data = jpegs[(cam, f.ts)]
                if encoding is None:
                    msg, topic, typ = (
                        w.compressed(st, f"{cam}_optical", data),
                        image_topic(cam),
                        "sensor_msgs/msg/CompressedImage",
                    )
                else:
                    px = _pixels(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), encoding)
                    msg, topic, typ = (
                        w.raw(st, f"{cam}_optical", px, encoding),
                        image_topic(cam, False),
                        "sensor_msgs/msg/Image",
                    )
                events.append((st, 1 + k, (topic, typ, msg)))
        if odom_hz:
            for t in odom_times(frames, odom_hz):
                events.append(
                    (
                        int(t),
                        0,
                        ("/odom", "nav_msgs/msg/Odometry", w.odometry(int(t), car_at(frames, int(t)))),
                    )
                )
        for log_ns, _, (topic, typ, msg) in sorted(events, key=lambda e: (e[0], e[1])):
            w.write(topic, typ, log_ns, msg)


def _pixels(bgr: np.ndarray, encoding: str) -> np.ndarray:
    """A BGR image laid out in a raw ``encoding`` (8-bit colour and mono, mono16, Bayer 8)."""
    if encoding == "bgr8":
        return bgr
    if encoding == "rgb8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if encoding == "mono8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if encoding == "mono16":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    raise ValueError(f"write_drive does not write {encoding!r}")


def camera_poses_csv(frames: Sequence[Frame], cameras: Sequence[str] = CAMERAS) -> str:
    """``camera_poses.csv``: name,condition,qw,qx,qy,qz,tx,ty,tz,camera of every frame."""
    rows = ["name,condition,qw,qx,qy,qz,tx,ty,tz,camera"]
    for f in sorted(frames, key=lambda f: (f.condition, stamp_of(f))):
        for cam in cameras:
            v = Pose.from_cam_to_world(f.cam_to_world(cam)).to_list()
            name = f"{image_topic(cam).strip('/')}/{stamp_of(f):019d}"
            rows.append(",".join([name, f.condition, *(f"{x:.10g}" for x in v), cam]))
    return "\n".join(rows) + "\n"


def write_rosbag(src: Path, dst: Path, frames: Sequence[Frame]) -> dict[str, int]:
    """Lay the RobotCar-layout world at ``src`` out as bags under ``dst``; returns counts."""
    conds = sorted({f.condition for f in frames})
    for cond in conds:
        drive = [f for f in frames if f.condition == cond]
        jpegs = {
            (cam, f.ts): (src / "images" / cond / cam / f"{f.ts}.jpg").read_bytes()
            for f in drive
            for cam in CAMERAS
        }
        write_drive(dst / cond, drive, jpegs)
    for part in ("intrinsics", "extrinsics"):
        shutil.copytree(src / part, dst / part)
    write_text_atomic(dst / "camera_poses.csv", camera_poses_csv(frames))
    return {"bags": len(conds), "bag_images": len(frames) * len(CAMERAS)}
