"""nightloc-index --engine ray: shards described by Ray actors, an index byte-identical to a local build.

One local Ray instance (2 CPUs) serves the whole module; every build uses one actor.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

ray = pytest.importorskip("ray", reason="engine ray needs the [ray] extra (pip install 'nightloc[ray]')")

from nightloc.runtime.cli.index import cli  # noqa: E402
from nightloc.runtime.core.errors import FormatError, ImageError, NightlocError  # noqa: E402
from nightloc.runtime.describe.describer import Describer  # noqa: E402
from nightloc.runtime.index import build_index  # noqa: E402
from nightloc.runtime.index import ray_extract as extract_ray  # noqa: E402
from nightloc.runtime.index import shards as index_mod  # noqa: E402
from nightloc.runtime.index.database import load_database  # noqa: E402
from nightloc.runtime.index.ray_extract import ShardWorker, plan_actors, plan_object_store  # noqa: E402
from nightloc.runtime.index.shards import work_dir_of  # noqa: E402
from tiny_model import make_db_folder, make_images, make_tiny_model  # noqa: E402

N = 24
SHARD = 10  # 3 shards: 10 + 10 + 4
ONE = {"actors": 1}


@pytest.fixture(scope="module")
def cluster():
    """One local 2-CPU Ray instance for the module (the engine reuses it and leaves it running)."""
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    store = plan_object_store(extract_ray.shm_free_bytes())
    extra = {"_plasma_directory": store.plasma_directory} if store.plasma_directory else {}
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=store.bytes,
        logging_level=logging.WARNING,
        **extra,
    )
    # the test workers below live in this module, which the Ray workers cannot import
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    ray.shutdown()


@pytest.fixture(scope="module")
def world(tmp_path_factory, cluster):
    root = tmp_path_factory.mktemp("w")
    images = make_images(N, seed=11)
    model = make_tiny_model(root / "model")
    db = make_db_folder(root / "data", images)
    idx = root / "local"
    build_index(model, db, idx, threads=1, shard_size=SHARD, progress=False)
    return {"root": root, "images": images, "model": model, "db": db, "idx": idx}


def _meta(idx: Path) -> dict:
    meta = json.loads((idx / "index.json").read_text())
    meta.pop("created")
    return meta


def assert_same_index(a: Path, b: Path) -> None:
    for name in ("hnsw.bin", "records.jsonl"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ma, mb = _meta(a), _meta(b)
    assert (ma["hnsw_sha256"], ma["records_sha256"]) == (mb["hnsw_sha256"], mb["records_sha256"])
    assert ma == mb


# -- test workers (run inside Ray actors) ---------------------------------------------------
class LoggingWorker(ShardWorker):
    """Appends every shard number it is asked for to ``$root/calls.log``."""

    log: str = ""

    def describe(self, number, lo, recs, bins, strict):
        with open(self.log, "a") as f:
            f.write(f"{number}\n")
        return super().describe(number, lo, recs, bins, strict)


def _logging_worker(path: Path) -> type:
    return type("LoggingWorker", (LoggingWorker,), {"log": str(path)})


class DiesOnceWorker(ShardWorker):
    """Its process dies on the first call of the build (a marker file remembers that it did)."""

    marker: str = ""

    def describe(self, number, lo, recs, bins, strict):
        if not os.path.exists(self.marker):
            Path(self.marker).write_text(str(number))
            os._exit(1)
        return super().describe(number, lo, recs, bins, strict)


class AlwaysDiesWorker(ShardWorker):
    def describe(self, number, lo, recs, bins, strict):
        os._exit(1)


class WrongModelWorker(ShardWorker):
    """A node where the model folder is missing."""

    def __init__(self, model_dir, precision, threads, cwd=None):
        super().__init__(model_dir + "/not-here", precision, threads, cwd)


# -- sizing, without Ray ---------------------------------------------------------------------
def test_actor_count_and_threads():
    assert plan_actors(2, None, None, 3) == extract_ray.ActorPlan(1, 2)
    assert plan_actors(8, None, None, 30) == extract_ray.ActorPlan(7, 1)
    assert plan_actors(8, 3, None, 30) == extract_ray.ActorPlan(3, 2)
    assert plan_actors(8, 3, 4, 30) == extract_ray.ActorPlan(3, 4)
    assert plan_actors(8, None, None, 2).actors == 2  # never more actors than shards
    assert plan_actors(1, None, None, 5) == extract_ray.ActorPlan(1, 1)  # one CPU: cannot be avoided
    p = plan_actors(2, 2, None, 5)
    assert (p.actors, p.threads) == (1, 2) and "--actors 2 would take every CPU" in p.note
    assert "using 7" in plan_actors(8, 12, None, 30).note


def test_object_store_stays_in_shm_or_moves_to_tmp_explicitly():
    big = plan_object_store(24 * 2**30)
    assert (big.bytes, big.plasma_directory, big.note) == (extract_ray.STORE_BYTES, None, None)
    mid = plan_object_store(300 * 2**20)  # shrunk to fit /dev/shm
    assert mid.plasma_directory is None and mid.bytes == int(0.9 * 300 * 2**20)
    small = plan_object_store(64 * 2**20, tmp="/scratch")  # Docker's default /dev/shm
    assert small.plasma_directory == "/scratch" and small.bytes >= extract_ray.RAY_MIN_STORE_BYTES
    assert small.note.startswith("note: /dev/shm has only 64 MiB free") and "/scratch" in small.note
    assert plan_object_store(None).plasma_directory is None  # not Linux: Ray's choice


def test_nightloc_errors_survive_the_trip_from_a_worker():
    e = FormatError(Path("/m/manifest.json"), "bad", 3)
    back = extract_ray._rebuild_error(*pickle.loads(pickle.dumps(extract_ray._portable_error(e))))
    assert type(back) is FormatError and str(back) == str(e) and (back.path, back.line) == (e.path, 3)


def test_missing_ray_is_one_line_error_before_any_work(world, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(NightlocError, match=r"^engine ray needs ray: pip install 'nightloc\[ray\]'$"):
        build_index(world["model"], world["db"], tmp_path / "i", engine="ray")
    assert list(tmp_path.iterdir()) == []


# -- builds on the module's Ray instance -----------------------------------------------------
def test_ray_build_is_byte_identical_to_local(world, tmp_path):
    s = build_index(
        world["model"],
        world["db"],
        tmp_path / "r",
        threads=1,
        shard_size=SHARD,
        engine="ray",
        engine_options=ONE,
    )
    assert s.indexed == N and s.resumed_shards == 0
    assert_same_index(world["idx"], tmp_path / "r")
    assert not work_dir_of(tmp_path / "r").exists()


def test_actor_threads_do_not_change_the_bits(world, tmp_path):
    """Actors left to choose their threads (2 here) give the shards a 1-thread local run gives."""
    d = Describer(world["model"], threads=1)
    recs = load_database(world["db"])[1]
    bins = [d.bin_for(r.condition) for r in recs]
    jobs = [
        index_mod.ShardJob(i, lo, min(N, lo + SHARD), tmp_path / f"s{i}.npz")
        for i, lo in enumerate((0, 10, 20))
    ]
    seen = []
    spec = index_mod.DescribeSpec(str(world["model"]), "fp32", None, False)
    extract_ray.describe_shards(spec, recs, bins, jobs, seen.append, actors=1)
    assert sorted(j.number for j in seen) == [0, 1, 2]
    for j in jobs:
        want = index_mod.describe_shard(d, recs, bins, j.lo, j.hi, False)
        with np.load(j.path) as got:
            assert got["desc"].tobytes() == want["desc"].tobytes()
            assert got["ok"].tolist() == list(range(j.lo, j.hi))


def test_finished_shards_are_skipped(world, tmp_path, monkeypatch):
    out = tmp_path / "idx"
    calls = {"n": 0}
    real = Describer.describe_bin

    def interrupted(self, img, b):
        calls["n"] += 1
        if calls["n"] == 15:  # in the second shard
            raise KeyboardInterrupt
        return real(self, img, b)

    monkeypatch.setattr(Describer, "describe_bin", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_index(world["model"], world["db"], out, threads=1, shard_size=SHARD, progress=False)
    monkeypatch.setattr(Describer, "describe_bin", real)
    assert sorted(p.name for p in work_dir_of(out).iterdir()) == ["plan.json", "shard_00000.npz"]
    log = tmp_path / "calls.log"
    opts = {**ONE, "worker_cls": _logging_worker(log)}
    s = build_index(
        world["model"], world["db"], out, threads=1, shard_size=SHARD, engine="ray", engine_options=opts
    )
    assert sorted(log.read_text().split()) == ["1", "2"]  # shard 0 was not described again
    assert s.resumed_shards == 1 and s.indexed == N
    assert_same_index(world["idx"], out)


def test_a_dead_worker_is_replaced_and_its_shard_run_again(world, tmp_path, capsys):
    marker = tmp_path / "died"
    cls = type("DiesOnce", (DiesOnceWorker,), {"marker": str(marker)})
    s = build_index(
        world["model"],
        world["db"],
        tmp_path / "r",
        threads=1,
        shard_size=SHARD,
        engine="ray",
        engine_options={**ONE, "worker_cls": cls},
    )
    assert marker.read_text() == "0" and s.indexed == N
    err = capsys.readouterr().err
    assert "note: shard 0: its Ray worker died" in err and "(1/3)" in err
    assert_same_index(world["idx"], tmp_path / "r")


def test_a_shard_that_keeps_killing_workers_fails_with_one_line(world, tmp_path):
    with pytest.raises(NightlocError, match=r"shard_00000.npz: shard 0 failed 2 times on Ray workers \("):
        build_index(
            world["model"],
            world["db"],
            tmp_path / "r",
            threads=1,
            shard_size=SHARD,
            engine="ray",
            engine_options={**ONE, "retries": 1, "worker_cls": AlwaysDiesWorker},
        )
    assert not (tmp_path / "r").exists()


def test_a_model_that_does_not_load_on_a_worker_is_its_own_error(world, tmp_path):
    with pytest.raises(FormatError, match="not-here: model directory not found"):
        build_index(
            world["model"],
            world["db"],
            tmp_path / "r",
            threads=1,
            engine="ray",
            engine_options={**ONE, "worker_cls": WrongModelWorker},
        )


def test_bad_images_skipped_like_local_or_fatal_with_strict(world, tmp_path):
    db = make_db_folder(tmp_path / "d", world["images"][:6])
    (db / "db" / "001.png").write_bytes(b"")
    (db / "db" / "003.png").write_text("not an image")
    kw = {"threads": 1, "shard_size": 4, "progress": False}
    build_index(world["model"], db, tmp_path / "local", **kw)
    s = build_index(world["model"], db, tmp_path / "ray", engine="ray", engine_options=ONE, **kw)
    assert s.indexed == 4 and len(s.skipped) == 2
    assert_same_index(tmp_path / "local", tmp_path / "ray")  # skipped images and messages included
    with pytest.raises(ImageError, match=r"001.png: zero-byte") as e:
        build_index(world["model"], db, tmp_path / "s", strict=True, engine="ray", engine_options=ONE, **kw)
    assert type(e.value) is ImageError and "\n" not in str(e.value)
    assert not (tmp_path / "s").exists()
    args = ["--model", str(world["model"]), "--db", str(db), "-o", str(tmp_path / "strict"), "--threads", "1"]
    r = CliRunner().invoke(
        cli, [*args, "--shard-size", "4", "--strict", "-q", "--engine", "ray", "--actors", "1"]
    )
    assert r.exit_code == 2, r.output
    line = r.output.strip().splitlines()[-1]
    assert (
        line.startswith("Error: ") and "001.png: zero-byte" in line and "(--strict; finished shards" in line
    )
    assert not (tmp_path / "strict").exists()


def test_cli_engine_ray(world, tmp_path):
    out = tmp_path / "idx"
    args = ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(out), "--threads", "1"]
    r = CliRunner().invoke(cli, [*args, "--shard-size", str(SHARD), "-q", "--engine", "ray", "--actors", "2"])
    assert r.exit_code == 0, r.output
    assert "--actors 2 would take every CPU of the Ray cluster (2): using 1" in r.output
    assert f"indexed {N} images (0 skipped, 0 shards resumed)" in r.output
    assert_same_index(world["idx"], out)


def test_shards_are_written_as_they_arrive_and_kept_when_interrupted(world, tmp_path, monkeypatch):
    out = tmp_path / "idx"
    real = index_mod.write_shard

    def write_then_interrupt(job, shard):
        real(job, shard)
        raise KeyboardInterrupt  # Ctrl-C right after the first shard came back

    monkeypatch.setattr(index_mod, "write_shard", write_then_interrupt)
    args = ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(out), "--threads", "1"]
    r = CliRunner().invoke(cli, [*args, "--shard-size", str(SHARD), "-q", "--engine", "ray", "--actors", "1"])
    assert r.exit_code == 130, r.output
    assert "interrupted: 1 finished shard(s) kept in" in r.output
    assert sorted(p.name for p in work_dir_of(out).iterdir()) == ["plan.json", "shard_00000.npz"]
    monkeypatch.setattr(index_mod, "write_shard", real)
    s = build_index(
        world["model"], world["db"], out, threads=1, shard_size=SHARD, engine="ray", engine_options=ONE
    )
    assert s.resumed_shards == 1
    assert_same_index(world["idx"], out)
