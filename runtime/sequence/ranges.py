"""Index arithmetic the sequence model's modules share."""

from __future__ import annotations

import numpy as np


def expand_ranges(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, index) for every index in ``start[row] .. start[row] + count[row] - 1``."""
    row = np.repeat(np.arange(len(count)), count)
    return row, start[row] + (np.arange(len(row)) - np.repeat(np.cumsum(count) - count, count))
