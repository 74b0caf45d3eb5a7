"""Images to descriptors: the model's manifest, ONNX sessions, shared weights, whitening, conditions."""

from .classifier import AUTO, BuiltinDayNight, load_classifier
from .describer import Describer
from .manifest import MANIFEST_NAME, Manifest, load_manifest
from .session import ARENA_ENV, BranchSessions, cpu_flags
from .whitening import apply_whitening

__all__ = [
    "ARENA_ENV",
    "AUTO",
    "BranchSessions",
    "BuiltinDayNight",
    "Describer",
    "MANIFEST_NAME",
    "Manifest",
    "apply_whitening",
    "cpu_flags",
    "load_classifier",
    "load_manifest",
]
