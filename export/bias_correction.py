"""Bias correction of a static int8 (QDQ) graph: take the mean shift that quantisation puts on
each Conv's output off its int32 bias (in the bias's own scale). Two methods:

* ``analytic`` (Nagel et al., "Data-Free Quantization Through Weight Equalization and Bias
  Correction", ICCV 2019, section 4.2, with the input means measured): the weight error's
  shift ``E[conv(x, W_q - W)] = sum_k (W_q - W)[c, i, k] E[x_i]`` per output channel ``c``,
  ``x`` the int8 graph's own (dequantised) input; one pass of the calibration inputs.
* ``empirical`` (the same paper's empirical variant): Conv by Conv in graph order, the int8
  output's per-channel mean minus the fp32 output's on the calibration inputs, with every
  earlier Conv already corrected; covers activation rounding and clipping too, one pass per
  Conv (each on the graph cut at that Conv).

Depthwise-separable networks (EfficientNet-Lite, MobileNet) carry large such shifts: a 3x3
depthwise kernel has only 9 weights per scale.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
from onnx import NodeProto, TensorProto, helper, numpy_helper


def _session(model: onnx.ModelProto, threads: int | None):
    import onnxruntime as ort

    from nightloc.runtime.session import session_options

    opts = session_options(threads)
    # no QDQ fusion: the float tensors between DequantizeLinear and Conv must stay readable
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    return ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])


def channel_means(
    model: onnx.ModelProto, names: Sequence[str], inputs: Sequence[np.ndarray], input_name: str,
    threads: int | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Per-channel mean of the NCHW tensors ``names`` of ``model`` over ``inputs`` (each input
    weighs the same, whatever its size)."""
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    have = {o.name for o in probe.graph.output}
    wanted = list(dict.fromkeys(names))
    probe.graph.output.extend(
        helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in wanted if n not in have
    )
    sess = _session(probe, threads)
    acc = {n: np.zeros(0) for n in wanted}
    for x in inputs:
        for n, out in zip(wanted, sess.run(wanted, {input_name: x}), strict=True):
            m = out.astype(np.float64).mean(axis=(0, 2, 3))
            acc[n] = m if acc[n].size == 0 else acc[n] + m
    return {n: v / len(inputs) for n, v in acc.items()}


def _dequantized(inits: dict[str, TensorProto], dq: NodeProto) -> np.ndarray:
    """The float weights a per-channel DequantizeLinear (axis 0) of an initializer gives."""
    q = numpy_helper.to_array(inits[dq.input[0]]).astype(np.float64)
    scale = numpy_helper.to_array(inits[dq.input[1]]).astype(np.float64)
    zero = numpy_helper.to_array(inits[dq.input[2]]).astype(np.float64) if len(dq.input) > 2 else 0.0
    shape = (-1,) + (1,) * (q.ndim - 1)
    return (q - np.reshape(zero, shape) if np.ndim(zero) else q - zero) * np.reshape(scale, shape)


def weight_shift(w_q: np.ndarray, w: np.ndarray, x_mean: np.ndarray, group: int) -> np.ndarray:
    """Mean output shift per output channel of a Conv whose weights ``w`` (C_out, C_in/g, kh, kw)
    became ``w_q``, for per-channel input means ``x_mean`` (C_in,)."""
    dw = (w_q - w).sum(axis=(2, 3))  # (C_out, C_in/g)
    c_out, c_in_g = dw.shape
    per_group = c_out // group
    xg = x_mean.reshape(group, c_in_g)  # input channels of each group
    return np.einsum("gok,gk->go", dw.reshape(group, per_group, c_in_g), xg).reshape(c_out)


METHODS = ("analytic", "empirical")


def _shift_bias(inits: dict[str, TensorProto], bdq: NodeProto, shift: np.ndarray) -> None:
    """Take ``shift`` (float, per output channel) off the int32 bias behind ``bdq``."""
    bias, scale = inits[bdq.input[0]], numpy_helper.to_array(inits[bdq.input[1]]).astype(np.float64)
    values = numpy_helper.to_array(bias).astype(np.int64) - np.round(shift / scale).astype(np.int64)
    info = np.iinfo(np.int32)
    bias.CopyFrom(numpy_helper.from_array(np.clip(values, info.min, info.max).astype(np.int32), bias.name))


def _is_dequantized(node: NodeProto | None, inits: dict[str, TensorProto]) -> bool:
    """True for a DequantizeLinear of an initializer (a quantised weight or bias)."""
    return node is not None and node.op_type == "DequantizeLinear" and node.input[0] in inits


def _cut(model: onnx.ModelProto, input_name: str, output: str) -> onnx.ModelProto:
    """``model`` cut down to what ``output`` needs (onnxruntime runs every node it is given)."""
    from onnx.utils import Extractor

    return Extractor(model).extract_model([input_name], [output])


def correct_bias(
    fp32: str | os.PathLike, int8: str | os.PathLike, inputs: Sequence[np.ndarray], input_name: str,
    method: str = "analytic", threads: int | None = None,
) -> int:  # fmt: skip
    """Rewrite ``int8`` (a QDQ graph of ``fp32``) with its Conv biases corrected by ``method``
    (see the module doc) on ``inputs``; return how many Conv layers were corrected.

    A Conv is corrected when its weights and bias come through DequantizeLinear (the quantised
    ones) and ``fp32`` has a Conv of the same name; the others are left alone."""
    if method not in METHODS:
        raise ValueError(f"unknown bias correction {method!r}; choose one of {', '.join(METHODS)}")
    int8 = Path(int8)
    q = onnx.load(str(int8))
    ref = onnx.load(str(fp32))
    producer = {o: n for n in q.graph.node for o in n.output}
    qinits = {t.name: t for t in q.graph.initializer}
    finits = {t.name: t for t in ref.graph.initializer}
    fconv = {n.name: n for n in ref.graph.node if n.op_type == "Conv"}
    convs = []
    for n in q.graph.node:
        if n.op_type != "Conv" or len(n.input) < 3 or n.name not in fconv:
            continue
        wdq, bdq = producer.get(n.input[1]), producer.get(n.input[2])
        if not all(_is_dequantized(d, qinits) for d in (wdq, bdq)):
            continue
        if fconv[n.name].input[1] not in finits:
            continue
        convs.append((n, wdq, bdq))
    if not convs:
        return 0
    if method == "analytic":
        means = channel_means(q, [n.input[0] for n, _, _ in convs], inputs, input_name, threads)
        for n, wdq, bdq in convs:
            group = next((a.i for a in n.attribute if a.name == "group"), 1)
            w = numpy_helper.to_array(finits[fconv[n.name].input[1]]).astype(np.float64)
            _shift_bias(qinits, bdq, weight_shift(_dequantized(qinits, wdq), w, means[n.input[0]], group))
    else:
        want = channel_means(ref, [fconv[n.name].output[0] for n, _, _ in convs], inputs, input_name, threads)
        for n, _, bdq in convs:
            got = channel_means(_cut(q, input_name, n.output[0]), [n.output[0]], inputs, input_name, threads)
            _shift_bias(qinits, bdq, got[n.output[0]] - want[fconv[n.name].output[0]])
    tmp = int8.with_name(int8.name + ".tmp")
    onnx.save_model(q, str(tmp))
    os.replace(tmp, int8)
    return len(convs)
