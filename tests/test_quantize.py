"""export/quantize.py: the Conv layers an int8 recipe keeps in float, and what they buy on real
night images."""

from __future__ import annotations

import onnx
import pytest

from conftest import gp_night, int8_cosines
from nightloc.export.onnx_graph import attr, initializers
from nightloc.export.quantize import Calibration, QuantRecipe, quantize_branch


def _convs(graph) -> list[onnx.NodeProto]:
    return [n for n in onnx.load(str(graph)).graph.node if n.op_type == "Conv"]


def test_recipe_names_the_first_last_and_depthwise_convs(offtheshelf_graph) -> None:
    convs = _convs(offtheshelf_graph)
    dims = {t.name: list(t.dims) for t in initializers(onnx.load(str(offtheshelf_graph))).values()}
    depthwise = {n.name for n in convs if attr(n, "group", 1) > 1 and dims[n.input[1]][1] == 1}
    assert 0 < len(depthwise) < len(convs)
    assert QuantRecipe().excluded(offtheshelf_graph) == []
    assert set(QuantRecipe(fp32_first=2, fp32_last=1).excluded(offtheshelf_graph)) == {
        convs[0].name,
        convs[1].name,
        convs[-1].name,
    }
    assert set(QuantRecipe(fp32_depthwise=True).excluded(offtheshelf_graph)) == depthwise


def test_float_convs_keep_float_weights_in_the_int8_graph(offtheshelf_graph, tmp_path) -> None:
    calib = Calibration()
    calib.calibrate = gp_night(range(100, 104), 96)
    calib.held_out = calib.calibrate[:1]
    out = tmp_path / "int8.onnx"
    quantize_branch(offtheshelf_graph, out, calib, QuantRecipe(fp32_first=3))
    q = onnx.load(str(out))
    inits = initializers(q)
    convs = [n for n in q.graph.node if n.op_type == "Conv"]
    float_weights = [n.name for n in convs if n.input[1] in inits]
    assert float_weights == [n.name for n in convs[:3]]
    assert inits[convs[0].input[1]].data_type == onnx.TensorProto.FLOAT


@pytest.fixture(scope="module")
def float_layer_errors(offtheshelf_graph, tmp_path_factory) -> dict[str, float]:
    """Mean cosine error to fp32 on Gardens Point night places 170..199 (160 px) per recipe."""
    recipes = {
        "plain": QuantRecipe(),
        "first9": QuantRecipe(fp32_first=9),
        "depthwise": QuantRecipe(fp32_depthwise=True),
    }
    cos = int8_cosines(offtheshelf_graph, recipes, tmp_path_factory.mktemp("float-layers"))
    return {k: float(1 - v.mean()) for k, v in cos.items()}


def test_early_layers_in_float_cut_the_int8_error_on_night_images(float_layer_errors) -> None:
    # measured: plain 0.0096, the stem and first two MBConv blocks in float 0.0027
    assert float_layer_errors["first9"] < 0.5 * float_layer_errors["plain"]


def test_depthwise_convs_in_float_are_no_worse_than_int8(float_layer_errors) -> None:
    # measured 0.0075 against 0.0096; while onnxruntime re-quantised the float Convs fed by a
    # DequantizeLinear to one scale per tensor (runtime.session.DISABLED_OPTIMIZERS) it was 0.064
    assert float_layer_errors["depthwise"] < float_layer_errors["plain"]


@pytest.mark.parametrize(
    "flags, reduced",
    [
        ({"avx2", "fma", "avx512f", "avx512bw"}, True),  # AVX-512 without VNNI: u8s8 saturates
        ({"avx2", "fma"}, True),
        ({"avx2", "avx512f", "avx512_vnni"}, False),
        ({"avx2", "avx_vnni"}, False),
        ({"fp", "asimd", "asimddp"}, False),  # ARM: no x86 kernels
    ],
)
def test_reduced_range_exactly_on_x86_without_vnni(flags: set[str], reduced: bool) -> None:
    from nightloc.export.quantize import cpu_needs_reduced_range

    assert cpu_needs_reduced_range(flags) is reduced


@pytest.mark.parametrize("reduce_range, bound", [(True, 64), (False, 128)])
def test_reduce_range_quantises_conv_weights_to_7_bits(offtheshelf_graph, tmp_path, reduce_range, bound):
    from onnx import numpy_helper

    calib = Calibration()
    calib.calibrate = gp_night(range(100, 103), 96)
    calib.held_out = calib.calibrate[:1]
    out = tmp_path / "int8.onnx"
    quantize_branch(offtheshelf_graph, out, calib, QuantRecipe(reduce_range=reduce_range))
    inits = initializers(onnx.load(str(out)))
    w8 = [numpy_helper.to_array(t) for t in inits.values() if t.data_type == onnx.TensorProto.INT8]
    assert w8
    top = max(int(abs(w.astype(int)).max()) for w in w8)
    assert top <= bound and (reduce_range or top > 64)
    assert ("7bit-weights" in QuantRecipe(reduce_range=reduce_range).name()) is reduce_range
