"""Streaming reader (and a small writer) for VisualSfM ``NVM_V3`` models.

Format (``../shared/specs/datasets.md``)::

    NVM_V3
    <blank>
    N                                   camera count
    name focal qw qx qy qz cx cy cz k1 0   N lines; q world->camera, c the camera centre
    <blank>
    M                                   point count
    X Y Z R G B n  img feat x y  ...    M lines; n (image, feature, x, y) observations

A file may hold several models; the model list ends with a ``0`` line, followed by a PLY
section. Only the first model is read; when more follow, :attr:`NvmModel.notes` says so.
Camera names such as ``./overcast-reference/rear/<ts>.png`` are normalised to the benchmark
names ``overcast-reference/rear/<ts>.jpg`` (``./`` stripped, ``.png`` -> ``.jpg``).

The file is read line by line, so a model of millions of points never sits in memory as
text; per image only the set of point ids it sees is kept (what co-visibility needs).
"""

from __future__ import annotations

import logging
import math
import os
from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import FormatError
from ..core.io_utils import atomic_open
from ..core.pose import Pose, quaternion_problem

log = logging.getLogger(__name__)

CAMERA_TOKENS = 11


@dataclass(frozen=True)
class NvmCamera:
    """One camera of an NVM model."""

    #: normalised benchmark name (``condition/camera/<ts>.jpg``)
    name: str
    #: the name exactly as written in the file
    raw_name: str
    focal: float
    pose: Pose
    k1: float = 0.0


@dataclass
class NvmModel:
    """The first model of an NVM file: cameras and, per camera, the point ids it sees."""

    path: Path
    cameras: list[NvmCamera]
    #: ``points[i]`` = frozenset of point ids (0-based, file order) seen by ``cameras[i]``
    points: list[frozenset[int]]
    n_points: int
    #: (n_points, 3) float64 point coordinates when read with ``keep_xyz=True``
    xyz: np.ndarray | None = None
    #: remarks about the file (e.g. "3 models: read the first")
    notes: list[str] = field(default_factory=list)

    def points_by_name(self) -> dict[str, frozenset[int]]:
        return {c.name: p for c, p in zip(self.cameras, self.points, strict=True)}

    def camera_by_name(self) -> dict[str, NvmCamera]:
        return {c.name: c for c in self.cameras}


def normalize_name(name: str) -> str:
    """``./overcast-reference/rear/1.png`` -> ``overcast-reference/rear/1.jpg``."""
    name = name.replace("\\", "/")
    while name.startswith("./"):
        name = name[2:]
    if name.lower().endswith(".png"):
        name = name[:-4] + ".jpg"
    return name


class _Lines:
    """Non-blank lines of a text file with their 1-based line numbers."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.f = open(path, encoding="utf-8-sig", errors="replace")  # noqa: SIM115
        self.lineno = 0

    def __iter__(self) -> Iterator[tuple[int, list[str]]]:
        for line in self.f:
            self.lineno += 1
            toks = line.split()
            if toks:
                yield self.lineno, toks

    def close(self) -> None:
        self.f.close()


def _next(it: Iterator[tuple[int, list[str]]], lines: _Lines, what: str) -> tuple[int, list[str]]:
    try:
        return next(it)
    except StopIteration:
        raise FormatError(lines.path, f"file ends early: expected {what}", lines.lineno) from None


def _count(toks: list[str], path: Path, lineno: int, what: str) -> int:
    if len(toks) != 1:
        raise FormatError(path, f"expected the {what} (one integer), got {len(toks)} tokens", lineno)
    try:
        n = int(toks[0])
    except ValueError:
        raise FormatError(path, f"expected the {what} (an integer), got {toks[0]!r}", lineno) from None
    if n < 0:
        raise FormatError(path, f"negative {what} {n}", lineno)
    return n


def _floats(toks: Sequence[str], path: Path, lineno: int, what: str) -> list[float]:
    try:
        v = [float(x) for x in toks]
    except ValueError:
        bad = next(x for x in toks if not _is_float(x))
        raise FormatError(path, f"bad number {bad!r} in {what}", lineno) from None
    if not all(math.isfinite(x) for x in v):
        raise FormatError(path, f"non-finite number in {what}", lineno)
    return v


def _is_float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


def read_nvm(path: str | os.PathLike, with_points: bool = True, keep_xyz: bool = False) -> NvmModel:
    """Read the first model of an NVM_V3 file (streaming).

    ``with_points=False`` stops after the cameras (fast; ``points`` are then empty sets).
    Raises :class:`FormatError` naming the file and line on malformed input.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "NVM file not found")
    lines = _Lines(path)
    try:
        return _read(lines, with_points, keep_xyz)
    finally:
        lines.close()


def _read(lines: _Lines, with_points: bool, keep_xyz: bool) -> NvmModel:
    path = lines.path
    it = iter(lines)
    try:
        lineno, toks = next(it)
    except StopIteration:
        raise FormatError(path, "empty file (expected an NVM_V3 header)") from None
    if toks[0] != "NVM_V3":
        raise FormatError(path, f"not an NVM_V3 file (first line starts with {toks[0]!r})", lineno)
    notes: list[str] = []
    if len(toks) > 1:
        notes.append(f"header options {' '.join(toks[1:])!r} ignored")

    lineno, toks = _next(it, lines, "the camera count")
    n_cams = _count(toks, path, lineno, "camera count")
    cameras: list[NvmCamera] = []
    for i in range(n_cams):
        lineno, toks = _next(it, lines, f"camera line {i + 1} of {n_cams}")
        if len(toks) != CAMERA_TOKENS:
            raise FormatError(
                path,
                f"camera line needs {CAMERA_TOKENS} tokens (name focal qw qx qy qz cx cy cz k1 0), "
                f"got {len(toks)}",
                lineno,
            )
        v = _floats(toks[1:], path, lineno, "camera line")
        q = np.asarray(v[1:5])
        if np.linalg.norm(q) < 1e-9:
            raise FormatError(path, "camera quaternion is zero", lineno)
        why = quaternion_problem(q)
        if why is not None:
            raise FormatError(path, f"camera {why}", lineno)
        pose = Pose.from_center(q, np.asarray(v[5:8]))
        cameras.append(NvmCamera(normalize_name(toks[0]), toks[0], v[0], pose, v[8]))

    if not with_points:
        return NvmModel(path, cameras, [frozenset()] * n_cams, 0, None, notes)

    lineno, toks = _next(it, lines, "the point count")
    n_pts = _count(toks, path, lineno, "point count")
    obs_img = array("q")  # image index of every observation, in file order
    obs_count = array("q")  # observations per point
    point_line = array("q")  # line number of every point, for error messages
    xyz = np.empty((n_pts, 3)) if keep_xyz else None
    for pid in range(n_pts):
        lineno, toks = _next(it, lines, f"point line {pid + 1} of {n_pts}")
        if len(toks) < 7:
            raise FormatError(
                path, f"point line needs at least 7 tokens (X Y Z R G B n), got {len(toks)}", lineno
            )
        try:
            n_obs = int(toks[6])
        except ValueError:
            raise FormatError(path, f"bad observation count {toks[6]!r}", lineno) from None
        if len(toks) != 7 + 4 * n_obs:
            raise FormatError(
                path,
                f"point line with {n_obs} observations needs {7 + 4 * n_obs} tokens, got {len(toks)}",
                lineno,
            )
        if xyz is not None:
            xyz[pid] = _floats(toks[:3], path, lineno, "point coordinates")
        try:
            obs_img.extend(map(int, toks[7::4]))
        except ValueError:
            raise FormatError(path, "bad image index in point observations", lineno) from None
        obs_count.append(n_obs)
        point_line.append(lineno)
    imgs = np.frombuffer(obs_img, dtype=np.int64) if len(obs_img) else np.zeros(0, np.int64)
    pids = np.repeat(np.arange(n_pts), np.frombuffer(obs_count, dtype=np.int64)) if n_pts else imgs
    bad = np.flatnonzero((imgs < 0) | (imgs >= n_cams))
    if len(bad):
        raise FormatError(
            path,
            f"observation of image {imgs[bad[0]]}, but the model has {n_cams} cameras",
            point_line[int(pids[bad[0]])],
        )
    order = np.argsort(imgs, kind="stable")
    bounds = np.searchsorted(imgs[order], np.arange(n_cams + 1))
    sorted_pids = pids[order]
    points = [frozenset(sorted_pids[bounds[i] : bounds[i + 1]].tolist()) for i in range(n_cams)]

    # What follows the first model: nothing, a `0` end marker (+ PLY section), or more models.
    nxt = next(it, None)
    if nxt is not None and nxt[1] != ["0"]:
        lineno, toks = nxt
        if len(toks) == 1 and toks[0].isdigit():
            notes.append(f"line {lineno}: the file holds more than one model; read the first only")
        else:
            notes.append(f"line {lineno}: unexpected content after the first model; ignored")
    for n in notes:
        log.info("%s: %s", path, n)
    return NvmModel(path, cameras, points, n_pts, xyz, notes)


def write_nvm(
    path: str | os.PathLike,
    cameras: Sequence[tuple[str, float, Pose]],
    points: np.ndarray,
    colors: np.ndarray,
    observations: Sequence[Sequence[tuple[int, float, float]]],
) -> None:
    """Write one NVM_V3 model atomically (used by the synthetic world).

    ``cameras``: (raw name, focal, pose); ``points`` (M, 3); ``colors`` (M, 3) uint8;
    ``observations[j]``: (image index, x, y) of point j, x/y relative to the principal point.
    """
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(f"NVM_V3\n\n{len(cameras)}\n")
        for name, focal, pose in cameras:
            q, c = pose.q, pose.center
            f.write(
                f"{name} {focal:.6f} {q[0]:.12g} {q[1]:.12g} {q[2]:.12g} {q[3]:.12g} "
                f"{c[0]:.9g} {c[1]:.9g} {c[2]:.9g} 0 0\n"
            )
        f.write(f"\n{len(points)}\n")
        for j, (p, col, obs) in enumerate(zip(points, colors, observations, strict=True)):
            parts = [f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {int(col[0])} {int(col[1])} {int(col[2])} {len(obs)}"]
            parts += [f"{im} {j} {x:.3f} {y:.3f}" for im, x, y in obs]
            f.write(" ".join(parts) + "\n")
        f.write("\n0\n")
