"""TF-"same" padding folded into Conv auto_pad: same descriptors, no Pad nodes, at any size."""

from __future__ import annotations

import collections

import numpy as np
import onnx
import pytest
import torch

from nightloc.export.onnx_export import DescriptorGraph, export_graph, session
from nightloc.export.same_padding import fold_same_padding
from nightloc.runtime.core.conditions import BinTable
from nightloc.train.model import build_model

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def graph():
    bins = BinTable.from_mapping({"day": ["overcast-reference"], "night": ["night"]})
    model = build_model("efficientnet_lite0", 1, bins).eval()
    return DescriptorGraph(model.branch("night")).eval()


def test_exported_efficientnet_has_no_pad_nodes_and_matches_torch(graph, tmp_path):
    path = export_graph(graph, tmp_path / "night.onnx")
    ops = collections.Counter(n.op_type for n in onnx.load(str(path)).graph.node)
    assert ops["Pad"] == 0 and ops["Conv"] == 49
    convs = [n for n in onnx.load(str(path)).graph.node if n.op_type == "Conv"]
    same = [n for n in convs if any(a.name == "auto_pad" and a.s == b"SAME_UPPER" for a in n.attribute)]
    assert len(same) == 5  # the five stride-2 convolutions
    sess = session(path)
    for h, w in [(64, 64), (77, 101), (96, 33), (31, 32)]:  # even, odd and mixed sizes
        x = np.random.default_rng(h * w).random((1, 3, h, w), dtype=np.float32)
        with torch.no_grad():
            ref = graph(torch.from_numpy(x))[1].numpy()
        got = sess.run(["pooled"], {"image": x})[0]
        np.testing.assert_allclose(got, ref, atol=2e-5)


def test_fold_leaves_other_pads_alone():
    """A Pad that feeds a stride-1 Conv, or pads with a value, is not folded."""
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, None, None])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, None, None])
    w = helper.make_tensor("w", TensorProto.FLOAT, [1, 1, 3, 3], np.ones(9, np.float32))
    pads = helper.make_tensor("pads", TensorProto.INT64, [8], [0, 0, 1, 1, 0, 0, 1, 1])
    nodes = [
        helper.make_node("Pad", ["x", "pads"], ["p"], mode="constant"),
        helper.make_node("Conv", ["p", "w"], ["y"], strides=[1, 1]),
    ]
    model = helper.make_model(helper.make_graph(nodes, "g", [x], [y], [w, pads]))
    assert fold_same_padding(model) == 0
    assert [n.op_type for n in model.graph.node] == ["Pad", "Conv"]
