"""The answer to one query: what nightloc-run writes per image (shared by run, sequences, reports)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .pose import Pose


@dataclass(frozen=True)
class BinChoice:
    """What the classifier said about one image: every bin's probability, best first."""

    probabilities: dict[str, float]

    @property
    def ranked(self) -> list[str]:
        return sorted(self.probabilities, key=lambda b: -self.probabilities[b])

    @property
    def top(self) -> str:
        return self.ranked[0]

    def to_search(self, fallback: float | None) -> list[str]:
        """The bins to describe with: the top one, and the second when the top one's
        probability is below ``fallback``."""
        ranked = self.ranked
        if fallback is not None and self.probabilities[ranked[0]] < fallback and len(ranked) > 1:
            return ranked[:2]
        return ranked[:1]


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
    #: the index's top candidates (at least ``k``; the sequence model's K; not in the JSONL)
    cand_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    cand_scores: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32), repr=False)
    #: ``--sequence``/``--rig``: the single-image answer and the sequence's facts
    single_topk_names: list[str] = field(default_factory=list)
    single_topk_scores: list[float] = field(default_factory=list)
    sequence: dict[str, Any] | None = None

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
            **self._sequence_json(),
            "timings_ms": {k: round(1000 * v, 3) for k, v in self.timings.items()},
        }

    def _sequence_json(self) -> dict[str, Any]:
        if self.sequence is None:
            return {}
        seq = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.sequence.items()}
        return {
            "sequence": seq,
            "single_topk_names": self.single_topk_names,
            "single_topk_scores": [round(float(s), 6) for s in self.single_topk_scores],
        }
