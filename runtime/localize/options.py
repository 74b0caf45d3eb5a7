"""How a batch run writes and runs: one frozen, validated options object for the CLI and the API."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import check_counts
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
    ``queue_size``: images decoded ahead; ``bag_out``: the poses of bag frames as a bag
    (:mod:`~nightloc.runtime.formats.bag_out`, format ``bag_out_format``, default by its name).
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
    bag_out: Path | None = None
    bag_out_format: str | None = None

    def __post_init__(self) -> None:
        for name in ("jsonl", "h5", "pairs", "report", "kapture", "dataset", "bag_out"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                if not isinstance(value, (str, os.PathLike)) or not str(value):
                    raise ValueError(f"{name} must be a path, got {value!r}")
                object.__setattr__(self, name, Path(value))
        check_counts(self, ("pairs_k", "queue_size"))
        if self.bag_out_format is not None:
            from ..formats.bag_out import FORMATS

            if self.bag_out_format not in FORMATS:
                raise ValueError(
                    f"bag_out_format must be one of {', '.join(FORMATS)}, got {self.bag_out_format!r}"
                )
            if self.bag_out is None:
                raise ValueError("bag_out_format goes with bag_out")
        if self.sequence is not None and not isinstance(self.sequence, SequenceOptions):
            raise ValueError(f"sequence must be SequenceOptions or None, got {type(self.sequence).__name__}")
