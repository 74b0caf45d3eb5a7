"""Pose maths against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nightloc.runtime.core.pose import (
    THRESHOLDS,
    Pose,
    average_poses,
    localized,
    pose_errors,
    position_error,
    quat_to_rot,
    quaternion_problem,
    rot_to_quat,
    rotation_error,
)

S = math.sqrt(0.5)


def test_quaternion_of_90_degrees_about_each_axis():
    # q = (cos 45, sin 45 * axis)
    Rz = quat_to_rot([S, 0, 0, S])
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    Rx = quat_to_rot([S, S, 0, 0])
    np.testing.assert_allclose(Rx, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    Ry = quat_to_rot([S, 0, S, 0])
    np.testing.assert_allclose(Ry, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    # 180 degrees about x: the trace<0 branch of rot_to_quat
    np.testing.assert_allclose(rot_to_quat(np.diag([1.0, -1, -1])), [0, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rot_to_quat(np.diag([-1.0, 1, -1])), [0, 0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rot_to_quat(np.diag([-1.0, -1, 1])), [0, 0, 0, 1], atol=1e-12)


def test_quaternion_is_normalised_and_w_positive():
    q = rot_to_quat(quat_to_rot([-2, 0, 0, -2]))  # same rotation as (S, 0, 0, S)
    np.testing.assert_allclose(q, [S, 0, 0, S], atol=1e-12)
    with pytest.raises(ValueError):
        quat_to_rot([0, 0, 0, 0])


def test_random_rotation_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(rot_to_quat(quat_to_rot(q)), q, atol=1e-9)


def test_center_versus_translation():
    # camera rotated 90 deg about z, centre at (1, 2, 3): t = -R c
    p = Pose.from_center([S, 0, 0, S], [1, 2, 3])
    np.testing.assert_allclose(p.t, [2, -1, -3], atol=1e-12)  # -R c = -(-2, 1, 3)
    np.testing.assert_allclose(p.center, [1, 2, 3], atol=1e-12)
    # a world point at the centre maps to the camera origin
    np.testing.assert_allclose(p.R @ np.array([1, 2, 3.0]) + p.t, 0, atol=1e-12)


def test_cam_to_world_round_trip_and_matrix_forms():
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    p = Pose(q, rng.normal(size=3))
    Twc = p.cam_to_world()
    np.testing.assert_allclose(Twc @ p.world_to_cam(), np.eye(4), atol=1e-12)
    back = Pose.from_cam_to_world(Twc)
    np.testing.assert_allclose(back.R, p.R, atol=1e-12)
    np.testing.assert_allclose(back.t, p.t, atol=1e-12)
    again = Pose.from_world_to_cam(p.world_to_cam())
    np.testing.assert_allclose(again.R, p.R, atol=1e-12)
    np.testing.assert_allclose(again.t, p.t, atol=1e-12)
    np.testing.assert_allclose(again.world_to_cam(), p.world_to_cam(), atol=1e-12)
    assert Pose.from_list(p.to_list()).to_list() == pytest.approx(p.to_list())


def test_train_file_example_line():
    # spec: `night/rear/1418235223450115.jpg 1 0 0 10.0 0 1 0 -5.0 0 0 1 2.0 0 0 0 1`
    T = np.array([1, 0, 0, 10.0, 0, 1, 0, -5.0, 0, 0, 1, 2.0, 0, 0, 0, 1]).reshape(4, 4)
    p = Pose.from_cam_to_world(T)
    np.testing.assert_allclose(p.q, [1, 0, 0, 0])
    np.testing.assert_allclose(p.center, [10, -5, 2])
    np.testing.assert_allclose(p.t, [-10, 5, -2])


def test_errors_compare_centres_not_translations():
    a = Pose.from_center([1, 0, 0, 0], [0, 0, 0])
    b = Pose.from_center([S, 0, 0, S], [3, 4, 0])
    assert position_error(a, b) == pytest.approx(5.0)
    assert rotation_error(a, b) == pytest.approx(90.0)
    # same centre, different rotation: t differs but the position error is zero
    c = Pose.from_center([S, 0, 0, S], [0, 0, 0] + np.array([1.0, 1, 1]))
    d = Pose.from_center([1, 0, 0, 0], [1, 1, 1])
    assert np.linalg.norm(c.t - d.t) > 1 and position_error(c, d) == pytest.approx(0, abs=1e-12)


def test_rotation_error_equals_quaternion_formula():
    rng = np.random.default_rng(2)
    for _ in range(50):
        q1, q2 = rng.normal(size=4), rng.normal(size=4)
        p1, p2 = Pose(q1, [0, 0, 0]), Pose(q2, [0, 0, 0])
        expect = math.degrees(2 * math.acos(min(1.0, abs(float(p1.q @ p2.q)))))
        assert rotation_error(p1, p2) == pytest.approx(expect, abs=1e-5)


def test_thresholds_and_localized():
    assert THRESHOLDS == ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
    gt = Pose.from_center([1, 0, 0, 0], [0, 0, 0])
    est = Pose.from_center(
        rot_to_quat(quat_to_rot([math.cos(math.radians(1.5)), 0, 0, math.sin(math.radians(1.5))])),
        [0.3, 0, 0],
    )
    dt, dr = pose_errors(est, gt)
    assert dt == pytest.approx(0.3) and dr == pytest.approx(3.0)
    assert [localized(dt, dr, th) for th in THRESHOLDS] == [False, True, True]


def test_invalid_pose():
    with pytest.raises(ValueError):
        Pose([0, 0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError):
        Pose([1, 0, 0, 0], [np.nan, 0, 0])


def test_average_poses():
    a = Pose.from_center([1, 0, 0, 0], [0, 0, 0])
    b = Pose.from_center([S, 0, 0, S], [2, 0, 0])
    m = average_poses([a, b])
    np.testing.assert_allclose(m.center, [1, 0, 0], atol=1e-12)
    assert rotation_error(m, a) == pytest.approx(45.0, abs=1e-6)
    w = average_poses([a, b], [1.0, 0.0])
    assert position_error(w, a) == pytest.approx(0, abs=1e-12)
    with pytest.raises(ValueError):
        average_poses([])


def test_quaternions_from_files_must_be_unit():
    assert quaternion_problem([1, 0, 0, 0]) is None
    assert quaternion_problem([S, 0, 0, S + 4e-4]) is None  # text rounding is tolerated
    assert "norm 2, not 1" in quaternion_problem([2, 0, 0, 0])
    assert "norm 1.002" in quaternion_problem([1.002, 0, 0, 0])
    assert "zero norm" in quaternion_problem([0, 0, 0, 0])
    assert "not 4 finite numbers" in quaternion_problem([1, 0, float("nan"), 0])
    # internal constructions still normalise: rotation matrices and averaged poses
    np.testing.assert_allclose(Pose([2, 0, 0, 0], [0, 0, 0]).q, [1, 0, 0, 0])
    assert quaternion_problem(Pose.from_Rt(quat_to_rot([S, 0, 0, S]), [0, 0, 0]).q) is None


def test_average_pose_quaternion_has_w_positive():
    a = Pose.from_center([np.cos(1.2), 0, np.sin(1.2), 0], [0, 0, 0])
    b = Pose.from_center([np.cos(1.3), 0, np.sin(1.3), 0], [1, 0, 0])
    m = average_poses([a, b])
    assert m.q[0] >= 0 and rotation_error(m, a) == pytest.approx(rotation_error(m, b), abs=1e-9)
