"""The queries of a run: folders, globs and list files as image items, named as their dataset names them."""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from ..core.conditions import BinTable
from ..core.errors import FormatError, NightlocError, UnknownConditionError
from ..imaging.images import IMAGE_SUFFIXES, list_images
from ..readers import LAYOUT_LABEL, detect_kind, find_layout, query_name


# -- inputs ------------------------------------------------------------------------------
@dataclass(frozen=True)
class QueryItem:
    """A query image: where it is, its name, and the name the result file gives it
    (decided by the dataset's layout, see :func:`name_items`; default the name).

    A frame of a ROS bag has the bag as ``path`` and its ``topic/stamp`` as ``name``
    (:mod:`.bag_queries`; its pixels are streamed from the bag), and its rig camera as ``camera``."""

    path: Path
    name: str
    submission: str = ""
    #: ``list.txt:LINE`` when a list file named the image (for the messages)
    source: str = ""
    #: the camera of a rig, where the folder above the image does not name it (a bag's topic)
    camera: str = ""

    @property
    def where(self) -> str:
        """The image for messages: its path, or ``BAG:topic/stamp`` of a bag frame."""
        return f"{self.path}:{self.name}" if self.camera else str(self.path)

    @property
    def submission_name(self) -> str:
        return self.submission or self.name


def is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


def resolve_inputs(
    specs: Iterable[str | os.PathLike], root: str | os.PathLike | None = None
) -> list[QueryItem]:
    """Query images from folders (recursive), globs, list files (one path per line) or image files.

    Names are paths relative to the folder, the glob's fixed prefix, or as written in the
    list file (relative to ``root``, default the list file's folder).
    """
    items: list[QueryItem] = []
    for spec in specs:
        s = str(spec)
        p = Path(s)
        if p.is_dir():
            found = list_images(p)
            if not found:
                raise FormatError(p, "no images found in this folder")
            items += [QueryItem(f, f.relative_to(p).as_posix()) for f in found]
        elif p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
            items.append(QueryItem(p, p.name))
        elif p.is_file():
            items += _read_list(p, Path(root) if root else p.parent)
        elif is_glob(s):
            base = Path(*[c for c in _prefix(p.parts)]) if _prefix(p.parts) else Path(".")
            found = sorted(Path(f) for f in glob.glob(s, recursive=True) if Path(f).is_file())
            if not found:
                raise FormatError(s, "the glob matches no file")
            items += [QueryItem(f, _rel(f, base)) for f in found]
        else:
            raise FormatError(s, "not a folder, image, list file or glob that matches files")
    return items


def _prefix(parts: tuple[str, ...]) -> list[str]:
    out = []
    for c in parts:
        if is_glob(c):
            break
        out.append(c)
    return out


def _rel(f: Path, base: Path) -> str:
    try:
        return f.relative_to(base).as_posix()
    except ValueError:
        return f.as_posix()


def _read_list(path: Path, root: Path) -> list[QueryItem]:
    """A list file: one image path per line (``#`` comments and blank lines skipped).

    A path may hold spaces; anything after it (the camera columns of
    ``queries_with_intrinsics.txt``) is ignored, see :func:`list_line_path`.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark at the start is not a path
    except UnicodeDecodeError:
        raise FormatError(path, "not a text list of images (and not an image with a known suffix)") from None
    items = []
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = list_line_path(line)
        if tok is None:
            raise FormatError(path, f"{line.split()[0]!r} is not an image name", i)
        f = Path(tok) if Path(tok).is_absolute() else root / tok
        items.append(QueryItem(f, tok.replace("\\", "/"), source=f"{path}:{i}"))
    if not items:
        raise FormatError(path, "the list file names no image")
    return items


def list_line_path(line: str) -> str | None:
    """The image path of a list-file line: its longest start that ends in an image suffix and
    is followed by whitespace or the end (``a b.jpg`` -> ``a b.jpg``;
    ``night/rear/1.jpg SIMPLE_RADIAL 1024 ...`` -> ``night/rear/1.jpg``); None if there is none."""
    best = None
    low = line.lower()
    for suf in IMAGE_SUFFIXES:
        at = low.find(suf)
        while at >= 0:
            end = at + len(suf)
            if end == len(line) or line[end].isspace():
                best = max(best or 0, end)
            at = low.find(suf, at + 1)
    return line[:best] if best else None


def check_unique(items: list[QueryItem]) -> None:
    """Result names must be unique: two inputs with one result name is an error."""
    seen: dict[str, Path] = {}
    for it in items:
        n = it.submission_name
        if n in seen:
            raise NightlocError(f"{it.path} and {seen[n]} both give the result name {n!r}")
        seen[n] = it.path


def item_layouts(items: list[QueryItem], dataset: Path | None = None) -> list[tuple[Path, str] | None]:
    """(dataset root, kind) of each query: ``dataset`` for all, or the one found above each
    image (:func:`~nightloc.runtime.readers.find_layout`, once per folder); None for none."""
    if dataset is not None:
        return [(dataset, detect_kind(dataset))] * len(items)
    by_dir: dict[Path, tuple[Path, str] | None] = {}
    out = []
    for it in items:
        parent = Path(os.path.abspath(it.path)).parent
        if parent not in by_dir:
            by_dir[parent] = find_layout(it.path)
        out.append(by_dir[parent])
    return out


def name_items(
    items: list[QueryItem], dataset: Path | None = None, from_path: bool = False, images: Path | None = None
) -> tuple[list[QueryItem], list[str]]:
    """Name each query as its dataset does (RobotCar Seasons ``night/rear/<ts>.jpg`` in the
    JSONL, ``rear/<ts>.jpg`` in the result file; the place sets and poses.csv folders by the
    path under their root), whatever way the images were given. The dataset is ``dataset``
    (every query must lie inside it) or else the one found above each image
    (:func:`~nightloc.runtime.readers.find_layout`); images in no dataset keep the name as
    given (``from_path``: ``condition/camera/<image>``, named as RobotCar Seasons does).
    ``images``: the images folder of the kapture dataset ``dataset``.
    Returns the items and one line per dataset that decided names, for the log."""
    out, used = [], {}
    for it, layout in zip(items, item_layouts(items, dataset), strict=True):
        if layout is None:
            sub = robotcar_submission(it.name) if from_path else it.name
            out.append(QueryItem(it.path, it.name, sub, it.source, it.camera))
            continue
        name, sub = query_name(it.path, *layout, images=images)
        used.setdefault(layout, sub)
        out.append(QueryItem(it.path, name, sub, it.source, it.camera))
    notes = [
        f"result names: the {LAYOUT_LABEL[k]} layout of {root} (e.g. {ex})" for (root, k), ex in used.items()
    ]
    return out, notes


def condition_of_path(path: str | os.PathLike, table: BinTable) -> str:
    """Condition of a RobotCar-style path ``.../<condition>/<camera>/<ts>.jpg``."""
    parts = Path(path).parts
    cond = parts[-3] if len(parts) >= 3 else ""
    if cond not in table:
        raise UnknownConditionError(
            f"{path}: no known condition in the path (expected <condition>/<camera>/<image>, got "
            f"{cond!r}); valid names: {', '.join(dict.fromkeys([*table.conditions, *table.names]))}"
        )
    return cond


def robotcar_name(path: str | os.PathLike) -> str:
    """``condition/camera/<image>`` of a RobotCar-style path."""
    return "/".join(Path(path).parts[-3:])


def robotcar_submission(name: str) -> str:
    """``condition/camera/<image>`` -> ``camera/<image>``."""
    return "/".join(name.split("/")[-2:])


def name_problem(item: QueryItem) -> str | None:
    """Why a query's name cannot go into the space-separated result file, or None."""
    n = item.submission_name
    if not n or any(c.isspace() for c in n):
        return (
            f"its result name {n!r} has whitespace, which the space-separated result file cannot "
            "hold (rename the file)"
        )
    return None


def split_nameable(
    items: list[QueryItem], conditions: list[str]
) -> tuple[list[QueryItem], list[str], list[tuple[QueryItem, str]]]:
    """(items the result file can name, their conditions, [(item, problem)] of the others)."""
    keep, conds, bad = [], [], []
    for it, c in zip(items, conditions, strict=True):
        why = name_problem(it)
        if why is None:
            keep.append(it)
            conds.append(c)
        else:
            bad.append((it, why))
    return keep, conds, bad
