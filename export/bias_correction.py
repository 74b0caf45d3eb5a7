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
from onnx import NodeProto, TensorProto, numpy_helper

from .onnx_graph import attr, initializers, probe, quantised_convs, save_atomic


def channel_means(
    model: onnx.ModelProto, names: Sequence[str], inputs: Sequence[np.ndarray], input_name: str,
    threads: int | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Per-channel mean of the NCHW tensors ``names`` of ``model`` over ``inputs`` (each input
    weighs the same, whatever its size)."""
    wanted = list(dict.fromkeys(names))
    sess = probe(model, wanted, threads)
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


def _cut(model: onnx.ModelProto, input_name: str, output: str) -> onnx.ModelProto:
    """``model`` cut down to what ``output`` needs (onnxruntime runs every node it is given)."""
    from onnx.utils import Extractor

    return Extractor(model).extract_model([input_name], [output])


def correct_bias_model(
    q: onnx.ModelProto, ref: onnx.ModelProto, inputs: Sequence[np.ndarray], input_name: str,
    method: str = "analytic", threads: int | None = None,
) -> int:  # fmt: skip
    """Correct the Conv biases of ``q`` (a QDQ graph of ``ref``) in place by ``method``; return
    how many Conv layers were corrected: those with quantised weights and bias and a Conv of the
    same name in ``ref``."""
    if method not in METHODS:
        raise ValueError(f"unknown bias correction {method!r}; choose one of {', '.join(METHODS)}")
    convs = [c for c in quantised_convs(q, ref) if c.bias_dq is not None]
    if not convs:
        return 0
    qinits, finits = initializers(q), initializers(ref)
    if method == "analytic":
        means = channel_means(q, [c.node.input[0] for c in convs], inputs, input_name, threads)
        for c in convs:
            w = numpy_helper.to_array(finits[c.fp32.input[1]]).astype(np.float64)
            shift = weight_shift(
                _dequantized(qinits, c.weight_dq), w, means[c.node.input[0]], attr(c.node, "group", 1)
            )
            _shift_bias(qinits, c.bias_dq, shift)
    else:
        want = channel_means(ref, [c.fp32.output[0] for c in convs], inputs, input_name, threads)
        for c in convs:
            out = c.node.output[0]
            got = channel_means(_cut(q, input_name, out), [out], inputs, input_name, threads)
            _shift_bias(qinits, c.bias_dq, got[out] - want[c.fp32.output[0]])
    return len(convs)


def correct_bias(
    fp32: str | os.PathLike, int8: str | os.PathLike, inputs: Sequence[np.ndarray], input_name: str,
    method: str = "analytic", threads: int | None = None,
) -> int:  # fmt: skip
    """Rewrite ``int8`` (a QDQ graph of ``fp32``) with its Conv biases corrected by ``method``
    (see the module doc and :func:`correct_bias_model`) on ``inputs``; return how many Conv
    layers were corrected. A graph with none is left as it is."""
    q = onnx.load(str(int8))
    n = correct_bias_model(q, onnx.load(str(fp32)), inputs, input_name, method, threads)
    if n:
        save_atomic(q, Path(int8))
    return n
