"""Users' own data: a folder of images with an optional poses.csv."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.readers import open_dataset
from nightloc.runtime.readers.folder import load_folder

HEADER = "name,condition,qw,qx,qy,qz,tx,ty,tz"


def _images(root, names):
    for n in names:
        p = root / n
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.full((8, 8, 3), 100, np.uint8))


@pytest.fixture
def folder(tmp_path):
    root = tmp_path / "mydata"
    _images(root, ["day/0001.jpg", "day/0002.jpg", "night/0001.jpg", "night/0002.png", "extra.jpg"])
    return root


def test_default_roles_by_condition(folder):
    (folder / "poses.csv").write_text(
        f"{HEADER}\n"
        "# comment line\n"
        "day/0001.jpg,overcast-reference,1,0,0,0,1,2,3\n"
        "day/0002.jpg,overcast-reference,0.7071068,0,0,0.7071068,0,0,0\n"
        "\n"
        "night/0001.jpg,night,1,0,0,0,,,\n".replace(",,,\n", ",0,0,0\n")
        + "night/0002.png,night,,,,,,,\n"
    )
    ds = open_dataset(folder)
    assert ds.name == "mydata"
    assert [r.name for r in ds.database] == ["day/0001.jpg", "day/0002.jpg"]
    assert [r.name for r in ds.queries] == ["night/0001.jpg", "night/0002.png"]
    np.testing.assert_allclose(ds.database[0].pose.t, [1, 2, 3])  # t, not the centre
    np.testing.assert_allclose(ds.database[0].pose.center, [-1, -2, -3])
    assert ds.queries[1].pose is None and ds.queries[0].pose is not None
    assert ds.database[0].path == folder / "day" / "0001.jpg"
    assert "extra.jpg" not in ds.by_name()  # unlisted images are ignored
    # --db-condition picks another database condition
    ds = load_folder(folder, db_condition="night")
    assert [r.condition for r in ds.database] == ["night", "night"]


def test_role_camera_and_place_columns(folder):
    (folder / "poses.csv").write_text(
        f"{HEADER},camera,place,role\n"
        "day/0001.jpg,sun,1,0,0,0,0,0,0,front,7,db\n"
        "day/0002.jpg,sun,1,0,0,0,0,0,0,,,query\n"
        "night/0001.jpg,my-night,1,0,0,0,0,0,0,back,3,\n"
    )
    ds = open_dataset(folder)
    assert [(r.name, r.camera, r.place) for r in ds.database] == [("day/0001.jpg", "front", 7)]
    assert [r.name for r in ds.queries] == ["day/0002.jpg", "night/0001.jpg"]
    assert ds.queries[1].condition == "my-night" and ds.queries[1].place == 3


def test_conditions_checked_against_bins(folder):
    (folder / "poses.csv").write_text(
        f"{HEADER}\nday/0001.jpg,overcast-reference,1,0,0,0,0,0,0\nnight/0001.jpg,fog,1,0,0,0,0,0,0\n"
    )
    assert len(open_dataset(folder).queries) == 1  # user names are fine without a bin table
    with pytest.raises(FormatError) as e:
        open_dataset(folder, bins=BinTable.paper())
    assert e.value.line == 3 and "unknown condition 'fog'" in str(e.value)


@pytest.mark.parametrize(
    "text,line,problem",
    [
        ("", None, "empty file"),
        ("name,condition\n", 1, "lacks column(s) qw"),
        (f"{HEADER},colour\n", 1, "unknown column(s) colour"),
        (f"{HEADER}\nday/0001.jpg,sun,1,0,0\n", 2, "expected 9 fields, got 5"),
        (f"{HEADER}\nday/0001.jpg,sun,1,0,0,0,x,0,0\n", 2, "bad number"),
        (f"{HEADER}\nday/0001.jpg,sun,1,0,0,0,0,0,\n", 2, "all of qw"),
        (f"{HEADER}\nday/0001.jpg,sun,0,0,0,0,0,0,0\n", 2, "zero norm"),
        (f"{HEADER}\nday/0001.jpg,sun,2,0,0,0,0,0,0\n", 2, "has norm 2, not 1"),
        (f"{HEADER}\n#c\nday/0001.jpg,sun,0.5,0.5,0.5,0.49,0,0,0\n", 3, "has norm 0.995"),
        (f"{HEADER}\nday/0001.jpg,sun,1,0,0,0,inf,0,0\n", 2, "non-finite"),
        (f"{HEADER}\nday/0001.jpg,,1,0,0,0,0,0,0\n", 2, "empty condition"),
        (f"{HEADER}\n,sun,1,0,0,0,0,0,0\n", 2, "empty name"),
        (f"{HEADER}\nday/0009.jpg,sun,1,0,0,0,0,0,0\n", 2, "not found"),
        (
            f"{HEADER}\n#c\nday/0001.jpg,sun,,,,,,,\nday/0001.jpg,sun,,,,,,,\n",
            4,
            "listed twice (first on line 3)",
        ),
        (f"{HEADER},role\nday/0001.jpg,sun,,,,,,,,ref-ish\n", 2, "role must be db or query"),
        (f"{HEADER},place\nday/0001.jpg,sun,,,,,,,,x\n", 2, "place must be an integer"),
        (f"{HEADER}\n", None, "no image rows"),
    ],
)
def test_bad_csv_names_file_and_line(folder, text, line, problem):
    p = folder / "poses.csv"
    p.write_text(text)
    with pytest.raises(FormatError) as e:
        open_dataset(folder)
    assert problem in str(e.value) and e.value.line == line and str(e.value).startswith(str(p))


def test_missing_images_can_be_skipped(folder):
    (folder / "poses.csv").write_text(
        f"{HEADER}\nday/0001.jpg,overcast-reference,,,,,,,\nday/0404.jpg,overcast-reference,,,,,,,\n"
    )
    ds = open_dataset(folder, missing="skip")
    assert [r.name for r in ds.database] == ["day/0001.jpg"]


def test_plain_folder(folder):
    ds = open_dataset(folder)
    assert len(ds.database) == 5 and ds.queries == [] and ds.database[0].pose is None
    assert {r.condition for r in ds.database} == {"overcast-reference"}
    q = open_dataset(folder, condition="night")
    assert q.database == [] and len(q.queries) == 5 and q.queries[0].condition == "night"
    with pytest.raises(FormatError, match="unknown condition"):
        open_dataset(folder, condition="fog", bins=BinTable.paper())
    empty = folder.parent / "empty"
    empty.mkdir()
    with pytest.raises(FormatError, match="no images found"):
        load_folder(empty)
