"""nightloc-run: localize query images against an index (retrieval, pose of the top match).

Outputs the benchmark result file (``camera/<ts>.jpg qw qx qy qz tx ty tz``) and a JSON-lines
file with, per query, the top-k database names and scores, the pose and per-stage timings.
Both are written atomically: an interrupted run leaves neither behind half-written.
"""

from __future__ import annotations

import glob
import json
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np

from .cli_common import friendly_errors
from .conditions import BinTable
from .describe import Describer
from .errors import FormatError, ImageError, NightlocError, UnknownConditionError
from .images import IMAGE_SUFFIXES, list_images, read_image
from .index import ImageIndex, load_index
from .io_utils import atomic_open
from .pose import Pose, average_poses
from .prefetch import prefetch_images
from .results import submission_name, write_results

STAGES = ("decode", "describe", "search", "pose")


# -- inputs ------------------------------------------------------------------------------
@dataclass(frozen=True)
class QueryItem:
    """A query image: where it is and the name it gets in the outputs."""

    path: Path
    name: str

    @property
    def submission_name(self) -> str:
        """``camera/<ts>.jpg``: the last two components of the name."""
        return submission_name(self.name)


def _is_glob(s: str) -> bool:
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
        elif _is_glob(s):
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
        if _is_glob(c):
            break
        out.append(c)
    return out


def _rel(f: Path, base: Path) -> str:
    try:
        return f.relative_to(base).as_posix()
    except ValueError:
        return f.as_posix()


def _read_list(path: Path, root: Path) -> list[QueryItem]:
    """A list file: one image per line (first whitespace token; ``#`` comments, blanks skipped)."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise FormatError(path, "not a text list of images (and not an image with a known suffix)") from None
    items = []
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()[0]
        f = Path(tok) if Path(tok).is_absolute() else root / tok
        if Path(tok).suffix.lower() not in IMAGE_SUFFIXES:
            raise FormatError(path, f"{tok!r} is not an image name", i)
        items.append(QueryItem(f, tok.replace("\\", "/")))
    if not items:
        raise FormatError(path, "the list file names no image")
    return items


def check_unique(items: list[QueryItem]) -> None:
    """Result names must be unique: two inputs with one ``camera/<ts>.jpg`` name is an error."""
    seen: dict[str, Path] = {}
    for it in items:
        n = it.submission_name
        if n in seen:
            raise NightlocError(f"{it.path} and {seen[n]} both give the result name {n!r}")
        seen[n] = it.path


def condition_of_path(path: str | os.PathLike, table: BinTable) -> str:
    """Condition of a RobotCar-style path ``.../<condition>/<camera>/<ts>.jpg``."""
    parts = Path(path).parts
    cond = parts[-3] if len(parts) >= 3 else ""
    try:
        table.bin_of(cond)
    except UnknownConditionError:
        raise UnknownConditionError(
            f"{path}: no known condition in the path (expected <condition>/<camera>/<image>, got "
            f"{cond!r}); valid names: {', '.join(table.conditions + table.names)}"
        ) from None
    return cond


def robotcar_name(path: str | os.PathLike) -> str:
    """``condition/camera/<ts>.jpg`` of a RobotCar-style path."""
    return "/".join(Path(path).parts[-3:])


# -- localization ------------------------------------------------------------------------
@dataclass
class Localization:
    """Result of one query."""

    name: str
    pose: Pose | None
    topk_names: list[str]
    topk_scores: list[float]
    timings: dict[str, float]
    condition: str = ""
    bin: str = ""
    topk_ids: list[int] = field(default_factory=list)

    @property
    def submission_name(self) -> str:
        return submission_name(self.name)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "submission_name": self.submission_name,
            "condition": self.condition,
            "bin": self.bin,
            "pose": self.pose.to_list() if self.pose is not None else None,
            "topk_names": self.topk_names,
            "topk_scores": [round(float(s), 6) for s in self.topk_scores],
            "timings_ms": {k: round(1000 * v, 3) for k, v in self.timings.items()},
        }


class Localizer:
    """Describe a query with its condition's branch, search the index, take the pose.

    Only the branches of the conditions actually queried get an onnxruntime session.
    """

    def __init__(
        self,
        model_dir: str | os.PathLike,
        index_dir: str | os.PathLike,
        precision: str = "fp32",
        threads: int | None = None,
        k: int = 10,
        fuse_topk: int = 1,
        verify: bool = True,
        ef: int | None = None,
    ) -> None:
        self.describer = Describer(model_dir, precision=precision, threads=threads, verify=verify)
        self.index: ImageIndex = load_index(
            index_dir, self.describer.manifest, self.describer.manifest_hash, threads=1, verify=verify, ef=ef
        )
        if k < 1 or fuse_topk < 1:
            raise ValueError("k and fuse_topk must be >= 1")
        self.k = k
        self.fuse_topk = fuse_topk

    def localize(
        self,
        image: np.ndarray | str | os.PathLike,
        condition: str,
        name: str | None = None,
        k: int | None = None,
        fuse_topk: int | None = None,
    ) -> Localization:
        """Localize one image (an RGB uint8 array, or a path decoded with OpenCV)."""
        bin_name = self.describer.bin_for(condition)
        t0 = time.perf_counter()
        if isinstance(image, (str, os.PathLike)):
            name = name or Path(image).name
            img = read_image(image)
        else:
            img = _as_rgb(image)
        decode = time.perf_counter() - t0
        return self._localize(img, name or "<array>", condition, bin_name, decode, k, fuse_topk)

    def _localize(
        self,
        img: np.ndarray,
        name: str,
        condition: str,
        bin_name: str,
        decode_s: float,
        k: int | None = None,
        fuse_topk: int | None = None,
    ) -> Localization:
        k = k or self.k
        fuse = fuse_topk or self.fuse_topk
        t = {"decode": decode_s}
        t0 = time.perf_counter()
        desc = self.describer.describe_bin(img, bin_name)
        t1 = time.perf_counter()
        ids, scores = self.index.search(desc, max(k, fuse))
        ids, scores = ids[0], scores[0]
        t2 = time.perf_counter()
        pose = self._pose(ids, scores, fuse)
        t3 = time.perf_counter()
        t.update(describe=t1 - t0, search=t2 - t1, pose=t3 - t2)
        recs = self.index.records
        return Localization(
            name=name,
            pose=pose,
            topk_names=[recs[i].name for i in ids[:k]],
            topk_scores=[float(s) for s in scores[:k]],
            timings=t,
            condition=condition,
            bin=bin_name,
            topk_ids=[int(i) for i in ids[:k]],
        )

    def _pose(self, ids: np.ndarray, scores: np.ndarray, fuse: int) -> Pose | None:
        recs = self.index.records
        if fuse <= 1:
            return recs[int(ids[0])].pose
        cand = [(recs[int(i)].pose, float(s)) for i, s in zip(ids[:fuse], scores[:fuse], strict=True)]
        cand = [(p, s) for p, s in cand if p is not None]
        if not cand:
            return None
        return average_poses([p for p, _ in cand], [max(s, 0.0) for _, s in cand])

    def localize_paths(
        self, items: list[QueryItem], conditions: list[str], queue_size: int = 8
    ) -> Iterator[tuple[QueryItem, Localization | None, ImageError | None]]:
        """Localize many files, decoding ahead in a background thread (bounded queue)."""
        bins = [self.describer.bin_for(c) for c in conditions]
        for d in prefetch_images(range(len(items)), lambda i: items[i].path, maxsize=queue_size):
            it = items[d.item]
            if d.error is not None:
                yield it, None, d.error
                continue
            yield it, self._localize(d.image, it.name, conditions[d.item], bins[d.item], d.seconds), None


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """An RGB(A) or grayscale array (uint8 or uint16) as RGB uint8."""
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    if img.dtype != np.uint8:
        raise ValueError(f"expected a uint8 or uint16 image array, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return np.ascontiguousarray(img[:, :, :3])
    raise ValueError(f"expected an (H, W), (H, W, 3) or (H, W, 4) image array, got shape {img.shape}")


# -- result files ------------------------------------------------------------------------
@dataclass
class RunSummary:
    total: int = 0
    localized: int = 0
    no_pose: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    stage_sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    seconds: float = 0.0

    def line(self, out: Path, jsonl: Path) -> str:
        n = max(1, self.total - len(self.failed))
        per = ", ".join(f"{s} {1000 * self.stage_sums[s] / n:.1f}" for s in STAGES)
        return (
            f"localized {self.localized}/{self.total} images ({len(self.failed)} failed, "
            f"{self.no_pose} without pose) in {self.seconds:.1f} s; mean ms/query: {per} -> {out}, {jsonl}"
        )


def run_queries(
    localizer: Localizer,
    items: list[QueryItem],
    conditions: list[str],
    out: str | os.PathLike,
    jsonl: str | os.PathLike | None = None,
    strict: bool = False,
    progress: bool = False,
    queue_size: int = 8,
) -> RunSummary:
    """Localize ``items`` and write the result file and the JSON-lines file atomically."""
    out = Path(out)
    jsonl = Path(jsonl) if jsonl else out.with_suffix(".jsonl")
    if jsonl.resolve() == out.resolve():
        raise ValueError(f"{out}: the result file and the JSON-lines file must differ")
    summary = RunSummary(total=len(items))
    t0 = time.perf_counter()
    poses: list[tuple[str, Pose]] = []
    bar = click.progressbar(length=len(items), label="localizing", file=sys.stderr) if progress else None
    with atomic_open(jsonl, "w", encoding="utf-8") as fj:
        if bar is not None:
            bar.__enter__()
        try:
            for it, loc, err in localizer.localize_paths(items, conditions, queue_size):
                if bar is not None:
                    bar.update(1)
                if err is not None:
                    if strict:
                        raise ImageError(f"{err} (--strict)")
                    summary.failed.append((str(it.path), str(err)))
                    fj.write(json.dumps({"name": it.name, "path": str(it.path), "error": str(err)}) + "\n")
                    continue
                assert loc is not None
                for s in STAGES:
                    summary.stage_sums[s] += loc.timings[s]
                fj.write(json.dumps({**loc.to_json(), "path": str(it.path)}) + "\n")
                if loc.pose is None:
                    summary.no_pose += 1
                else:
                    summary.localized += 1
                    poses.append((loc.name, loc.pose))
        finally:
            if bar is not None:
                bar.__exit__(None, None, None)
        write_results(out, poses)
    summary.seconds = time.perf_counter() - t0
    return summary


# -- CLI ---------------------------------------------------------------------------------
@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("images", nargs=-1, required=True)
@click.option(
    "--model", "model_dir", required=True, type=click.Path(path_type=Path), help="exported model dir"
)
@click.option(
    "--index", "index_dir", required=True, type=click.Path(path_type=Path), help="nightloc-index output"
)
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path), help="benchmark result file")
@click.option(
    "--jsonl",
    type=click.Path(path_type=Path),
    default=None,
    help="per-query details [default: OUT with suffix .jsonl]",
)
@click.option("--condition", default=None, help="condition or bin name of every query")
@click.option(
    "--condition-from-path",
    is_flag=True,
    help="read each query's condition from its path: <condition>/<camera>/<image>",
)
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=None,
    help="base folder of relative paths in a list file [default: the list file's folder]",
)
@click.option("--topk", "k", type=int, default=10, show_default=True, help="database matches kept per query")
@click.option(
    "--fuse-topk",
    type=int,
    default=1,
    show_default=True,
    help="pose = score-weighted mean of the top-K database poses (1: top-1 pose)",
)
@click.option("--precision", type=click.Choice(["fp32", "int8"]), default="fp32", show_default=True)
@click.option("--threads", type=int, default=None, help="onnxruntime intra-op threads [default: all cores]")
@click.option("--ef", type=int, default=None, help="HNSW search ef [default: the index's, see index.json]")
@click.option("--queue", "queue_size", type=int, default=8, show_default=True, help="images decoded ahead")
@click.option("--strict", is_flag=True, help="fail on the first bad image instead of skipping it")
@click.option("-q", "--quiet", is_flag=True, help="no progress bar")
@friendly_errors
def cli(
    images: tuple[str, ...],
    model_dir: Path,
    index_dir: Path,
    out: Path,
    jsonl: Path | None,
    condition: str | None,
    condition_from_path: bool,
    root: Path | None,
    k: int,
    fuse_topk: int,
    precision: str,
    threads: int | None,
    ef: int | None,
    queue_size: int,
    strict: bool,
    quiet: bool,
) -> None:
    """Localize IMAGES (folders, globs, list files or image files) against INDEX with MODEL."""
    if (condition is None) == (not condition_from_path):
        raise NightlocError("give exactly one of --condition NAME or --condition-from-path")
    loc = Localizer(
        model_dir, index_dir, precision=precision, threads=threads, k=k, fuse_topk=fuse_topk, ef=ef
    )
    table = loc.describer.manifest.bin_table
    items = resolve_inputs(images, root)
    if condition_from_path:
        conds = [condition_of_path(it.path, table) for it in items]
        items = [QueryItem(it.path, robotcar_name(it.path)) for it in items]
    else:
        try:
            table.bin_of(condition)
        except UnknownConditionError:
            raise UnknownConditionError(
                f"unknown condition {condition!r}; valid names: {', '.join(table.conditions + table.names)}"
            ) from None
        conds = [condition] * len(items)
    check_unique(items)
    s = run_queries(loc, items, conds, out, jsonl, strict=strict, progress=not quiet, queue_size=queue_size)
    for path, err in s.failed:
        click.echo(f"skipped {path}: {err.removeprefix(path + ': ')}", err=True)
    click.echo(s.line(out, jsonl or out.with_suffix(".jsonl")))


if __name__ == "__main__":  # pragma: no cover
    cli()
