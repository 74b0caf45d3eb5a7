"""Place-aligned image sets: no poses, a place id per image, correct within a frame tolerance.

* **Nordland style**: condition folders holding the same file names (``summer/images-00010.png``,
  ``winter/images-00010.png``): same name = same place; the place id is the index of the name
  in sorted order over all folders. ``db`` / ``query`` name the database folder and the query
  folder(s) (default: ``summer`` / ``winter`` when present, else the first folder in sorted order
  is the database and the others are queries). ``places=(start, stop)`` keeps places
  ``start <= id < stop`` (for disjoint train / test ranges). Default tolerance: 1 frame.
* **SPED style**: ``query/NNNN.png``, ``ref/NNNN.png`` and ``ground_truth.csv`` (``query,ref[,note]``);
  also ``query/`` + ``db/`` + ``pairs.csv`` (``query,db``) like ../shared/data/robotcar-night-demo.
  A pair's place id is the number in the ref file name (indices may have gaps: SPED lacks 115);
  references without a pair keep their own number; queries without a pair are left out (logged).
  Without ``ground_truth.csv`` query and ref files of the same name are paired. Tolerance 0.

Conditions are the folder names (``summer``, ``winter``, ``ref``, ``query``) unless
``db_condition`` / ``query_condition`` say otherwise (map them onto bins for condition
branches, e.g. ``query_condition="night"``).
"""

from __future__ import annotations

import csv
import logging
import os
from pathlib import Path

from ..core.errors import FormatError
from ..core.records import Dataset, ImageRecord
from ..imaging.images import IMAGE_SUFFIXES

log = logging.getLogger(__name__)

SPED_GT = "ground_truth.csv"
SPED_NIGHT_PAIRS = "night_pairs_visual.csv"
#: ``night_pairs_visual.csv`` categories -> (query side is night, ref side is night)
SPED_NIGHT_SIDES: dict[str, tuple[bool, bool]] = {
    "query_night_ref_day": (True, False),
    "query_day_ref_night": (False, True),
    "both_night": (True, True),
}


def _images_in(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _image_dirs(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and _images_in(p))


def is_nordland(root: str | os.PathLike) -> bool:
    """At least two image folders sharing file names, and no loose images."""
    root = Path(root)
    if not root.is_dir() or _images_in(root):
        return False
    dirs = _image_dirs(root)
    if len(dirs) < 2:
        return False
    a, b = set(_images_in(dirs[0])), set(_images_in(dirs[1]))
    return len(a & b) >= 0.5 * min(len(a), len(b))


def is_sped(root: str | os.PathLike) -> bool:
    root = Path(root)
    return (root / "query").is_dir() and ((root / "ref").is_dir() or (root / "db").is_dir())


def load_nordland(
    root: str | os.PathLike,
    db: str | None = None,
    query: str | list[str] | None = None,
    place_tolerance: int = 1,
    places: tuple[int, int] | None = None,
    db_condition: str | None = None,
    query_condition: str | None = None,
) -> Dataset:
    """Read a Nordland-style set (see the module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise FormatError(root, "folder not found")
    dirs = {d.name: d for d in _image_dirs(root)}
    if len(dirs) < 2:
        raise FormatError(root, f"expected two or more condition folders of images, found {sorted(dirs)}")
    if db is None:
        db = "summer" if "summer" in dirs else sorted(dirs)[0]
    if query is None:
        query = ["winter"] if "winter" in dirs and db != "winter" else [d for d in sorted(dirs) if d != db]
    qnames = [query] if isinstance(query, str) else list(query)
    for d in [db, *qnames]:
        if d not in dirs:
            raise FormatError(root / d, f"no such image folder; found {', '.join(sorted(dirs))}")
    if db in qnames:
        raise ValueError(f"folder {db!r} is both database and query")
    files = {d: _images_in(dirs[d]) for d in [db, *qnames]}
    order = sorted(set().union(*files.values()))
    place_of = {n: i for i, n in enumerate(order)}
    lo, hi = places if places is not None else (0, len(order))

    def recs(d: str, cond: str | None) -> list[ImageRecord]:
        return [
            ImageRecord(f"{d}/{n}", dirs[d] / n, cond or d, "", None, place_of[n])
            for n in files[d]
            if lo <= place_of[n] < hi
        ]

    database = recs(db, db_condition)
    queries = [r for q in qnames for r in recs(q, query_condition)]
    if not database or not queries:
        raise FormatError(root, f"no images in place range {lo}..{hi}")
    return Dataset(root.name, root, database, queries, place_tolerance=place_tolerance)


def load_sped(
    root: str | os.PathLike,
    place_tolerance: int = 0,
    db_condition: str = "ref",
    query_condition: str = "query",
) -> Dataset:
    """Read a SPED-style set (see the module docstring)."""
    root = Path(root)
    qdir, rdir = root / "query", root / "ref"
    if not rdir.is_dir():
        rdir = root / "db"
    if not (qdir.is_dir() and rdir.is_dir()):
        raise FormatError(root, "expected query/ and ref/ (or db/) folders (SPED layout)")
    qfiles, rfiles = set(_images_in(qdir)), set(_images_in(rdir))
    pairs: dict[str, str] = {}
    gt = next((root / n for n in (SPED_GT, "pairs.csv") if (root / n).is_file()), None)
    if gt is not None:
        pairs = _read_pairs(gt, qfiles, rfiles, rdir.name)
    else:
        pairs = {n: n for n in sorted(qfiles & rfiles)}
    ref_place: dict[str, int] = {}
    used: set[int] = set()
    for r in sorted(set(pairs.values())):
        ref_place[r] = _number(r, len(ref_place))
        used.add(ref_place[r])
    nxt = max(used, default=-1) + 1
    for r in sorted(rfiles - set(ref_place)):
        n = _number(r, None)
        if n is None or n in used:
            n, nxt = nxt, nxt + 1
        ref_place[r] = n
        used.add(n)
    database = [
        ImageRecord(f"{rdir.name}/{r}", rdir / r, db_condition, "", None, ref_place[r])
        for r in sorted(rfiles)
    ]
    queries = [
        ImageRecord(f"query/{q}", qdir / q, query_condition, "", None, ref_place[pairs[q]])
        for q in sorted(pairs)
    ]
    unpaired = len(qfiles - set(pairs))
    if unpaired:
        log.info("%s: %d query images without a ground-truth pair left out", root, unpaired)
    if not queries:
        raise FormatError(root, "no query/ref pairs")
    return Dataset(root.name, root, database, queries, place_tolerance=place_tolerance)


def _number(name: str, default: int | None) -> int | None:
    stem = Path(name).stem
    return int(stem) if stem.isdigit() else default


def _read_pairs(path: Path, qfiles: set[str], rfiles: set[str], rname: str) -> dict[str, str]:
    pairs: dict[str, str] = {}
    with open(path, encoding="utf-8-sig", newline="") as f:
        header = None
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            row = [c.strip() for c in next(csv.reader([line]))]
            if header is None:
                header = [c.lower() for c in row]
                rcol = "ref" if "ref" in header else "db"
                if "query" not in header or rcol not in header:
                    raise FormatError(path, "header must have 'query' and 'ref' (or 'db') columns", lineno)
                qi, ri = header.index("query"), header.index(rcol)
                continue
            if len(row) <= max(qi, ri):
                raise FormatError(path, f"expected at least {max(qi, ri) + 1} fields, got {len(row)}", lineno)
            q, r = row[qi].split("/")[-1], row[ri].split("/")[-1]
            for name, files, d in ((q, qfiles, "query"), (r, rfiles, rname)):
                if name not in files:
                    raise FormatError(path, f"{d}/{name} not found", lineno)
            if q in pairs:
                raise FormatError(path, f"query/{q} paired twice", lineno)
            pairs[q] = r
    if header is None:
        raise FormatError(path, "empty file (expected a header query,ref)")
    return pairs


def read_sped_night_pairs(root: str | os.PathLike) -> dict[int, str]:
    """``{index: category}`` from ``night_pairs_visual.csv`` (day<->night, night<->night pairs);
    categories are those of :data:`SPED_NIGHT_SIDES` (see :func:`sped_night_sides`)."""
    path = Path(root) / SPED_NIGHT_PAIRS
    out: dict[int, str] = {}
    if not path.is_file():
        return out
    with open(path, encoding="utf-8-sig", newline="") as f:
        for lineno, row in enumerate(csv.reader(f), 1):
            if lineno == 1 or not row:
                continue
            try:
                index, category = int(row[0]), row[1].strip()
            except (ValueError, IndexError):
                raise FormatError(path, "expected index,category[,confidence]", lineno) from None
            if category not in SPED_NIGHT_SIDES:
                known = ", ".join(SPED_NIGHT_SIDES)
                raise FormatError(path, f"unknown category {category!r} (expected one of {known})", lineno)
            out[index] = category
    return out


def sped_night_sides(category: str) -> tuple[bool, bool]:
    """(query side is night, ref side is night) of a ``night_pairs_visual.csv`` category;
    ``both_night`` pairs are night on both sides, an unlabelled pair (``""``) on neither."""
    return SPED_NIGHT_SIDES.get(category, (False, False))


def sped_day_night(category: str) -> bool:
    """True for a day<->night pair (one side night, the other day)."""
    q, r = sped_night_sides(category)
    return q != r
