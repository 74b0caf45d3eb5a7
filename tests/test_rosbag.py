"""ROS bags in and out (the library layer): frames, stamps, poses and mounts read from
bags that rosbags' own writers wrote from the synthetic world, and poses written back as a bag."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("rosbags", reason="the [ros] extra (rosbags) is not installed")

from nightloc.runtime.core.errors import FormatError, ImageError, NightlocError, OutputError  # noqa: E402
from nightloc.runtime.core.pose import Pose, pose_errors, rot_to_quat  # noqa: E402
from nightloc.runtime.formats.bag_out import (  # noqa: E402
    PoseMessage,
    bag_output,
    pose_topic,
    score_topic,
    write_pose_bag,
)
from nightloc.runtime.imaging.images import read_image  # noqa: E402
from nightloc.runtime.readers import open_dataset  # noqa: E402
from nightloc.runtime.readers.rosbag import (  # noqa: E402
    BagImages,
    bag_topics,
    camera_of_topic,
    frame_name,
    image_topics,
    is_bag,
    parse_frame_name,
    require_rosbags,
)
from nightloc.runtime.readers.rosbag_pose import (  # noqa: E402
    PosedFrames,
    Track,
    bag_database,
    read_mounts,
    read_track,
)
from nightloc.runtime.readers.rosbag_rig import read_rig_file, topic_mounts  # noqa: E402
from nightloc.runtime.sequence.frames import split_sequences, timestamp  # noqa: E402
from nightloc.runtime.sequence.rig import rig_of  # noqa: E402
from nightloc.synth import SynthConfig, build_world, cli, make_frames, synthesize  # noqa: E402
from nightloc.synth.rosbag import BagWriter, car_at, image_topic, stamp_of, write_drive  # noqa: E402
from nightloc.synth.world import CAMERAS, extrinsics  # noqa: E402

REAR = image_topic("rear")
DAY = "overcast-reference"
CFG = SynthConfig.quick()


@pytest.fixture(scope="module")
def worlds(tmp_path_factory) -> tuple[Path, Path]:
    """(the quick world as bags, the same world in the RobotCar layout)."""
    tmp = tmp_path_factory.mktemp("bags")
    return synthesize(tmp / "bags", quick=True, layout="rosbag"), synthesize(tmp / "folder", quick=True)


@pytest.fixture(scope="module")
def frames() -> list:
    return make_frames(CFG, build_world(CFG))


def _drive(frames: list, cond: str) -> list:
    return sorted((f for f in frames if f.condition == cond), key=stamp_of)


def _truth(world: Path) -> dict[str, Pose]:
    lines = (world / "camera_poses.csv").read_text().splitlines()
    assert lines[0] == "name,condition,qw,qx,qy,qz,tx,ty,tz,camera"
    return {v[0]: Pose.from_list([float(x) for x in v[2:9]]) for v in (ln.split(",") for ln in lines[1:])}


# -- names -------------------------------------------------------------------------------
def test_frame_names_carry_the_stamp_that_sequences_read():
    name = frame_name("/cam/rear/image_raw", 1_700_000_000_123_456_789)
    assert name == "cam/rear/image_raw/1700000000123456789"
    assert parse_frame_name(name) == ("/cam/rear/image_raw", 1_700_000_000_123_456_789)
    assert frame_name("/sim/cam", 12_500_000_000) == "sim/cam/0000000012500000000"  # sim time: padded
    assert timestamp(name) == pytest.approx(1_700_000_000.123456789, abs=1e-6)
    assert timestamp("sim/cam/0000000012500000000") == pytest.approx(12.5)
    assert parse_frame_name("night/rear/1417176458000000.jpg") is None
    assert camera_of_topic("/cam/rear/image_raw/compressed") == "rear"
    assert camera_of_topic("/front_camera/image_rect_color") == "front_camera"
    assert camera_of_topic("/image_raw") == "image_raw"
    # one topic is one sequence, in stamp order, broken at gaps
    names = [frame_name("/a/image_raw", t) for t in (3 * 10**9, 1 * 10**9, 2 * 10**9, 9 * 10**9)]
    seqs, _ = split_sequences(names, max_gap=2.0)
    assert [[f.name for f in s.frames] for s in seqs] == [sorted(names)[:3], sorted(names)[3:]]


# -- the synthetic bags ------------------------------------------------------------------
def test_synthetic_layout_holds_a_bag_per_drive(worlds):
    bags, _ = worlds
    info = json.loads((bags / "synth.json").read_text())
    assert info["layout"] == "rosbag" and info["bags"] == 10
    for cond in (DAY, "night", "night-rain"):
        assert is_bag(bags / cond) and (bags / cond / f"{cond}.mcap").is_file()
        topics = bag_topics(bags / cond)
        n = CFG.n_reference if cond == DAY else CFG.n_queries
        assert {image_topic(c): topics[image_topic(c)] for c in CAMERAS} == {
            image_topic(c): ("sensor_msgs/msg/CompressedImage", n) for c in CAMERAS
        }
        assert topics["/odom"][0] == "nav_msgs/msg/Odometry" and topics["/odom"][1] > 100 * n
        assert topics["/tf_static"] == ("tf2_msgs/msg/TFMessage", 1)
        assert set(image_topics(bags / cond)) == {image_topic(c) for c in CAMERAS}
    assert (bags / "extrinsics" / "rear_extrinsics.txt").is_file()
    assert not is_bag(bags) and not is_bag(bags / "camera_poses.csv")


def test_bag_frames_are_the_folder_layouts_images(worlds, frames):
    bags, folder = worlds
    got = list(BagImages(bags / "night", [REAR]))
    drive = _drive(frames, "night")
    assert [f.name for f in got] == [f"cam/rear/image_raw/compressed/{stamp_of(d):019d}" for d in drive]
    for f, d in zip(got, drive, strict=True):
        assert (f.camera, f.frame_id, f.stamp_from, f.stamp_ns) == (
            "rear",
            "rear_optical",
            "header",
            stamp_of(d),
        )
        assert f.image.shape == (CFG.image_size, CFG.image_size, 3) and f.image.dtype == np.uint8
        np.testing.assert_array_equal(
            f.rgb8(), read_image(folder / "images" / "night" / "rear" / f"{d.ts}.jpg")
        )
        assert f.record("night").path == bags / "night" and f.record("night").name == f.name


def test_database_poses_equal_the_folder_layouts(worlds):
    """Each camera's pose: /odom interpolated at the image stamp (100 Hz, not at the stamps)
    composed with the /tf_static mount equals the RobotCar layout's within 1 cm and 0.1 deg."""
    bags, folder = worlds
    topics = [image_topic(c) for c in CAMERAS]
    recs, skipped = bag_database(bags / DAY, topics, "/odom", DAY)
    assert skipped == [] and len(recs) == 3 * CFG.n_reference
    db = {(r.camera, Path(r.name).stem): r.pose for r in open_dataset(folder).database}
    truth = _truth(bags)
    for r in recs:
        us = f"{parse_frame_name(r.name)[1] // 1000:016d}"  # the folder names frames by microseconds
        dt, dr = pose_errors(r.pose, db[(r.camera, us)])
        assert dt < 0.01 and dr < 0.1, (r.name, dt, dr)
        dt, dr = pose_errors(r.pose, truth[r.name])
        assert dt < 0.01 and dr < 0.1, (r.name, dt, dr)
        assert r.condition == DAY and r.path == bags / DAY


def test_interpolation_matches_the_synthetic_track(tmp_path, frames):
    """PoseStamped at the frame stamps only; poses in between are the drive's (linear, slerp)."""
    drive = _drive(frames, "night")
    bag = tmp_path / "p.bag"
    with BagWriter(bag, "ros1") as w:
        for f in drive:
            w.write("/pose", "geometry_msgs/msg/PoseStamped", stamp_of(f), w.pose_stamped(stamp_of(f), f.car))
    track = read_track(bag, "/pose")
    assert len(track) == len(drive) and track.frames == ("map", "base_link")
    rng = np.random.default_rng(0)
    for a, b in zip(drive, drive[1:], strict=False):
        for u in (0.0, rng.uniform(0.05, 0.95), 0.5):
            t = int(stamp_of(a) + u * (stamp_of(b) - stamp_of(a)))
            np.testing.assert_allclose(track.at(t, max_gap=10.0), car_at(drive, t), atol=1e-9)
    # slerp proper: 0 -> 90 deg about z, a quarter of the way is 22.5 deg
    q90 = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    tr = Track(
        np.array([0, 100]), np.array([[0.0, 0, 0], [1, 2, 0]]), np.array([[1.0, 0, 0, 0], q90]), "t", ("", "")
    )
    T = tr.at(25, max_gap=1.0)
    np.testing.assert_allclose(T[:3, 3], [0.25, 0.5, 0])
    assert np.degrees(np.arctan2(T[1, 0], T[0, 0])) == pytest.approx(22.5)
    assert tr.at(-1, 1.0) is None and tr.at(101, 1.0) is None and tr.at(50, 4e-8) is None
    assert tr.at(100, 1e-9) is not None  # a sample at the stamp itself


def test_a_frame_without_poses_near_it_is_skipped_and_said(tmp_path, frames):
    drive = _drive(frames, "night")
    jpegs = {f.ts: cv2.imencode(".jpg", np.full((32, 32, 3), 90, np.uint8))[1].tobytes() for f in drive}
    hole = stamp_of(drive[2])
    # PoseStamped 50 ms before and after every frame but the third
    merged = tmp_path / "merged"
    with BagWriter(merged, "mcap") as w:
        for f in drive:
            st = stamp_of(f)
            w.write(REAR, "sensor_msgs/msg/CompressedImage", st, w.compressed(st, "base_link", jpegs[f.ts]))
            if st != hole:
                for d in (-50_000_000, 50_000_000):
                    w.write("/pose", "geometry_msgs/msg/PoseStamped", st + d, w.pose_stamped(st + d, f.car))
    pf = PosedFrames(merged, [REAR], "/pose", max_pose_gap=0.1)
    got = list(pf)
    assert len(got) == len(drive) - 1
    assert [n for n, _ in pf.skipped] == [frame_name(REAR, hole)]
    assert pf.skipped[0][1].startswith("no /pose pose within 0.1 s on both sides (nearest: 0.")
    # camera frame = vehicle frame: the identity mount; the pose is the car's
    f0, p0 = got[0]
    np.testing.assert_allclose(p0.cam_to_world(), car_at(drive, f0.stamp_ns), atol=1e-6)
    # a pose topic that covers none of the images is an error saying so
    with pytest.raises(NightlocError, match=r"do not cover the images of /cam/rear/image_raw/compressed"):
        list(PosedFrames(merged, [REAR], "/pose", max_pose_gap=0.01))


@pytest.mark.parametrize("tf_type", ["tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"])
def test_tf_track_takes_its_frame_pair(tmp_path, frames, tf_type):
    from rosbags.typesys import get_types_from_msg

    drive = _drive(frames, "night")
    bag = tmp_path / "tf.bag"
    with BagWriter(bag, "ros1") as w:
        if tf_type not in w.ts.types:  # ROS 1's tf/tfMessage: tf2's fields
            w.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", tf_type))
        for f in drive:
            st = stamp_of(f)
            odom = np.eye(4)
            odom[0, 3] = 100.0
            tfs = w.tf([(st, "map", "base_link", f.car), (st, "/odom", "base_link", odom)]).transforms
            w.write("/tf", tf_type, st, w.ts.types[tf_type](transforms=tfs))
    assert bag_topics(bag)["/tf"][0] == tf_type
    tr = read_track(bag, "/tf", ("map", "base_link"))
    assert len(tr) == len(drive) and tr.frames == ("map", "base_link")
    np.testing.assert_allclose(tr.at(stamp_of(drive[1]), 0.1), drive[1].car, atol=1e-9)
    assert read_track(bag, "/tf", ("/odom", "base_link")).positions[0, 0] == 100.0
    with pytest.raises(FormatError, match=r"tf topic: give its \(world, vehicle\) frames"):
        read_track(bag, "/tf")
    with pytest.raises(
        FormatError,
        match=r"holds no pose of map->base_footprint \(frame pairs in it: map->base_link, odom->base_link\)",
    ):
        read_track(bag, "/tf", ("map", "base_footprint"))


def test_mounts_come_from_tf_static(worlds, tmp_path):
    bags, _ = worlds
    m = read_mounts(bags / DAY, "base_link", [f"{c}_optical" for c in CAMERAS])
    for c in CAMERAS:
        np.testing.assert_allclose(m[f"{c}_optical"], extrinsics(c), atol=1e-12)
    assert np.array_equal(read_mounts(bags / DAY, "base_link", ["base_link"])["base_link"], np.eye(4))
    with pytest.raises(
        NightlocError,
        match=r"no camera mount: no /tf_static chain from base_link to camera frame front_optical "
        r"\(/tf_static holds base_link->left_link",
    ):
        read_mounts(bags / DAY, "base_link", ["front_optical"])
    # a rig without mounts: images in a camera frame, no /tf_static
    bag = tmp_path / "nomount"
    with BagWriter(bag, "mcap") as w:
        w.write(
            REAR,
            "sensor_msgs/msg/CompressedImage",
            10**9,
            w.compressed(
                10**9, "rear_optical", cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes(), "png"
            ),
        )
        w.write("/odom", "nav_msgs/msg/Odometry", 10**9, w.odometry(10**9, np.eye(4)))
    with pytest.raises(
        NightlocError, match=r"the bag has no /tf_static transforms\); give the mounts in a rig file"
    ):
        PosedFrames(bag, [REAR], "/odom")
    with pytest.raises(
        NightlocError, match=r"the rig has no mount for topic\(s\) /cam/rear/image_raw/compressed"
    ):
        PosedFrames(bag, [REAR], "/odom", mounts={"/cam/left/image_raw": np.eye(4)})
    ((f, pose),) = list(PosedFrames(bag, [REAR], "/odom", mounts={REAR: extrinsics("rear")}))
    np.testing.assert_allclose(pose.cam_to_world(), extrinsics("rear"), atol=1e-12)


# -- encodings, stamps, subsampling ------------------------------------------------------
def _scene() -> np.ndarray:
    """A smooth BGR image (demosaicing is exact enough on it) with distinct channels."""
    y, x = np.mgrid[0:48, 0:64].astype(np.float32)
    return np.stack([40 + 2 * x, 60 + 3 * y, 200 - 1.5 * x - y], axis=2).clip(0, 255).astype(np.uint8)


def _mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """The Bayer mosaic of ``pattern`` (its first 2x2 block, row by row: ``rggb``)."""
    ch = {"r": 2, "g": 1, "b": 0}
    out = np.empty(bgr.shape[:2], bgr.dtype)
    for k, c in enumerate(pattern):
        out[k // 2 :: 2, k % 2 :: 2] = bgr[k // 2 :: 2, k % 2 :: 2, ch[c]]
    return out


RAW = {
    "rgb8": lambda b: b[:, :, ::-1],
    "bgr8": lambda b: b,
    "rgba8": lambda b: np.dstack([b[:, :, ::-1], np.full(b.shape[:2], 7, np.uint8)]),
    "bgra8": lambda b: np.dstack([b, np.full(b.shape[:2], 7, np.uint8)]),
    "mono8": lambda b: b[:, :, 1],
    "mono16": lambda b: b[:, :, 1].astype(np.uint16) * 257 + 3,
    **{f"bayer_{p}8": functools.partial(_mosaic, pattern=p) for p in ("rggb", "bggr", "gbrg", "grbg")},
}


@pytest.mark.parametrize("storage", ["ros1", "mcap", "sqlite3"])
def test_every_encoding_round_trips(tmp_path, storage):
    bgr = _scene()
    bag = tmp_path / ("b.bag" if storage == "ros1" else "b")
    with BagWriter(bag, storage) as w:
        for k, (enc, make) in enumerate(RAW.items()):
            st = (k + 1) * 10**9
            w.write(f"/{enc}/image_raw", "sensor_msgs/msg/Image", st, w.raw(st, "cam", make(bgr), enc))
        w.write(
            "/be/image_raw",
            "sensor_msgs/msg/Image",
            1,
            w.raw(5, "cam", RAW["mono16"](bgr), "mono16", bigendian=True),
        )
        for fmt, ext in (("jpeg", ".jpg"), ("png", ".png"), ("rgb8; jpeg compressed bgr8", ".jpg")):
            t = f"/{ext[1:]}{len(fmt)}/image_raw/compressed"
            w.write(
                t,
                "sensor_msgs/msg/CompressedImage",
                1,
                w.compressed(1, "cam", cv2.imencode(ext, bgr)[1].tobytes(), fmt),
            )
        w.write(
            "/png16/compressed",
            "sensor_msgs/msg/CompressedImage",
            1,
            w.compressed(1, "c", cv2.imencode(".png", RAW["mono16"](bgr))[1].tobytes(), "png"),
        )
    got = {f.topic: f.image for f in BagImages(bag, list(image_topics(bag)))}
    assert len(got) == len(RAW) + 5
    for enc in ("rgb8", "bgr8", "rgba8", "bgra8"):
        np.testing.assert_array_equal(got[f"/{enc}/image_raw"], bgr)
    np.testing.assert_array_equal(got["/mono8/image_raw"], bgr[:, :, 1])
    for t in ("/mono16/image_raw", "/be/image_raw", "/png16/compressed"):
        assert got[t].dtype == np.uint16
        np.testing.assert_array_equal(got[t], RAW["mono16"](bgr))
    for p in ("rggb", "bggr", "gbrg", "grbg"):  # demosaiced into the right channels
        err = np.abs(got[f"/bayer_{p}8/image_raw"][4:-4, 4:-4].astype(int) - bgr[4:-4, 4:-4]).max()
        assert err <= 6, (p, err)
    np.testing.assert_array_equal(got["/png3/image_raw/compressed"], bgr)
    for t in ("/jpg4/image_raw/compressed", "/jpg26/image_raw/compressed"):
        assert np.abs(got[t].astype(int) - bgr).mean() < 3


def test_padded_rows_and_zero_stamps(tmp_path):
    bgr = _scene()
    bag = tmp_path / "z"
    with BagWriter(bag, "mcap") as w:
        m = w.raw(0, "cam", bgr, "bgr8")  # zero header stamp
        padded = np.zeros((48, 64 * 3 + 8), np.uint8)
        padded[:, : 64 * 3] = bgr.reshape(48, -1)
        m2 = w.ts.types["sensor_msgs/msg/Image"](
            header=w.header(0, "cam"),
            height=48,
            width=64,
            encoding="bgr8",
            is_bigendian=0,
            step=64 * 3 + 8,
            data=padded.reshape(-1),
        )
        w.write("/cam/image_raw", "sensor_msgs/msg/Image", 1_500_000_000, m)
        w.write("/cam/image_raw", "sensor_msgs/msg/Image", 2_500_000_000, m2)
    # a bare .mcap reads as well as its folder
    bare = next(bag.glob("*.mcap"))
    for src in (bag, bare):
        stream = BagImages(src, ["cam/image_raw"])  # the leading slash may be left out
        got = list(stream)
        assert [f.name for f in got] == [
            "cam/image_raw/0000000001500000000",
            "cam/image_raw/0000000002500000000",
        ]
        assert [f.stamp_from for f in got] == ["log time", "log time"]
        np.testing.assert_array_equal(got[1].image, bgr)
        assert stream.notes == [
            f"{src}: /cam/image_raw: 2 frames have a zero header stamp; timed and named by their log time"
        ]
    with pytest.raises(ImageError, match=r":cam/image_raw/0000000001500000000: 64x48 exceeds 3000 pixels$"):
        list(BagImages(bag, ["/cam/image_raw"], max_pixels=3000))


def test_out_of_order_and_repeated_stamps_are_skipped_and_said(tmp_path):
    bag = tmp_path / "o.bag"
    stamps = [1, 2, 2, 5, 4, 6]  # seconds; the log times are in order
    with BagWriter(bag, "ros1") as w:
        for k, s in enumerate(stamps):
            w.write(
                "/cam/image_raw",
                "sensor_msgs/msg/Image",
                (k + 1) * 10**10,
                w.raw(s * 10**9, "cam", np.zeros((4, 4), np.uint8), "mono8"),
            )
    stream = BagImages(bag, ["/cam/image_raw"], decode=False)
    got = list(stream)
    assert [f.stamp_ns // 10**9 for f in got] == [1, 2, 5, 6] and all(f.image is None for f in got)
    assert [n for n, _ in stream.skipped] == [
        frame_name("/cam/image_raw", 2 * 10**9),
        frame_name("/cam/image_raw", 4 * 10**9),
    ]
    assert "(the same stamp as the previous frame)" in stream.skipped[0][1]
    assert "(out of order)" in stream.skipped[1][1]
    assert "2 frames skipped for stamps out of order or repeated" in stream.notes[-1]


def test_subsampling(tmp_path):
    bag = tmp_path / "hz"
    period = 1_000_000_000 // 30
    with BagWriter(bag, "sqlite3") as w:
        for cam in ("a", "b"):
            for k in range(90):  # 3 s of a 30 Hz camera, slightly jittered
                st = 10**12 + k * period + (k % 3) * 1000
                w.write(
                    f"/{cam}/image_raw",
                    "sensor_msgs/msg/Image",
                    st,
                    w.raw(st, cam, np.zeros((2, 2), np.uint8), "mono8"),
                )
    topics = ["/a/image_raw", "/b/image_raw"]
    every = list(BagImages(bag, topics, every=3, decode=False))
    assert len(every) == 60 and [f.stamp_ns for f in every if f.topic == "/a/image_raw"][:2] == [
        10**12,
        10**12 + 3 * period,
    ]
    hz = list(BagImages(bag, topics, hz=5, decode=False))
    per = {t: [f.stamp_ns for f in hz if f.topic == t] for t in topics}
    assert (
        len(per["/a/image_raw"]) in (15, 16) and per["/a/image_raw"] == per["/b/image_raw"]
    )  # a rig keeps the same stamps
    assert np.allclose(np.diff(per["/a/image_raw"]) / 1e9, 0.2, atol=period / 1e9)
    counted = []
    list(BagImages(bag, topics[:1], hz=5, decode=False, progress=counted.append))
    assert sum(counted) == 90
    bare = next(bag.glob("*.db3"))  # a bare sqlite3 file reads as its folder
    assert [f.name for f in BagImages(bare, topics, every=3, decode=False)] == [f.name for f in every]
    with pytest.raises(ValueError, match="every or hz, not both"):
        BagImages(bag, topics, every=2, hz=5)


# -- bad input ---------------------------------------------------------------------------
def test_a_topic_not_in_the_bag_lists_its_image_topics(worlds):
    bags, _ = worlds
    with pytest.raises(FormatError) as e:
        BagImages(bags / "night", ["/cam/front/image_raw"])
    msg = str(e.value)
    assert msg.startswith(f"{bags / 'night'}: no topic /cam/front/image_raw in this bag; its image topics: ")
    assert "/cam/left/image_raw/compressed (4 CompressedImage)" in msg and "\n" not in msg
    with pytest.raises(FormatError, match=r"topic /odom holds nav_msgs/msg/Odometry, not image messages"):
        BagImages(bags / "night", ["/odom"])
    with pytest.raises(
        FormatError,
        match=r"topic /cam/rear/image_raw/compressed holds sensor_msgs/msg/CompressedImage, not pose",
    ):
        read_track(bags / "night", REAR)


def test_topic_listing_is_read_once_and_again_when_the_bag_changes(tmp_path, monkeypatch):
    from nightloc.runtime.readers import rosbag

    opened: list[Path] = []
    real = rosbag.open_bag
    monkeypatch.setattr(rosbag, "open_bag", lambda p: opened.append(Path(p)) or real(p))
    bag = tmp_path / "b.bag"

    def write(topics: list[str]) -> None:
        with BagWriter(bag, "ros1") as w:
            for t in topics:
                w.write(
                    t, "sensor_msgs/msg/Image", 10**9, w.raw(10**9, "c", np.zeros((8, 8), np.uint8), "mono8")
                )

    write(["/a/image_raw"])
    assert list(bag_topics(bag)) == ["/a/image_raw"] and list(image_topics(bag)) == ["/a/image_raw"]
    assert len(opened) == 1  # the second listing came from the first
    bag.unlink()
    write(["/a/image_raw", "/b/image_raw"])  # rewritten in place: another size
    assert sorted(bag_topics(bag)) == ["/a/image_raw", "/b/image_raw"] and len(opened) == 2
    listing = bag_topics(bag)
    listing.clear()  # a caller's copy: the next listing is whole
    assert len(bag_topics(bag)) == 2


def test_unsupported_encodings_and_formats_name_the_frame(tmp_path):
    bag = tmp_path / "u.bag"
    with BagWriter(bag, "ros1") as w:
        w.write(
            "/depth/image_raw",
            "sensor_msgs/msg/Image",
            10**9,
            w.raw(10**9, "c", np.zeros((4, 4), np.float32), "32FC1"),
        )
        w.write(
            "/yuv/image_raw",
            "sensor_msgs/msg/Image",
            10**9,
            w.raw(10**9, "c", np.zeros((4, 8), np.uint8), "yuv422"),
        )
        w.write(
            "/d/compressedDepth",
            "sensor_msgs/msg/CompressedImage",
            10**9,
            w.compressed(10**9, "c", b"\0" * 12 + b"\x89PNG", "16UC1; compressedDepth png"),
        )
        w.write(
            "/bad/compressed",
            "sensor_msgs/msg/CompressedImage",
            10**9,
            w.compressed(10**9, "c", b"\xff\xd8\xff\xe0garbage", "jpeg"),
        )
        w.write(
            "/short/image_raw",
            "sensor_msgs/msg/Image",
            10**9,
            w.ts.types["sensor_msgs/msg/Image"](
                header=w.header(10**9, "c"),
                height=4,
                width=4,
                encoding="rgb8",
                is_bigendian=0,
                step=12,
                data=np.zeros(20, np.uint8),
            ),
        )
    name = "0000000001000000000"
    cases = {
        "/depth/image_raw": rf"{bag}:depth/image_raw/{name}: unsupported image encoding '32FC1' "
        r"\(nightloc reads Image encodings rgb8, ",
        "/yuv/image_raw": r"unsupported image encoding 'yuv422'",
        "/d/compressedDepth": r"unsupported CompressedImage format '16UC1; compressedDepth png'",
        "/bad/compressed": rf"{bag}:bad/compressed/{name}: not a readable image",
        "/short/image_raw": r"rgb8 4x4 needs rows of 12 bytes; the message has step 12 and 20 bytes "
        r"\(truncated or corrupt\)",
    }
    for topic, pattern in cases.items():
        with pytest.raises(ImageError, match=pattern) as e:
            list(BagImages(bag, [topic]))
        assert "\n" not in str(e.value)


def test_truncated_corrupt_and_non_bags_are_one_line_errors(worlds, frames, tmp_path):
    bags, _ = worlds
    good = bags / "night" / "night.mcap"
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    ros1 = tmp_path / "r.bag"
    with BagWriter(ros1, "ros1") as w:
        for k in range(3):
            w.write(
                "/c/image_raw",
                "sensor_msgs/msg/Image",
                (k + 1) * 10**9,
                w.raw((k + 1) * 10**9, "c", np.zeros((64, 64), np.uint8), "mono8"),
            )
    cut1 = tmp_path / "cut.bag"
    cut1.write_bytes(ros1.read_bytes()[:-200])
    sq = tmp_path / "sq"
    drive = _drive(frames, "night")[:2]
    jpeg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    write_drive(sq, drive, {("rear", f.ts): jpeg for f in drive}, "sqlite3", ["rear"], odom_hz=None)
    assert [f.stamp_ns for f in BagImages(sq, [REAR])] == [stamp_of(f) for f in drive]
    db3 = next(sq.glob("*.db3"))
    db3.write_bytes(b"garbage" * 100)
    junk = tmp_path / "junk.bag"
    junk.write_text("not a bag")
    for bad in (cut, cut1, sq, junk):
        with pytest.raises(FormatError) as e:
            list(BagImages(bad, [REAR if bad in (cut, sq) else "/c/image_raw"]))
        assert str(e.value).startswith(f"{bad}: ") and "\n" not in str(e.value)
        assert "corrupt" in str(e.value) and "truncated" in str(e.value)
    with pytest.raises(FormatError, match="bag not found"):
        bag_topics(tmp_path / "absent.bag")
    with pytest.raises(FormatError, match=r"not a ROS 2 bag folder \(no metadata.yaml\)"):
        bag_topics(tmp_path)
    with pytest.raises(FormatError, match=r"not a bag file"):
        bag_topics(bags / "camera_poses.csv")


def test_a_corrupt_message_mid_bag_stops_the_stream_with_one_line(worlds, tmp_path):
    """The frames before it have been streamed; the bad one is named by topic and log time."""
    bags, _ = worlds
    data = bytearray((bags / "night" / "night.mcap").read_bytes())
    at = data.rfind(b"rear_optical") - 16  # the last rear image's CDR header (frame_id after the stamp)
    data[at : at + 4] = b"\xff\xff\xff\x7f"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    got = []
    with pytest.raises(FormatError) as e:
        for f in BagImages(bad, [REAR]):
            got.append(f.name)
    assert len(got) == CFG.n_queries - 1
    assert str(e.value).startswith(f"{bad}: {REAR} at log time ") and "undecodable message" in str(e.value)


def test_missing_rosbags_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(
        NightlocError, match=r"^ROS bags need the rosbags package: pip install 'nightloc\[ros\]'$"
    ):
        require_rosbags()


# -- poses out ---------------------------------------------------------------------------
def _poses(frames: list) -> list[PoseMessage]:
    drive = _drive(frames, "night")
    out = []
    for k, f in enumerate(drive):
        out.append(
            PoseMessage("rear", stamp_of(f), Pose.from_cam_to_world(f.cam_to_world("rear")), 0.5 + k / 100)
        )
        out.append(PoseMessage("vehicle", stamp_of(f), Pose.from_cam_to_world(f.car), 0.9))
    return out


def _read_back(path: Path) -> dict[str, list[tuple[int, int, object]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([path]) as r:
        for con, t, raw in r.messages():
            out.setdefault(con.topic, []).append((t, con.msgtype, r.deserialize(raw, con.msgtype)))
    return out


@pytest.mark.parametrize("name", ["out", "out.mcap", "out.bag", "sq"])
def test_pose_bag_reads_back(tmp_path, frames, name):
    fmt = "sqlite3" if name == "sq" else None
    poses = _poses(frames)
    path = tmp_path / name
    assert write_pose_bag(path, poses, fmt=fmt) == len(poses)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporaries left
    if name in ("out", "sq"):
        assert (path / "metadata.yaml").is_file() and len(list(path.iterdir())) == 2
    got = _read_back(path)
    assert set(got) == {
        pose_topic("rear"),
        score_topic("rear"),
        pose_topic("vehicle"),
        score_topic("vehicle"),
    }
    assert pose_topic("rear") == "/nightloc/rear/pose"
    want = [p for p in poses if p.name == "rear"]
    for (t, typ, msg), p in zip(got["/nightloc/rear/pose"], want, strict=True):
        assert typ == "geometry_msgs/msg/PoseStamped" and msg.header.frame_id == "map"
        assert t == p.stamp_ns == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        o, q = msg.pose.orientation, msg.pose.position
        back = Pose.from_cam_to_world(_c2w([q.x, q.y, q.z], [o.w, o.x, o.y, o.z]))
        dt, dr = pose_errors(back, p.pose)
        assert dt < 1e-9 and dr < 1e-5
        np.testing.assert_allclose([q.x, q.y, q.z], p.pose.center)  # camera-to-world: the centre
    scores = [(t, m.data) for t, _, m in got["/nightloc/rear/score"]]
    assert scores == [(p.stamp_ns, pytest.approx(p.score, abs=1e-6)) for p in want]


def _c2w(t: list[float], q: list[float]) -> np.ndarray:
    from nightloc.runtime.core.pose import quat_to_rot

    T = np.eye(4)
    T[:3, :3] = quat_to_rot(np.array(q))
    T[:3, 3] = t
    return T


def test_pose_bag_reads_with_the_mcap_library(tmp_path, frames):
    pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is not installed")
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    poses = _poses(frames)
    for path in (tmp_path / "b", tmp_path / "b.mcap"):
        write_pose_bag(path, poses)
        f = next(path.glob("*.mcap")) if path.is_dir() else path
        with open(f, "rb") as fh:
            rows = [
                (ch.topic, sc.name, m.log_time, msg)
                for sc, ch, m, msg in make_reader(
                    fh, decoder_factories=[DecoderFactory()]
                ).iter_decoded_messages()
            ]
        pose_rows = [r for r in rows if r[0] == "/nightloc/rear/pose"]
        want = [p for p in poses if p.name == "rear"]
        assert len(pose_rows) == len(want)
        for (_, schema, log_time, msg), p in zip(pose_rows, want, strict=True):
            assert schema == "geometry_msgs/msg/PoseStamped" and log_time == p.stamp_ns
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == p.stamp_ns
            np.testing.assert_allclose(
                [msg.pose.position.x, msg.pose.position.y, msg.pose.position.z], p.pose.center
            )


def test_pose_bag_refuses_existing_outputs_and_inputs(tmp_path, frames, worlds):
    bags, _ = worlds
    poses = _poses(frames)[:4]
    out = tmp_path / "out"
    write_pose_bag(out, poses)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir())
    with pytest.raises(
        OutputError, match=r"out \(--bag-out\): already exists \(pass --overwrite to replace it\)"
    ):
        write_pose_bag(out, poses)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir()) == before
    assert write_pose_bag(out, poses[:2], overwrite=True) == 2
    assert len(_read_back(out)["/nightloc/rear/pose"]) == 1
    f = tmp_path / "one.mcap"
    write_pose_bag(f, poses)
    with pytest.raises(OutputError, match="already exists"):
        write_pose_bag(f, poses)
    with pytest.raises(OutputError, match=r"is the input .*night \(BAG\)"):
        write_pose_bag(bags / "night", poses, overwrite=True, inputs=[("BAG", bags / "night")])
    other = tmp_path / "notabag"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(OutputError, match="is not an output of this command"):
        write_pose_bag(other, poses, overwrite=True)
    with pytest.raises(OutputError, match=r"a ROS 1 bag is a .bag file; name it x.bag"):
        write_pose_bag(tmp_path / "x", poses, fmt="ros1")
    assert bag_output(tmp_path / "y.bag").is_dir is False and bag_output(tmp_path / "y").is_dir is True


def test_synth_cli_writes_bags(tmp_path):
    r = CliRunner().invoke(cli, [str(tmp_path / "w"), "--quick", "--layout", "rosbag"])
    assert r.exit_code == 0, r.output
    assert "(ROS 2 MCAP bags): 10 drives, 156 images (96 px)" in r.output
    assert is_bag(tmp_path / "w" / "night")


# -- rigs ----------------------------------------------------------------------------------
def _rig_toml(path: Path) -> Path:
    rear, left = extrinsics("rear"), extrinsics("left")
    q = rot_to_quat(rear[:3, :3])
    rows = ", ".join("[" + ", ".join(f"{x:.12g}" for x in r) + "]" for r in left)
    path.write_text(
        f'["{image_topic("rear")}"]\ntranslation = [{", ".join(f"{x:g}" for x in rear[:3, 3])}]\n'
        f"rotation_wxyz = [{', '.join(f'{x:.15g}' for x in q)}]\n\n"
        f'["cam/left/image_raw/compressed"]  # the leading slash may be left out\nmatrix = [{rows}]\n'
    )
    return path


def test_rig_file_and_tf_static_give_the_same_mounts(worlds, tmp_path):
    bags, _ = worlds
    mounts = read_rig_file(_rig_toml(tmp_path / "rig.toml"))
    assert set(mounts) == {image_topic("rear"), image_topic("left")}
    for cam in ("rear", "left"):
        np.testing.assert_allclose(mounts[image_topic(cam)], extrinsics(cam), atol=1e-9)
    tf = topic_mounts(bags / DAY, [image_topic(c) for c in ("rear", "left")])
    assert set(tf) == set(mounts)
    for t in tf:
        np.testing.assert_allclose(tf[t], mounts[t], atol=1e-9)
    rig = rig_of(tf, "tf_static")
    assert sorted(rig.extrinsics) == ["left", "rear"]
    np.testing.assert_allclose(rig.camera("rear"), extrinsics("rear"), atol=1e-9)
    with pytest.raises(NightlocError, match=r"topics /a/image_raw and /b/a/image both name camera 'a'"):
        rig_of({"/a/image_raw": np.eye(4), "/b/a/image": np.eye(4)})
    # the same poses through either
    topics = [image_topic("rear"), image_topic("left")]
    a = [p for _, p in PosedFrames(bags / DAY, topics, "/odom", decode=False)]
    b = [p for _, p in PosedFrames(bags / DAY, topics, "/odom", mounts=mounts, decode=False)]
    assert len(a) == len(b) == 2 * CFG.n_reference
    errs = np.array([pose_errors(x, y) for x, y in zip(a, b, strict=True)])
    assert errs[:, 0].max() < 1e-9 and errs[:, 1].max() < 1e-4  # m, deg (arccos rounding)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", r"the rig file lists no topic"),
        ('["/c"]\nmatrix = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]\n', r"/c: matrix must be 4 rows of 4"),
        (
            '["/c"]\nmatrix = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n',
            r"/c: matrix is not a rigid transform",
        ),
        (
            '["/c"]\ntranslation = [0, 0, 0]\nrotation_wxyz = [2, 0, 0, 0]\n',
            r"/c: rotation_wxyz: .* has norm 2",
        ),
        ('["/c"]\ntranslation = [0, 0]\nrotation_wxyz = [1, 0, 0, 0]\n', r"/c: translation must be 3"),
        ('["/c"]\ntranslation = [0, 0, 0]\n', r"/c: give translation and rotation_wxyz \(or matrix\)"),
        ('["/c"]\nrotation = [1, 0, 0, 0]\n', r"/c: unknown key\(s\) rotation"),
        ("c = 1\n", r"c: expected a table"),
        ("[c\n", r"not valid TOML"),
    ],
)
def test_bad_rig_files_are_one_line_errors(tmp_path, text, problem):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    with pytest.raises(FormatError, match=problem) as e:
        read_rig_file(p)
    assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value)
