"""The data model every room shares: records, poses, answers, result files, errors, safe writes."""

from .conditions import (
    DAY_CONDITIONS,
    NIGHT_CONDITIONS,
    PAPER_BINS,
    REFERENCE_CONDITION,
    ROBOTCAR_CONDITIONS,
    BinTable,
    is_night,
    load_bins,
)
from .errors import FormatError, ImageError, MismatchError, NightlocError, OutputError, UnknownConditionError
from .io_utils import atomic_open, read_json, sha256_file, write_json_atomic, write_text_atomic
from .localization import BinChoice, Localization
from .pose import THRESHOLDS, Pose, localized, pose_errors
from .records import Dataset, ImageRecord
from .results import read_results, write_results

__all__ = [
    "BinChoice",
    "BinTable",
    "DAY_CONDITIONS",
    "Dataset",
    "FormatError",
    "ImageError",
    "ImageRecord",
    "Localization",
    "MismatchError",
    "NIGHT_CONDITIONS",
    "NightlocError",
    "OutputError",
    "PAPER_BINS",
    "Pose",
    "REFERENCE_CONDITION",
    "ROBOTCAR_CONDITIONS",
    "THRESHOLDS",
    "UnknownConditionError",
    "atomic_open",
    "is_night",
    "load_bins",
    "localized",
    "pose_errors",
    "read_json",
    "read_results",
    "sha256_file",
    "write_json_atomic",
    "write_results",
    "write_text_atomic",
]
