"""The benchmark result file: one ``NAME qw qx qy qz tx ty tz`` line per query.

q is the world-to-camera unit quaternion (w first; read back, its norm must be 1 within 1e-3)
and t the translation (not the centre), as the online benchmark (RobotCar Seasons, Aachen,
CMU) expects. Names are written as given: the dataset's reader decides them
(:attr:`~nightloc.runtime.core.records.ImageRecord.submission_name`,
:func:`nightloc.runtime.readers.query_name`). The file is written atomically: it appears
whole or not at all.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

from .errors import FormatError
from .io_utils import atomic_open
from .pose import Pose, quaternion_problem


def format_line(name: str, pose: Pose) -> str:
    return " ".join([name, *(repr(float(v)) for v in pose.to_list())])


def write_results(path: str | os.PathLike, results: Mapping[str, Pose] | Iterable[tuple[str, Pose]]) -> int:
    """Write ``name -> Pose`` results atomically, names as given; returns the number of lines.

    A name with whitespace, or the same name twice, is a ValueError (nothing is written).
    """
    items = results.items() if isinstance(results, Mapping) else results
    lines: list[str] = []
    seen: set[str] = set()
    for name, pose in items:
        n = name
        if not n or any(c.isspace() for c in n):
            raise ValueError(f"result name {name!r} is empty or has whitespace")
        if n in seen:
            raise ValueError(f"result name {n!r} appears twice")
        if not isinstance(pose, Pose):
            raise ValueError(f"result for {name!r} is not a Pose ({type(pose).__name__})")
        seen.add(n)
        lines.append(format_line(n, pose))
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write("".join(line + "\n" for line in lines))
    return len(lines)


def read_pose_lines(
    path: str | os.PathLike, what: str = "result file"
) -> Iterator[tuple[str, list[float], int]]:
    """``(name, [qw qx qy qz a b c], line)`` of each ``name qw qx qy qz a b c`` line (the
    benchmark result file; Aachen's and CMU's pose lists have the same shape), checked: eight
    tokens, finite numbers, a unit quaternion, every name once; FormatError naming file and line."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, f"{what} not found")
    first: dict[str, int] = {}
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for i, line in enumerate(f, 1):
            toks = line.split()
            if not toks:
                continue
            if len(toks) != 8:
                raise FormatError(path, f"expected 'name qw qx qy qz tx ty tz', got {len(toks)} tokens", i)
            try:
                v = [float(x) for x in toks[1:]]
            except ValueError:
                raise FormatError(path, "bad number", i) from None
            if not all(math.isfinite(x) for x in v):
                raise FormatError(path, "non-finite number", i)
            if math.sqrt(sum(x * x for x in v[:4])) < 1e-9:
                raise FormatError(path, "quaternion is zero", i)
            why = quaternion_problem(v[:4])
            if why is not None:
                raise FormatError(path, why, i)
            if toks[0] in first:
                raise FormatError(path, f"{toks[0]} appears twice (first on line {first[toks[0]]})", i)
            first[toks[0]] = i
            yield toks[0], v, i


def read_results(path: str | os.PathLike) -> dict[str, Pose]:
    """Read a result file back; FormatError naming file and line on malformed lines.

    An empty file is a valid (empty) result set.
    """
    return {name: Pose.from_list(v) for name, v, _ in read_pose_lines(path)}
