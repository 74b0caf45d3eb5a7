"""``condition.onnx``: the checkpoint's condition classifier as one small ONNX graph."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.io_utils import sha256_file
from nightloc.runtime.imaging.image_stats import N_STATS
from nightloc.train.classifier import FILE, unpack

from .same_padding import fold_same_padding


def export_condition_graph(graph: torch.nn.Module, side: int, path: Path, opset: int) -> None:
    """Write ``graph`` (inputs ``image`` at ``side`` px and ``stats``, output ``probabilities``)
    as ONNX at ``path`` and check onnxruntime against torch on one input."""
    image = torch.rand(1, 3, side * 3 // 4, side)
    stats = torch.rand(1, N_STATS)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            (image, stats),
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=["image", "stats"],
            output_names=["probabilities"],
            dynamic_axes={"image": {2: "height", 3: "width"}},
            do_constant_folding=True,
        )
    model = onnx.load(str(path))
    if fold_same_padding(model):
        onnx.save_model(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    x = np.random.default_rng(2).random((1, 3, side, side * 2 // 3), dtype=np.float32)
    s = np.random.default_rng(3).random((1, N_STATS), dtype=np.float32)
    with torch.no_grad():
        want = graph(torch.from_numpy(x), torch.from_numpy(s)).numpy()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    (got,) = sess.run(["probabilities"], {"image": x, "stats": s})
    if not np.allclose(got, want, atol=1e-4):
        raise NightlocError(f"{path}: onnxruntime disagrees with torch (max {np.abs(got - want).max():.2e})")


def export_classifier(
    entry: Any, bins: BinTable, out_dir: Path, opset: int, source: object
) -> dict[str, Any]:
    """Write ``out_dir/condition.onnx``, check it against torch, return its manifest entry."""
    graph, config = unpack(entry, bins, source)
    path = out_dir / FILE
    side = int(config["side"])
    export_condition_graph(graph, side, path, opset)
    return {
        "file": FILE,
        "sha256": sha256_file(path),
        "bins": list(bins.names),
        "side": side,
        "stats_version": int(config["stats_version"]),
        "features": config.get("features"),
        "trained_on": {k: config[k] for k in ("images", "per_bin") if k in config},
        "held_out": config.get("held_out"),
    }
