"""nightloc-eval: percentages against hand-computed poses, Recall@k, plots, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import fail_fsync_of
from nightloc.runtime.cli.evaluate import cli
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.pose import Pose, quat_to_rot, rot_to_quat
from nightloc.runtime.core.records import Dataset, ImageRecord
from nightloc.runtime.core.results import write_results
from nightloc.runtime.evaluation.evaluate import (
    evaluate,
    evaluate_poses,
    evaluate_recall,
    match_line,
    plot_cdfs,
)
from tiny_model import make_pose, write_rgb


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _moved(p: Pose, metres: float = 0.0, degrees: float = 0.0) -> Pose:
    """``p`` with its centre moved ``metres`` along x and rotated ``degrees`` about y."""
    R = _rot_y(degrees) @ quat_to_rot(p.q)
    return Pose.from_center(rot_to_quat(R), p.center + np.array([metres, 0.0, 0.0]))


# (condition, index, metres, degrees) ; None = no estimate
CASES = [
    ("night", 0, 0.0, 0.0),  # all three
    ("night", 1, 0.3, 0.0),  # 2nd, 3rd
    ("night", 2, 0.0, 3.0),  # 2nd, 3rd
    ("night", 3, 6.0, 0.0),  # none
    ("night", 4, None, None),  # missing -> failure
    ("night-rain", 5, 0.0, 0.0),  # all three
    ("dawn", 6, 0.1, 1.0),  # all three
    ("dawn", 7, 4.0, 0.0),  # 3rd only
    ("dawn", 8, None, None),  # missing
]


def _queries(root: Path = Path("/x")) -> list[ImageRecord]:
    return [
        ImageRecord(
            f"{c}/rear/{1000 + i}.jpg",
            root / c / "rear" / f"{1000 + i}.jpg",
            c,
            "rear",
            Pose.from_list(make_pose(i)),
        )
        for c, i, _, _ in CASES
    ]


def _results(queries: list[ImageRecord]) -> dict[str, Pose]:
    out = {}
    for q, (_, _, m, d) in zip(queries, CASES, strict=True):
        if m is not None:
            out[q.submission_name] = _moved(q.pose, m, d)
    return out


def test_percentages_match_hand_computation():
    qs = _queries()
    rep = evaluate_poses(_results(qs), [*qs, ImageRecord("sun/rear/1.jpg", Path("/y"), "sun")])
    c = rep["conditions"]
    assert c["night"]["n"] == 5 and c["night"]["estimated"] == 4
    np.testing.assert_allclose(c["night"]["localized_pct"], [20.0, 60.0, 60.0])
    np.testing.assert_allclose(c["night-rain"]["localized_pct"], [100.0, 100.0, 100.0])
    np.testing.assert_allclose(c["dawn"]["localized_pct"], [100 / 3, 100 / 3, 200 / 3])
    s = rep["summary"]
    np.testing.assert_allclose(s["night-all"]["localized_pct"], [200 / 6, 400 / 6, 400 / 6])
    np.testing.assert_allclose(s["day-all"]["localized_pct"], [100 / 3, 100 / 3, 200 / 3])
    np.testing.assert_allclose(s["all"]["localized_pct"], [300 / 9, 500 / 9, 600 / 9])
    assert rep["queries_without_gt"] == 1 and rep["results_not_in_gt"] == 0
    dt, dr = rep["errors"]["night"][2]
    assert dt == pytest.approx(0.0, abs=1e-9) and dr == pytest.approx(3.0, abs=1e-6)
    assert np.isinf(rep["errors"]["night"][4][0])


def test_recall_with_place_tolerance():
    db = [ImageRecord(f"ref/{p:04d}.png", Path("/r"), "summer", place=p) for p in range(20)]
    qs = [ImageRecord(f"query/{p:04d}.png", Path("/q"), "winter", place=p) for p in (0, 5, 10, 15, 18)]
    ds = Dataset("t", Path("/t"), db, qs, place_tolerance=1)

    def row(q, places):
        return {"name": q, "topk_names": [f"ref/{p:04d}.png" for p in places]}

    rows = [
        row("query/0000.png", [0] + list(range(10, 19))),  # hit at 1
        row("0000.png", [0] * 10),  # not a dataset name: reported, not guessed
        row("query/0005.png", [8, 9, 5, 1, 2, 3, 1, 2, 3, 1]),  # hit at 3
        row("query/0010.png", [0, 1, 2, 3, 4, 5, 11, 1, 2, 3]),  # within tolerance at 7
        row("query/0015.png", [2] * 10),  # miss
    ]  # 0018 missing -> miss
    rep = evaluate_recall(rows, ds)
    assert rep["all"] == {"R@1": 20.0, "R@5": 40.0, "R@10": 60.0}
    assert rep["rows_not_in_dataset"] == 1 and rep["unmatched_examples"] == ["0000.png"]
    assert rep["answered"] == 4 and rep["tolerance"] == 1
    ds.place_tolerance = 0
    assert evaluate_recall(rows, ds)["all"]["R@10"] == 40.0


def _gt_folder(root: Path) -> Path:
    lines = ["name,condition,qw,qx,qy,qz,tx,ty,tz,camera,place,role"]
    for c, i, _, _ in CASES:
        name = f"{c}/rear/{1000 + i}.jpg"
        write_rgb(root / name, np.zeros((4, 4, 3), np.uint8))
        lines.append(f"{name},{c},{','.join(map(repr, make_pose(i)))},rear,,query")
    (root / "poses.csv").write_text("\n".join(lines) + "\n")
    return root


def test_cli_table_json_and_plots(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "results.txt"
    write_results(res, _results(_queries()))
    (tmp_path / "results.jsonl").write_text(
        json.dumps({"name": "night/rear/1000.jpg", "timings_ms": {"decode": 1.0, "describe": 3.0}}) + "\n"
    )
    r = CliRunner().invoke(
        cli,
        [str(res), "--gt", str(gt), "--json", str(tmp_path / "rep.json"), "--plots", str(tmp_path / "plots")],
    )
    assert r.exit_code == 0, r.output
    lines = {ln.split()[0]: ln.split()[1:] for ln in r.output.splitlines() if ln.strip()}
    assert lines["night"] == ["5", "20.0", "60.0", "60.0"]
    assert lines["night-all"] == ["6", "33.3", "66.7", "66.7"]
    assert lines["day-all"] == ["3", "33.3", "33.3", "66.7"]
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["poses"]["summary"]["all"]["n"] == 9
    assert rep["timings_ms"] == {"decode": 1.0, "describe": 3.0}
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert "plots skipped: matplotlib is not installed" in r.output
    else:
        assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
            "cdf_position.png",
            "cdf_rotation.png",
        ]


def test_plot_cdfs_writes_pngs(tmp_path):
    pytest.importorskip("matplotlib")
    errs = {"night": [[0.1, 1.0], [float("inf"), float("inf")]], "dawn": [[3.0, 4.0]]}
    files = plot_cdfs(errs, tmp_path)
    assert [f.name for f in files] == ["cdf_position.png", "cdf_rotation.png"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)


def test_bad_result_file_names_line(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    res.write_text("rear/1000.jpg 1 0 0 0 0 0 0\nrear/1001.jpg 1 0 0\n")
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt)])
    assert r.exit_code == 2 and "r.txt:2" in r.output


def test_evaluate_library_returns_dict(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    qs = _queries()
    write_results(res, {qs[0].submission_name: qs[0].pose})  # one exact night estimate
    rep = evaluate(res, gt)
    assert rep["poses"]["conditions"]["night"]["localized_pct"] == [20.0, 20.0, 20.0]  # 4 failures
    assert rep["poses"]["gt_with_result"] == 1 and rep["poses"]["not_run"] == {"dawn": 3, "night-rain": 1}


def test_empty_result_file_is_an_error_naming_it(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    write_results(res, {})
    with pytest.raises(FormatError, match=f"{res}: empty result file"):
        evaluate(res, gt)
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt)])
    assert r.exit_code == 2 and f"Error: {res}: empty result file" in r.output


def test_synthetic_world_end_to_end(tmp_path):
    """synthesize -> index the reference traversal -> run every query -> eval (tiny model: plumbing)."""
    from nightloc import synth
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from nightloc.runtime.core.conditions import ROBOTCAR_CONDITIONS
    from nightloc.runtime.readers import open_dataset
    from tiny_model import TINY_BINS, make_tiny_model

    world = synth.synthesize(tmp_path / "world", seed=0, quick=True)
    bins = dict(TINY_BINS)
    bins["other"] = [c for c in ROBOTCAR_CONDITIONS if not any(c in v for v in bins.values())]
    model = make_tiny_model(tmp_path / "model", bins=bins)
    ds = open_dataset(world)
    r = CliRunner().invoke(
        index_cli,
        ["--model", str(model), "--db", str(world), "-o", str(tmp_path / "idx"), "--threads", "1", "-q"],
    )
    assert r.exit_code == 0, r.output
    assert f"indexed {len(ds.database)} images (0 skipped" in r.output
    queries = [str(world / "images" / c) for c in sorted({q.condition for q in ds.queries})]
    res = tmp_path / "results.txt"
    r = CliRunner().invoke(
        run_cli,
        [
            *queries,
            "--condition-from-path",
            "--model",
            str(model),
            "--index",
            str(tmp_path / "idx"),
            "-o",
            str(res),
            "--threads",
            "1",
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    assert len(res.read_text().splitlines()) == len(ds.queries)
    rep = evaluate(res, world)
    # evaluation also scores the held-out test split, whose poses only the synthetic world publishes
    gt = [q for q in open_dataset(world, test_poses=True).queries if q.pose is not None]
    # --split test keeps the held-out split only (the train queries then do not count as failures)
    from nightloc.runtime.readers.robotcar import split_names

    test_names = split_names(world)["test"]
    rep_test = evaluate(res, world, split="test")
    assert rep_test["poses"]["summary"]["all"]["n"] == len(test_names) > 0
    assert rep_test["poses"]["summary"]["all"]["n"] < rep["poses"]["summary"]["all"]["n"]
    assert rep["poses"]["queries_with_gt"] == len(gt) and rep["poses"]["results_not_in_gt"] == len(
        ds.queries
    ) - len(gt)
    assert rep["poses"]["summary"]["night-all"]["n"] == sum(
        q.condition in ("night", "night-rain") for q in gt
    )
    assert rep["poses"]["summary"]["all"]["estimated"] == len(gt)

    # one camera folder given with --condition: the dataset (found above it) names the results
    # rear/<ts>.jpg as the benchmark wants, and nightloc-eval matches them exactly
    base = ["--model", str(model), "--index", str(tmp_path / "idx"), "--threads", "1", "-q"]
    night = tmp_path / "night.txt"
    r = CliRunner().invoke(
        run_cli, [str(world / "images" / "night" / "rear"), "--condition", "night", *base, "-o", str(night)]
    )
    assert r.exit_code == 0, r.output
    assert f"result names: the RobotCar Seasons layout of {world}" in r.output
    names = [line.split()[0] for line in night.read_text().splitlines()]
    rear = sorted(q.submission_name for q in ds.queries if q.condition == "night" and q.camera == "rear")
    assert sorted(names) == rear and all(n.startswith("rear/") for n in names)
    rep_night = evaluate(night, world)
    assert rep_night["poses"]["results_not_in_gt"] == 0
    assert rep_night["poses"]["gt_with_result"] == sum(
        q.condition == "night" and q.camera == "rear" for q in gt
    )
    # a result file with the dataset's own names (night/rear/<ts>.jpg, as the JSONL holds them):
    # reported with the name it probably meant, never guessed; a bare timestamp is ambiguous
    # (three cameras share it) and gets no hint
    for prefix, hint in (
        ("night/", r" \(names must match exactly: 'night/rear/\d+\.jpg' is probably 'rear/"),
        ("", ""),
    ):
        bare = tmp_path / "bare.txt"
        lines = night.read_text().splitlines()
        bare.write_text("".join(prefix + (ln if prefix else ln.split("/", 1)[1]) + "\n" for ln in lines))
        with pytest.raises(FormatError, match="no result name is a query.*" + hint) as err:
            evaluate(bare, world)
        assert bool(hint) == ("probably" in str(err.value))
    named = tmp_path / "named.txt"
    folder = world / "images" / "night" / "rear"
    r = CliRunner().invoke(
        run_cli, [str(folder), "--condition", "night", *base, "-o", str(named), "--dataset", str(world)]
    )
    assert r.exit_code == 0 and named.read_text() == night.read_text()
    # an image outside any dataset keeps its name as given; --dataset refuses an image outside it
    import shutil

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.copy(next((world / "images" / "night" / "rear").iterdir()), elsewhere / "copy.jpg")
    r = CliRunner().invoke(
        run_cli, [str(elsewhere), "--condition", "night", *base, "-o", str(tmp_path / "x.txt")]
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "x.txt").read_text().split()[0] == "copy.jpg"
    r = CliRunner().invoke(
        run_cli,
        [
            str(elsewhere),
            "--condition",
            "night",
            *base,
            "-o",
            str(tmp_path / "y.txt"),
            "--dataset",
            str(world),
        ],
    )
    assert r.exit_code == 2 and f"not inside the dataset {world}" in r.output
    assert not (tmp_path / "y.txt").exists()


def test_names_match_exactly_and_near_misses_are_reported():
    pose = Pose.from_list(make_pose(1))
    gt = [ImageRecord("night/rear/1.jpg", Path("/a"), "night", "rear", pose, submission="rear/1.jpg")]
    assert evaluate_poses({"rear/1.jpg": pose}, gt)["summary"]["all"]["localized_pct"] == [100.0] * 3
    rep = evaluate_poses({"left/1.jpg": pose}, gt)  # another camera: never matched, no hint
    assert rep["results_not_in_gt"] == 1 and rep["summary"]["all"]["estimated"] == 0
    assert rep["unmatched_hint"] is None
    for near in ("1.jpg", "/data/images/night/rear/1.jpg", "night/rear/1.jpg"):
        rep = evaluate_poses({near: pose}, gt)
        assert rep["summary"]["all"]["estimated"] == 0, near  # not guessed
        assert rep["unmatched_hint"] == [near, "rear/1.jpg"]
        assert "probably 'rear/1.jpg'" in match_line(rep, "r.txt")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_outputs_never_replace_inputs(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    write_results(res, _results(_queries()))
    jsonl = tmp_path / "r.jsonl"
    jsonl.write_text(json.dumps({"name": "night/rear/1000.jpg", "timings_ms": {"decode": 1.0}}) + "\n")
    before = {p: _sha(p) for p in (res, jsonl, gt / "poses.csv")}
    for extra in (
        ["--json", str(res)],
        ["--json", str(jsonl)],
        ["--json", str(gt / "report.json")],
        ["--plots", str(gt)],
        ["--json", str(gt / "poses.csv")],
    ):
        r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), *extra, "--overwrite"])
        assert r.exit_code == 2 and "the input" in r.output and "condition" not in r.output, r.output
    assert {p: _sha(p) for p in before} == before
    assert not (gt / "report.json").exists() and not (gt / "cdf_position.png").exists()


def test_existing_report_needs_overwrite(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    write_results(res, _results(_queries()))
    rep = tmp_path / "rep.json"
    rep.write_text("{}")
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--json", str(rep)])
    assert r.exit_code == 2 and f"{rep} (--json): already exists (pass --overwrite" in r.output
    assert rep.read_text() == "{}" and "night" not in r.output  # refused before scoring
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--json", str(rep), "--overwrite"])
    assert r.exit_code == 0 and json.loads(rep.read_text())["poses"]["summary"]["all"]["n"] == 9


def test_night_only_run_marks_other_conditions_not_run(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    qs = _queries()
    night = {k: v for k, v in _results(qs).items() if k in {q.submission_name for q in qs[:5]}}
    write_results(res, night)  # night queries only (4 estimates, one failure)
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--json", str(tmp_path / "rep.json")])
    assert r.exit_code == 0, r.output
    lines = {ln.split()[0]: ln.split()[1:] for ln in r.output.splitlines() if ln.strip()}
    assert lines["night"] == ["5", "20.0", "60.0", "60.0"]
    assert lines["night-all"] == lines["all"] == ["5", "20.0", "60.0", "60.0"]  # dawn left out of all
    assert lines["dawn"] == ["3", "not", "run"] and lines["night-rain"] == ["1", "not", "run"]
    assert lines["day-all"] == ["3", "not", "run"]
    assert "0.0" not in {tok for ln in r.output.splitlines() for tok in ln.split()}
    rep = json.loads((tmp_path / "rep.json").read_text())["poses"]
    assert rep["not_run"] == {"dawn": 3, "night-rain": 1} and "day-all" not in rep["summary"]
    # a failed query listed in results.jsonl makes its condition count as run (a failure, not "not run")
    failed = {"name": "night-rain/rear/1005.jpg", "error": "boom"}
    (tmp_path / "r.jsonl").write_text(json.dumps(failed) + "\n")
    rep = evaluate(res, gt)["poses"]
    assert rep["not_run"] == {"dawn": 3}
    assert rep["conditions"]["night-rain"]["localized_pct"] == [0.0, 0.0, 0.0]


def test_unmatched_names_are_counted_and_listed(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "r.txt"
    p = Pose.from_list(make_pose(0))
    extra = {f"front/{i}.jpg": p for i in range(7)}
    write_results(res, {**_results(_queries()), **extra})
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt)])
    assert r.exit_code == 0, r.output
    assert f"7 of 9 ground-truth queries have a result in {res}" in r.output
    assert "7 result names are not in the ground truth: front/0.jpg, front/1.jpg" in r.output
    assert "(and 2 more)" in r.output
    write_results(res, extra)
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt)])
    assert r.exit_code == 2 and "no result name is a query of" in r.output and "front/0.jpg" in r.output


# -- place-aligned sets and --split through the CLI -------------------------------------------
N_PLACES = 12
#: winter query of place 3 shows place 9 (a miss: 6 places away), that of place 6 shows place 7
#: (a hit at R@1 within the Nordland tolerance of 1 frame); the others show their own place
SHOWN = {3: 9, 6: 7}


def _frame(p: int) -> str:
    return f"images-{(p + 1) * 10:05d}.png"


@pytest.fixture(scope="module")
def nordland_run(tmp_path_factory):
    """A Nordland-style folder (summer database, winter queries), indexed and run with a tiny model."""
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from tiny_model import make_images, make_tiny_model, noisy

    root = tmp_path_factory.mktemp("nordland")
    images = make_images(N_PLACES, seed=5)
    gt = root / "nordland"
    for p, img in enumerate(images):
        write_rgb(gt / "summer" / _frame(p), img)
        write_rgb(gt / "winter" / _frame(p), noisy(images[SHOWN.get(p, p)], seed=p))
    model = make_tiny_model(root / "model", bins={"day": ["summer"], "night": ["winter"]})
    runner = CliRunner()
    r = runner.invoke(
        index_cli, ["--model", str(model), "--db", str(gt), "-o", str(root / "idx"), "--threads", "1", "-q"]
    )
    assert r.exit_code == 0, r.output
    res = root / "run" / "results.txt"
    res.parent.mkdir()
    args = [str(gt / "winter"), "--condition", "winter", "--model", str(model), "--index", str(root / "idx")]
    r = runner.invoke(run_cli, [*args, "-o", str(res), "--threads", "1", "-q"])
    assert r.exit_code == 0, r.output
    return {"gt": gt, "results": res, "jsonl": res.with_suffix(".jsonl")}


def _place(name: str) -> int:
    return int(name.rsplit("-", 1)[1].split(".")[0]) // 10 - 1


def test_cli_recall_on_a_place_aligned_set(nordland_run, tmp_path):
    gt, res = nordland_run["gt"], nordland_run["results"]
    rows = [json.loads(x) for x in nordland_run["jsonl"].read_text().splitlines()]
    assert len(rows) == N_PLACES and all(x["pose"] is None for x in rows)  # no poses: recall only
    # Recall@k recomputed from the run's own top-k lists, tolerance 1 frame
    want = {}
    for k in (1, 5, 10):
        hits = [any(abs(_place(n) - _place(x["name"])) <= 1 for n in x["topk_names"][:k]) for x in rows]
        want[f"R@{k}"] = 100.0 * np.mean(hits)
    assert want["R@1"] == pytest.approx(100.0 * (N_PLACES - 1) / N_PLACES)  # only place 3 misses
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--json", str(tmp_path / "rep.json")])
    assert r.exit_code == 0, r.output
    lines = {ln.split()[0]: ln.split()[1:] for ln in r.output.splitlines() if ln.strip()}
    assert lines["recall"] == ["(tol", "1)", "n", "R@1", "R@5", "R@10"]  # the Recall@k table, not poses
    assert lines["winter"] == lines["all"] == [f"{want[k]:.1f}" for k in ("R@1", "R@5", "R@10")]
    assert "ground-truth queries have a result" not in r.output  # no pose table on a place set
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert "poses" not in rep and rep["recall"]["tolerance"] == 1 and rep["recall"]["n"] == N_PLACES
    assert rep["recall"]["all"] == pytest.approx(want) and rep["recall"]["answered"] == N_PLACES


def test_cli_recall_needs_the_runs_jsonl(nordland_run, tmp_path):
    gt = nordland_run["gt"]
    res = tmp_path / "results.txt"  # the result file alone, without its results.jsonl
    res.write_bytes(nordland_run["results"].read_bytes())
    missing = tmp_path / "x.jsonl"
    for extra, error in (
        ([], f"{tmp_path / 'results.jsonl'}: Recall@k needs the run's results.jsonl (pass --jsonl)"),
        (["--jsonl", str(missing)], f"{missing}: JSON-lines file not found"),  # a mistyped --jsonl
    ):
        args = [str(res), "--gt", str(gt), "--json", str(tmp_path / "rep.json"), *extra]
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 2 and "Traceback" not in r.output
        assert f"Error: {error}" in r.output
        assert not (tmp_path / "rep.json").exists()
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--jsonl", str(nordland_run["jsonl"])])
    assert r.exit_code == 0 and "recall (tol 1)" in r.output


def test_cli_split_train_on_the_synthetic_world(tmp_path):
    """Exact poses for the robotcar_v2_train.txt queries, 10 m off for every other query:
    --split train scores 100 % on the train queries only, --split test 0 %, all in between."""
    from nightloc import synth
    from nightloc.runtime.readers import open_dataset
    from nightloc.runtime.readers.robotcar import split_names

    world = synth.synthesize(tmp_path / "world", seed=0, quick=True)
    queries = [q for q in open_dataset(world, test_poses=True).queries if q.pose is not None]
    lists = split_names(world)
    train = lists["train"]
    assert 0 < sum(q.name in train for q in queries) < len(queries)
    res = tmp_path / "results.txt"
    write_results(
        res, {q.submission_name: q.pose if q.name in train else _moved(q.pose, 10.0) for q in queries}
    )
    n_train = sum(q.name in train for q in queries)
    reps = {}
    for split in ("train", "test", "all"):
        out = tmp_path / f"{split}.json"
        r = CliRunner().invoke(cli, [str(res), "--gt", str(world), "--split", split, "--json", str(out)])
        assert r.exit_code == 0, r.output
        reps[split] = json.loads(out.read_text())["poses"]
        if split == "train":
            assert f"{n_train} of {n_train} ground-truth queries have a result" in r.output
        if split != "all":  # the queries left out are named as such, not as unknown to the ground truth
            other = {"train": "test", "test": "train"}[split]
            n_other = sum(q.name in lists[other] for q in queries)
            n_neither = sum(q.name not in lists["train"] | lists["test"] for q in queries)
            assert 0 < n_other and 0 < n_neither  # left/right images: posed by the rig, in no list
            assert (
                f"; {n_other + n_neither} results are queries that --split {split} leaves out "
                f"({n_other} in the {other} split, {n_neither} in neither split list)"
            ) in r.output, r.output
            assert "not in the ground truth" not in r.output, r.output
            assert reps[split]["results_not_in_gt"] == 0
    assert reps["train"]["summary"]["all"]["n"] == n_train
    assert reps["train"]["summary"]["all"]["localized_pct"] == [100.0, 100.0, 100.0]
    assert set(reps["train"]["conditions"]) == {q.condition for q in queries if q.name in train}
    assert reps["test"]["summary"]["all"]["localized_pct"] == [0.0, 0.0, 0.0]
    assert reps["all"]["summary"]["all"]["n"] == len(queries)
    np.testing.assert_allclose(reps["all"]["summary"]["all"]["localized_pct"], 100.0 * n_train / len(queries))


@pytest.mark.parametrize("failing", ["cdf_rotation.png", "rep.json"])
def test_a_write_failure_leaves_no_plots_folder_nor_report(tmp_path, monkeypatch, failing):

    pytest.importorskip("matplotlib")
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "results.txt"
    write_results(res, _results(_queries()))
    fail_fsync_of(monkeypatch, failing)
    plots, rep = tmp_path / "out" / "plots", tmp_path / "rep.json"
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--plots", str(plots), "--json", str(rep)])
    assert r.exit_code == 2, r.output
    where = plots / failing if failing.endswith(".png") else rep
    assert r.output.strip().splitlines()[-1] == (
        f"Error: {where}: cannot write (No space left on device); nothing was left half-written"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt", "results.txt"]  # no out/, plots/, rep.json


def _strict(text: str):
    """json.loads that refuses Infinity / NaN (as Node's JSON.parse does)."""

    def refuse(name: str):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_json_report_is_strict_json_with_null_for_non_finite(tmp_path):
    gt = _gt_folder(tmp_path / "gt")
    res = tmp_path / "results.txt"
    write_results(res, _results(_queries()))  # one query without an estimate: infinite errors
    r = CliRunner().invoke(cli, [str(res), "--gt", str(gt), "--json", str(tmp_path / "rep.json")])
    assert r.exit_code == 0, r.output
    text = (tmp_path / "rep.json").read_text()
    rep = _strict(text)
    assert "Infinity" not in text and "NaN" not in text
    errors = rep["poses"]["errors"]
    assert None in _flat(errors)  # the query without an estimate: its errors are null
    assert "null" in " ".join(CliRunner().invoke(cli, ["-h"]).output.split())


def _flat(x):
    if isinstance(x, dict):
        return [v for y in x.values() for v in _flat(y)]
    if isinstance(x, list):
        return [v for y in x for v in _flat(y)]
    return [x]
