"""Training under torchrun: 2 CPU processes (gloo) end with identical weights that match a
1-process run of the same global batch; ``--resume`` and the ``-m nightloc.train.cli`` entry
work under torchrun; rank 0 alone writes the run's files.

Why "within float tolerance" and not bit-identical: the 2-process gradient is the all-reduced
sum of two partial sums, a different summation order than one process's. Adam divides each
gradient by its running RMS, so a parameter whose gradient is ~0 (float noise) moves by up to
one learning rate either way: the test bounds the difference by the updates Adam can make.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nightloc.synth import SynthConfig, synthesize
from nightloc.train.checkpoint import load_checkpoint, load_tensors
from nightloc.train.config import TrainConfig
from nightloc.train.distributed import Dist
from nightloc.train.fit import STATE_NAME, train_run

pytestmark = pytest.mark.slow
WORKER = Path(__file__).with_name("ddp_worker.py")
LR, STEPS = 1e-4, 5


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    cfg = SynthConfig(
        seed=0,
        image_size=64,
        n_reference=40,
        n_queries=40,
        conditions=("night", "sun"),
        n_wall_points=1500,
        n_ground_points=600,
    )
    return synthesize(tmp_path_factory.mktemp("synth") / "world", config=cfg)


def config(world, out: Path, epochs: int = 1) -> dict:
    return {
        "data": {"path": str(world), "val_fraction": 0.5},
        "model": {"arch": "efficientnet_lite0", "n_specific": 1, "max_side": 64},
        "test": {"max_side": 64, "scales": [1.0]},
        "tuples": {
            "n_pos": 2,
            "n_neg": 3,
            "n_ref_per_epoch": 7,
            "n_query_per_epoch": 6,
            "neg_pool_size": 40,
            "neg_min_m": 12.0,
            "neg_place_m": 5.0,
        },
        # 13 tuples, 3 per step: 5 steps, the last with one tuple (rank 1 runs the zero-weight stand-in)
        "optim": {"lr": LR, "epochs": epochs, "batch_tuples": 3, "seed": 0, "device": "cpu", "threads": 1},
        "whitening": {"dim": 32},
        "classifier": {"enable": False},  # fitted on rank 0 after training: nothing distributed to test
        "output": {"dir": str(out)},
    }


def env() -> dict[str, str]:
    e = dict(os.environ, OMP_NUM_THREADS="1")
    e.pop("WORLD_SIZE", None)
    return e


def torchrun(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args]
    r = subprocess.run(cmd, cwd=cwd, env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def runs(world, tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    c1 = config(world, root / "one")
    c1["output"]["keep_every_epoch"] = True  # epoch_000.pt: the weights before training
    one = train_run(TrainConfig.from_dict(c1), show_progress=False, dist=Dist())
    cfg2 = root / "two.json"
    cfg2.write_text(json.dumps(config(world, root / "two")))
    r = torchrun(str(WORKER), str(cfg2), str(root), cwd=root)
    ranks = [torch.load(root / f"rank{k}.pt", weights_only=True) for k in (0, 1)]
    return {"root": root, "one": one, "ranks": ranks, "log": r.stderr}


def abs_diff(a: dict, b: dict) -> torch.Tensor:
    """|a - b| of every float tensor of two state dicts, flattened into one vector."""
    return torch.cat([(a[k].float() - b[k].float()).abs().flatten() for k in a if a[k].is_floating_point()])


def test_both_ranks_end_with_identical_weights(runs):
    r0, r1 = runs["ranks"]
    assert r0["threads"] == r1["threads"] == max(1, (os.cpu_count() or 1) // 2)
    assert r0["weights"].keys() == r1["weights"].keys()
    for k, v in r0["weights"].items():
        assert torch.equal(v, r1["weights"][k]), k
    assert "distributed: 2 processes (gloo)" in runs["log"]


def test_matches_one_process_with_the_same_global_batch(runs):
    one = runs["one"].model.state_dict()
    two = runs["ranks"][0]["weights"]
    h1, h2 = runs["one"].history[-1], runs["ranks"][0]["history"][-1]
    assert h1["tuples"] == h2["tuples"] == 13 and h1["skipped"] == h2["skipped"] == 0
    for key in ("loss", "d_pos", "d_neg"):
        assert h2[key] == pytest.approx(h1[key], rel=1e-5)
    assert h2["val"]["R@1"] == pytest.approx(h1["val"]["R@1"], abs=0.03)
    diffs = abs_diff(one, two)
    moved = abs_diff(one, load_checkpoint(runs["root"] / "one" / "epoch_000.pt")[0].state_dict())
    assert float(moved.max()) > LR / 2  # training moved the weights
    assert float(diffs.max()) <= 2 * LR * STEPS  # at most what Adam's steps can move apart
    assert float((diffs > 1e-6).float().mean()) < 1e-3  # all but a few near-zero-gradient weights agree


def test_rank0_alone_writes_and_the_checkpoint_loads(runs):
    out = runs["root"] / "two"
    names = sorted(p.name for p in out.iterdir())
    assert names == ["best.pt", "last.pt", "model.pt", "train_log.json", STATE_NAME]
    model, cfg, white = load_checkpoint(out / "model.pt")
    assert white is not None and cfg["epoch"] == 1
    assert runs["log"].count("wrote ") == 1  # one rank logs


def test_resume_under_torchrun_with_the_cli_module(world, runs):
    """``torchrun -m nightloc.train.cli fit --resume`` continues the 2-process run for an epoch."""
    root = runs["root"]
    toml = root / "two.toml"
    toml.write_text(TrainConfig.from_dict(config(world, root / "two", epochs=2)).to_toml())
    r = torchrun("-m", "nightloc.train.cli", "fit", "--config", str(toml), "--resume", "--quiet", cwd=root)
    assert "resumed after epoch 1" in r.stderr and "wrote " in r.stderr
    st = load_tensors(root / "two" / STATE_NAME, "state")
    assert st["epoch"] == 2 and len(json.loads(st["history"])) == 3
    assert load_checkpoint(root / "two" / "model.pt")[1]["epoch"] in (1, 2)


def test_a_tiny_fit_peaks_under_1_5_gib_per_process(tmp_path):
    """The tiny fit of benchmarks/train_memory.py (quick 96-px world, 8 tuples, one epoch, the
    default 1024-px three-scale test recipe) under torchrun: each process's VmHWM stays under
    1.5 GiB (it was about 5.5 GB when validation enlarged the 96-px images to 1024 px in
    batches of 32 and cached the enlarged pixels)."""
    from benchmarks.train_memory import LIMIT_BYTES, tiny_config

    world = synthesize(tmp_path / "world", seed=0, quick=True)
    tiny = tiny_config(world, tmp_path / "run")
    tiny["whitening"]["n_pairs"] = 4  # fewer 1024-px images to describe: the same peak, sooner
    tiny["classifier"] = {"enable": False}  # sooner still (benchmarks/train_memory.py measures the whole fit)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(tiny))
    r = torchrun(str(WORKER), str(cfg), str(tmp_path), cwd=tmp_path)
    assert "validation at 96 px" in r.stderr
    peaks = [torch.load(tmp_path / f"rank{k}.pt", weights_only=True)["vm_hwm_bytes"] for k in (0, 1)]
    assert all(0 < p < LIMIT_BYTES for p in peaks), [f"{p / 2**20:.0f} MiB" for p in peaks]
    _, ckpt_cfg, white = load_checkpoint(tmp_path / "run" / "model.pt")
    assert ckpt_cfg["max_side"] == 1024 and white is not None  # the deployed recipe is unchanged


def test_gloo_interface_when_the_host_name_is_loopback(monkeypatch):
    """The known trap: a host name resolving to 127.x makes gloo bind to loopback."""
    from nightloc.runtime.core.errors import NightlocError
    from nightloc.train import distributed

    addr = {"vm": "127.0.1.1", "node2": "10.0.0.2", "localhost": "127.0.0.1"}
    monkeypatch.setattr(distributed.socket, "gethostname", lambda: "vm")
    monkeypatch.setattr(distributed.socket, "gethostbyname", lambda h: addr[h])
    monkeypatch.delenv("GLOO_SOCKET_IFNAME", raising=False)
    monkeypatch.setenv("MASTER_ADDR", "localhost")
    distributed._gloo_interface()
    assert os.environ["GLOO_SOCKET_IFNAME"] == "lo"  # single node: loopback is right
    monkeypatch.delenv("GLOO_SOCKET_IFNAME")
    monkeypatch.setenv("MASTER_ADDR", "node2")
    with pytest.raises(NightlocError, match="set GLOO_SOCKET_IFNAME .* reaches it"):
        distributed._gloo_interface()  # multi-node: say so instead of hanging
    monkeypatch.setenv("GLOO_SOCKET_IFNAME", "eth0")
    distributed._gloo_interface()
    assert os.environ["GLOO_SOCKET_IFNAME"] == "eth0"  # the user's choice is kept
    monkeypatch.delenv("GLOO_SOCKET_IFNAME")
    monkeypatch.setattr(distributed.socket, "gethostname", lambda: "node2")
    distributed._gloo_interface()
    assert "GLOO_SOCKET_IFNAME" not in os.environ  # a routable host name needs nothing


def test_single_process_dist_is_a_no_op():
    d = Dist()
    assert not d.enabled and d.is_main and d.part([1, 2, 3]) == [1, 2, 3]
    assert d.all_gather("x") == ["x"] and d.broadcast(5) == 5
    assert Dist(rank=1, world=3).part(list(range(7))) == [1, 4]
