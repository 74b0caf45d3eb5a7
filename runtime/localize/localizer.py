"""The localizer: describe a query with its condition's branch, search the index, take the pose."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..core.errors import ImageError
from ..core.localization import BinChoice, Localization
from ..core.outputs import Input
from ..core.pose import Pose, average_poses
from ..describe.classifier import AUTO, ConditionClassifier, check_fallback, load_classifier
from ..describe.describer import Describer
from ..imaging.images import MAX_PIXELS, check_array, read_image
from ..index import ImageIndex, load_index
from ..readers.sources import decode_sources
from .queries import QueryItem


# -- localization ------------------------------------------------------------------------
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
        candidates: int | None = None,
    ) -> Localization:
        """Localize one image (an RGB uint8 array, or a path decoded with OpenCV).

        ``candidates``: index candidates kept in ``cand_ids`` for a sequence model (at least
        ``k``; None: ``k``).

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
        return self._localize(img, name or "<array>", condition, bin_name, decode, k, fuse_topk, candidates)

    def _localize(
        self,
        img: np.ndarray,
        name: str,
        condition: str,
        bin_name: str | None,
        decode_s: float,
        k: int | None = None,
        fuse_topk: int | None = None,
        candidates: int | None = None,
    ) -> Localization:
        k = k or self.k
        cands = candidates or 0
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
            i, sc = self.index.search(d, max(k, fuse, cands))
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
            cand_ids=np.asarray(ids, np.int64),
            cand_scores=np.asarray(scores, np.float64),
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
        self,
        items: list[QueryItem],
        conditions: list[str],
        queue_size: int = 8,
        candidates: int | None = None,
    ) -> Iterator[tuple[QueryItem, Localization | None, ImageError | None]]:
        """Localize many files or bag frames, decoding ahead in a background thread (bounded
        queue; a bag's frames streamed from it); ``candidates``: as in :meth:`localize`."""
        bins = [self._bin(c) for c in conditions]
        for d in decode_sources([(it.path, it.name) for it in items], maxsize=queue_size):
            it = items[d.item]
            if d.error is not None:
                yield it, None, d.error
                continue
            try:  # a descriptor the index refuses (NaN) fails this image alone
                loc = self._localize(
                    d.image, it.name, conditions[d.item], bins[d.item], d.seconds, candidates=candidates
                )
            except ImageError as e:
                yield it, None, ImageError(f"{it.where}: {e}")
                continue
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
