"""Place-aligned sets on the real Nordland and SPED images (skipped when absent)."""

from __future__ import annotations

import pytest

from conftest import data_dir
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.readers import open_dataset
from nightloc.runtime.readers.placeset import (
    load_nordland,
    load_sped,
    read_sped_night_pairs,
    sped_day_night,
    sped_night_sides,
)


def test_nordland_real():
    root = data_dir("nordland-64x32")
    ds = open_dataset(root)
    assert len(ds.database) == 3576 and len(ds.queries) == 3576 and ds.place_tolerance == 1
    assert {r.condition for r in ds.database} == {"summer"}
    assert {r.condition for r in ds.queries} == {"winter"}
    assert ds.database[0].name == "summer/images-00010.png" and ds.database[0].place == 0
    assert ds.queries[-1].name == "winter/images-35760.png" and ds.queries[-1].place == 3575
    # same file name = same place
    pairs = zip(ds.database, ds.queries, strict=True)
    assert all(d.place == q.place and d.path.name == q.path.name for d, q in pairs)


def test_gardens_point_layout_as_shipped():
    """Three traversals in condition folders (day_left, day_right, night_right): place-aligned."""
    root = data_dir("gardens-point-100-199")
    ds = open_dataset(root, place_tolerance=2)
    assert {r.condition for r in ds.database} == {"day_left"}
    assert {r.condition for r in ds.queries} == {"day_right", "night_right"}
    assert len(ds.database) == 100 and len(ds.queries) == 200 and ds.place_tolerance == 2
    by = {(r.condition, r.path.name): r.place for r in ds.all_records()}
    assert by[("night_right", "Image100.jpg")] == by[("day_left", "Image100.jpg")] == 0
    assert by[("day_right", "Image199.jpg")] == 99
    val = open_dataset(root, places=(70, 100))  # places 170..199
    assert {r.path.name for r in val.database} == {f"Image{i}.jpg" for i in range(170, 200)}


def test_nordland_options():
    root = data_dir("nordland-64x32")
    ds = load_nordland(
        root, db="winter", query="summer", place_tolerance=2, places=(1788, 3576), query_condition="snow"
    )
    assert len(ds.database) == 1788 and ds.database[0].place == 1788 and ds.place_tolerance == 2
    assert ds.database[0].condition == "winter" and ds.queries[0].condition == "snow"
    with pytest.raises(FormatError, match="no such image folder"):
        load_nordland(root, db="autumn")


def test_nordland_missing_files_keep_place_ids(tmp_path):
    for season, names in {"summer": ["a.png", "b.png", "c.png"], "winter": ["a.png", "c.png"]}.items():
        (tmp_path / season).mkdir()
        for n in names:
            (tmp_path / season / n).write_bytes(b"")
    ds = open_dataset(tmp_path, kind="nordland")
    assert [(r.name, r.place) for r in ds.queries] == [("winter/a.png", 0), ("winter/c.png", 2)]


def test_sped_real_with_gap_at_115():
    root = data_dir("sped-thumbs")
    ds = open_dataset(root)
    assert len(ds.database) == 606 and len(ds.queries) == 606 and ds.place_tolerance == 0
    places = [q.place for q in ds.queries]
    assert 115 not in places and places[114] == 114 and places[115] == 116
    db = {r.place: r for r in ds.database}
    for q in ds.queries:
        assert db[q.place].path.name == q.path.name
    pairs = read_sped_night_pairs(root)
    assert len(pairs) == 51 and set(pairs.values()) >= {"query_night_ref_day"}
    # docs/nordland-sped.md: 36 day<->night pairs and 15 night<->night pairs, night on both sides
    assert sum(sped_day_night(c) for c in pairs.values()) == 36
    both = [i for i, c in pairs.items() if sped_night_sides(c) == (True, True)]
    assert len(both) == 15
    sides = [sped_night_sides(c) for c in pairs.values()]
    assert sum(q for q, _ in sides) == 11 + 15 and sum(r for _, r in sides) == 25 + 15


def test_sped_night_pairs_unknown_category_names_the_line(tmp_path):
    (tmp_path / "night_pairs_visual.csv").write_text(
        "index,category,confidence\n4,query_night_ref_day,seen\n8,night_and_night,seen\n"
    )
    with pytest.raises(FormatError, match=r"night_pairs_visual.csv:3: unknown category 'night_and_night'"):
        read_sped_night_pairs(tmp_path)
    assert sped_night_sides("") == (False, False)


def test_robotcar_demo_pairs():
    root = data_dir("robotcar-night-demo")
    ds = open_dataset(root, db_condition="overcast-reference", query_condition="night")
    db = {r.place: r.name for r in ds.database}
    got = {q.name: db[q.place] for q in ds.queries}
    assert got == {
        "query/query1.jpg": "db/db4.jpg",
        "query/query2.jpg": "db/db1.jpg",
        "query/query3.jpg": "db/db3.jpg",
    }
    assert len(set(db)) == 5  # the two distractors have their own places


def _sped(tmp_path, gt):
    for d in ("query", "ref"):
        (tmp_path / d).mkdir()
        for n in ("0000.png", "0002.png"):
            (tmp_path / d / n).write_bytes(b"")
    (tmp_path / "ref" / "0007.png").write_bytes(b"")
    if gt is not None:
        (tmp_path / "ground_truth.csv").write_text(gt)
    return tmp_path


def test_sped_without_ground_truth_pairs_same_names(tmp_path):
    ds = load_sped(_sped(tmp_path, None))
    assert [(q.name, q.place) for q in ds.queries] == [("query/0000.png", 0), ("query/0002.png", 2)]
    assert sorted(r.place for r in ds.database) == [0, 2, 7]


@pytest.mark.parametrize(
    "gt,line,problem",
    [
        ("", None, "empty file"),
        ("a,b\n", 1, "header must have"),
        ("query,ref\nquery/0000.png\n", 2, "expected at least 2 fields"),
        ("query,ref\nquery/0001.png,ref/0000.png\n", 2, "query/0001.png not found"),
        ("query,ref\nquery/0000.png,ref/0000.png\nquery/0000.png,ref/0002.png\n", 3, "paired twice"),
    ],
)
def test_sped_bad_ground_truth(tmp_path, gt, line, problem):
    root = _sped(tmp_path, gt)
    with pytest.raises(FormatError) as e:
        load_sped(root)
    assert problem in str(e.value) and e.value.line == line
