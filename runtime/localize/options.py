"""How a batch run writes and runs: one frozen, validated options object for the CLI and the API."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..sequence.runner import SequenceOptions


@dataclass(frozen=True)
class RunOptions:
    """The settings of :func:`~nightloc.runtime.localize.run.run_queries`, checked on creation.

    ``jsonl``: the per-query JSON lines (None: the result file with suffix .jsonl); ``h5``:
    hloc's global-descriptor file of the queries; ``pairs``: hloc's retrieval pairs, the
    ``pairs_k`` best database images of each query (None: all that were kept); ``report``: the
    HTML report, with ground truth from ``dataset`` (or the dataset the queries lie in);
    ``kapture``: the queries as a kapture folder; ``sequence``: localize the queries as
    sequences and/or rig observations; ``strict``: the first bad image is an error;
    ``queue_size``: images decoded ahead.
    """

    jsonl: Path | None = None
    h5: Path | None = None
    pairs: Path | None = None
    pairs_k: int | None = None
    report: Path | None = None
    kapture: Path | None = None
    dataset: Path | None = None
    sequence: SequenceOptions | None = None
    strict: bool = False
    overwrite: bool = False
    progress: bool = False
    queue_size: int = 8

    def __post_init__(self) -> None:
        for name in ("jsonl", "h5", "pairs", "report", "kapture", "dataset"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                if not isinstance(value, (str, os.PathLike)) or not str(value):
                    raise ValueError(f"{name} must be a path, got {value!r}")
                object.__setattr__(self, name, Path(value))
        for name in ("pairs_k", "queue_size"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.sequence is not None and not isinstance(self.sequence, SequenceOptions):
            raise ValueError(f"sequence must be SequenceOptions or None, got {type(self.sequence).__name__}")
