"""ROS bags through the commands: ``nightloc-index --db BAG --topic T --pose-topic P``,
``nightloc-run BAG --topic T`` (names, sequences, rigs, --bag-out, --kapture, --report,
--realtime) and ``nightloc-eval --gt`` on the synthetic bag world; the bad input of each."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("rosbags", reason="the [ros] extra (rosbags) is not installed")

from nightloc.runtime.cli.evaluate import cli as eval_cli  # noqa: E402
from nightloc.runtime.cli.index import cli as index_cli  # noqa: E402
from nightloc.runtime.cli.run import cli as run_cli  # noqa: E402
from nightloc.runtime.core.pose import Pose, pose_errors  # noqa: E402
from nightloc.runtime.core.results import read_results  # noqa: E402
from nightloc.runtime.index import load_index  # noqa: E402
from nightloc.runtime.readers.rosbag import BagFrame, frame_name  # noqa: E402
from nightloc.runtime.readers.rosbag_rig import topic_mounts  # noqa: E402
from nightloc.synth import SynthConfig, build_world, make_frames, synthesize  # noqa: E402
from nightloc.synth.rosbag import BagWriter, image_topic, stamp_of, write_drive  # noqa: E402
from nightloc.synth.world import CAMERAS  # noqa: E402
from tiny_model import make_tiny_model  # noqa: E402

TOPICS = [image_topic(c) for c in CAMERAS]
REAR = image_topic("rear")
DAY = "overcast-reference"


def _topics(*topics: str) -> list[str]:
    return [a for t in topics for a in ("--topic", t)]


def _invoke(cmd, args: list, code: int = 0):
    r = CliRunner().invoke(cmd, [str(a) for a in args])
    assert r.exit_code == code, r.output
    return r


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """The quick world as bags and in the RobotCar layout, a tiny model, and the day bag's index."""
    tmp = tmp_path_factory.mktemp("bagcli")
    bags = synthesize(tmp / "bags", quick=True, layout="rosbag")
    model = make_tiny_model(tmp / "model")
    index = tmp / "index"
    _invoke(index_cli, ["--model", model, "--db", bags / DAY, *_topics(*TOPICS), "--pose-topic", "/odom",
                        "--condition", DAY, "-o", index, "-q"])  # fmt: skip
    return {"bags": bags, "model": model, "index": index, "tmp": tmp}


def _folder(world: dict[str, Path]) -> Path:
    """The same quick world in the RobotCar layout (made once)."""
    out = world["tmp"] / "folder"
    return out if out.is_dir() else synthesize(out, quick=True)


def _truth(bags: Path, condition: str, camera: str | None = None) -> dict[str, Pose]:
    lines = (bags / "camera_poses.csv").read_text().splitlines()[1:]
    rows = [ln.split(",") for ln in lines]
    return {
        v[0]: Pose.from_list([float(x) for x in v[2:9]])
        for v in rows
        if v[1] == condition and (camera is None or v[9] == camera)
    }


def _run(world: dict[str, Path], out: Path, *extra, topics=(REAR,), code: int = 0):
    args = [world["bags"] / "night", *_topics(*topics), "--condition", "night", "--model", world["model"]]
    return _invoke(run_cli, [*args, "--index", world["index"], "-o", out, "-q", *extra], code)


# -- the database ------------------------------------------------------------------------
def test_bag_index_is_the_posed_day_drive(world):
    ix = load_index(world["index"])
    truth = _truth(world["bags"], DAY)
    assert sorted(r.name for r in ix.records) == sorted(truth)  # every frame of the 3 topics, posed
    for r in ix.records:
        assert r.path == world["bags"] / DAY and r.camera == r.name.split("/")[1]
        dt, dr = pose_errors(r.pose, truth[r.name])
        assert dt < 0.01 and dr < 0.1, (r.name, dt, dr)


def test_bag_frames_describe_as_the_folder_layouts_images(world):
    """The pixels streamed from the bag are the layout's JPEGs: the same descriptors."""
    folder = _folder(world)
    fidx = world["tmp"] / "findex"
    _invoke(index_cli, ["--model", world["model"], "--db", folder, "-o", fidx, "-q"])
    a, b = load_index(world["index"]), load_index(fidx)
    by_name = dict(zip((r.name for r in b.records), b.vectors(), strict=True))
    for r, v in zip(a.records, a.vectors(), strict=True):
        cam, ns = r.name.split("/")[1], int(r.name.rsplit("/", 1)[1])
        np.testing.assert_allclose(v, by_name[f"{DAY}/{cam}/{ns // 1000}.jpg"], atol=1e-6)


def test_frames_without_a_pose_are_reported_and_skipped(world, tmp_path):
    bag = tmp_path / "holes"
    jpeg = cv2.imencode(".jpg", np.full((32, 32, 3), 90, np.uint8))[1].tobytes()
    stamps = [1_500_000_000_000_000_000 + i * 500_000_000 for i in range(4)]
    car = np.eye(4)
    with BagWriter(bag, "mcap") as w:
        for i, st in enumerate(stamps):
            w.write(REAR, "sensor_msgs/msg/CompressedImage", st, w.compressed(st, "base_link", jpeg))
            if i != 2:  # no pose near the third frame
                for d in (-50_000_000, 50_000_000):
                    car[0, 3] = (st + d) * 1e-9
                    w.write("/pose", "geometry_msgs/msg/PoseStamped", st + d, w.pose_stamped(st + d, car))
    out = tmp_path / "ix"
    args = [
        "--model",
        world["model"],
        "--db",
        bag,
        "--topic",
        REAR,
        "--pose-topic",
        "/pose",
        "--condition",
        DAY,
        "-q",
    ]
    r = _invoke(index_cli, [*args, "-o", out, "--max-pose-gap", "0.1"])
    assert f"skipped {bag}:{frame_name(REAR, stamps[2])}: no /pose pose within 0.1 s" in r.output
    assert "indexed 3 images" in r.output
    assert [x.name for x in load_index(out).records] == [
        frame_name(REAR, s) for i, s in enumerate(stamps) if i != 2
    ]
    # a pose topic that covers none of the images: one line, nothing written
    r = _invoke(index_cli, [*args, "-o", tmp_path / "none", "--max-pose-gap", "0.01"], 2)
    assert (
        r.output.count("\n") == 1 and "do not cover the images of /cam/rear/image_raw/compressed" in r.output
    )
    assert not (tmp_path / "none").exists()


# -- queries -----------------------------------------------------------------------------
def test_bag_run_names_frames_topic_stamp_in_every_output(world, tmp_path):
    out = tmp_path / "r.txt"
    _run(world, out, "--kapture", tmp_path / "kq", "--report", tmp_path / "rep.html", "--sequence", "online")
    want = sorted(_truth(world["bags"], "night", "rear"))
    assert sorted(read_results(out)) == want
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert sorted(r["name"] for r in rows) == want
    assert all(
        r["submission_name"] == r["name"] and r["sequence"]["id"].endswith(REAR.strip("/")) for r in rows
    )
    assert all(r["path"] == str(world["bags"] / "night") for r in rows)
    # a sequence over the drive: the frames in stamp order, one step per frame
    assert [r["sequence"]["index"] for r in sorted(rows, key=lambda r: r["name"])] == list(range(len(want)))
    records = (tmp_path / "kq" / "sensors" / "records_camera.txt").read_text()
    assert all(n in records for n in want)
    html = (tmp_path / "rep.html").read_text()
    assert html.count("data:image/jpeg;base64,") == len(want) * (1 + 10)  # each query and its top-10


def test_bag_run_evaluates_against_camera_poses(world, tmp_path):
    out = tmp_path / "r.txt"
    _run(world, out, topics=TOPICS)
    js = tmp_path / "e.json"
    r = _invoke(eval_cli, [out, "--gt", world["bags"], "--json", js])
    rep = json.loads(js.read_text())["poses"]
    assert rep["gt_with_result"] == 12 and rep["conditions"]["night"]["n"] == 12
    assert "12 of 108 ground-truth queries have a result" in r.output


def test_every_and_hz_subsample(world, tmp_path):
    _run(world, tmp_path / "a.txt", "--every", "2")
    names = sorted(_truth(world["bags"], "night", "rear"))
    assert sorted(read_results(tmp_path / "a.txt")) == names[::2]
    r = _run(world, tmp_path / "b.txt", "--hz", "1000")
    assert sorted(read_results(tmp_path / "b.txt")) == names
    assert "4 frames on cam/rear/image_raw/compressed" in r.output


def _mcap_poses(path: Path) -> list[tuple[str, int, int, np.ndarray]]:
    """(topic, log time, header stamp, camera centre) of each PoseStamped, read with mcap's decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    f = next(path.glob("*.mcap")) if path.is_dir() else path
    out = []
    with open(f, "rb") as fh:
        for sc, ch, m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if sc.name == "geometry_msgs/msg/PoseStamped":
                st = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                p = msg.pose.position
                out.append((ch.topic, m.log_time, st, np.array([p.x, p.y, p.z])))
    return out


@pytest.mark.parametrize("mounts", ["tf_static", "rig-file"])
def test_rig_of_topics_is_one_vehicle_with_its_pose_in_the_bag(world, tmp_path, mounts):
    pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is not installed")
    extra = ["--rig", "--sequence", "online", "--bag-out", tmp_path / "p"]
    if mounts == "rig-file":
        toml = tmp_path / "rig.toml"
        m = topic_mounts(world["bags"] / "night", TOPICS)
        toml.write_text(
            "".join(f'["{t}"]\nmatrix = {[list(map(float, r)) for r in T]}\n' for t, T in m.items())
        )
        extra += ["--rig-file", toml]
    out = tmp_path / "r.txt"
    r = _run(world, out, *extra, topics=TOPICS)
    assert "sequence online + rig: 12 frames in 1 sequences" in r.output
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert all(x["sequence"]["rig_cameras"] == 3 for x in rows)  # cameras from the topics, 3 per stamp
    res = read_results(out)
    got = _mcap_poses(tmp_path / "p")
    cams = [g for g in got if g[0] != "/nightloc/vehicle/pose"]
    assert len(cams) == len(res) == 12
    for topic, log_time, stamp, centre in cams:  # each equals r.txt's pose, stamped with its image
        name = frame_name(image_topic(topic.split("/")[2]), stamp)
        assert log_time == stamp
        np.testing.assert_allclose(centre, res[name].center, atol=1e-9)
    vehicle = [g for g in got if g[0] == "/nightloc/vehicle/pose"]
    assert sorted(g[2] for g in vehicle) == sorted({g[2] for g in cams})  # one per stamp
    mount = topic_mounts(world["bags"] / "night", [REAR])[REAR]
    for _, _, stamp, centre in vehicle:
        rear = res[frame_name(REAR, stamp)].cam_to_world()
        np.testing.assert_allclose(centre, (rear @ np.linalg.inv(mount))[:3, 3], atol=1e-6)


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "bare-mcap"])
def test_every_bag_format_localizes_every_frame(world, tmp_path, storage):
    """ROS 1 (raw rgb8 Image), ROS 2 sqlite3 and a bare .mcap, written by rosbags' own writers
    from the night rear camera, run with --sequence online --bag-out."""
    folder = _folder(world)
    drive = [
        f
        for f in make_frames(SynthConfig.quick(), build_world(SynthConfig.quick()))
        if f.condition == "night"
    ]
    jpegs = {
        ("rear", f.ts): (folder / "images" / "night" / "rear" / f"{f.ts}.jpg").read_bytes() for f in drive
    }
    raw = storage == "ros1"
    path = tmp_path / ("n.bag" if raw else "n")
    write_drive(
        path, drive, jpegs, "mcap" if storage == "bare-mcap" else storage, ["rear"], "rgb8" if raw else None
    )
    if storage == "bare-mcap":
        path = next(path.glob("*.mcap"))
    topic = image_topic("rear", compressed=not raw)
    out = tmp_path / "r.txt"
    args = [
        path,
        "--topic",
        topic,
        "--condition",
        "night",
        "--model",
        world["model"],
        "--index",
        world["index"],
    ]
    _invoke(run_cli, [*args, "-o", out, "-q", "--sequence", "online", "--bag-out", tmp_path / "p.mcap"])
    assert sorted(read_results(out)) == sorted(frame_name(topic, stamp_of(f)) for f in drive)
    assert len(_mcap_poses(tmp_path / "p.mcap")) == len(drive)


# -- realtime ----------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class FakeStream:
    """Pushing a frame costs ``cost`` seconds on the clock."""

    def __init__(self, clock: FakeClock, cost: float) -> None:
        self.clock, self.cost, self.log = clock, cost, []

    def push(self, image, timestamp=None, name=None):
        self.clock.t += self.cost
        self.log.append(("push", name, timestamp))
        return name

    def skip(self) -> None:
        self.log.append(("skip",))


def _frames(n: int, period_ns: int) -> list[BagFrame]:
    img = np.zeros((4, 4, 3), np.uint8)
    st = [1_600_000_000_000_000_000 + i * period_ns for i in range(n)]
    return [BagFrame(frame_name(REAR, s), REAR, "rear", s, s, "rear", "header", Path("b"), img) for s in st]


@pytest.mark.parametrize(
    ("cost", "used", "latencies"),
    [(0.25, [0, 2, 5, 7, 9], [0.25, 0.3, 0.25, 0.3, 0.35]), (0.04, list(range(10)), [0.04] * 10)],
)
def test_realtime_takes_the_newest_frame_and_drops_the_ones_it_missed(cost, used, latencies):
    from nightloc.runtime.localize.realtime import replay

    clock = FakeClock()
    stream = FakeStream(clock, cost)
    frames = _frames(10, 100_000_000)  # 10 Hz
    answers, rep = replay(stream, frames, clock)
    got = [f.name for f, _ in answers]
    assert got == [frames[i].name for i in used]
    assert (rep.used, rep.dropped, rep.total) == (len(used), 10 - len(used), 10)
    np.testing.assert_allclose(rep.latencies, latencies, atol=1e-9)
    assert rep.period == pytest.approx(0.1)
    # each dropped frame is a skip before the next push: the motion model sees the longer step
    at = [stream.log.index(("push", n, frames[i].time)) for i, n in zip(used, got, strict=True)]
    skips_before = [stream.log[:a].count(("skip",)) for a in at]
    assert skips_before == [i - k for k, i in enumerate(used)]
    assert f"{len(used)}/10 frames used, {10 - len(used)} dropped" in rep.line()


def test_realtime_cli_writes_the_used_frames(world, tmp_path, monkeypatch):
    from nightloc.runtime.localize import realtime

    monkeypatch.setattr(realtime.WallClock, "sleep_until", lambda self, t: None)  # no waiting in tests
    out = tmp_path / "rt.txt"
    r = _run(world, out, "--realtime", "--bag-out", tmp_path / "rt.mcap")
    assert "realtime: 4/4 frames used, 0 dropped (keeps up); camera 0.5 Hz" in r.output
    assert sorted(read_results(out)) == sorted(_truth(world["bags"], "night", "rear"))
    assert (tmp_path / "rt.mcap").is_file()
    r = _run(world, tmp_path / "e.txt", "--realtime", "--every", "2")
    assert "realtime: 2/2 frames used" in r.output
    assert sorted(read_results(tmp_path / "e.txt")) == sorted(_truth(world["bags"], "night", "rear"))[::2]
    r = _run(world, tmp_path / "x.txt", "--realtime", topics=TOPICS, code=2)
    assert "--realtime replays one bag's one camera topic" in r.output


# -- bad input ---------------------------------------------------------------------------
def test_bad_bag_input_is_one_line(world, tmp_path):
    bags = world["bags"]
    out = tmp_path / "r.txt"
    common = ["--condition", "night", "--model", world["model"], "--index", world["index"], "-o", out, "-q"]
    cases = [
        (
            [bags / "night", "--topic", "/nope"],
            "no topic /nope in this bag; its image topics: /cam/left/image_raw/",
        ),
        (
            [bags / "night"],
            "a bag needs --topic (its image topics: /cam/left/image_raw/compressed (4 Compressed",
        ),
        ([world["model"], "--topic", REAR], "--topic goes with a ROS bag"),
        ([bags / "night", "--topic", REAR, "--bag-out", bags / "night"], "(--bag-out) is the input"),
        ([bags / "night", "--topic", REAR, "--every", "2", "--hz", "3"], "give --every or --hz, not both"),
    ]
    for args, msg in cases:
        r = _invoke(run_cli, [*args, *common], 2)
        assert r.output.count("\n") == 1 and r.output.startswith("Error: ") and msg in r.output, r.output
        assert not out.exists() and not out.with_suffix(".jsonl").exists()
    existing = tmp_path / "p.mcap"
    existing.write_bytes(b"x")
    r = _invoke(run_cli, [bags / "night", "--topic", REAR, *common, "--bag-out", existing], 2)
    assert f"{existing} (--bag-out): already exists (pass --overwrite to replace it)" in r.output
    assert r.output.count("\n") == 1 and existing.read_bytes() == b"x" and not out.exists()
    # a rig whose camera has no mount: no /tf_static chain to its frame
    lone = tmp_path / "lone"
    jpeg = cv2.imencode(".jpg", np.full((32, 32, 3), 90, np.uint8))[1].tobytes()
    with BagWriter(lone, "mcap") as w:
        for st in (10**18, 10**18 + 10**8):
            w.write(REAR, "sensor_msgs/msg/CompressedImage", st, w.compressed(st, "rear_optical", jpeg))
    r = _invoke(run_cli, [lone, "--topic", REAR, "--rig", *common], 2)
    assert (
        r.output.count("\n") == 1
        and "no camera mount: no /tf_static chain from base_link to camera frame" in r.output
    )
    r = _invoke(index_cli, ["--model", world["model"], "--db", bags / DAY, "-o", tmp_path / "i"], 2)
    assert "a bag --db needs --topic (its image topics: /cam/left/image_raw/compressed (16" in r.output
    r = _invoke(
        index_cli, ["--model", world["model"], "--db", bags / DAY, "--topic", REAR, "-o", tmp_path / "i"], 2
    )
    assert "a bag --db needs --pose-topic" in r.output and not (tmp_path / "i").exists()


def test_sources_decode_files_and_bag_frames_in_the_order_given(world, tmp_path):
    from nightloc.runtime.imaging.images import read_image
    from nightloc.runtime.readers.rosbag import BagImages
    from nightloc.runtime.readers.sources import decode_sources, read_many

    bag = world["bags"] / "night"
    frames = {f.name: f.rgb8() for f in BagImages(bag, [REAR])}
    n = sorted(frames)
    jpg = tmp_path / "a.jpg"
    cv2.imwrite(str(jpg), np.full((8, 8, 3), 200, np.uint8))
    gone = frame_name(REAR, 1)
    sources = [(jpg, "a.jpg"), (bag, n[0]), (bag, gone), (bag, n[2]), (bag, n[1])]
    got = list(decode_sources(sources))
    assert [d.item for d in got] == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(got[0].image, read_image(jpg))
    np.testing.assert_array_equal(got[1].image, frames[n[0]])
    assert got[2].image is None and f"{bag}:{gone}: no such frame in the bag" in str(got[2].error)
    # n[1] comes before n[2] in the bag: streamed in one pass, n[2] is no longer where it was asked
    np.testing.assert_array_equal(got[4].image, frames[n[1]])
    assert got[3].image is None and "not in the bag's order" in str(got[3].error)
    sizes = read_many([(bag, n[3]), (bag, n[1]), (jpg, "a.jpg")], lambda im: im.shape)
    assert sizes == {
        (bag, n[3]): frames[n[3]].shape,
        (bag, n[1]): frames[n[1]].shape,
        (jpg, "a.jpg"): (8, 8, 3),
    }
