"""RobotCar Seasons reader on fixtures that mirror the spec, with real names and counts."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from conftest import DATA
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.readers import open_dataset
from nightloc.runtime.readers.robotcar import (
    read_extrinsics,
    read_intrinsics,
    read_pose_list,
    read_query_locations,
    read_test_list,
    split_names,
    timestamp_conditions,
)

LIST = DATA / "robotcar-seasons-lists" / "queries_with_intrinsics.txt"
SPEC_COUNTS = {
    "dawn": 483,
    "dusk": 394,
    "night": 438,
    "night-rain": 440,
    "overcast-summer": 463,
    "overcast-winter": 390,
    "rain": 421,
    "snow": 489,
    "sun": 460,
}
#: the first two rear-camera names per condition of queries_with_intrinsics.txt (copied from the
#: real list, so the reader fixtures below need no shared data; test_inline_names_are_real checks them)
REAL_REAR_NAMES = (
    "dawn/rear/1418721354984638.jpg",
    "dawn/rear/1418721355075498.jpg",
    "dusk/rear/1424450251914125.jpg",
    "dusk/rear/1424450252005000.jpg",
    "night/rear/1418235223450115.jpg",
    "night/rear/1418235223540977.jpg",
    "night-rain/rear/1418840405770055.jpg",
    "night-rain/rear/1418840406020022.jpg",
    "overcast-summer/rear/1432293482453153.jpg",
    "overcast-summer/rear/1432293482544153.jpg",
    "overcast-winter/rear/1447410673200056.jpg",
    "overcast-winter/rear/1447410673563758.jpg",
    "rain/rear/1416907251866820.jpg",
    "rain/rear/1416907251957808.jpg",
    "snow/rear/1422953219645359.jpg",
    "snow/rear/1422953219736235.jpg",
    "sun/rear/1425997174178646.jpg",
    "sun/rear/1425997174269522.jpg",
)
PICKED: dict = {}
CAM1 = "./overcast-reference/rear/1.png 400 1 0 0 0 0 0 0 0 0"
REF_TS = ["1417176458999821", "1417176459999821", "1417176460999821"]
INTRINSICS = {
    "rear": (400, 400, 508.222931, 498.187378),
    "left": (400, 400, 500.107605, 511.461426),
    "right": (400, 400, 502.503754, 490.259033),
}
JPEG = bytes.fromhex(
    "ffd8ffe000104a46494600010100000100010000ffdb004300080606070605080707070909080a0c140d0c0b0b0c1912130f141d1a"
    "1f1e1d1a1c1c20242e2720222c231c1c2837292c30313434341f27393d38323c2e333432ffc0000b080001000101011100ffc4001f"
    "0000010501010101010100000000000000000102030405060708090a0bffc400b5100002010303020403050504040000017d010203"
    "00041105122131410613516107227114328191a1082342b1c11552d1f02433627282090a161718191a25262728292a343536373839"
    "3a434445464748494a535455565758595a636465666768696a737475767778797a838485868788898a92939495969798999aa2a3a4"
    "a5a6a7a8a9aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5d6d7d8d9dae1e2e3e4e5e6e7e8e9eaf1f2f3f4f5f6f7f8f9fa"
    "ffda0008010100003f00fbd3ffd9"
)


def real_query_names() -> list[str]:
    if not LIST.is_file():
        pytest.skip(f"{LIST} not found (set NIGHTLOC_DATA)")
    return [line.split()[0] for line in LIST.read_text().splitlines() if line.strip()]


def test_real_list_counts_match_the_spec():
    names = real_query_names()
    assert len(names) == 11934
    ts = timestamp_conditions(names)
    assert len(ts) == 3978
    assert Counter(ts.values()) == SPEC_COUNTS
    # each query timestamp exists for all three cameras
    per_ts = Counter(n.split("/")[2] for n in names)
    assert set(per_ts.values()) == {3}


def test_inline_names_are_real():
    """The fixture's inline names are the first two rear names per condition of the real list."""
    names = real_query_names()
    first: dict[str, list[str]] = {}
    for n in names:
        cond, cam, _ = n.split("/")
        if cam == "rear" and len(first.setdefault(cond, [])) < 2:
            first[cond].append(n)
    assert sorted(n for v in first.values() for n in v) == sorted(REAL_REAR_NAMES)
    # each inline timestamp exists for the left and right cameras too
    have = set(names)
    assert all(n.replace("/rear/", f"/{cam}/") in have for n in REAL_REAR_NAMES for cam in ("left", "right"))


def c2w(name: str, c) -> str:
    T = np.eye(4)
    T[:3, 3] = c
    return name + " " + " ".join(f"{v:g}" for v in T.reshape(-1))


@pytest.fixture
def root(tmp_path):
    """A miniature RobotCar Seasons v2 root: 2 real query timestamps per condition."""
    picked: dict[str, list[str]] = {}
    for n in REAL_REAR_NAMES:
        cond, _, f = n.split("/")
        picked.setdefault(cond, []).append(f[:-4])
    r = tmp_path / "robotcar"
    for cond, tss in [("overcast-reference", REF_TS), *picked.items()]:
        for cam in ("left", "rear", "right"):
            d = r / "images" / cond / cam
            d.mkdir(parents=True)
            for ts in tss:
                (d / f"{ts}.jpg").write_bytes(JPEG)
    for cam, (fx, fy, cx, cy) in INTRINSICS.items():
        p = r / "intrinsics" / f"{cam}_intrinsics.txt"
        p.parent.mkdir(exist_ok=True)
        p.write_text(f"fx: {fx}\nfy: {fy}\ncx: {cx}\ncy: {cy}\n")
        e = r / "extrinsics" / f"{cam}_extrinsics.txt"
        e.parent.mkdir(exist_ok=True)
        e.write_text("0,0,-1,-2\n1,0,0,0\n0,-1,0,1.5\n0,0,0,1\n")
    cams = [
        f"./overcast-reference/{cam}/{ts}.png 400 1 0 0 0 {i} 0 0 0 0"
        for i, ts in enumerate(REF_TS)
        for cam in ("left", "rear", "right")
    ]
    pts = ["0 0 5 1 2 3 2 0 0 1 1 1 0 1 1", "0 1 5 1 2 3 2 1 0 0 0 4 0 0 0", "1 1 1 0 0 0 1 8 0 0 0"]
    nvm = r / "3D-models" / "all-merged" / "all.nvm"
    nvm.parent.mkdir(parents=True)
    nvm.write_text(
        "NVM_V3\n\n"
        + f"{len(cams)}\n"
        + "\n".join(cams)
        + f"\n\n{len(pts)}\n"
        + "\n".join(pts)
        + "\n\n0\n\n1\nall.ply\n"
    )
    train = [c2w(f"{cond}/rear/{tss[0]}.jpg", [10.0, -5.0, 2.0]) for cond, tss in picked.items()]
    (r / "robotcar_v2_train.txt").write_text("\n".join(train) + "\n")
    (r / "robotcar_v2_test.txt").write_text("".join(f"rear/{tss[1]}.png\n" for tss in picked.values()))
    loc = r / "3D-models" / "individual" / "queries_per_location"
    loc.mkdir(parents=True)
    (loc / "queries_location_001.txt").write_text(
        "".join(f"{c}/{cam}/{t[0]}.jpg\n" for c, t in picked.items() for cam in ("left", "rear", "right"))
    )
    PICKED[r] = picked
    return r


def test_dataset_from_a_spec_root(root):
    ds = open_dataset(root)
    picked = PICKED[root]
    assert ds.name == "robotcar-seasons" and len(ds.database) == 9
    assert {r.condition for r in ds.database} == {"overcast-reference"}
    db = {r.name: r for r in ds.database}
    rec = db[f"overcast-reference/rear/{REF_TS[0]}.jpg"]
    assert rec.camera == "rear" and rec.path.name == f"{REF_TS[0]}.jpg"
    np.testing.assert_allclose(rec.pose.center, [0, 0, 0])
    np.testing.assert_allclose(db[f"overcast-reference/left/{REF_TS[2]}.jpg"].pose.center, [2, 0, 0])
    # NVM image 0 (left, ts0) sees point 0; image 1 (rear, ts0) sees 0 and 1; image 4 (rear, ts1)
    # sees 1; image 8 (right, ts2) sees 2
    assert rec.points == frozenset({0, 1})
    assert db[f"overcast-reference/left/{REF_TS[0]}.jpg"].points == frozenset({0})
    assert db[f"overcast-reference/rear/{REF_TS[1]}.jpg"].points == frozenset({1})
    assert db[f"overcast-reference/right/{REF_TS[2]}.jpg"].points == frozenset({2})
    assert rec.submission_name == f"rear/{REF_TS[0]}.jpg"
    # queries: 9 conditions x 2 timestamps x 3 cameras; poses for the train timestamps, the
    # rear one from the list, left and right through the extrinsics
    assert len(ds.queries) == 54
    assert Counter(q.condition for q in ds.queries) == {c: 6 for c in SPEC_COUNTS}
    with_pose = {q.name: q.pose for q in ds.queries if q.pose is not None}
    want = {f"{c}/{cam}/{t[0]}.jpg" for c, t in picked.items() for cam in ("left", "rear", "right")}
    assert set(with_pose) == want
    night_rear = with_pose[f"night/rear/{picked['night'][0]}.jpg"]
    np.testing.assert_allclose(night_rear.center, [10, -5, 2])
    np.testing.assert_allclose(night_rear.t, [-10, 5, -2])
    # all three extrinsics are the same rig matrix here, so every camera of a timestamp has its pose
    left = with_pose[f"night/left/{picked['night'][0]}.jpg"]
    np.testing.assert_allclose(left.cam_to_world(), night_rear.cam_to_world(), atol=1e-9)
    only_rear = open_dataset(root, cameras=["rear"], with_points=False)
    assert len(only_rear.database) == 3 and len(only_rear.queries) == 18
    assert all(r.points is None for r in only_rear.database)


def test_spec_example_train_line(tmp_path):
    p = tmp_path / "robotcar_v2_train.txt"
    p.write_text("night/rear/1418235223450115.jpg 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1\n")
    pl = read_pose_list(p)
    pose = pl.poses["night/rear/1418235223450115.jpg"]
    np.testing.assert_allclose(pose.center, [10, -5, 2])
    np.testing.assert_allclose(pose.q, [1, 0, 0, 0])
    assert pl.extensions == {".jpg"} and pl.lines["night/rear/1418235223450115.jpg"] == 1
    p.write_text("\nnight/rear/1418235223450115.png 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1\n")
    pl = read_pose_list(p)
    assert pl.extensions == {".png"} and list(pl.poses) == ["night/rear/1418235223450115.jpg"]
    assert pl.lines["night/rear/1418235223450115.jpg"] == 2


def test_png_train_names_and_pose_convention(root):
    lines = (root / "robotcar_v2_train.txt").read_text().replace(".jpg", ".png")
    (root / "robotcar_v2_train.txt").write_text(lines)
    ds = open_dataset(root)
    assert sum(q.pose is not None for q in ds.queries) == 27  # 9 rear + their left and right
    assert all(q.name.endswith(".jpg") for q in ds.queries)


def test_calibration_files(root):
    k = read_intrinsics(root / "intrinsics" / "rear_intrinsics.txt")
    assert (k.fx, k.fy, k.cx, k.cy) == INTRINSICS["rear"]
    E = read_extrinsics(root / "extrinsics" / "rear_extrinsics.txt")
    assert E.shape == (4, 4) and E[3].tolist() == [0, 0, 0, 1]
    p = root / "intrinsics" / "left_intrinsics.txt"
    p.write_text("fx 400\nfy 400\ncx 500.107605\ncy 511.461426\n")  # `label value` without colons
    assert read_intrinsics(p).cy == pytest.approx(511.461426)
    p.write_text("fx 400\nfy 400\ncx 500.1\n")
    with pytest.raises(FormatError, match="expected 4 lines"):
        read_intrinsics(p)
    p.write_text("fx 400\nfy four\n")
    with pytest.raises(FormatError, match=r"left_intrinsics.txt:2: bad number"):
        read_intrinsics(p)
    p.write_text("fx 400\nfy 400\ncx 500.107605\ncy 511.461426\n")
    e = root / "extrinsics" / "left_extrinsics.txt"
    e.write_text("1,0,0\n")
    with pytest.raises(FormatError, match=r"left_extrinsics.txt:1: expected 4"):
        open_dataset(root)


@pytest.mark.parametrize(
    "text, line, problem",
    [
        ("0,0,-1,-2\nnan,nan,nan,nan\n0,-1,0,1.5\n0,0,0,1\n", 2, "non-finite number in 'nan,nan,nan,nan'"),
        ("0,0,-2,-2\n2,0,0,0\n0,-2,0,1.5\n0,0,0,1\n", 1, "invalid rotation: the 3x3 is not orthonormal"),
        ("0,0,1,-2\n1,0,0,0\n0,-1,0,1.5\n0,0,0,1\n", 1, "invalid rotation: det R = -1, not +1"),
        ("0,0,-1,-2\n1,0,0,0\n0,-1,0,1.5\n0,0,1,1\n", 4, "the last row must be 0 0 0 1"),
    ],
)
def test_extrinsics_are_checked_like_poses(root, text, line, problem):
    e = root / "extrinsics" / "left_extrinsics.txt"
    good = e.read_text()
    e.write_text(text)
    with pytest.raises(FormatError) as err:
        open_dataset(root)  # a scaled matrix would move the left camera's ground truth silently
    assert str(err.value).startswith(f"{e}:{line}: {problem}"), err.value
    e.write_text(good.replace("1,0,0,0", "1.0004,0,0,0"))  # 6-digit text rounding passes
    assert read_extrinsics(e)[1, 0] == pytest.approx(1.0004)


def test_test_list_and_locations(root):
    ts = timestamp_conditions(open_dataset(root, with_points=False).by_name())
    names = read_test_list(root / "robotcar_v2_test.txt", ts)
    assert len(names) == 9 and all(n.split("/")[1] == "rear" and n.endswith(".jpg") for n in names)
    assert split_names(root)["test"] == set(names)
    locs = read_query_locations(root)
    assert list(locs) == [1] and len(locs[1]) == 27


def _bad(root, rel, text):
    p = root / rel
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "rel,text,line,problem",
    [
        ("robotcar_v2_train.txt", "", None, "empty file"),
        ("robotcar_v2_train.txt", "night/rear/1418235223450115.jpg 1 0 0 10\n", 1, "got 5 tokens"),
        (
            "robotcar_v2_train.txt",
            "\nnite/rear/1418235223450115.jpg" + " 0" * 16 + "\n",
            2,
            "unknown condition 'nite'",
        ),
        ("robotcar_v2_train.txt", "night/top/1418235223450115.jpg" + " 0" * 16 + "\n", 1, "unknown camera"),
        ("robotcar_v2_train.txt", "night/rear/1418235223450115.jpg" + " x" * 16 + "\n", 1, "bad number"),
        (
            "robotcar_v2_train.txt",
            "night/rear/1418235223450115.jpg 1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1\n",
            1,
            "not [R c; 0 0 0 1]",
        ),
        (
            "robotcar_v2_train.txt",
            "night/rear/1418235223450115.jpg" + " 1 0 0 0 0 1 0 0 0 0 -1 0 0 0 0 1" + "\n",
            1,
            "invalid rotation",
        ),
        (
            "robotcar_v2_train.txt",
            "night/rear/1418235223450999.jpg 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1\n",
            1,
            "image night/rear/1418235223450999.jpg not found",
        ),
        ("robotcar_v2_test.txt", "", None, "empty file"),
        ("robotcar_v2_test.txt", "rear/1418235223450999.png\n", 1, "under no images/<condition>/rear/"),
        ("robotcar_v2_test.txt", "rear/a b\n", 1, "one name per line"),
        ("robotcar_v2_test.txt", "top/1418235223450115.png\n", 1, "expected camera/<timestamp>.png"),
        ("3D-models/all-merged/all.nvm", "NVM_V3\n\n2\n" + CAM1 + "\n", 4, "camera line 2 of 2"),
        ("3D-models/all-merged/all.nvm", "", None, "empty file"),
        (
            "3D-models/all-merged/all.nvm",
            "NVM_V3\n\n1\n" + CAM1 + "\n\n0\n",
            None,
            "image ./overcast-reference/rear/1.png (camera 1) not found",
        ),
        (
            "3D-models/all-merged/all.nvm",
            "NVM_V3\n\n1\n./night/rear/1.png 400 1 0 0 0 0 0 0 0 0\n\n0\n",
            None,
            "is not overcast-reference/<camera>/<ts>",
        ),
    ],
)
def test_bad_input_names_file_and_line(root, rel, text, line, problem):
    p = _bad(root, rel, text)
    with pytest.raises(FormatError) as e:
        open_dataset(root)
    msg = str(e.value)
    assert problem in msg and e.value.line == line and msg.startswith(f"{p}:")


def test_missing_images_error_or_skip(root):
    cond, tss = next(iter(PICKED[root].items()))
    (root / "images" / cond / "rear" / f"{tss[0]}.jpg").unlink()
    (root / "images" / "overcast-reference" / "left" / f"{REF_TS[1]}.jpg").unlink()
    with pytest.raises(FormatError) as e:
        open_dataset(root)
    assert "1 more missing" in str(e.value) and "--skip-missing" in str(e.value)
    ds = open_dataset(root, missing="skip")
    assert len(ds.database) == 8 and f"{cond}/rear/{tss[0]}.jpg" not in ds.by_name()


def test_unknown_condition_folder_and_shared_timestamp(root):
    (root / "images" / "fog" / "rear").mkdir(parents=True)
    with pytest.raises(FormatError, match="unknown condition 'fog'; known: overcast-reference, dawn"):
        open_dataset(root)
    (root / "images" / "fog" / "rear").rmdir()
    (root / "images" / "fog").rmdir()
    cond, tss = next(iter(PICKED[root].items()))
    (root / "images" / "sun" / "rear" / f"{tss[0]}.jpg").write_bytes(JPEG)
    with pytest.raises(FormatError, match=f"timestamp {tss[0]} appears in conditions"):
        open_dataset(root)


def test_missing_model_and_bad_options(root):
    (root / "3D-models" / "all-merged" / "all.nvm").unlink()
    with pytest.raises(FormatError, match="reference model not found"):
        open_dataset(root, kind="robotcar")
    with pytest.raises(ValueError, match="do not apply"):
        open_dataset(root, kind="robotcar", condition="night")
    with pytest.raises(ValueError, match="unknown camera"):
        open_dataset(root, kind="robotcar", cameras=["front"])


def test_pose_list_duplicates(tmp_path):
    p = tmp_path / "t.txt"
    line = "night/rear/1418235223450115.jpg 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1\n"
    p.write_text(line + line.replace(".jpg", ".png"))
    with pytest.raises(FormatError, match=r"t.txt:2: .* listed twice \(first on line 1\)"):
        read_pose_list(p)
    p.write_text(line)  # once: read back as the camera-to-world matrix it spells
    pose = read_pose_list(p).poses["night/rear/1418235223450115.jpg"]
    T = [[1, 0, 0, 10], [0, 1, 0, -5], [0, 0, 1, 2], [0, 0, 0, 1]]
    np.testing.assert_allclose(pose.cam_to_world(), T, atol=1e-12)
    np.testing.assert_allclose(Pose.from_cam_to_world(np.eye(4)).world_to_cam(), np.eye(4), atol=1e-12)


# -- issue 33 ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "R,problem",
    [
        (np.diag([2.0, 2.0, 2.0]), "not orthonormal (R^T R differs from I by 3"),  # scaled
        (np.array([[1, 0.3, 0], [0, 1, 0], [0, 0, 1]]), "not orthonormal"),  # sheared
        (np.diag([1.001, 1.0, 1.0]) * 1.01, "not orthonormal"),  # 1 % scale
        (np.diag([1.0, 1.0, -1.0]), "det R = -1, not +1"),  # a reflection
    ],
)
def test_pose_matrix_that_is_not_a_rotation_names_file_and_line(tmp_path, R, problem):
    p = tmp_path / "robotcar_v2_train.txt"
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [1, 2, 3]
    good = "night/rear/1418235223450115.jpg 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1"
    bad = "night/rear/1418235223450116.jpg " + " ".join(f"{v:.6f}" for v in T.reshape(-1))
    p.write_text(f"{good}\n{bad}\n")
    with pytest.raises(FormatError) as e:
        read_pose_list(p)
    assert str(e.value).startswith(f"{p}:2: invalid rotation") and problem in str(e.value), str(e.value)


def test_pose_matrix_rounded_to_six_digits_is_a_rotation(tmp_path):
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R
    p = tmp_path / "robotcar_v2_train.txt"
    p.write_text("night/rear/1418235223450115.jpg " + " ".join(f"{v:.6f}" for v in T.reshape(-1)) + "\n")
    np.testing.assert_allclose(read_pose_list(p).poses["night/rear/1418235223450115.jpg"].R, R.T, atol=1e-5)


def test_byte_order_mark_at_the_start_of_a_list(tmp_path):
    p = tmp_path / "robotcar_v2_train.txt"
    p.write_bytes(b"\xef\xbb\xbfnight/rear/1418235223450115.jpg 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1\n")
    assert list(read_pose_list(p).poses) == ["night/rear/1418235223450115.jpg"]
