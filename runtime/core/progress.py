"""Progress for long work: a click bar on a terminal, periodic lines in a log or a pipe.

``click.progressbar`` prints only its label when stderr is not a terminal (CI logs, ``nohup``,
``2> log``), so a long build looked stuck; :class:`LineProgress` prints a line when the work
starts, whenever another ``step`` of it is done or ``seconds`` have passed, and at the end.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from typing import IO, Any

import click


class LineProgress:
    """``label: k/n (p %) ...`` lines, with the elapsed time, for a non-terminal stream."""

    def __init__(
        self, length: int, label: str, file: IO[str] | None = None, step: float = 0.1, seconds: float = 30.0
    ) -> None:
        self.length, self.label = int(length), label
        self.file = file or sys.stderr
        self.step, self.seconds = step, seconds
        self.done = 0
        self._t0 = self._last_t = time.monotonic()
        self._last_done = 0

    def _line(self, what: str) -> None:
        pct = 100.0 * self.done / self.length if self.length else 100.0
        took = time.monotonic() - self._t0
        print(f"{self.label}: {self.done}/{self.length} ({pct:.0f} %) {what} {took:.0f} s", file=self.file)
        self.file.flush()

    def __enter__(self) -> LineProgress:
        print(f"{self.label}: 0/{self.length} ...", file=self.file)
        self.file.flush()
        return self

    def update(self, n: int) -> None:
        self.done += int(n)
        now = time.monotonic()
        due = self.length and self.done - self._last_done >= max(1, self.step * self.length)
        if self.done < self.length and (due or now - self._last_t >= self.seconds):
            self._line("after")
            self._last_t, self._last_done = now, self.done

    def __exit__(self, *exc: Any) -> None:
        self._line("done in" if exc[0] is None else "stopped after")


class _NoBar:
    def update(self, n: int) -> None:
        pass


@contextlib.contextmanager
def progress_bar(length: int, label: str, show: bool = True, file: IO[str] | None = None) -> Iterator[Any]:
    """A progress reporter with ``update(n)``: a click bar on a terminal, lines elsewhere, or nothing."""
    file = file or sys.stderr
    if not show:
        yield _NoBar()
    elif file.isatty():
        with click.progressbar(length=length, label=label, file=file) as bar:
            yield bar
    else:
        with LineProgress(length, label, file) as bar:
            yield bar
