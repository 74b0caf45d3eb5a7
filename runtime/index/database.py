"""The database a build describes: records from any reader, which can be indexed, file fingerprints."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.conditions import REFERENCE_CONDITION
from ..core.errors import FormatError, NightlocError
from ..core.records import Dataset, ImageRecord
from ..readers import detect_kind, open_dataset
from ..readers.folder import POSES_CSV


# -- datasets --------------------------------------------------------------------------
def load_database(
    dataset: str | os.PathLike | Dataset | Sequence[ImageRecord],
    condition: str | None = None,
    missing: str = "error",
) -> tuple[str, list[ImageRecord]]:
    """(dataset label, database records); ``condition`` overrides every record's condition;
    ``missing="skip"`` leaves out images that a dataset's lists name but that do not exist."""
    if isinstance(dataset, Dataset):
        label, recs = str(dataset.root), list(dataset.database)
    elif isinstance(dataset, (str, os.PathLike)):
        path = Path(dataset)
        if not path.exists():
            raise FormatError(path, "dataset not found")
        label, recs = str(path), list(open_dataset(path, missing=missing).database)
    else:
        label, recs = "<records>", list(dataset)
    if condition is not None:
        recs = [_with_condition(r, condition) for r in recs]
    if not recs:
        raise NightlocError(f"{label}: the dataset has no database images")
    return label, recs


def plain_folder_note(dataset: object, condition: str | None) -> str | None:
    """The note that a plain folder (no poses.csv, no ``condition``) is taken as the reference."""
    if condition is not None or not isinstance(dataset, (str, os.PathLike)):
        return None
    path = Path(dataset)
    try:
        kind = detect_kind(path)
    except FormatError:
        return None
    if kind != "folder" or (path / POSES_CSV).is_file():
        return None
    return (
        f"note: {path} is a plain folder of images (no poses.csv): every image is taken as condition "
        f"{REFERENCE_CONDITION!r}, without pose (pass --condition to choose another)"
    )


def _with_condition(r: ImageRecord, condition: str) -> ImageRecord:
    return dataclasses.replace(r, condition=condition)


def name_problem(name: str) -> str | None:
    """Why a database image's name cannot be indexed (whitespace: hloc's pairs file and the
    space-separated result files cannot hold it), or None."""
    if not name or any(c.isspace() for c in name):
        return (
            f"its name {name!r} is empty or has whitespace, which hloc's pairs and the result files "
            "cannot hold (rename the file)"
        )
    return None


def indexable(recs: list[ImageRecord], strict: bool) -> tuple[list[ImageRecord], list[tuple[str, str]]]:
    """(records whose name can be indexed, [(path, why)] of the others); ``strict``: an error."""
    keep, skipped = [], []
    for r in recs:
        why = name_problem(r.name)
        if why is None:
            keep.append(r)
        elif strict:
            raise NightlocError(f"{r.path}: {why} (--strict)")
        else:
            skipped.append((str(r.path), f"{r.path}: {why}"))
    return keep, skipped


#: bytes read at the start, middle and end of an image for its resume fingerprint
SAMPLE_BYTES = 4096


def sample_digest(path: str | os.PathLike) -> int:
    """A cheap 64-bit fingerprint of a file's bytes: blake2b of :data:`SAMPLE_BYTES` at its
    start, middle and end (the whole file up to 12 KiB). It tells a replaced image of the same
    size and mtime; a change that touches none of the three windows goes unseen."""
    h = hashlib.blake2b(digest_size=8)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        for at in sorted({0, max(0, (size - SAMPLE_BYTES) // 2), max(0, size - SAMPLE_BYTES)}):
            f.seek(at)
            h.update(f.read(SAMPLE_BYTES))
    return int.from_bytes(h.digest(), "little", signed=True)


def file_stats(recs: Sequence[ImageRecord], lo: int, hi: int) -> np.ndarray:
    """``(hi - lo, 3)`` int64 (size, mtime_ns, :func:`sample_digest`) of records ``lo:hi``'s
    files (-1: unreadable), stored in each shard: a resumed shard must still describe the same
    files (one of an older build, without the digest, is described again)."""
    out = np.full((hi - lo, 3), -1, dtype=np.int64)
    for k in range(lo, hi):
        try:
            st = os.stat(recs[k].path)
            out[k - lo] = (st.st_size, st.st_mtime_ns, sample_digest(recs[k].path))
        except (OSError, ValueError):
            continue
    return out
