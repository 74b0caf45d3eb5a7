"""A robot's loop end to end on the synthetic world's bags: day bag -> nightloc-index -> night bag
through nightloc-run (single images, and --sequence online) -> nightloc-eval against the bag
world's camera_poses.csv, with the off-the-shelf model (nightloc-train init, exported at 160 px).

The bag run must score exactly what the same drives as RobotCar-layout folders score (the bag's
frames are the layout's JPEGs, so the descriptors, matches and poses are the same whatever the
kernels), and well above chance at night.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

pytest.importorskip("rosbags", reason="the [ros] extra (rosbags) is not installed")

from nightloc.runtime.cli.evaluate import cli as eval_cli  # noqa: E402
from nightloc.runtime.cli.index import cli as index_cli  # noqa: E402
from nightloc.runtime.cli.run import cli as run_cli  # noqa: E402
from nightloc.synth import synthesize  # noqa: E402
from nightloc.synth.rosbag import image_topic  # noqa: E402
from nightloc.synth.world import CAMERAS  # noqa: E402

pytestmark = pytest.mark.slow

TOPICS = [a for c in CAMERAS for a in ("--topic", image_topic(c))]
#: (5 m, 10 deg) by chance: a random database image of the right camera (1/3) within 5 m (about
#: 4 of the 16 places): about 8 %; the off-the-shelf model localizes 8 of 12 night images here
MIN_NIGHT_COARSE = 40.0


def _ok(cmd, args: list) -> str:
    r = CliRunner().invoke(cmd, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    from nightloc.export.cli import main as export_cli
    from nightloc.train.cli import main as train_cli

    tmp = tmp_path_factory.mktemp("ots")
    _ok(train_cli, ["init", "--max-side", "160", "--scales", "1", "-o", tmp / "m.pt"])
    _ok(export_cli, [tmp / "m.pt", "-o", tmp / "onnx", "--max-side", "160", "--scales", "1"])
    return tmp / "onnx"


def _score(results: Path, gt: Path) -> dict:
    js = results.with_suffix(".eval.json")
    _ok(eval_cli, [results, "--gt", gt, "--json", js])
    return json.loads(js.read_text())["poses"]


def test_bag_loop_scores_as_the_folder_layout(model, tmp_path):
    bags = synthesize(tmp_path / "bags", quick=True, layout="rosbag")
    folder = synthesize(tmp_path / "folder", quick=True)
    bag_ix, folder_ix = tmp_path / "bag_ix", tmp_path / "folder_ix"
    _ok(index_cli, ["--model", model, "--db", bags / "overcast-reference", *TOPICS, "--pose-topic", "/odom",
                    "--condition", "overcast-reference", "-o", bag_ix, "-q"])  # fmt: skip
    _ok(index_cli, ["--model", model, "--db", folder, "-o", folder_ix, "-q"])
    common = ["--condition", "night", "--model", model, "-q"]
    for mode in ([], ["--sequence", "online"]):
        tag = mode[-1] if mode else "single"
        rb, rf = tmp_path / f"bag_{tag}.txt", tmp_path / f"folder_{tag}.txt"
        _ok(run_cli, [bags / "night", *TOPICS, *common, "--index", bag_ix, "-o", rb, *mode])
        _ok(run_cli, [folder / "images" / "night", *common, "--index", folder_ix, "-o", rf, *mode])
        b, f = _score(rb, bags), _score(rf, folder)
        assert b["gt_with_result"] == f["gt_with_result"] == 12
        assert b["conditions"]["night"]["localized_pct"] == f["conditions"]["night"]["localized_pct"], tag
        assert b["conditions"]["night"]["localized_pct"][2] >= MIN_NIGHT_COARSE, (tag, b["conditions"])
