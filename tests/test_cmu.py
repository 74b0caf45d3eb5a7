"""Extended CMU Seasons reader on the synthetic twin: slices, centres, dates, names, errors."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.readers import detect_kind, find_layout, open_dataset
from nightloc.runtime.readers.cmu import CONDITIONS_FILE, camera_and_time, read_ground_truth
from nightloc.synth import synthesize


@pytest.fixture(scope="module")
def cmu_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmu")
    return {
        "cmu": synthesize(root / "cmu", seed=4, quick=True, layout="cmu"),
        "robotcar": synthesize(root / "robotcar", seed=4, quick=True),
    }


def test_slices_poses_from_centres_and_conditions_from_dates(cmu_world):
    cw, rw = cmu_world["cmu"], cmu_world["robotcar"]
    assert detect_kind(cw) == "cmu"
    ds = open_dataset(cw)
    src = open_dataset(rw, test_poses=True)
    lr = [r for r in src.database if r.camera in ("left", "right")]
    assert len(ds.database) == len(lr)
    assert {r.name.split("/")[0] for r in ds.all_records()} == {"slice2", "slice3"}
    # the ground truth holds the centre: the reader's t is -R c, so centres round-trip
    centres = sorted(tuple(np.round(r.pose.center, 5)) for r in ds.database)
    assert centres == sorted(tuple(np.round(r.pose.center, 5)) for r in lr)
    gt = read_ground_truth(cw / "slice2" / "ground-truth-database-images-slice2.txt")
    name, (pose, _) = next(iter(gt.items()))
    line = (cw / "slice2" / "ground-truth-database-images-slice2.txt").read_text().splitlines()[0].split()
    np.testing.assert_allclose(pose.center, [float(v) for v in line[5:8]], atol=1e-6)
    assert not np.allclose(pose.t, pose.center)
    # camera and date from the name; the date table gives the RobotCar conditions back
    q = ds.queries[0]
    assert q.camera in ("c0", "c1") and camera_and_time(q.name)[1].year >= 2014
    assert {x.condition for x in ds.queries} == {x.condition for x in src.queries}
    assert q.submission_name == q.name.rsplit("/", 1)[1] and q.pose is None
    assert all(x.pose is not None for x in open_dataset(cw, test_poses=True).queries)
    assert find_layout(q.path) == (cw, "cmu")


def test_without_a_date_table_queries_are_one_condition(cmu_world, tmp_path):
    import shutil

    root = tmp_path / "cmu"
    shutil.copytree(cmu_world["cmu"], root)
    (root / CONDITIONS_FILE).unlink()
    assert {q.condition for q in open_dataset(root).queries} == {"query"}
    lst = root / "slice3" / "test-images-slice3.txt"
    lst.write_text(lst.read_text() + "img_99999_c0_1417781692553810us.jpg\n")
    n = len(lst.read_text().splitlines())
    with pytest.raises(FormatError, match=rf"test-images-slice3.txt:{n}: image slice3/query/img_99999"):
        open_dataset(root)
    bad = root / "intrinsics.txt"
    bad.write_text("c0 PINHOLE 96 96 37.5 37.5 48 48\n")
    with pytest.raises(FormatError, match="intrinsics.txt:1: expected 'camera OPENCV"):
        open_dataset(root, missing="skip")


def test_run_and_eval_name_queries_by_file_name(cmu_world, tmp_path):
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from nightloc.runtime.evaluation.evaluate import evaluate
    from tiny_model import make_tiny_model

    cw = cmu_world["cmu"]
    model = make_tiny_model(tmp_path / "m")
    r = CliRunner().invoke(
        index_cli, ["--model", str(model), "--db", str(cw), "-o", str(tmp_path / "i"), "-q"]
    )
    assert r.exit_code == 0, r.output
    res = tmp_path / "r.txt"
    args = ["--model", str(model), "--index", str(tmp_path / "i"), "-o", str(res), "--threads", "1", "-q"]
    # one results file for all slices
    r = CliRunner().invoke(
        run_cli, [str(cw / "slice2" / "query"), str(cw / "slice3" / "query"), "--condition", "night", *args]
    )
    assert r.exit_code == 0, r.output
    names = [line.split()[0] for line in res.read_text().splitlines()]
    assert len(names) == len(open_dataset(cw).queries) and all(n.startswith("img_") for n in names)
    rep = evaluate(res, cw)
    assert rep["poses"]["results_not_in_gt"] == 0 and rep["poses"]["gt_with_result"] == len(names)
