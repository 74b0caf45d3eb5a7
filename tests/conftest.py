"""Shared test settings: where the real images live (``NIGHTLOC_DATA``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("NIGHTLOC_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (or $NIGHTLOC_DATA); tests using it skip when it is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real data not found at {DATA} (set NIGHTLOC_DATA)")
    return DATA


def data_dir(name: str) -> Path:
    """A folder of the shared data, or skip the test with the reason."""
    p = DATA / name
    if not p.is_dir():
        pytest.skip(f"{p} not found (set NIGHTLOC_DATA)")
    return p
