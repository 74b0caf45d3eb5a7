"""nightloc: retrieval-based visual localization that keeps working at night.

The public API. Everything a user needs is importable from here; the modules under
``nightloc.runtime`` / ``nightloc.train`` / ``nightloc.export`` are internal and may move.
Names load on first use, so ``import nightloc`` is cheap and a runtime-only install (no torch)
can use every runtime name; ``TrainConfig``, ``fit`` and ``export_model`` need ``nightloc[train]``.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> (module, attribute)
_NAMES: dict[str, tuple[str, str]] = {
    # datasets and the data model
    "open_dataset": ("nightloc.runtime.readers", "open_dataset"),
    "Dataset": ("nightloc.runtime.core.records", "Dataset"),
    "ImageRecord": ("nightloc.runtime.core.records", "ImageRecord"),
    "Pose": ("nightloc.runtime.core.pose", "Pose"),
    "Localization": ("nightloc.runtime.core.localization", "Localization"),
    "NightlocError": ("nightloc.runtime.core.errors", "NightlocError"),
    # describing and indexing
    "Describer": ("nightloc.runtime.describe.describer", "Describer"),
    "build_index": ("nightloc.runtime.index.build", "build_index"),
    "IndexOptions": ("nightloc.runtime.index.options", "IndexOptions"),
    "load_index": ("nightloc.runtime.index.store", "load_index"),
    "ImageIndex": ("nightloc.runtime.index.store", "ImageIndex"),
    # localizing
    "Localizer": ("nightloc.runtime.localize.localizer", "Localizer"),
    "run_queries": ("nightloc.runtime.localize.run", "run_queries"),
    "RunOptions": ("nightloc.runtime.localize.options", "RunOptions"),
    "resolve_inputs": ("nightloc.runtime.localize.queries", "resolve_inputs"),
    # sequences and rigs
    "StreamLocalizer": ("nightloc.runtime.sequence.runner", "StreamLocalizer"),
    "SequenceOptions": ("nightloc.runtime.sequence.runner", "SequenceOptions"),
    "SequenceParams": ("nightloc.runtime.sequence.hmm", "SequenceParams"),
    "Rig": ("nightloc.runtime.sequence.rig", "Rig"),
    # evaluation
    "evaluate": ("nightloc.runtime.evaluation.evaluate", "evaluate"),
    # training and export (nightloc[train]: torch)
    "TrainConfig": ("nightloc.train.config", "TrainConfig"),
    "load_config": ("nightloc.train.config", "load_config"),
    "fit": ("nightloc.train.fit", "fit"),
    "export_model": ("nightloc.export.onnx_export", "export_model"),
}

__all__ = sorted(_NAMES)


def __getattr__(name: str) -> Any:
    """Import a public name on first use (``from nightloc import Localizer``)."""
    if name not in _NAMES:
        raise AttributeError(f"module 'nightloc' has no attribute {name!r}")
    module, attr = _NAMES[name]
    try:
        value = getattr(importlib.import_module(module), attr)
    except ImportError as e:
        if module.startswith(("nightloc.train", "nightloc.export")):
            raise ImportError(
                f"nightloc.{name} needs the training extra (torch): pip install 'nightloc[train]' ({e})"
            ) from e
        raise
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_NAMES])
