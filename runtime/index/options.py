"""How an index is built: one frozen, validated options object for the CLI and the API alike."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..core.errors import NightlocError, check_counts
from .base import DEFAULT_BACKEND, ENGINES, check_backend_options

PRECISIONS = ("fp32", "int8")
MISSING = ("error", "skip")


@dataclass(frozen=True)
class IndexOptions:
    """The settings of :func:`~nightloc.runtime.index.build.build_index`, checked on creation.

    ``condition`` overrides every database image's condition (a plain folder's); ``shard_size``
    images per resumable shard (None: a tenth of the database, 16..256); ``missing="skip"``
    leaves out images a dataset's lists name but that do not exist; ``backend`` picks the index
    and ``backend_options`` are its build options (its module's ``OPTIONS``: hnsw ``M``,
    ``ef_construction``, ``ef``; faiss ``factory``, ``nprobe``, ``refine``); ``engine`` picks who
    describes the shards (``local``, or ``ray`` with ``engine_options`` ``address``, ``actors``).
    """

    condition: str | None = None
    precision: str = "fp32"
    threads: int | None = None
    shard_size: int | None = None
    strict: bool = False
    overwrite: bool = False
    restart: bool = False
    progress: bool = False
    seed: int = 0
    missing: str = "error"
    backend: str = DEFAULT_BACKEND
    backend_options: Mapping[str, Any] = field(default_factory=dict)
    engine: str = "local"
    engine_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise NightlocError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        check_counts(self, ("threads", "shard_size"))
        if self.missing not in MISSING:
            raise NightlocError(f"missing must be one of {', '.join(MISSING)}, got {self.missing!r}")
        if self.engine not in ENGINES:
            raise NightlocError(f"unknown engine {self.engine!r} (known: {', '.join(ENGINES)})")
        # an unknown backend, a missing extra or another backend's option: before any work
        check_backend_options(self.backend, dict(self.backend_options))
        object.__setattr__(self, "backend_options", dict(self.backend_options))  # a copy: not the caller's
        object.__setattr__(self, "engine_options", dict(self.engine_options))
