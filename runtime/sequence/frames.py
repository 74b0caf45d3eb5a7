"""Query images as time-ordered sequences (and, for a camera rig, as vehicle observations).

Order: the timestamps that the names carry (RobotCar Seasons ``<ts>.jpg`` and Extended CMU
Seasons ``..._<ts>us.jpg``, in microseconds), else the order of the list file that named the
images, else natural name order (``Image2`` before ``Image10``). A sequence is one folder
(``night/rear``: a change of folder or camera starts another) and breaks where two frames are
more than ``max_gap`` seconds apart.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import PurePosixPath

from ..core.errors import NightlocError

_TS = re.compile(r"(\d{10,19})(?:us)?$")
#: seconds per unit by the number of digits of a timestamp
_UNITS = {10: 1.0, 13: 1e-3, 16: 1e-6, 19: 1e-9}
_DIGITS = re.compile(r"(\d+)")


def timestamp(name: str) -> float | None:
    """Seconds of the timestamp a file name carries (10/13/16/19 digits: s/ms/us/ns), or None."""
    m = _TS.search(PurePosixPath(name).stem)
    if m is None or len(m.group(1)) not in _UNITS:
        return None
    return int(m.group(1)) * _UNITS[len(m.group(1))]


def natural_key(name: str) -> tuple:
    """Sort key that orders the numbers inside names by value."""
    return tuple(int(p) if p.isdigit() else p for p in _DIGITS.split(name))


@dataclass(frozen=True)
class Frame:
    """One query (``index`` into the caller's list) at its place in a sequence."""

    index: int
    name: str
    #: seconds, when the name carries a timestamp
    time: float | None
    #: the camera of a rig (the folder above the image), "" without a rig
    camera: str = ""


@dataclass
class FrameSequence:
    """Frames of one folder (one camera, or a whole rig) in time order."""

    id: str
    frames: list[Frame]
    #: how the order was decided: "timestamps", "list order" or "name order"
    order: str
    #: rig: frames grouped by timestamp (one vehicle observation each); else one frame each
    groups: list[list[Frame]]


def split_sequences(
    names: Sequence[str],
    listed: bool = False,
    max_gap: float | None = None,
    rig: bool = False,
    cameras: Sequence[str] | None = None,
    vehicles: Sequence[str] | None = None,
) -> tuple[list[FrameSequence], list[str]]:
    """Sequences of the query names (see the module docstring) and notes for the log.

    ``listed``: the names came from a list file, in its order. ``rig``: the folder above each
    image is its camera, and the frames of one timestamp are one vehicle observation.
    ``cameras`` / ``vehicles``: each name's camera and the vehicle (one rig sequence) it belongs
    to, where the folders do not say (a bag's frames: the camera of the topic, the bag); an empty
    entry falls back to the folders. Duplicated timestamps within one camera are an error naming
    both images.
    """
    folders: dict[str, list[int]] = {}
    cams = [
        (cameras[i] if cameras and cameras[i] else PurePosixPath(n).parent.name) if rig else ""
        for i, n in enumerate(names)
    ]
    for i, n in enumerate(names):
        p = PurePosixPath(n)
        own = vehicles[i] if vehicles else ""
        if rig:
            key = own or str(p.parent.parent)
        else:
            key = f"{own}:{p.parent}" if own else str(p.parent)
        folders.setdefault(key, []).append(i)
    notes: list[str] = []
    out: list[FrameSequence] = []
    for folder, idx in folders.items():
        frames = [Frame(i, names[i], timestamp(names[i]), cams[i] if rig else "") for i in idx]
        label = folder if folder not in ("", ".") else "(top folder)"
        if all(f.time is not None for f in frames):
            _check_duplicates(frames, label)
            timed = sorted(frames, key=lambda f: (f.time, f.camera))
            if listed and [f.index for f in timed] != [f.index for f in frames]:
                notes.append(f"{label}: the list's order differs from the timestamps; ordered by timestamps")
            frames, order = timed, "timestamps"
        elif rig:
            raise NightlocError(
                f"{label}: --rig needs timestamped names (camera/<timestamp>.jpg) to know which images "
                f"were taken together; {next(f.name for f in frames if f.time is None)} has none"
            )
        elif listed:
            order = "list order"
        else:
            frames, order = sorted(frames, key=lambda f: natural_key(f.name)), "name order"
        for k, part in enumerate(_split_gaps(frames, max_gap)):
            sid = label if k == 0 else f"{label}#{k + 1}"
            out.append(FrameSequence(sid, part, order, _groups(part, rig)))
    return out, notes


def _check_duplicates(frames: list[Frame], label: str) -> None:
    seen: dict[tuple[str, float], str] = {}
    for f in frames:
        key = (f.camera, f.time)
        if key in seen:
            raise NightlocError(
                f"{label}: {seen[key]} and {f.name} carry the same timestamp (a sequence needs one frame "
                "per camera and time)"
            )
        seen[key] = f.name  # type: ignore[index]


def _split_gaps(frames: list[Frame], max_gap: float | None) -> list[list[Frame]]:
    parts: list[list[Frame]] = [[]]
    for f in frames:
        prev = parts[-1][-1] if parts[-1] else None
        if (
            prev is not None
            and max_gap is not None
            and f.time is not None
            and prev.time is not None
            and f.time - prev.time > max_gap
        ):
            parts.append([])
        parts[-1].append(f)
    return [p for p in parts if p]


def _groups(frames: list[Frame], rig: bool) -> list[list[Frame]]:
    if not rig:
        return [[f] for f in frames]
    groups: list[list[Frame]] = []
    for f in frames:
        if groups and groups[-1][0].time == f.time:
            groups[-1].append(f)
        else:
            groups.append([f])
    return groups
