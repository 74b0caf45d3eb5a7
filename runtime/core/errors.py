"""Exceptions shared by every nightloc step; CLIs turn them into one-line errors."""

from __future__ import annotations


class NightlocError(Exception):
    """Base class: a user-facing problem with a clear one-line message."""


class FormatError(NightlocError):
    """A file does not follow its format; names the file and, when known, the line."""

    def __init__(self, path: object, problem: str, line: int | None = None) -> None:
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {problem}")
        self.path = path
        self.line = line
        self.problem = problem


class UnknownConditionError(NightlocError):
    """A condition or bin name that the bin table does not know."""


class ImageError(NightlocError):
    """An image that cannot be read or used (unreadable, empty, truncated, too large)."""


class ImageArrayError(ImageError, ValueError):
    """An in-memory image array of the wrong shape, type or size (also a ValueError)."""


class MismatchError(NightlocError):
    """Two artefacts that do not belong together (index vs model, checkpoint vs export)."""


class OutputError(NightlocError):
    """An output path that cannot or must not be written (an input, a folder, an existing file)."""


def check_counts(options: object, names: tuple[str, ...]) -> None:
    """ValueError for an attribute of ``options`` named in ``names`` that is given (not None) but
    not an integer >= 1 (the options objects' counts: threads, shard size, queue, ...)."""
    for name in names:
        value = getattr(options, name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
