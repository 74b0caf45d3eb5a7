"""Lazy per-bin onnxruntime sessions of an exported model dir."""

from __future__ import annotations

import os

import numpy as np
import pytest

from nightloc.runtime.errors import FormatError, NightlocError
from nightloc.runtime.manifest import load_manifest
from nightloc.runtime.session import BranchSessions, open_session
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
