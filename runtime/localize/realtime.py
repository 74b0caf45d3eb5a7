"""Replay a bag at its recorded rate into the online sequence localizer, as a live node runs
(``nightloc-run BAG --topic T --realtime``).

Frame ``i`` arrives at ``start + (stamp_i - stamp_0)``. Whenever the localizer is free it takes
the newest frame that has arrived (waiting for the next one when none has); the frames that
arrived while it was busy and are not the newest are dropped (:meth:`StreamLocalizer.skip`, so
the motion model knows the step is longer). The report gives frames used / dropped and each used
frame's latency (arrival to answer) against the camera's frame period. The bag is read and
decoded ahead in a background thread, as a camera driver would deliver frames.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..core.localization import Localization
from ..imaging.prefetch import Decoded, prefetch_stream
from ..readers.rosbag import BagFrame


class Clock(Protocol):
    """Seconds on a monotonic clock, and waiting until a time on it."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class WallClock:
    """The real clock (``time.perf_counter``)."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        dt = t - time.perf_counter()
        if dt > 0:
            time.sleep(dt)


@dataclass
class ReplayReport:
    """What a replay did: frames used and dropped, latencies (s) of the used ones, the period."""

    total: int = 0
    used: int = 0
    dropped: int = 0
    latencies: list[float] = field(default_factory=list)
    #: the stamps (ns) of the frames seen so far, used or dropped
    stamps: list[int] = field(default_factory=list)

    @property
    def period(self) -> float:
        """The median spacing of the frames' stamps (s); 0 with fewer than two frames."""
        return float(np.median(np.diff(self.stamps))) * 1e-9 if len(self.stamps) > 1 else 0.0

    def line(self) -> str:
        """``realtime: 40/120 frames used, 80 dropped; camera 10.0 Hz (period 100 ms); latency ...``."""
        rate = (
            f"camera {1 / self.period:.1f} Hz (period {1000 * self.period:.0f} ms)"
            if self.period
            else "one frame"
        )
        lat = np.asarray(self.latencies) * 1000
        if not len(lat):
            return f"realtime: 0/{self.total} frames used; {rate}"
        p50, p95 = np.percentile(lat, [50, 95])
        per = f" = {p50 / (1000 * self.period):.2f}x the period" if self.period else ""
        keeps = "keeps up" if self.dropped == 0 else f"drops {100 * self.dropped / max(1, self.total):.0f} %"
        return (
            f"realtime: {self.used}/{self.total} frames used, {self.dropped} dropped ({keeps}); {rate}; "
            f"latency (arrival to answer) median {p50:.1f} ms{per}, p95 {p95:.1f} ms, max {lat.max():.1f} ms"
        )


def replay(
    stream: Any,
    frames: Iterable[BagFrame],
    clock: Clock | None = None,
    queue_size: int = 4,
) -> tuple[Iterator[tuple[BagFrame, Localization]], ReplayReport]:
    """(the used frames with their answers, as they come; the report, filled as they do).

    ``stream``: a :class:`~nightloc.runtime.sequence.runner.StreamLocalizer` (``push``, ``skip``);
    ``frames``: decoded frames in time order (:class:`~nightloc.runtime.readers.rosbag.BagImages`);
    ``clock``: the wall clock by default."""
    report = ReplayReport()
    return _run(stream, frames, clock or WallClock(), queue_size, report), report


def _run(
    stream: Any, frames: Iterable[BagFrame], clock: Clock, queue_size: int, report: ReplayReport
) -> Iterator[tuple[BagFrame, Localization]]:
    ahead = prefetch_stream((Decoded(f, None, None, 0.0) for f in frames), queue_size)
    nxt = next(ahead, None)
    if nxt is None:
        return
    s0, t0 = nxt.item.stamp_ns, clock.now()
    stamps = report.stamps

    def arrival(f: BagFrame) -> float:
        return t0 + (f.stamp_ns - s0) * 1e-9

    while nxt is not None:
        clock.sleep_until(arrival(nxt.item))  # nothing new: wait for the next frame
        now = clock.now()
        latest = nxt.item
        stamps.append(latest.stamp_ns)
        nxt = next(ahead, None)
        while nxt is not None and arrival(nxt.item) <= now:  # arrived while busy: keep the newest
            stream.skip()
            report.dropped += 1
            latest = nxt.item
            stamps.append(latest.stamp_ns)
            nxt = next(ahead, None)
        loc = stream.push(latest.rgb8(), timestamp=latest.time, name=latest.name)
        report.used += 1
        report.latencies.append(clock.now() - arrival(latest))
        report.total = report.used + report.dropped
        yield latest, loc
