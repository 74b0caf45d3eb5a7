"""export/onnx_graph.py: attributes, probe sessions, the quantised Convs of a QDQ graph, atomic save."""

from __future__ import annotations

import numpy as np
import onnx

from conftest import gp_night
from nightloc.export.onnx_graph import attr, probe, quantised_convs, save_atomic
from nightloc.export.quantize import Calibration, QuantRecipe, quantize_branch


def test_quantised_convs_pair_every_int8_conv_with_its_fp32_conv(offtheshelf_graph, tmp_path):
    calib = Calibration(calibrate=gp_night(range(100, 102), 160))
    calib.held_out = calib.calibrate[:1]
    out = tmp_path / "int8.onnx"
    quantize_branch(offtheshelf_graph, out, calib, QuantRecipe(bias_correction=""))
    q, ref = onnx.load(str(out)), onnx.load(str(offtheshelf_graph))
    convs = quantised_convs(q, ref)
    n_conv = sum(n.op_type == "Conv" for n in ref.graph.node)
    assert len(convs) == n_conv  # nothing excluded by the default recipe
    for c in convs:
        assert c.node.name == c.fp32.name and c.weight_dq.op_type == "DequantizeLinear"
        assert c.bias_dq is not None and c.weight_dq.output[0] == c.node.input[1]
    # a float graph has no quantised Convs
    assert quantised_convs(ref, ref) == []
    depthwise = [c for c in convs if attr(c.node, "group", 1) > 1]
    assert depthwise and attr(convs[0].node, "no_such_attribute", 7) == 7


def test_probe_exposes_an_intermediate_tensor_and_save_is_atomic(offtheshelf_graph, tmp_path):
    ref = onnx.load(str(offtheshelf_graph))
    first = next(n for n in ref.graph.node if n.op_type == "Conv")
    x = gp_night(range(100, 101), 160)[0]
    outputs = [o.name for o in ref.graph.output]
    sess = probe(ref, [first.output[0], first.output[0]], threads=1)
    (y,) = sess.run([first.output[0]], {"image": x})
    assert y.ndim == 4 and y.shape[0] == 1 and np.isfinite(y).all()
    assert [o.name for o in ref.graph.output] == outputs  # the model given is left as it was
    dest = tmp_path / "copy.onnx"
    save_atomic(ref, dest)
    assert onnx.load(str(dest)).graph.node[0].name == ref.graph.node[0].name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.onnx"]  # no temporary left behind
