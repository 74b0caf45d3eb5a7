"""NVM_V3 reader: cameras, per-image point sets, several models, malformed files."""

from __future__ import annotations

import numpy as np
import pytest

from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.readers.nvm import normalize_name, read_nvm, write_nvm

# the spec's literal Aachen-style camera line
AACHEN = "db/1045.jpg 1084.59 -0.0305504 -0.212047 0.12058 0.969311 738.038 -6.17486 -41.8371 0.0810989 0"
R1 = "./overcast-reference/rear/1417176458999821.png 400 1 0 0 0 1 2 3 0 0"
R2 = "./overcast-reference/left/1417176458999821.png 400 0.7071068 0 0 0.7071068 4 5 6 0 0"
POINTS = [
    "1.0 2.0 3.0 255 0 0 2 0 0 10.5 -3.25 1 7 0.5 0.5",
    "4.0 5.0 6.0 0 255 0 1 1 3 1 1",
    "7.0 8.0 9.0 0 0 255 2 0 1 2 2 2 0 3 3",
]


def nvm_text(cameras=(R1, R2, AACHEN), points=POINTS, tail="\n0\n"):
    return (
        "NVM_V3\n\n"
        + f"{len(cameras)}\n"
        + "\n".join(cameras)
        + f"\n\n{len(points)}\n"
        + "\n".join(points)
        + "\n"
        + tail
    )


@pytest.fixture
def nvm(tmp_path):
    def make(text, name="all.nvm"):
        p = tmp_path / name
        p.write_text(text)
        return p

    return make


def test_names_are_normalised():
    assert normalize_name("./overcast-reference/rear/1.png") == "overcast-reference/rear/1.jpg"
    assert normalize_name("db/1045.jpg") == "db/1045.jpg"
    assert normalize_name(".\\a\\b.PNG") == "a/b.jpg"


def test_cameras_and_points(nvm):
    m = read_nvm(nvm(nvm_text()), keep_xyz=True)
    assert [c.name for c in m.cameras] == [
        "overcast-reference/rear/1417176458999821.jpg",
        "overcast-reference/left/1417176458999821.jpg",
        "db/1045.jpg",
    ]
    assert m.cameras[0].raw_name == R1.split()[0]
    # identity rotation, centre (1, 2, 3): t = -c
    np.testing.assert_allclose(m.cameras[0].pose.t, [-1, -2, -3])
    # 90 degrees about z, centre (4, 5, 6)
    np.testing.assert_allclose(m.cameras[1].pose.center, [4, 5, 6], atol=1e-6)
    np.testing.assert_allclose(m.cameras[1].pose.t, [5, -4, -6], atol=1e-5)
    aachen = m.cameras[2]
    assert aachen.focal == pytest.approx(1084.59) and aachen.k1 == pytest.approx(0.0810989)
    np.testing.assert_allclose(aachen.pose.center, [738.038, -6.17486, -41.8371], atol=1e-6)
    # point 0 seen by images 0 and 1, point 1 by image 1, point 2 by images 0 and 2
    assert m.points == [frozenset({0, 2}), frozenset({0, 1}), frozenset({2})]
    assert m.n_points == 3 and m.notes == []
    np.testing.assert_allclose(m.xyz[2], [7, 8, 9])
    assert m.points_by_name()["db/1045.jpg"] == {2}


def test_cameras_only(nvm):
    m = read_nvm(nvm(nvm_text()), with_points=False)
    assert len(m.cameras) == 3 and m.n_points == 0 and all(not p for p in m.points)


def test_several_models_read_the_first_and_say_so(nvm):
    second = "1\n" + R1 + "\n\n0\n\n0\n\n1\nmodel.ply\n"
    m = read_nvm(nvm(nvm_text(tail="\n" + second)))
    assert len(m.cameras) == 3 and len(m.points) == 3
    assert any("more than one model" in n for n in m.notes)
    # a `0` end marker followed by a PLY section is a single model
    m = read_nvm(nvm(nvm_text(tail="\n0\n\n1\nall.ply\n")))
    assert m.notes == []
    # no end marker at all is fine too
    assert read_nvm(nvm(nvm_text(tail=""))).notes == []


@pytest.mark.parametrize(
    "text,line,problem",
    [
        ("", None, "empty file"),
        ("\n\n", None, "empty file"),
        ("NVM_V2\n", 1, "not an NVM_V3 file"),
        ("NVM_V3\n\n", 2, "file ends early: expected the camera count"),
        ("NVM_V3\n\nthree\n", 3, "expected the camera count (an integer)"),
        ("NVM_V3\n\n2\n" + R1 + "\n", 4, "camera line 2 of 2"),
        ("NVM_V3\n\n1\n" + R1 + " extra\n", 4, "needs 11 tokens"),
        ("NVM_V3\n\n1\n" + R1.replace(" 400 ", " 4x0 ") + "\n", 4, "bad number '4x0'"),
        ("NVM_V3\n\n1\n" + R1.replace(" 1 0 0 0 ", " 0 0 0 0 ") + "\n", 4, "quaternion is zero"),
        ("NVM_V3\n\n1\n" + R1.replace(" 1 0 0 0 ", " 2 0 0 0 ") + "\n", 4, "camera quaternion (qw,qx,qy,qz)"),
        ("NVM_V3\n\n1\n" + R1 + "\n\n", 5, "expected the point count"),
        ("NVM_V3\n\n1\n" + R1 + "\n\n2\n1 2 3 0 0 0 0\n", 7, "point line 2 of 2"),
        ("NVM_V3\n\n1\n" + R1 + "\n\n1\n1 2 3 0 0 0 1 0 0 1\n", 7, "needs 11 tokens, got 10"),
        ("NVM_V3\n\n1\n" + R1 + "\n\n1\n1 2 3 0 0 0 1 5 0 1 1\n", 7, "has 1 cameras"),
        ("NVM_V3\n\n1\n" + R1 + "\n\n1\n1 2 3 0 0 0 x 0 0 1 1\n", 7, "bad observation count"),
        ("NVM_V3\n\n1\n" + R1 + "\n\n1\n1 2 3\n", 7, "at least 7 tokens"),
    ],
)
def test_malformed_files_name_file_and_line(nvm, text, line, problem):
    p = nvm(text)
    with pytest.raises(FormatError) as e:
        read_nvm(p)
    assert e.value.line == line and problem in str(e.value)
    assert str(e.value).startswith(f"{p}:{line}:" if line else f"{p}:")


def test_truncated_real_sized_file(nvm, tmp_path):
    full = nvm_text()
    p = nvm(full[: full.index(POINTS[2]) + 30])  # cut inside the last point line
    with pytest.raises(FormatError, match="needs 15 tokens"):
        read_nvm(p)


def test_missing_file(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        read_nvm(tmp_path / "none.nvm")


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    cams = [
        (f"./overcast-reference/rear/{i:016d}.png", 62.5, Pose(rng.normal(size=4), rng.normal(size=3)))
        for i in range(4)
    ]
    P = rng.normal(size=(5, 3))
    obs = [[(0, 1.0, 2.0), (3, -1.0, 0.5)], [(1, 0, 0)], [], [(2, 3, 3), (1, 0, 0)], [(0, 0, 0)]]
    write_nvm(tmp_path / "m.nvm", cams, P, np.zeros((5, 3), np.uint8), obs)
    m = read_nvm(tmp_path / "m.nvm", keep_xyz=True)
    for (_, _, pose), c in zip(cams, m.cameras, strict=True):
        np.testing.assert_allclose(c.pose.R, pose.R, atol=1e-9)
        np.testing.assert_allclose(c.pose.center, pose.center, atol=1e-6)
    assert m.points == [frozenset({0, 4}), frozenset({1, 3}), frozenset({3}), frozenset({0})]
    np.testing.assert_allclose(m.xyz, P, atol=1e-6)
