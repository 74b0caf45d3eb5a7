"""Capturing conditions and the bins that merge them (one network branch per bin)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from .errors import FormatError, UnknownConditionError
from .io_utils import read_toml

REFERENCE_CONDITION = "overcast-reference"

#: The ten RobotCar Seasons conditions (the reference traversal first).
ROBOTCAR_CONDITIONS: tuple[str, ...] = (
    "overcast-reference",
    "dawn",
    "dusk",
    "night",
    "night-rain",
    "overcast-summer",
    "overcast-winter",
    "rain",
    "snow",
    "sun",
)

NIGHT_CONDITIONS: tuple[str, ...] = ("night", "night-rain")
#: the query condition of Aachen Day-Night's day queries (its night queries are ``night``)
DAY = "day"
DAY_CONDITIONS: tuple[str, ...] = (
    "dawn",
    "dusk",
    "overcast-summer",
    "overcast-winter",
    "rain",
    "snow",
    "sun",
)

#: The paper's merge table: dawn | snow | sun | night+night-rain | overcast-* | dusk+rain.
PAPER_BINS: dict[str, tuple[str, ...]] = {
    "dawn": ("dawn",),
    "snow": ("snow",),
    "sun": ("sun",),
    "night": ("night", "night-rain"),
    "overcast": ("overcast-summer", "overcast-winter", "overcast-reference"),
    "dusk-rain": ("dusk", "rain"),
}


@dataclass(frozen=True)
class BinTable:
    """An ordered set of condition bins; each condition belongs to exactly one bin."""

    bins: tuple[tuple[str, tuple[str, ...]], ...]

    def __post_init__(self) -> None:
        seen: dict[str, str] = {}
        names = [b for b, _ in self.bins]
        if not names:
            raise ValueError("a bin table needs at least one bin")
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate bin names in {names}")
        for b, conds in self.bins:
            if not conds:
                raise ValueError(f"bin {b!r} has no conditions")
            for c in conds:
                if c in seen:
                    raise ValueError(f"condition {c!r} is in bins {seen[c]!r} and {b!r}")
                seen[c] = b

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Iterable[str]]) -> BinTable:
        """Build from ``{bin: [conditions]}`` (order kept)."""
        return cls(tuple((str(b), tuple(str(c) for c in cs)) for b, cs in mapping.items()))

    @classmethod
    def paper(cls) -> BinTable:
        """The paper's default table."""
        return cls.from_mapping(PAPER_BINS)

    @classmethod
    def single(cls, name: str = "all", conditions: Iterable[str] = ROBOTCAR_CONDITIONS) -> BinTable:
        """One bin holding every condition (the condition-agnostic model, N_c = 1)."""
        return cls.from_mapping({name: tuple(conditions)})

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> BinTable:
        """Read ``[bins]`` tables: ``night = ["night", "night-rain"]``."""
        path = Path(path)
        data = read_toml(path, "bin file not found")
        bins = data.get("bins")
        if not isinstance(bins, dict) or not bins:
            raise FormatError(path, "expected a [bins] table such as night = ['night', 'night-rain']")
        for b, cs in bins.items():
            if not isinstance(cs, list) or not all(isinstance(c, str) for c in cs):
                raise FormatError(path, f"bin {b!r} must be a list of condition names")
        try:
            return cls.from_mapping(bins)
        except ValueError as e:
            raise FormatError(path, str(e)) from None

    # -- queries -------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b for b, _ in self.bins)

    @property
    def conditions(self) -> tuple[str, ...]:
        return tuple(c for _, cs in self.bins for c in cs)

    def __len__(self) -> int:
        return len(self.bins)

    def __contains__(self, name: object) -> bool:
        """Whether :meth:`bin_of` knows ``name`` (a condition or a bin)."""
        return name in self.conditions or name in self.names

    def members(self, bin_name: str) -> tuple[str, ...]:
        for b, cs in self.bins:
            if b == bin_name:
                return cs
        raise UnknownConditionError(f"unknown bin {bin_name!r}; {self.describe()}")

    def bin_of(self, name: str) -> str:
        """Bin for a condition name, or the name itself when it is a bin."""
        for b, cs in self.bins:
            if name in cs:
                return b
        if name in self.names:
            return name
        raise UnknownConditionError(f"unknown condition {name!r}; {self.describe()}")

    def index_of(self, name: str) -> int:
        """Position of the bin of a condition (or bin) name."""
        return self.names.index(self.bin_of(name))

    def night_bin(self, name: str = "") -> str | None:
        """The night bin: ``name``'s bin when given, else the bin named ``night``, else the bin
        holding the condition ``night``, else the only bin whose name contains "night" (None if
        there is none)."""
        if name:
            return self.bin_of(name)
        if "night" in self.names:
            return "night"
        if "night" in self.conditions:
            return self.bin_of("night")
        found = [b for b in self.names if "night" in b.lower()]
        return found[0] if len(found) == 1 else None

    def describe(self) -> str:
        parts = [f"{b} = {' + '.join(cs)}" for b, cs in self.bins]
        return f"known conditions: {', '.join(self.conditions)}; known bins: " + "; ".join(parts)

    # -- (de)serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict[str, list[str]]:
        return {b: list(cs) for b, cs in self.bins}

    @classmethod
    def from_dict(cls, d: Mapping[str, Iterable[str]]) -> BinTable:
        return cls.from_mapping(d)


def load_bins(path: str | os.PathLike | None) -> BinTable:
    """The bin table from a TOML file, or the paper's default when ``path`` is None."""
    return BinTable.paper() if path is None else BinTable.from_toml(path)


def is_night(condition: str) -> bool:
    """True for the benchmark's "night all" conditions."""
    return condition in NIGHT_CONDITIONS
