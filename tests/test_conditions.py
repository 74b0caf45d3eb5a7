"""Condition names and bin tables (paper default, TOML override, unknown names)."""

from __future__ import annotations

import pytest

from nightloc.runtime.core.conditions import (
    DAY_CONDITIONS,
    NIGHT_CONDITIONS,
    REFERENCE_CONDITION,
    ROBOTCAR_CONDITIONS,
    BinTable,
    is_night,
    load_bins,
)
from nightloc.runtime.core.errors import FormatError, UnknownConditionError


def test_robotcar_names_partition_into_reference_day_night():
    assert len(ROBOTCAR_CONDITIONS) == 10
    assert set(ROBOTCAR_CONDITIONS) == {REFERENCE_CONDITION, *DAY_CONDITIONS, *NIGHT_CONDITIONS}
    assert not set(DAY_CONDITIONS) & set(NIGHT_CONDITIONS)
    assert is_night("night") and is_night("night-rain") and not is_night("dusk")


def test_paper_bins_match_the_paper_table():
    b = BinTable.paper()
    assert b.names == ("dawn", "snow", "sun", "night", "overcast", "dusk-rain")
    assert b.bin_of("night-rain") == b.bin_of("night") == "night"
    assert b.bin_of("overcast-reference") == "overcast"
    assert b.bin_of("rain") == b.bin_of("dusk") == "dusk-rain"
    assert b.index_of("rain") == 5 and b.index_of("dawn") == 0
    assert sorted(b.conditions) == sorted(ROBOTCAR_CONDITIONS)
    assert b.bin_of("night") == b.bin_of(b.bin_of("night"))  # a bin name maps to itself


def test_unknown_condition_lists_the_known_bins():
    with pytest.raises(UnknownConditionError) as e:
        BinTable.paper().bin_of("fog")
    assert "'fog'" in str(e.value) and "night = night + night-rain" in str(e.value)
    # condition names and bins are listed apart
    assert "known conditions: dawn, snow, sun, night, night-rain, overcast-summer" in str(e.value)
    assert "; known bins: dawn = dawn; snow = snow" in str(e.value)
    with pytest.raises(UnknownConditionError):
        BinTable.paper().members("nope")


def test_single_bin_and_dict_round_trip():
    s = BinTable.single()
    assert len(s) == 1 and all(s.bin_of(c) == "all" for c in ROBOTCAR_CONDITIONS)
    p = BinTable.paper()
    assert BinTable.from_dict(p.to_dict()) == p


def test_invalid_tables_are_refused():
    with pytest.raises(ValueError, match="is in bins"):
        BinTable.from_mapping({"a": ["night"], "b": ["night"]})
    with pytest.raises(ValueError, match="no conditions"):
        BinTable.from_mapping({"a": []})


def test_toml_override(tmp_path):
    f = tmp_path / "bins.toml"
    f.write_text('[bins]\nday = ["overcast-reference", "sun", "summer"]\ndark = ["night", "night-rain"]\n')
    b = load_bins(f)
    assert b.names == ("day", "dark") and b.bin_of("summer") == "day"
    assert load_bins(None) == BinTable.paper()


@pytest.mark.parametrize(
    "text,problem",
    [
        ("[bins\n", "not valid TOML"),
        ("x = 1\n", "expected a [bins] table"),
        ("[bins]\nnight = 'night'\n", "must be a list"),
        ('[bins]\na = ["night"]\nb = ["night"]\n', "is in bins"),
    ],
)
def test_bad_toml_names_the_file(tmp_path, text, problem):
    f = tmp_path / "bins.toml"
    f.write_text(text)
    with pytest.raises(FormatError) as e:
        load_bins(f)
    assert str(f) in str(e.value) and problem in str(e.value)


def test_missing_toml(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        load_bins(tmp_path / "nope.toml")
