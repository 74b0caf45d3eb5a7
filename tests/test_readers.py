"""open_dataset: kind detection and option checking."""

from __future__ import annotations

import pytest

from conftest import data_dir
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.readers import detect_kind, open_dataset


def test_detect_real_sets():
    assert detect_kind(data_dir("nordland-64x32")) == "nordland"
    assert detect_kind(data_dir("sped-thumbs")) == "sped"
    assert detect_kind(data_dir("robotcar-night-demo")) == "sped"  # query/ + db/ + pairs.csv


def test_detect_folder_and_robotcar(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.jpg").write_bytes(b"")
    assert detect_kind(tmp_path) == "folder"
    (tmp_path / "poses.csv").write_text("name,condition,qw,qx,qy,qz,tx,ty,tz\n")
    assert detect_kind(tmp_path) == "folder"
    (tmp_path / "images" / "overcast-reference").mkdir(parents=True)
    assert detect_kind(tmp_path) == "robotcar"


def test_unknown_things_are_clear_errors(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        open_dataset(tmp_path / "nope")
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(FormatError, match="not a folder"):
        open_dataset(tmp_path / "f.txt")
    with pytest.raises(FormatError, match="not a known dataset"):
        open_dataset(tmp_path)
    with pytest.raises(ValueError, match="unknown dataset kind"):
        open_dataset(tmp_path, kind="kitti")


def test_options_are_checked():
    d = data_dir("sped-thumbs")
    with pytest.raises(ValueError, match="do not apply to a sped dataset"):
        open_dataset(d, cameras=["rear"])
    ds = open_dataset(d, place_tolerance=None, query_condition="night")  # None options are dropped
    assert ds.queries[0].condition == "night"
    assert len(open_dataset(d, test_poses=True, missing="skip").queries) == 606  # generic options
