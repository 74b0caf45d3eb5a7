"""Fold TensorFlow-"same" padding into the convolutions of an exported graph.

EfficientNet-Lite0's stride-2 convolutions pad their input with an explicit ``Pad`` whose
amounts are computed from the input size at run time (``train.backbones.efficientnet.SameConv2d``:
``k - 2 + size % 2`` in total, the smaller half first). That is exactly ONNX's
``auto_pad="SAME_UPPER"``, which onnxruntime computes per input shape without materialising a
padded copy of the activation (at 1024 px the largest is 96 x 512 x 512 floats, 100 MB). The
export's parity check against torch (even and odd input sizes) guards the rewrite.
"""

from __future__ import annotations

import onnx
from onnx import helper

from .onnx_graph import attr


def fold_same_padding(model: onnx.ModelProto) -> int:
    """Rewrite ``Pad(constant 0) -> Conv(pads 0, stride 2)`` pairs to ``Conv(auto_pad=SAME_UPPER)``
    in place, drop the shape arithmetic that only fed those pads; return how many were folded."""
    g = model.graph
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    outputs = {o.name for o in g.output}
    folded = 0
    for pad in [n for n in g.node if n.op_type == "Pad"]:
        users = consumers.get(pad.output[0], [])
        if len(users) != 1 or pad.output[0] in outputs:
            continue
        conv = users[0]
        mode = attr(pad, "mode", b"constant")
        value_given = len(pad.input) > 2 and pad.input[2]
        if (
            conv.op_type != "Conv"
            or mode not in (b"constant", "constant")
            or value_given
            or len(pad.input) > 3
        ):
            continue
        if any(attr(conv, "pads", [0, 0, 0, 0])) or list(attr(conv, "strides", [1, 1])) != [2, 2]:
            continue
        if list(attr(conv, "dilations", [1, 1])) != [1, 1]:
            continue
        conv.input[0] = pad.input[0]
        keep = [a for a in conv.attribute if a.name not in ("pads", "auto_pad")]
        del conv.attribute[:]
        conv.attribute.extend([*keep, helper.make_attribute("auto_pad", "SAME_UPPER")])
        g.node.remove(pad)
        folded += 1
    if folded:
        _drop_dead_nodes(g)
    return folded


def _drop_dead_nodes(g: onnx.GraphProto) -> None:
    """Remove nodes none of whose outputs is used (repeatedly), and initializers nothing reads."""
    while True:
        used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    used = {i for n in g.node for i in n.input}
    for t in [t for t in g.initializer if t.name not in used]:
        g.initializer.remove(t)
