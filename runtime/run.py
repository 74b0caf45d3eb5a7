"""nightloc-run: localize query images against an index (retrieval, pose of the top match).

Outputs the benchmark result file (``NAME qw qx qy qz tx ty tz``, NAME as the query's dataset
names it: RobotCar Seasons ``camera/<ts>.jpg``) and a JSON-lines
file with, per query, the top-k database names and scores, the pose and per-stage timings.
Both are written atomically: an interrupted run leaves neither behind half-written, and
both are checked before any work (never an input, never replaced without ``--overwrite``).
"""

from __future__ import annotations

import glob
import json
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np

from .cli_common import friendly_errors
from .condition import AUTO, BinChoice, ConditionClassifier, check_fallback, load_classifier
from .conditions import BinTable
from .describe import Describer
from .errors import FormatError, ImageError, NightlocError, UnknownConditionError
from .images import IMAGE_SUFFIXES, MAX_PIXELS, check_array, list_images, read_image
from .index import ImageIndex, load_index
from .io_utils import atomic_open
from .outputs import Input, Output, check_outputs
from .pose import Pose, average_poses
from .prefetch import prefetch_images
from .progress import progress_bar
from .readers import LAYOUT_LABEL, detect_kind, find_layout, query_name
from .records import ImageRecord
from .results import write_results

#: the stages a query's timings hold (``classify`` only with ``--condition auto``)
STAGES = ("decode", "classify", "describe", "search", "pose")
#: exit status of a run in which no query image could be localized (bad input is 2)
ALL_FAILED_STATUS = 1


# -- inputs ------------------------------------------------------------------------------
@dataclass(frozen=True)
class QueryItem:
    """A query image: where it is, its name, and the name the result file gives it
    (decided by the dataset's layout, see :func:`name_items`; default the name)."""

    path: Path
    name: str
    submission: str = ""
    #: ``list.txt:LINE`` when a list file named the image (for the messages)
    source: str = ""

    @property
    def submission_name(self) -> str:
        return self.submission or self.name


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
    """A list file: one image path per line (``#`` comments and blank lines skipped).

    A path may hold spaces; anything after it (the camera columns of
    ``queries_with_intrinsics.txt``) is ignored, see :func:`list_line_path`.
    """
    try:
        text = path.read_text(encoding="utf-8")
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
    items: list[QueryItem], dataset: Path | None = None, from_path: bool = False
) -> tuple[list[QueryItem], list[str]]:
    """Name each query as its dataset does (RobotCar Seasons ``night/rear/<ts>.jpg`` in the
    JSONL, ``rear/<ts>.jpg`` in the result file; the place sets and poses.csv folders by the
    path under their root), whatever way the images were given. The dataset is ``dataset``
    (every query must lie inside it) or else the one found above each image
    (:func:`~nightloc.runtime.readers.find_layout`); images in no dataset keep the name as
    given (``from_path``: ``condition/camera/<image>``, named as RobotCar Seasons does).
    Returns the items and one line per dataset that decided names, for the log."""
    out, used = [], {}
    for it, layout in zip(items, item_layouts(items, dataset), strict=True):
        if layout is None:
            sub = robotcar_submission(it.name) if from_path else it.name
            out.append(QueryItem(it.path, it.name, sub, it.source))
            continue
        name, sub = query_name(it.path, *layout)
        used.setdefault(layout, sub)
        out.append(QueryItem(it.path, name, sub, it.source))
    notes = [
        f"result names: the {LAYOUT_LABEL[k]} layout of {root} (e.g. {ex})" for (root, k), ex in used.items()
    ]
    return out, notes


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
    """``condition/camera/<image>`` of a RobotCar-style path."""
    return "/".join(Path(path).parts[-3:])


def robotcar_submission(name: str) -> str:
    """``condition/camera/<image>`` -> ``camera/<image>``."""
    return "/".join(name.split("/")[-2:])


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
    #: the name in the result file when it differs from ``name`` (see :class:`QueryItem`)
    submission: str = ""
    #: the query's global descriptor (for hloc's descriptor file; not in the JSONL)
    descriptor: np.ndarray | None = field(default=None, repr=False)
    #: ``--condition auto``: the classifier's probabilities and the bins searched
    choice: BinChoice | None = None
    searched: list[str] = field(default_factory=list)

    @property
    def submission_name(self) -> str:
        return self.submission or self.name

    def to_json(self) -> dict[str, Any]:
        auto = {}
        if self.choice is not None:
            probs = self.choice.probabilities
            auto = {
                "bin_probability": round(probs[self.bin], 6),
                "bin_probabilities": {b: round(p, 6) for b, p in probs.items()},
                "bins_searched": self.searched,
            }
        return {
            "name": self.name,
            "submission_name": self.submission_name,
            "condition": self.condition,
            "bin": self.bin,
            **auto,
            "pose": self.pose.to_list() if self.pose is not None else None,
            "topk_names": self.topk_names,
            "topk_scores": [round(float(s), 6) for s in self.topk_scores],
            "timings_ms": {k: round(1000 * v, 3) for k, v in self.timings.items()},
        }


class Localizer:
    """Describe a query with its condition's branch, search the index, take the pose.

    Only the branches of the conditions actually queried get an onnxruntime session. The
    condition ``"auto"`` asks the model's condition classifier (or the built-in day/night
    one) for the bin; with ``auto_fallback`` P, a top probability below P describes with the
    two most likely bins and keeps the better-scoring match.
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
        nprobe: int | None = None,
        auto_fallback: float | None = None,
    ) -> None:
        self.auto_fallback = check_fallback(auto_fallback)
        self._classifier: ConditionClassifier | None = None
        self._threads = threads
        self.describer = Describer(model_dir, precision=precision, threads=threads, verify=verify)
        self.index: ImageIndex = load_index(
            index_dir,
            self.describer.manifest,
            self.describer.manifest_hash,
            threads=1,
            verify=verify,
            ef=ef,
            nprobe=nprobe,
            precision=self.describer.precision,
        )
        if k < 1 or fuse_topk < 1:
            raise ValueError("k and fuse_topk must be >= 1")
        self.k = k
        self.fuse_topk = fuse_topk

    @property
    def classifier(self) -> ConditionClassifier:
        """The classifier of ``condition="auto"`` (loaded on first use)."""
        if self._classifier is None:
            m = self.describer
            self._classifier = load_classifier(m.model_dir, m.manifest, self._threads)
        return self._classifier

    def _bin(self, condition: str) -> str | None:
        return None if condition == AUTO else self.describer.bin_for(condition)

    def localize(
        self,
        image: np.ndarray | str | os.PathLike,
        condition: str,
        name: str | None = None,
        k: int | None = None,
        fuse_topk: int | None = None,
    ) -> Localization:
        """Localize one image (an RGB uint8 array, or a path decoded with OpenCV).

        An array must be ``(H, W)``, ``(H, W, 1|3|4)`` uint8 or uint16 with ``H, W >= 1`` and at
        most ``NIGHTLOC_MAX_PIXELS`` pixels (ImageError otherwise, also a ValueError).
        """
        bin_name = self._bin(condition)
        t0 = time.perf_counter()
        if isinstance(image, (str, os.PathLike)):
            name = name or Path(image).name
            img = read_image(image)
        else:
            img = _as_rgb(image, name or "<array>")
        decode = time.perf_counter() - t0
        return self._localize(img, name or "<array>", condition, bin_name, decode, k, fuse_topk)

    def _localize(
        self,
        img: np.ndarray,
        name: str,
        condition: str,
        bin_name: str | None,
        decode_s: float,
        k: int | None = None,
        fuse_topk: int | None = None,
    ) -> Localization:
        k = k or self.k
        fuse = fuse_topk or self.fuse_topk
        t = {"decode": decode_s}
        choice = None
        if bin_name is None:
            t0 = time.perf_counter()
            choice = BinChoice(self.classifier.classify(img))
            t["classify"] = time.perf_counter() - t0
        t.update(describe=0.0, search=0.0)
        searched = [bin_name] if choice is None else choice.to_search(self.auto_fallback)
        best: tuple[float, str, np.ndarray, np.ndarray, np.ndarray] | None = None
        for b in searched:
            t0 = time.perf_counter()
            d = self.describer.describe_bin(img, b)
            t1 = time.perf_counter()
            i, sc = self.index.search(d, max(k, fuse))
            t["describe"] += t1 - t0
            t["search"] += time.perf_counter() - t1
            if best is None or float(sc[0][0]) > best[0]:
                best = (float(sc[0][0]), b, d, i[0], sc[0])
        assert best is not None
        _, bin_name, desc, ids, scores = best
        t2 = time.perf_counter()
        pose = self._pose(ids, scores, fuse)
        t["pose"] = time.perf_counter() - t2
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
            descriptor=np.asarray(desc, np.float32).reshape(-1),
            choice=choice,
            searched=searched if choice is not None else [],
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

    def inputs(self) -> list[Input]:
        """The model and index folders, as inputs that no output may touch."""
        return [("--model", self.describer.model_dir), ("--index", self.index.path)]

    def localize_paths(
        self, items: list[QueryItem], conditions: list[str], queue_size: int = 8
    ) -> Iterator[tuple[QueryItem, Localization | None, ImageError | None]]:
        """Localize many files, decoding ahead in a background thread (bounded queue)."""
        bins = [self._bin(c) for c in conditions]
        for d in prefetch_images(range(len(items)), lambda i: items[i].path, maxsize=queue_size):
            it = items[d.item]
            if d.error is not None:
                yield it, None, d.error
                continue
            loc = self._localize(d.image, it.name, conditions[d.item], bins[d.item], d.seconds)
            loc.submission = it.submission
            yield it, loc, None


def _as_rgb(image: np.ndarray, source: str = "<array>", max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """An RGB(A) or grayscale array (uint8 or uint16) as RGB uint8, checked first."""
    img = check_array(np.asarray(image), source, max_pixels, dtypes=(np.uint8, np.uint16))
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    return np.ascontiguousarray(img[:, :, :3])  # (H, W, 3) or (H, W, 4): check_array allows no other


# -- result files ------------------------------------------------------------------------
@dataclass
class RunSummary:
    total: int = 0
    localized: int = 0
    no_pose: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    stage_sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    seconds: float = 0.0
    #: paths of ``failed`` already reported while the run went (names the result file cannot hold)
    reported: set[str] = field(default_factory=set)
    #: ``--condition auto``: queries per chosen bin, and how many searched two bins
    auto_bins: dict[str, int] = field(default_factory=dict)
    auto_two: int = 0

    @property
    def all_failed(self) -> bool:
        """Whether no query image at all could be localized or retrieved."""
        return self.total > 0 and len(self.failed) == self.total

    def line(self, out: Path, jsonl: Path) -> str:
        n = max(1, self.total - len(self.failed))
        shown = [s for s in STAGES if s != "classify" or self.stage_sums[s] > 0]
        per = ", ".join(f"{s} {1000 * self.stage_sums[s] / n:.1f}" for s in shown)
        auto = ""
        if self.auto_bins:
            counts = ", ".join(f"{b} {c}" for b, c in sorted(self.auto_bins.items(), key=lambda x: -x[1]))
            auto = f"; auto bins: {counts}" + (f" ({self.auto_two} searched two)" if self.auto_two else "")
        return (
            f"localized {self.localized}/{self.total} images ({len(self.failed)} failed, "
            f"{self.no_pose} without pose) in {self.seconds:.1f} s; mean ms/query: {per}{auto} -> {out}, "
            f"{jsonl}"
        )

    def no_pose_note(self, jsonl: Path) -> str | None:
        """Why queries retrieved fine but got no pose, and where their matches are."""
        if not self.no_pose:
            return None
        return (
            f"note: retrieval worked for {self.no_pose} queries, but their database matches have no pose "
            f"(the indexed database has none), so the result file has no line for them; their top-k "
            f"database names and scores are in {jsonl}"
        )

    def failure_line(self) -> str:
        """The summary of a run in which every query image failed."""
        return f"no query image could be localized: all {self.total} failed (see the skipped lines above)"


def default_jsonl(out: str | os.PathLike) -> Path:
    """The JSON-lines file that goes with a result file: OUT with suffix ``.jsonl``."""
    return Path(out).with_suffix(".jsonl")


def run_outputs(
    out: str | os.PathLike,
    jsonl: str | os.PathLike | None = None,
    h5: str | os.PathLike | None = None,
    pairs: str | os.PathLike | None = None,
    report: str | os.PathLike | None = None,
) -> list[Output]:
    """The files a run writes, for :func:`check_outputs`."""
    outs = [Output(Path(out), "-o/--out"), Output(Path(jsonl) if jsonl else default_jsonl(out), "--jsonl")]
    extra = ((h5, "--h5"), (pairs, "--pairs"), (report, "--report"))
    outs += [Output(Path(p), flag) for p, flag in extra if p is not None]
    return outs


def name_problem(item: QueryItem) -> str | None:
    """Why a query's name cannot go into the space-separated result file, or None."""
    n = item.submission_name
    if not n or any(c.isspace() for c in n):
        return (
            f"its result name {n!r} has whitespace, which the space-separated result file cannot "
            "hold (rename the file)"
        )
    return None


def run_queries(
    localizer: Localizer,
    items: list[QueryItem],
    conditions: list[str],
    out: str | os.PathLike,
    jsonl: str | os.PathLike | None = None,
    strict: bool = False,
    progress: bool = False,
    queue_size: int = 8,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    h5: str | os.PathLike | None = None,
    pairs: str | os.PathLike | None = None,
    pairs_k: int | None = None,
    report: str | os.PathLike | None = None,
    dataset: str | os.PathLike | None = None,
) -> RunSummary:
    """Localize ``items`` and write the result file and the JSON-lines file atomically.

    Outputs are checked first (:func:`check_outputs`). Queries whose name the result file
    cannot hold are skipped from the start (``log`` gets one line each), the rest still run.
    ``h5``: hloc's global-descriptor file of the queries; ``pairs``: hloc's retrieval pairs,
    the ``pairs_k`` best database images of each query (default all that were kept);
    ``report``: the HTML report (:mod:`.report`), ground truth from ``dataset`` or the
    dataset the queries lie in.
    """
    out = Path(out)
    jsonl = Path(jsonl) if jsonl else default_jsonl(out)
    check_outputs(
        run_outputs(out, jsonl, h5, pairs, report),
        [*localizer.inputs(), *(("query image", it.path) for it in items)],
        overwrite,
    )
    summary = RunSummary(total=len(items))
    t0 = time.perf_counter()
    keep, keep_conds, bad = _split_names(items, conditions)
    poses: list[tuple[str, Pose]] = []
    found: list[Localization] = []
    found_items: list[QueryItem] = []
    with atomic_open(jsonl, "w", encoding="utf-8") as fj:
        for it, why in bad:
            if strict:
                raise NightlocError(f"{it.path}: {why} (--strict)")
            _record_failure(summary, fj, it, f"{it.path}: {why}")
            summary.reported.add(str(it.path))
            if log is not None:
                log(f"skipped {it.path}: {why}")
        with progress_bar(len(keep), "localizing", progress) as bar:
            for it, loc, err in localizer.localize_paths(keep, keep_conds, queue_size):
                bar.update(1)
                if err is not None:
                    named = f" (named by {it.source})" if it.source else ""
                    if strict:
                        raise ImageError(f"{err}{named} (--strict)")
                    _record_failure(summary, fj, it, f"{err}{named}")
                    continue
                assert loc is not None
                _record(summary, fj, it, loc, poses)
                found.append(loc)
                found_items.append(it)
        write_results(out, poses)
        _write_hloc(found, h5, pairs, pairs_k)
        if report is not None:
            _write_report(report, localizer, found_items, found, Path(dataset) if dataset else None, pairs_k)
    summary.seconds = time.perf_counter() - t0
    return summary


def _write_hloc(
    found: list[Localization], h5: str | os.PathLike | None, pairs: str | os.PathLike | None, k: int | None
) -> None:
    """hloc's files of a run: query descriptors and retrieval pairs (dataset names)."""
    if h5 is not None:
        from .hloc import write_global_descriptors

        write_global_descriptors(h5, [(loc.name, loc.descriptor) for loc in found])
    if pairs is not None:
        from .hloc import write_pairs

        write_pairs(pairs, [(loc.name, d) for loc in found for d in loc.topk_names[:k]])


def _write_report(
    path: str | os.PathLike,
    localizer: Localizer,
    items: list[QueryItem],
    found: list[Localization],
    dataset: Path | None,
    k: int | None,
) -> dict[str, int]:
    """The HTML report of a run, with each query's ground truth where its dataset has it."""
    from .readers import open_ground_truth
    from .report import ReportRow, write_report

    layouts = set(item_layouts(items, dataset))
    gt: dict[str, ImageRecord] = {}
    tolerance = 0
    for layout in sorted(lay for lay in layouts if lay is not None):
        ds = open_ground_truth(*layout)
        tolerance = max(tolerance, int(ds.place_tolerance))
        gt.update({q.name: q for q in ds.queries})
    recs = localizer.index.records
    rows = [
        ReportRow(
            it.name,
            it.path,
            loc.condition,
            [(recs[i], s) for i, s in zip(loc.topk_ids[:k], loc.topk_scores[:k], strict=True)],
            loc.pose,
            gt.get(it.name),
        )
        for it, loc in zip(items, found, strict=True)
    ]
    return write_report(path, rows, f"nightloc-run: {len(rows)} queries", tolerance)


def _split_names(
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


def _record_failure(summary: RunSummary, fj: Any, it: QueryItem, err: str) -> None:
    summary.failed.append((str(it.path), err))
    row = {"name": it.name, "submission_name": it.submission_name, "path": str(it.path), "error": err}
    fj.write(json.dumps(row) + "\n")


def _record(summary: RunSummary, fj: Any, it: QueryItem, loc: Localization, poses: list) -> None:
    for s in STAGES:
        summary.stage_sums[s] += loc.timings.get(s, 0.0)
    if loc.choice is not None:
        summary.auto_bins[loc.bin] = summary.auto_bins.get(loc.bin, 0) + 1
        summary.auto_two += len(loc.searched) > 1
    fj.write(json.dumps({**loc.to_json(), "path": str(it.path)}) + "\n")
    if loc.pose is None:
        summary.no_pose += 1
    else:
        summary.localized += 1
        poses.append((it.submission_name, loc.pose))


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
@click.option(
    "--condition",
    default=None,
    help="condition or bin name of every query; 'auto': the model's condition classifier (or the "
    "built-in day/night one) chooses the bin of each image",
)
@click.option(
    "--auto-fallback",
    type=float,
    default=None,
    help="with --condition auto: when the top bin's probability is below P, describe with the two "
    "most likely bins and keep the better-scoring match (up to 2x the cost)",
)
@click.option(
    "--condition-from-path",
    is_flag=True,
    help="read each query's condition from its path: <condition>/<camera>/<image>",
)
@click.option(
    "--dataset",
    type=click.Path(path_type=Path),
    default=None,
    help="the dataset the queries belong to; its layout names them in the result file "
    "(RobotCar Seasons: camera/<ts>.jpg) [default: the dataset found above the images, else "
    "the names as given]",
)
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=None,
    help="base folder of relative paths in a list file [default: the list file's folder]",
)
@click.option(
    "--topk", "--top-k", "k", type=int, default=10, show_default=True, help="database matches kept per query"
)
@click.option(
    "--h5",
    type=click.Path(path_type=Path),
    default=None,
    help="also write hloc's global-descriptor file of the queries (needs nightloc[hloc])",
)
@click.option(
    "--report",
    type=click.Path(path_type=Path),
    default=None,
    help="also write a self-contained HTML report: each query, its --top-k matches (green/red "
    "where ground truth exists) and the error distributions",
)
@click.option(
    "--pairs",
    type=click.Path(path_type=Path),
    default=None,
    help="also write hloc's retrieval pairs: 'query db' per line, the --top-k best of each query",
)
@click.option(
    "--fuse-topk",
    type=int,
    default=1,
    show_default=True,
    help="pose = score-weighted mean of the top-K database poses (1: top-1 pose)",
)
@click.option(
    "--precision",
    type=click.Choice(["fp32", "int8"]),
    default="fp32",
    show_default=True,
    help="graphs to run; must be the precision the index was built with",
)
@click.option("--threads", type=int, default=None, help="onnxruntime intra-op threads [default: all cores]")
@click.option("--ef", type=int, default=None, help="HNSW search ef [default: the index's, see index.json]")
@click.option(
    "--nprobe", type=int, default=None, help="faiss IVF lists searched [default: the index's, see index.json]"
)
@click.option("--queue", "queue_size", type=int, default=8, show_default=True, help="images decoded ahead")
@click.option("--strict", is_flag=True, help="fail on the first bad image instead of skipping it")
@click.option("--overwrite", is_flag=True, help="replace existing OUT and JSONL files")
@click.option("-q", "--quiet", is_flag=True, help="no progress bar")
@friendly_errors
def cli(
    images: tuple[str, ...],
    model_dir: Path,
    index_dir: Path,
    out: Path,
    jsonl: Path | None,
    condition: str | None,
    auto_fallback: float | None,
    condition_from_path: bool,
    dataset: Path | None,
    root: Path | None,
    k: int,
    h5: Path | None,
    pairs: Path | None,
    report: Path | None,
    fuse_topk: int,
    precision: str,
    threads: int | None,
    ef: int | None,
    nprobe: int | None,
    queue_size: int,
    strict: bool,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Localize IMAGES (folders, globs, list files or image files) against INDEX with MODEL.

    Exit status: 0 when at least one query was localized or retrieved, 1 when every query
    image failed, 2 for bad input (nothing is written then).
    """
    if (condition is None) == (not condition_from_path):
        raise NightlocError("give exactly one of --condition NAME or --condition-from-path")
    if auto_fallback is not None and condition != AUTO:
        raise NightlocError("--auto-fallback goes with --condition auto")
    jsonl = jsonl or default_jsonl(out)
    items = resolve_inputs(images, root)
    ins = _cli_inputs(model_dir, index_dir, root, images, items, dataset)
    check_outputs(run_outputs(out, jsonl, h5, pairs, report), ins, overwrite)
    if h5 is not None:
        from .hloc import _h5py

        _h5py()  # a missing h5py is an error before any work
    loc = Localizer(
        model_dir,
        index_dir,
        precision=precision,
        threads=threads,
        k=k,
        fuse_topk=fuse_topk,
        ef=ef,
        nprobe=nprobe,
        auto_fallback=auto_fallback,
    )
    if condition == AUTO:
        click.echo(f"--condition auto: {loc.classifier.name}", err=True)
    items, conds = _conditions(items, condition, condition_from_path, loc.describer.manifest.bin_table)
    items, notes = name_items(items, dataset, condition_from_path)
    for line in notes:
        click.echo(line, err=True)
    check_unique(items)
    s = run_queries(
        loc,
        items,
        conds,
        out,
        jsonl,
        strict=strict,
        progress=not quiet,
        queue_size=queue_size,
        overwrite=overwrite,
        log=lambda m: click.echo(m, err=True),
        h5=h5,
        pairs=pairs,
        report=report,
        dataset=dataset,
    )
    for path, err in s.failed:
        if path not in s.reported:
            click.echo(f"skipped {path}: {err.removeprefix(path + ': ')}", err=True)
    click.echo(s.line(out, jsonl))
    for path, what in ((h5, "hloc query descriptors"), (pairs, "hloc retrieval pairs"), (report, "report")):
        if path is not None:
            click.echo(f"wrote the {what} to {path}")
    note = s.no_pose_note(jsonl)
    if note:
        click.echo(note, err=True)
    if s.all_failed:
        click.echo(f"Error: {s.failure_line()}", err=True)
        sys.exit(ALL_FAILED_STATUS)


def _cli_inputs(
    model_dir: Path,
    index_dir: Path,
    root: Path | None,
    specs: tuple[str, ...],
    items: list[QueryItem],
    dataset: Path | None = None,
) -> list[Input]:
    """Every input of a run: model, index, list-file root, query folders / list files, images."""
    ins: list[Input] = [("--model", model_dir), ("--index", index_dir)]
    if root is not None:
        ins.append(("--root", root))
    if dataset is not None:
        ins.append(("--dataset", dataset))
    ins += [("IMAGES", s) for s in specs if not _is_glob(s)]
    ins += [("query image", it.path) for it in items]
    return ins


def _conditions(
    items: list[QueryItem], condition: str | None, from_path: bool, table: BinTable
) -> tuple[list[QueryItem], list[str]]:
    """(items, their conditions): from ``--condition`` or from each path."""
    if from_path:
        conds = [condition_of_path(it.path, table) for it in items]
        return [QueryItem(it.path, robotcar_name(it.path), source=it.source) for it in items], conds
    assert condition is not None
    if condition == AUTO:
        return items, [AUTO] * len(items)
    try:
        table.bin_of(condition)
    except UnknownConditionError:
        names = ", ".join(table.conditions + table.names)
        raise UnknownConditionError(
            f"unknown condition {condition!r}; valid names: {names}, or auto"
        ) from None
    return items, [condition] * len(items)


if __name__ == "__main__":  # pragma: no cover
    cli()
