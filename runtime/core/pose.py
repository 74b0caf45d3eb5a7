"""6-DoF camera poses (world-to-camera ``X_c = R X_w + t``) and the benchmark's errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: (metres, degrees) thresholds of the long-term localization benchmark.
THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
#: how far from 1 the norm of a quaternion read from a user file may be (text rounding)
UNIT_TOLERANCE = 1e-3


def quaternion_problem(q: list[float] | np.ndarray, tol: float = UNIT_TOLERANCE) -> str | None:
    """Why ``q`` (w, x, y, z) read from a file is not a unit quaternion, or None when it is.

    :class:`Pose` normalises whatever it is given (internal constructions rely on that);
    readers of user files call this first so that ``(2, 0, 0, 0)`` is an error, not a rotation.
    """
    v = np.asarray(q, dtype=np.float64).reshape(-1)
    if v.shape != (4,) or not np.all(np.isfinite(v)):
        return f"quaternion {v.tolist()} is not 4 finite numbers"
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return "quaternion has zero norm"
    if abs(n - 1.0) > tol:
        return f"quaternion (qw,qx,qy,qz) = {v.tolist()} has norm {n:.6g}, not 1 (tolerance {tol:g})"
    return None


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has zero or non-finite norm")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion with w >= 0 of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


@dataclass(frozen=True)
class Pose:
    """World-to-camera pose: unit quaternion ``q`` (w, x, y, z) and translation ``t``."""

    q: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=np.float64).reshape(4)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        n = np.linalg.norm(q)
        if not np.all(np.isfinite(q)) or not np.all(np.isfinite(t)) or n < 1e-12:
            raise ValueError(f"invalid pose q={q.tolist()} t={t.tolist()}")
        object.__setattr__(self, "q", q / n)
        object.__setattr__(self, "t", t)

    @property
    def R(self) -> np.ndarray:
        return quat_to_rot(self.q)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``c = -R^T t``."""
        return -self.R.T @ self.t

    @classmethod
    def from_Rt(cls, R: np.ndarray, t: np.ndarray) -> Pose:
        return cls(rot_to_quat(R), t)

    @classmethod
    def from_center(cls, q: np.ndarray, c: np.ndarray) -> Pose:
        """From the world-to-camera rotation and the camera centre (NVM, CMU style)."""
        return cls(q, -quat_to_rot(q) @ np.asarray(c, dtype=np.float64))

    @classmethod
    def from_world_to_cam(cls, T: np.ndarray) -> Pose:
        T = np.asarray(T, dtype=np.float64).reshape(4, 4)
        return cls.from_Rt(_orthonormal(T[:3, :3]), T[:3, 3])

    @classmethod
    def from_cam_to_world(cls, T: np.ndarray) -> Pose:
        """From a camera-to-world ``[R_wc c; 0 1]`` (robotcar_v2_train.txt)."""
        T = np.asarray(T, dtype=np.float64).reshape(4, 4)
        R = _orthonormal(T[:3, :3]).T
        return cls.from_Rt(R, -R @ T[:3, 3])

    def world_to_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def cam_to_world(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = self.center
        return T

    def to_list(self) -> list[float]:
        """``[qw, qx, qy, qz, tx, ty, tz]``."""
        return [*map(float, self.q), *map(float, self.t)]

    @classmethod
    def from_list(cls, v: list[float]) -> Pose:
        return cls(np.asarray(v[:4]), np.asarray(v[4:7]))


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """Closest rotation to ``R`` (tolerates the rounding of text files)."""
    u, _, vt = np.linalg.svd(R)
    Rn = u @ vt
    if np.linalg.det(Rn) < 0:
        raise ValueError("matrix is a reflection, not a rotation")
    return Rn


def position_error(est: Pose, gt: Pose) -> float:
    """Distance between camera centres in metres."""
    return float(np.linalg.norm(est.center - gt.center))


def rotation_error(est: Pose, gt: Pose) -> float:
    """Angle of ``R_gt^T R_est`` in degrees."""
    cos = (np.trace(gt.R.T @ est.R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_errors(est: Pose, gt: Pose) -> tuple[float, float]:
    """(position error in m, rotation error in deg)."""
    return position_error(est, gt), rotation_error(est, gt)


def localized(dt: float, dr: float, threshold: tuple[float, float]) -> bool:
    """Whether errors fall within a (metres, degrees) threshold."""
    return dt <= threshold[0] and dr <= threshold[1]


def average_poses(poses: list[Pose], weights: list[float] | None = None) -> Pose:
    """Weighted mean pose: centres averaged, rotations by the quaternion eigen-method."""
    if not poses:
        raise ValueError("no poses to average")
    w = np.ones(len(poses)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = np.clip(w, 0, None)
    w = w / w.sum() if w.sum() > 0 else np.full(len(poses), 1.0 / len(poses))
    Q = np.stack([p.q for p in poses])
    M = (Q * w[:, None]).T @ Q
    q = np.linalg.eigh(M)[1][:, -1]
    q = q if q[0] >= 0 else -q  # the eigenvector's sign is arbitrary: w >= 0 as in rot_to_quat
    c = (np.stack([p.center for p in poses]) * w[:, None]).sum(0)
    return Pose.from_center(q, c)
