"""runtime/condition.py: the built-in day/night classifier, bin choice, missing classifiers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.condition import (
    BUILTIN_FILE,
    BinChoice,
    BuiltinDayNight,
    check_fallback,
    day_night_bins,
    no_classifier_message,
)
from nightloc.runtime.conditions import BinTable
from nightloc.runtime.errors import FormatError, NightlocError
from nightloc.runtime.images import list_images, read_image


def test_bin_choice_falls_back_to_two_bins_below_the_threshold():
    c = BinChoice({"day": 0.3, "night": 0.6, "sun": 0.1})
    assert c.ranked == ["night", "day", "sun"] and c.top == "night"
    assert c.to_search(None) == ["night"]
    assert c.to_search(0.5) == ["night"]
    assert c.to_search(0.7) == ["night", "day"]
    assert BinChoice({"all": 1.0}).to_search(1.0) == ["all"]
    for bad in (0.0, -1.0, 1.5):
        with pytest.raises(NightlocError, match="--auto-fallback"):
            check_fallback(bad)


def test_day_and_night_bins_of_a_model():
    assert day_night_bins(BinTable.paper()) == ("overcast", "night")
    gp = BinTable.from_mapping({"day": ["day_left", "day_right"], "night": ["night_right"]})
    assert day_night_bins(gp) == ("day", "night")
    seasons = BinTable.from_mapping({"summer": ["summer"], "winter": ["winter"]})
    assert day_night_bins(seasons) is None
    one = BinTable.from_mapping({"all": ["overcast-reference", "night"]})
    assert day_night_bins(one) is None  # day and night in one bin: nothing to choose
    msg = no_classifier_message(seasons)
    assert "summer" in msg and "winter" in msg and "nightloc-train classifier" in msg
    with pytest.raises(NightlocError, match="no condition classifier and no day/night bins"):
        BuiltinDayNight(seasons)


def test_builtin_classifier_on_real_photos_no_training_saw():
    """Gardens Point places 170..199 and the RobotCar frames are held out of its training."""
    gp = data_dir("gardens-point-100-199")
    rc = data_dir("robotcar-day-night-unpaired")
    clf = BuiltinDayNight(BinTable.paper())
    samples = [
        (p, "night" in p.parent.name)
        for f in ("day_left", "day_right", "night_right")
        for p in sorted((gp / f).glob("Image1[7-9]?.jpg"))
    ]
    samples += [(p, s == "night") for s in ("day", "night") for p in list_images(rc / s)]
    assert len(samples) == 3 * 30 + 16
    said_night = np.array([BinChoice(clf.classify(read_image(p))).top == "night" for p, _ in samples])
    truth = np.array([n for _, n in samples])
    assert np.mean(said_night == truth) >= 0.90
    assert np.mean(said_night[truth]) >= 0.8 and np.mean(~said_night[~truth]) >= 0.9


def test_shipped_classifier_is_what_the_training_command_makes(tmp_path):
    from nightloc.train.cli import main as train_cli

    data_dir("sped-thumbs")
    out = tmp_path / "daynight.json"
    r = CliRunner().invoke(train_cli, ["daynight", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "held out all:" in r.output
    made, shipped = json.loads(out.read_text()), json.loads(BUILTIN_FILE.read_text())
    for key in ("mean", "scale", "W1", "b1", "w2", "b2"):
        np.testing.assert_allclose(made["head"][key], shipped["head"][key], rtol=1e-9, atol=1e-12)
    assert made["held_out_accuracy"] == shipped["held_out_accuracy"]
    assert made["stats_version"] == shipped["stats_version"]


def test_builtin_file_of_another_feature_version_is_refused(tmp_path):
    raw = json.loads(BUILTIN_FILE.read_text())
    raw["stats_version"] = 1
    f = tmp_path / "daynight.json"
    f.write_text(json.dumps(raw))
    with pytest.raises(FormatError, match="image_stats v1"):
        BuiltinDayNight(BinTable.paper(), f)
