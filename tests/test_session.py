"""Lazy per-bin onnxruntime sessions of an exported model dir."""

from __future__ import annotations

import os

import numpy as np
import pytest

from nightloc.runtime.core.errors import FormatError, NightlocError
from nightloc.runtime.describe.manifest import load_manifest
from nightloc.runtime.describe.session import BranchSessions, open_session
from tiny_model import make_tiny_model


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_tiny_model(tmp_path_factory.mktemp("m"), int8=True)


def test_only_requested_branch_is_loaded(model):
    s = BranchSessions(model, load_manifest(model), threads=1)
    assert s.loaded == ()
    x = np.random.default_rng(0).uniform(0, 1, (1, 3, 32, 40)).astype(np.float32)
    (d,) = s.run("night", x, ["descriptor"])
    assert d.shape == (1, 48)
    assert s.loaded == ("night",)
    assert s.get("night") is s.get("night")  # created once
    s.run("sun", x, ["pooled"])
    assert s.loaded == ("night", "sun")


@pytest.mark.parametrize("cores,expect", [(3, 3), (None, 1)])
def test_threads_default_to_the_machine_cores(model, monkeypatch, cores, expect):
    """Without ``threads`` the sessions use every core the machine reports (1 when unknown)."""
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    s = BranchSessions(model, load_manifest(model))
    assert s.threads == expect
    assert s.get("night").get_session_options().intra_op_num_threads == expect


def test_explicit_threads_reach_the_onnxruntime_session(model):
    s = BranchSessions(model, load_manifest(model), threads=2)
    assert s.get("sun").get_session_options().intra_op_num_threads == 2


def test_int8_variant_is_a_different_file_with_close_output(model):
    m = load_manifest(model)
    f32, i8 = BranchSessions(model, m, "fp32", 1), BranchSessions(model, m, "int8", 1)
    assert f32.file_of("night").name == "night.onnx"
    assert i8.file_of("night").name == "night.int8.onnx"
    x = np.random.default_rng(1).uniform(0, 1, (2, 3, 24, 24)).astype(np.float32)
    a = f32.run("night", x, ["descriptor"])[0]
    b = i8.run("night", x, ["descriptor"])[0]
    assert np.all(np.sum(a * b, axis=1) > 0.98)


def test_int8_missing_and_unknown_precision(tmp_path):
    model = make_tiny_model(tmp_path, int8=False)
    m = load_manifest(model)
    with pytest.raises(NightlocError, match="no int8 graph"):
        BranchSessions(model, m, "int8")
    with pytest.raises(NightlocError, match="unknown precision"):
        BranchSessions(model, m, "fp16")
    with pytest.raises(NightlocError, match="no branch for bin 'dusk'"):
        BranchSessions(model, m).get("dusk")


def test_garbage_onnx_is_a_clear_error(tmp_path):
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"this is not a protobuf graph" * 10)
    with pytest.raises(FormatError, match="x.onnx: onnxruntime cannot load"):
        open_session(bad, 1)
    with pytest.raises(FormatError, match="not found"):
        open_session(tmp_path / "missing.onnx")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An exported EfficientNet-Lite0 N_S=1 model of 2 bins whose night blocks differ from day's."""
    import torch

    from nightloc.export.onnx_export import export_model
    from nightloc.runtime.core.conditions import BinTable
    from nightloc.train.checkpoint import save_checkpoint
    from nightloc.train.model import build_model

    tmp = tmp_path_factory.mktemp("exp")
    bins = BinTable.from_mapping({"day": ["overcast-reference"], "night": ["night"]})
    model = build_model("efficientnet_lite0", 1, bins).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.specific[1].parameters():
            p.mul_(1 + 0.1 * torch.randn(p.shape, generator=g))
    save_checkpoint(tmp / "model.pt", model, {"max_side": 64, "scales": [1.0]})
    export_model(tmp / "model.pt", tmp / "model")
    return tmp / "model"


def test_second_branch_shares_the_first_ones_weights(exported):
    """From the second loaded branch on, sessions take their weights from one pool: the shared
    blocks' tensors exist once, and the descriptors are those of unshared sessions."""
    m = load_manifest(exported)
    shared, plain = (
        BranchSessions(exported, m, threads=1),
        BranchSessions(exported, m, threads=1, share_weights=False),
    )
    assert shared.share_weights and not plain.share_weights
    x = np.random.default_rng(2).random((2, 3, 64, 80), dtype=np.float32)
    day = shared.run("day", x, ["descriptor", "pooled"])
    assert shared.pool is None  # one branch: a plain session
    night = shared.run("night", x, ["descriptor", "pooled"])
    pool = shared.pool
    assert pool is not None and shared.loaded == ("day", "night")
    # every pooled tensor of the night graph but its own blocks' was already there from day
    assert 0 < pool.requests - len(pool) < pool.requests / 2
    assert len(pool) > pool.requests / 2 and pool.nbytes > 1e6
    for got, ref in (
        (day, plain.run("day", x, ["descriptor", "pooled"])),
        (night, plain.run("night", x, ["descriptor", "pooled"])),
    ):
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)
    assert shared.run("day", x, ["descriptor"])[0] == pytest.approx(day[0], abs=1e-6)  # reopened day
    assert not np.allclose(day[0], night[0], atol=1e-3)  # the branches do differ


def test_weight_sharing_needs_shared_files_and_onnx(exported, model, monkeypatch):
    """Self-contained graphs (and a runtime without the onnx package) load plain sessions."""
    from nightloc.runtime.describe import shared_weights

    assert not BranchSessions(model, load_manifest(model)).share_weights
    monkeypatch.setattr(shared_weights, "available", lambda: False)
    assert not BranchSessions(exported, load_manifest(exported)).share_weights


@pytest.mark.parametrize("mode", ["shared", "session", "none"])
def test_arena_modes_give_the_same_descriptors(model, monkeypatch, mode):
    """$NIGHTLOC_ORT_ARENA changes where activations live, not what the graph computes."""
    x = np.random.default_rng(3).uniform(0, 1, (1, 3, 40, 48)).astype(np.float32)
    ref = BranchSessions(model, load_manifest(model), threads=1).run("night", x, ["descriptor"])[0]
    monkeypatch.setenv("NIGHTLOC_ORT_ARENA", mode)
    s = BranchSessions(model, load_manifest(model), threads=1)
    np.testing.assert_allclose(s.run("night", x, ["descriptor"])[0], ref, atol=1e-6)
    opts = s.get("night").get_session_options()
    assert opts.enable_mem_pattern == (mode != "shared") and opts.enable_cpu_mem_arena == (mode != "none")
    if mode == "shared":
        assert opts.get_session_config_entry("session.use_env_allocators") == "1"


def test_bad_arena_mode_is_named(model, monkeypatch):
    monkeypatch.setenv("NIGHTLOC_ORT_ARENA", "huge")
    with pytest.raises(NightlocError, match="ARENA='huge': choose one of shared, session, none"):
        BranchSessions(model, load_manifest(model)).get("night")


def test_float_conv_after_dequantize_runs_in_float(tmp_path):
    """A Conv an int8 recipe keeps in float (float weights between a DequantizeLinear and a
    QuantizeLinear) is not re-quantised by onnxruntime's WeightBiasQuantization: it computes
    with its own weights."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    spread = np.geomspace(0.01, 10, 8)[:, None, None, None]  # per-channel weight scales
    w = (rng.standard_normal((8, 4, 3, 3)) * spread).astype(np.float32)
    b = rng.standard_normal(8).astype(np.float32)
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "s", "zp"], ["xq"]),
        helper.make_node("DequantizeLinear", ["xq", "s", "zp"], ["xd"]),
        helper.make_node("Conv", ["xd", "w", "b"], ["c"], pads=[1, 1, 1, 1]),
        helper.make_node("QuantizeLinear", ["c", "s_out", "zp"], ["cq"]),
        helper.make_node("DequantizeLinear", ["cq", "s_out", "zp"], ["y"]),
    ]
    inits = [
        numpy_helper.from_array(np.array(0.02, np.float32), "s"),
        numpy_helper.from_array(np.array(0.5, np.float32), "s_out"),
        numpy_helper.from_array(np.array(128, np.uint8), "zp"),
        numpy_helper.from_array(w, "w"),
        numpy_helper.from_array(b, "b"),
    ]
    g = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        inits,
    )
    path = tmp_path / "qdq-float-conv.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    x = rng.uniform(-2, 2, (1, 4, 16, 16)).astype(np.float32)
    plain = ort.SessionOptions()
    plain.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    want = ort.InferenceSession(str(path), plain, providers=["CPUExecutionProvider"]).run(["y"], {"x": x})[0]
    got = open_session(path, 1).run(["y"], {"x": x})[0]
    # both on the output's grid (step 0.5): re-quantised weights moved 45 % of the outputs
    assert np.abs(got - want).max() <= 0.5 + 1e-6
    assert np.mean(got != want) < 0.01
