"""export/weight_rounding.py: im2col patches, GPTQ rounding, and int8 graphs rounded on real images."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from conftest import gp_night, int8_cosines
from nightloc.export.quantize import Calibration, QuantRecipe, quantize_branch
from nightloc.export.weight_rounding import gptq_round, output_error, output_size, patches, round_weights


def _conv_graph(w: np.ndarray, **attrs) -> tuple[onnx.NodeProto, ort.InferenceSession]:
    node = helper.make_node("Conv", ["x", "w"], ["y"], name="conv", **attrs)
    g = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, None)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(w, "w")],
    )
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    return node, ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize(
    "c_in, c_out, group, k, stride, pads, dilation",
    [
        (6, 4, 1, 3, 2, [1, 1, 1, 1], 1),  # strided, padded
        (6, 6, 6, 3, 1, [1, 1, 1, 1], 1),  # depthwise
        (6, 4, 2, 3, 1, [0, 1, 2, 0], 1),  # grouped, uneven padding
        (5, 3, 1, 3, 1, [2, 2, 2, 2], 2),  # dilated
        (8, 5, 1, 1, 1, [0, 0, 0, 0], 1),  # pointwise
        (6, 4, 1, 3, 2, "SAME_UPPER", 1),  # EfficientNet's folded TensorFlow "same" (odd input)
        (6, 6, 6, 5, 2, "SAME_LOWER", 1),
        (6, 4, 1, 3, 2, "VALID", 1),
    ],
)
def test_patches_times_the_weights_is_the_convolution(c_in, c_out, group, k, stride, pads, dilation):
    rng = np.random.default_rng(0)
    w = rng.standard_normal((c_out, c_in // group, k, k)).astype(np.float32)
    x = rng.standard_normal((1, c_in, 11, 9)).astype(np.float32)
    padding = {"auto_pad": pads} if isinstance(pads, str) else {"pads": pads}
    node, sess = _conv_graph(w, strides=[stride] * 2, dilations=[dilation] * 2, group=group, **padding)
    y = sess.run(["y"], {"x": x})[0]
    oh, ow = output_size(x.shape, node, (k, k))
    assert (oh, ow) == y.shape[2:]
    pos = np.stack(np.meshgrid(np.arange(oh), np.arange(ow), indexing="ij"), axis=-1).reshape(-1, 2)
    cols = patches(x, node, (k, k), pos)  # (group, d, P)
    got = np.einsum("grd,gdp->grp", w.reshape(group, c_out // group, -1), cols).reshape(c_out, oh, ow)
    np.testing.assert_allclose(got, y[0], rtol=1e-4, atol=1e-4)


def _problem(seed: int, correlated: bool):
    rng = np.random.default_rng(seed)
    d, rows, n = 24, 16, 4000
    x = rng.standard_normal((n, d))
    if correlated:  # neighbouring inputs move together (as pixels of an im2col patch do)
        x = x @ np.linalg.cholesky(0.9 ** np.abs(np.subtract.outer(np.arange(d), np.arange(d)))).T
    h = (x.T @ x / n)[None]
    w = rng.standard_normal((1, rows, d))
    scale = np.abs(w).max(axis=2) / 127 * 20  # a coarse grid, so rounding errors are large
    return w, scale, h


def test_gptq_rounding_cuts_the_output_error_of_correlated_inputs():
    w, scale, h = _problem(0, correlated=True)
    nearest = np.clip(np.round(w / scale[..., None]), -127, 127)
    q = gptq_round(w, scale, h)
    assert q.dtype == np.int64 and np.abs(q).max() <= 127
    e_near = output_error(nearest * scale[..., None], w, h)
    e_gptq = output_error(q * scale[..., None], w, h)
    assert e_gptq < 0.5 * e_near, (e_gptq, e_near)


def test_gptq_rounding_is_nearest_rounding_when_inputs_are_uncorrelated():
    w, scale, _ = _problem(1, correlated=False)
    h = np.diag(np.linspace(0.5, 2.0, w.shape[2]))[None]  # diagonal: nothing to compensate through
    np.testing.assert_array_equal(gptq_round(w, scale, h), np.round(w / scale[..., None]))


def test_gptq_brings_int8_closer_to_fp32_on_real_night_images(offtheshelf_graph, tmp_path):
    """Calibrated on Gardens Point night places 100..115, checked on places 170..199 (unseen)."""
    recipes = {r: QuantRecipe(weight_rounding=r) for r in ("", "gptq")}
    err = {k: float(np.mean(1.0 - v)) for k, v in int8_cosines(offtheshelf_graph, recipes, tmp_path).items()}
    assert err["gptq"] < 0.8 * err[""], err
    # same nodes: the rounding changes int8 weight values only
    a, b = (onnx.load(str(tmp_path / f"int8-{r}.onnx")) for r in ("plain", "gptq"))
    assert [n.op_type for n in a.graph.node] == [n.op_type for n in b.graph.node]


def test_round_weights_reports_less_output_error_and_leaves_float_graphs_alone(offtheshelf_graph, tmp_path):
    import shutil

    calib = Calibration()
    calib.calibrate = gp_night(range(100, 104), 160)
    calib.held_out = calib.calibrate[:1]
    out = tmp_path / "int8.onnx"
    quantize_branch(offtheshelf_graph, out, calib, QuantRecipe())
    stats = round_weights(offtheshelf_graph, out, calib.calibrate, "image")
    assert stats["convs"] > 40 and stats["gptq"] < stats["nearest"], stats
    shutil.copytree(offtheshelf_graph.parent, tmp_path / "onnx")
    copy = tmp_path / "onnx" / offtheshelf_graph.name
    before = copy.read_bytes()
    assert round_weights(offtheshelf_graph, copy, calib.calibrate, "image")["convs"] == 0
    assert copy.read_bytes() == before


def test_unknown_rounding_is_refused(offtheshelf_graph, tmp_path):
    from nightloc.runtime.core.errors import NightlocError

    calib = Calibration(calibrate=gp_night(range(100, 101), 160))
    with pytest.raises(NightlocError, match="unknown weight rounding 'stochastic'"):
        quantize_branch(
            offtheshelf_graph, tmp_path / "q.onnx", calib, QuantRecipe(weight_rounding="stochastic")
        )


def test_export_cli_choices_are_the_roundings():
    from nightloc.export.cli import main as export_cli
    from nightloc.export.quantize import ROUNDINGS

    opt = next(o for o in export_cli.params if o.name == "int8_weight_rounding")
    assert list(opt.type.choices) == ["nearest", *ROUNDINGS]
