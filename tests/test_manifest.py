"""manifest.json: round trip, sha256 verification, clear errors for foreign or broken files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nightloc.runtime.core.conditions import BinTable, UnknownConditionError
from nightloc.runtime.core.errors import FormatError, MismatchError
from nightloc.runtime.core.io_utils import sha256_file
from nightloc.runtime.describe.manifest import (
    MANIFEST_NAME,
    BranchFile,
    Manifest,
    load_manifest,
    manifest_sha256,
)


def _model_dir(tmp_path):
    d = tmp_path / "model"
    d.mkdir()
    bins = BinTable.from_mapping({"night": ["night", "night-rain"], "day": ["overcast-reference", "sun"]})
    branches = {}
    for b in bins.names:
        (d / f"{b}.onnx").write_bytes(f"graph of {b}".encode())
        branches[b] = BranchFile(file=f"{b}.onnx", sha256=sha256_file(d / f"{b}.onnx"))
    np.savez(d / "whitening.npz", mean=np.zeros(8, np.float32), proj=np.eye(4, 8, dtype=np.float32))
    m = Manifest(
        arch="efficientnet_lite0",
        n_specific=1,
        bins=bins.to_dict(),
        branches=branches,
        descriptor_dim=4,
        pooled_dim=8,
        max_side=160,
        scales=[1.0, 0.7071],
        gem_p=3.0,
        whitening={"file": "whitening.npz", "sha256": sha256_file(d / "whitening.npz"), "dim": 4},
        source_checkpoint={"file": "model.pt", "sha256": "0" * 64},
    )
    (d / MANIFEST_NAME).write_text(json.dumps(m.to_dict()))
    return d, m


def test_round_trip_and_bins(tmp_path):
    d, m = _model_dir(tmp_path)
    got = load_manifest(d)
    assert got == m
    assert (
        got.bin_for("night-rain") == "night" and got.bin_for("sun") == "day" and got.bin_for("day") == "day"
    )
    with pytest.raises(UnknownConditionError, match="known bins: night = night \\+ night-rain"):
        got.bin_for("snow")
    assert manifest_sha256(d) == sha256_file(d / MANIFEST_NAME)


def test_tampered_graph_is_refused(tmp_path):
    d, m = _model_dir(tmp_path)
    (d / "night.onnx").write_bytes(b"another graph")
    with pytest.raises(MismatchError, match="night.onnx: bin 'night': sha256"):
        load_manifest(d)
    assert load_manifest(d, verify=False) == m  # an explicit opt-out still reads it, unchanged


def test_missing_file_and_foreign_manifest(tmp_path):
    d, _ = _model_dir(tmp_path)
    (d / "whitening.npz").unlink()
    with pytest.raises(FormatError, match="whitening.npz: whitening: file named in manifest.json is missing"):
        load_manifest(d)
    (d / MANIFEST_NAME).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(FormatError, match="not a nightloc model manifest"):
        load_manifest(d)
    (d / MANIFEST_NAME).write_text("{ not json")
    with pytest.raises(FormatError, match=f"{MANIFEST_NAME}:1: not valid JSON"):
        load_manifest(d)
    with pytest.raises(FormatError, match="model directory not found"):
        load_manifest(tmp_path / "nowhere")


def test_version_1_manifest_without_data_files_still_loads(tmp_path):
    """Model dirs written before external-data weights (format_version 1) keep working."""
    d, m = _model_dir(tmp_path)
    raw = json.loads((d / MANIFEST_NAME).read_text())
    raw["format_version"] = 1
    del raw["data_files"]
    for br in raw["branches"].values():
        del br["data"], br["int8_data"]
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    got = load_manifest(d)
    assert got.data_files == {} and got.branches["night"].files() == ["night.onnx"]
    raw["format_version"] = 3
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(FormatError, match="unsupported format_version 3"):
        load_manifest(d)


def test_weights_a_branch_reads_must_be_hashed(tmp_path):
    """A branch naming an external-data file that data_files does not hash is refused."""
    d, _ = _model_dir(tmp_path)
    raw = json.loads((d / MANIFEST_NAME).read_text())
    raw["branches"]["night"]["data"] = ["_shared.onnx.data"]
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(
        FormatError, match="bin 'night' reads _shared.onnx.data, which data_files does not hash"
    ):
        load_manifest(d)


@pytest.mark.parametrize(
    "key, value, problem",
    [
        ("max_side", 100000, "'max_side' must be a whole number of pixels in 16..8192, got 100000"),
        ("max_side", 0, "'max_side' must be a whole number of pixels in 16..8192, got 0"),
        ("max_side", -5, "'max_side' must be a whole number of pixels in 16..8192, got -5"),
        ("max_side", 512.5, "'max_side' must be a whole number of pixels in 16..8192, got 512.5"),
        ("scales", [], "'scales' must be a non-empty list of positive numbers"),
        ("scales", [-1.0], "'scales' must be finite positive numbers, got -1.0"),
        ("scales", [1.0, float("nan")], "'scales' must be finite positive numbers, got nan"),
        ("scales", 1.0, "'scales' must be a non-empty list of positive numbers"),
        ("gem_p", float("inf"), "'gem_p' must be a finite positive number, got inf"),
    ],
)
def test_edited_recipe_values_are_refused_naming_file_and_key(tmp_path, key, value, problem):
    d, _ = _model_dir(tmp_path)
    raw = json.loads((d / MANIFEST_NAME).read_text())
    raw[key] = value
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(FormatError) as e:
        load_manifest(d, verify=False)
    assert str(e.value).startswith(f"{d / MANIFEST_NAME}: {problem}"), e.value
