"""Image records: the one description of an image that readers, train and runtime share."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .pose import Pose


@dataclass(frozen=True)
class ImageRecord:
    """One image of a dataset.

    ``name`` is the dataset's name of the image (``condition/camera/<ts>.jpg`` for RobotCar Seasons),
    ``path`` where its pixels are, ``pose`` its world-to-camera pose when known, ``place``
    an integer place id for place-aligned sets (Nordland, SPED).
    ``points`` holds the ids of the 3D points it sees, for co-visibility, when known.
    ``submission`` is the name the benchmark's result file wants when it differs from
    ``name`` (RobotCar Seasons: ``camera/<ts>.jpg``); readers set it.
    """

    name: str
    path: Path
    condition: str
    camera: str = ""
    pose: Pose | None = None
    place: int | None = None
    points: frozenset[int] | None = None
    submission: str = ""

    @property
    def submission_name(self) -> str:
        """Name in the benchmark's result file (the dataset's reader decides it)."""
        return self.submission or self.name


@dataclass
class Dataset:
    """A database and a query list over one set of images."""

    name: str
    root: Path
    database: list[ImageRecord]
    queries: list[ImageRecord]
    #: frame tolerance for place-aligned sets: |place_q - place_db| <= tolerance is correct
    place_tolerance: int = 0

    def all_records(self) -> list[ImageRecord]:
        return [*self.database, *self.queries]

    def by_name(self) -> dict[str, ImageRecord]:
        return {r.name: r for r in self.all_records()}
