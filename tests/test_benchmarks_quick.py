"""The index-scale benchmark's quick mode and the report generator, end to end (no timing asserts)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import data_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import index_scale  # noqa: E402
from benchmarks.common import cpu_times, percentile, round_robin, steal_fraction, summarize  # noqa: E402
from benchmarks.report import ORDER, render  # noqa: E402


@pytest.fixture(scope="module")
def index_json(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "index_scale.json"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "index_scale.py"),
        "--quick",
        "--sizes",
        "1500",
        "--base-dim",
        "256",
        "--dims",
        "256,64",
        "--ef",
        "16,64",
        "--queries",
        "80",
        "--latency-queries",
        "20",
        "--json",
        str(out),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "machine:" in proc.stdout and "cpus (affinity" in proc.stdout
    return out


def test_index_scale_quick_json(index_json: Path) -> None:
    doc = json.loads(index_json.read_text())
    assert doc["benchmark"] == "index_scale" and doc["params"]["quick"] is True
    assert doc["machine"]["threads"]["cores"] >= 1 and doc["machine"]["cpu_model"]
    rows = doc["results"]
    # structured at both dims, plus the uniform contrast at both dims
    assert {(r["data"], r["dim"]) for r in rows} == {
        ("structured", 256),
        ("structured", 64),
        ("uniform", 256),
        ("uniform", 64),
    }
    for r in rows:
        assert r["n"] == 1500
        assert r["exact"]["recall@1"] == 1.0 and r["exact"]["recall@10"] == 1.0
        assert r["build_s"] > 0 and r["index_bytes_estimate"] > r["exact_matrix_bytes"]
        assert r["index_file_bytes"] > 0
        assert [h["ef"] for h in r["hnsw"]] == [16, 64]
        for h in r["hnsw"]:
            assert 0.0 <= h["recall@1"] <= 1.0 and 0.0 <= h["recall@10"] <= 1.0
            assert h["latency"]["n"] == 20 and h["latency"]["p95_ms"] >= h["latency"]["p50_ms"] > 0
        # a larger search beam never finds fewer true neighbours on the same graph
        assert r["hnsw"][1]["recall@10"] >= r["hnsw"][0]["recall@10"]
    st = {r["dim"]: r for r in rows if r["data"] == "structured"}
    # the true place exists: exact search finds it for most queries on structured data
    assert st[256]["exact"]["place_recall@1"] > 0.5


def test_report_has_the_tables(index_json: Path, tmp_path: Path) -> None:
    (tmp_path / "index_scale.json").write_text(index_json.read_text())
    md_path = tmp_path / "RESULTS.md"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "report.py"),
            "--results",
            str(tmp_path),
            "--out",
            str(md_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    md = md_path.read_text()
    assert "## 3. Index scale: HNSW vs exact search" in md
    assert "| data | n | dim | build s |" in md and "| data | n | dim | search | p50 |" in md
    assert "HNSW ef=16" in md and "HNSW ef=64" in md and "Quick mode" in md
    # sections without JSON are marked, not silently dropped
    assert md.count("_Not run in this results folder") == len(ORDER) - 1  # all sections but the one given
    assert "## Machine" in md and "CPU:" in md


def test_generator_structure() -> None:
    model = index_scale.DescriptorModel.synthetic(dim=128, rank=32, seed=1)
    data = index_scale.StructuredSet(model, n=600, n_queries=50, seed=1)
    x = data.chunk(0, 600)
    q = data.queries()
    assert x.dtype == np.float32 and (x >= 0).all()  # GeM-like: non-negative
    assert np.allclose(np.linalg.norm(x, axis=1), 1, atol=1e-5)
    # views of one place are closer than views of random other places
    same = np.sum(x[0::3][:100] * x[1::3][:100], 1).mean()
    other = np.sum(x[0::3][:100] * x[0::3][100:200], 1).mean()
    assert same > other
    # deterministic: the same chunk twice is identical
    assert np.array_equal(data.chunk(300, 450), data.chunk(300, 450))
    assert q.shape == (50, 128)
    w = index_scale.Whitening.fit(data.fit_sample(800), 32)
    y = w(x)
    assert y.shape == (600, 32) and np.allclose(np.linalg.norm(y, axis=1), 1, atol=1e-4)


def test_recall_and_stats_helpers() -> None:
    exact = np.array([[0.9, 0.8, 0.7], [0.5, 0.4, 0.3]], np.float32)
    found = np.array([[0.9, 0.7, 0.1], [0.4, 0.3, 0.2]], np.float32)
    assert index_scale.recall_at(found, exact, 1) == 0.5
    assert index_scale.recall_at(found, exact, 3) == pytest.approx((2 / 3 + 2 / 3) / 2)
    assert percentile([1, 2, 3, 4], 50) == pytest.approx(np.percentile([1, 2, 3, 4], 50))
    assert percentile([5, 1, 9, 3, 7], 95) == pytest.approx(np.percentile([5, 1, 9, 3, 7], 95))
    s = summarize([0.001, 0.002, 0.003])
    assert s["p50_ms"] == pytest.approx(2.0) and s["n"] == 3
    calls: list[str] = []
    times = round_robin(
        {"a": lambda i: calls.append(f"a{i}"), "b": lambda i: calls.append(f"b{i}")}, [0, 1, 2], warmup=1
    )
    assert len(times["a"]) == len(times["b"]) == 3
    # interleaved, rotating order after the warm-up pass
    assert calls[2:] == ["a0", "b0", "b1", "a1", "a2", "b2"]


def test_cpu_steal_is_measured_and_reported(index_json: Path, tmp_path: Path) -> None:
    before = [100, 0, 20, 500, 0, 0, 0, 30]
    after = [400, 0, 40, 700, 0, 0, 0, 230]  # 200 of 720 jiffies stolen
    assert steal_fraction(before, after) == pytest.approx(200 / 720, abs=1e-3)
    assert steal_fraction(None, after) is None and steal_fraction(before, before) is None
    now = cpu_times()
    if now is not None:  # Linux: eight non-negative counters, steal within [0, 1]
        assert len(now) == 8 and min(now) >= 0
        assert 0.0 <= (steal_fraction(now, [v + 1 for v in now]) or 0.0) <= 1.0
    (tmp_path / "index_scale.json").write_text(index_json.read_text())
    run = {
        "command": "x",
        "duration_s": 9,
        "benchmarks": [{"name": "index_scale", "rc": 0, "duration_s": 9, "cpu_steal": 0.43}],
    }
    assert "index_scale: ok (9 s, cpu steal 43%)" in render(tmp_path, run)


def test_results_carry_no_absolute_paths_of_this_machine():
    from benchmarks.common import ROOT, _clean, portable

    doc = {
        "command": f"{ROOT}/.venv/bin/python benchmarks/latency.py --json {ROOT}/benchmarks/results/x.json",
        "images": [str(ROOT.parent / "shared" / "data" / "robotcar-night-demo" / "query")],
        "cwd": str(ROOT),
        "n": 3,
    }
    out = portable(doc)
    assert out["command"] == ".venv/bin/python benchmarks/latency.py --json benchmarks/results/x.json"
    assert out["images"] == ["../shared/data/robotcar-night-demo/query"] and out["cwd"] == "."
    assert out["n"] == 3 and _clean(doc) == out  # every result writer goes through _clean


def test_report_renders_the_footprint_and_int8_tables(tmp_path: Path) -> None:
    """The footprint section renders the measured JSON (tables of disk, memory, arenas, GFLOP/s)."""
    import shutil

    shutil.copy(ROOT / "benchmarks" / "results" / "footprint.json", tmp_path / "footprint.json")
    md = render(tmp_path)
    assert "## 6. Deployment footprint" in md and "_Not run in this results folder" in md
    assert "| backbone | N_S | one network | own blocks per bin |" in md
    assert "| resnet50 | 1 | 93.9 MB |" in md and "6.00 -> 1.05" in md
    assert "| backbone | GMAC | ms | bound ms | GFLOP/s | of GEMM |" in md
    assert md.count("_Not run in this results folder") == len(ORDER) - 1  # all sections but the one given


def test_condition_auto_benchmark_json_renders(tmp_path: Path) -> None:
    """benchmarks/condition_auto.py (real-image parts) writes JSON that the report renders."""
    out = tmp_path / "condition_auto.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "condition_auto.py"), "--json", str(out)]
    cmd += ["--skip", "synthetic", "--skip", "localization", "--skip", "cost"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    if "not found" in proc.stderr and proc.returncode != 0:
        pytest.skip(f"real data missing: {proc.stderr[-200:]}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(out.read_text())["results"]
    real = r["real_day_night"]
    assert real["all"]["n"] == sum(v["n"] for k, v in real.items() if k != "all")
    assert sum(sum(row.values()) for row in real["all"]["confusion"].values()) == real["all"]["n"]
    assert r["real_model_classifier"]["gardens-point"]["n"] == 90
    md = render(tmp_path)
    assert "## 8. `--condition auto`" in md and "| gardens-point | 90 |" in md


def test_int8_recovery_recall_counts_by_place_ids() -> None:
    """Queries and database may be different place lists (``--test-from``): the frame tolerance
    is on place ids, not on list positions."""
    from benchmarks import int8_recovery

    d_places = list(range(100, 110))
    q_places = [101, 105, 109]  # places with gaps, as when calibration places are left out
    d = np.eye(10, dtype=np.float32)
    q = d[[1, 5, 2]]  # the last query's top-1 is place 102: 7 frames from 109
    r, top = int8_recovery.recall1(q, d, q_places, d_places)
    assert list(top) == [1, 5, 2] and r == pytest.approx(2 / 3)
    r, _ = int8_recovery.recall1(d[[3, 5, 9]], d, q_places, d_places)  # 103 is within 2 of 101
    assert r == 1.0


def test_report_renders_the_int8_float_layers_sweep(tmp_path: Path) -> None:
    """The stored int8_float_layers.json (a retired screening) renders as one row per count and bias."""
    import json
    import shutil

    src = ROOT / "benchmarks" / "results" / "int8_float_layers.json"
    shutil.copy(src, tmp_path / src.name)
    doc = json.loads(src.read_text())
    md = render(tmp_path)
    assert "## 7m. int8: how many first Convs to keep in float" in md
    assert "| first Convs in float | bias correction | 1 - cosine to fp32 |" in md
    for r in doc["results"]:
        assert f"| {r['fp32_first']} | {r['bias_correction']} |" in md
    # the measured sweep itself: more float layers, less error, at either bias correction
    for bias in {r["bias_correction"] for r in doc["results"]}:
        errs = [r["cosine_error"] for r in doc["results"] if r["bias_correction"] == bias]
        assert errs == sorted(errs, reverse=True)


def test_train_speed_times_the_four_ways_side_by_side(tmp_path: Path) -> None:
    out = tmp_path / "train_speed.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "train_speed.py"), "--side", "32", "--tuple-images", "3"]
    cmd += ["--steps", "1", "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == "train_speed" and doc["params"]["side"] == 32
    rows = doc["results"]
    assert list(rows) == [
        "nchw, a pass per tuple",
        "nchw, a pass per step",
        "nhwc, a pass per tuple",
        "nhwc, a pass per step",
    ]
    assert all(r["per_image"]["p50_ms"] > 0 and r["per_image"]["n"] == 1 for r in rows.values())
    assert rows["nchw, a pass per tuple"]["speedup_vs_nchw_a_pass_per_tuple"] == 1.0


def test_sequence_benchmark_takes_a_model_trained_on_gardens_points_folder_conditions(tmp_path: Path) -> None:
    """A model trained by ``benchmarks/gardens_point.py`` names its conditions by the folders
    (day_left, night_right), not RobotCar's: ``benchmarks/sequence.py --model`` describes the
    walk through those names (it raised UnknownConditionError on 'overcast-reference'). With
    N_S=0 every condition runs the same network, so the rows equal those of the default bins."""
    data_dir("gardens-point-100-199")
    bins = tmp_path / "bins.toml"
    bins.write_text('[bins]\nday = ["day_left", "day_right"]\nnight = ["night_right"]\n')
    bindir = Path(sys.executable).parent

    def cold_start_rows(name: str, *init_args: str) -> list[dict]:
        ckpt, onnx, out = tmp_path / f"{name}.pt", tmp_path / name, tmp_path / f"{name}.json"
        init = [str(bindir / "nightloc-train"), "init", "--n-specific", "0", *init_args, "-o", str(ckpt)]
        subprocess.run(init, check=True, capture_output=True, timeout=120)
        export = [str(bindir / "nightloc-export"), str(ckpt), "-o", str(onnx)]
        subprocess.run(
            [*export, "--max-side", "96", "--scales", "1"], check=True, capture_output=True, timeout=120
        )
        cmd = [sys.executable, str(ROOT / "benchmarks" / "sequence.py"), "--model", str(onnx)]
        cmd += ["--gp-places", "180-199", "--parts", "cold_start", "--json", str(out)]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return json.loads(out.read_text())["results"]["cold_start"]["runs"][0]["rows"]

    folders = cold_start_rows("folders", "--bins", str(bins))
    assert {r["db"] for r in folders} == {"day_left", "day_right"} and len(folders) == 6
    assert folders == cold_start_rows("default")
