"""runtime/describe/classifier.py: the built-in day/night classifier, bin choice, missing classifiers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError, NightlocError
from nightloc.runtime.core.localization import BinChoice
from nightloc.runtime.describe.classifier import (
    BUILTIN_FILE,
    BuiltinDayNight,
    check_fallback,
    day_night_bins,
    no_classifier_message,
)
from nightloc.runtime.imaging.images import list_images, read_image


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
    assert "held out all:" in r.output and (tmp_path / "daynight.onnx").is_file()
    made, shipped = json.loads(out.read_text()), json.loads(BUILTIN_FILE.read_text())
    assert made["held_out_accuracy"] == shipped["held_out_accuracy"]
    for key in ("format", "version", "stats_version", "side", "classes", "trained_on"):
        assert made[key] == shipped[key], key
    # the graphs agree on real day and night photos (bytes may differ with the exporter)
    table = BinTable.from_mapping({"day": ["day_left"], "night": ["night_right"]})
    ours, theirs = BuiltinDayNight(table, out), BuiltinDayNight(table)
    gp = data_dir("gardens-point-100-199")
    for p in [gp / "day_left" / "Image175.jpg", gp / "night_right" / "Image175.jpg"]:
        img = read_image(p)
        assert ours.classify(img) == pytest.approx(theirs.classify(img), abs=1e-5)


def _builtin_copy(tmp_path, **change):
    """A copy of the shipped classifier files in ``tmp_path`` with JSON fields changed."""
    import shutil

    raw = json.loads(BUILTIN_FILE.read_text())
    shutil.copy(BUILTIN_FILE.with_name(raw["file"]), tmp_path / raw["file"])
    raw.update(change)
    f = tmp_path / "daynight.json"
    f.write_text(json.dumps(raw))
    return f


def test_builtin_file_of_another_version_or_a_changed_graph_is_refused(tmp_path):
    table = BinTable.paper()
    with pytest.raises(FormatError, match="image_stats v1"):
        BuiltinDayNight(table, _builtin_copy(tmp_path, stats_version=1))
    with pytest.raises(FormatError, match="nightloc-daynight v2 file .*version 1"):
        BuiltinDayNight(table, _builtin_copy(tmp_path, version=1))
    f = _builtin_copy(tmp_path)
    with open(tmp_path / "daynight.onnx", "r+b") as g:
        g.seek(-20, 2)
        g.write(b"\0" * 20)
    with pytest.raises(
        FormatError,
        match=r"daynight.onnx: corrupt built-in day/night graph: sha256 does not match daynight.json",
    ):
        BuiltinDayNight(table, f)
    (tmp_path / "daynight.onnx").unlink()
    with pytest.raises(FormatError, match="graph missing"):
        BuiltinDayNight(table, f)
