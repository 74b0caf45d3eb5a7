"""Error-compensating rounding of a static int8 (QDQ) graph's Conv weights (GPTQ: Frantar et al.,
"GPTQ: Accurate Post-Training Quantization for Generative Pre-trained Transformers", ICLR 2023;
for convolutions "Optimal Brain Compression", NeurIPS 2022).

Plain int8 rounds every weight to its nearest grid point on its own. Here each Conv's weights are
rounded one input column at a time, on the grid the quantiser chose (its per-channel scales stay),
and the rounding error of a column is pushed onto the columns not yet rounded through the inverse
of the layer's input second moment ``H = E[x x^T]`` (``x`` an im2col patch, measured on the
calibration inputs): each output channel's ``E[((W_q - W) x)^2]`` is minimised greedily instead of
each weight's own error. The graph keeps its nodes, so it keeps its speed.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
from onnx import NodeProto, TensorProto, numpy_helper

from .onnx_graph import attr, initializers, probe, quantised_convs, save_atomic

#: sampled output positions per input and Conv for the second moments
POSITIONS = 2048
#: diagonal damping of ``H``, a fraction of its mean diagonal (GPTQ's default)
DAMP = 0.01


def pads(conv: NodeProto, x_shape: Sequence[int], kernel: tuple[int, int]) -> list[int]:
    """``conv``'s (top, left, bottom, right) padding on an input of ``x_shape`` (N, C, H, W),
    ``auto_pad`` (``SAME_UPPER`` / ``SAME_LOWER`` / ``VALID``) resolved as onnxruntime does."""
    mode = attr(conv, "auto_pad", b"NOTSET")
    mode = mode.decode() if isinstance(mode, bytes) else mode
    if mode in ("NOTSET", ""):
        return list(attr(conv, "pads", [0, 0, 0, 0]))
    if mode == "VALID":
        return [0, 0, 0, 0]
    s = attr(conv, "strides", [1, 1])
    d = attr(conv, "dilations", [1, 1])
    begin, end = [], []
    for i in range(2):
        size = x_shape[2 + i]
        total = max(0, (-(-size // s[i]) - 1) * s[i] + d[i] * (kernel[i] - 1) + 1 - size)
        small = total // 2
        begin.append(small if mode == "SAME_UPPER" else total - small)
        end.append(total - begin[-1])
    return begin + end


def patches(x: np.ndarray, conv: NodeProto, kernel: tuple[int, int], positions: np.ndarray) -> np.ndarray:
    """im2col columns of ``conv`` on ``x`` (1, C, H, W) at the output ``positions`` (P, 2):
    (group, C/group * kh * kw, P), rows in the order of the weight's (C_in/g, kh, kw)."""
    kh, kw = kernel
    sy, sx = attr(conv, "strides", [1, 1])
    dy, dx = attr(conv, "dilations", [1, 1])
    top, left, bottom, right = pads(conv, x.shape, kernel)
    group = attr(conv, "group", 1)
    xp = np.pad(x[0], ((0, 0), (top, bottom), (left, right)))
    rows = positions[:, 0, None] * sy + np.arange(kh) * dy  # (P, kh)
    cols = positions[:, 1, None] * sx + np.arange(kw) * dx  # (P, kw)
    p = xp[:, rows[:, :, None], cols[:, None, :]]  # (C, P, kh, kw)
    c, n = p.shape[0], p.shape[1]
    return p.reshape(group, c // group, n, kh, kw).transpose(0, 1, 3, 4, 2).reshape(group, -1, n)


def output_size(x_shape: Sequence[int], conv: NodeProto, kernel: tuple[int, int]) -> tuple[int, int]:
    """The (H, W) of ``conv``'s output on an input of ``x_shape`` (N, C, H, W)."""
    s = attr(conv, "strides", [1, 1])
    d = attr(conv, "dilations", [1, 1])
    p = pads(conv, x_shape, kernel)
    size = [x_shape[2] + p[0] + p[2], x_shape[3] + p[1] + p[3]]
    return tuple((size[i] - d[i] * (kernel[i] - 1) - 1) // s[i] + 1 for i in range(2))  # type: ignore[return-value]


def second_moments(
    model: onnx.ModelProto, convs: Sequence[tuple[NodeProto, tuple[int, int]]], inputs: Sequence[np.ndarray],
    input_name: str, threads: int | None = None, positions: int = POSITIONS, seed: int = 0,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Per Conv (by name) of ``model`` the mean ``x x^T`` of its im2col patches over ``inputs``,
    (group, d, d), from ``positions`` output positions sampled per input (seeded)."""
    wanted = list(dict.fromkeys(c.input[0] for c, _ in convs))
    sess = probe(model, wanted, threads)
    rng = np.random.default_rng(seed)
    acc: dict[str, np.ndarray] = {}
    count: dict[str, int] = {}
    for x in inputs:
        got = dict(zip(wanted, sess.run(wanted, {input_name: x}), strict=True))
        for conv, kernel in convs:
            a = got[conv.input[0]]
            oh, ow = output_size(a.shape, conv, kernel)
            pick = rng.choice(oh * ow, size=min(positions, oh * ow), replace=False)
            cols = patches(a, conv, kernel, np.stack([pick // ow, pick % ow], axis=1))
            h = np.matmul(cols, cols.transpose(0, 2, 1)).astype(np.float64)
            acc[conv.name] = acc[conv.name] + h if conv.name in acc else h
            count[conv.name] = count.get(conv.name, 0) + cols.shape[2]
    return {n: h / count[n] for n, h in acc.items()}


def gptq_round(
    w: np.ndarray, scale: np.ndarray, h: np.ndarray, qmax: int = 127, damp: float = DAMP
) -> np.ndarray:
    """Integer weights for ``w`` (group, rows, d) on the grid ``scale`` (group, rows) that keep
    ``sum_rows (W_q - W) H (W_q - W)^T`` small, ``h`` (group, d, d) the input second moment:
    column by column, each rounding error compensated on the later columns (GPTQ)."""
    w = w.astype(np.float64).copy()
    h = h.astype(np.float64).copy()
    d = h.shape[-1]
    diag = np.einsum("gii->gi", h)
    diag[diag <= 0] = 1.0  # an input that is always zero: its weights do not matter
    diag += damp * diag.mean(axis=1, keepdims=True)
    idx = np.arange(d)
    h[:, idx, idx] = diag
    u = np.linalg.cholesky(np.linalg.inv(h)).transpose(0, 2, 1)  # upper, U^T U = H^-1
    s = scale.astype(np.float64)
    q = np.zeros(w.shape, np.int64)
    for i in range(d):
        q[:, :, i] = np.clip(np.round(w[:, :, i] / s), -qmax, qmax)
        err = (w[:, :, i] - q[:, :, i] * s) / u[:, i, i][:, None]  # (group, rows)
        w[:, :, i:] -= err[:, :, None] * u[:, None, i, i:]
    return q


def output_error(w_q: np.ndarray, w: np.ndarray, h: np.ndarray) -> float:
    """``E ||(W_q - W) x||^2`` summed over output channels, ``w*`` (group, rows, d), ``h`` (group, d, d)."""
    dw = w_q - w
    return float(np.einsum("grd,gde,gre->", dw, h, dw))


def round_weights_model(
    q: onnx.ModelProto, ref: onnx.ModelProto, inputs: Sequence[np.ndarray], input_name: str,
    threads: int | None = None, positions: int = POSITIONS,
) -> dict[str, float]:  # fmt: skip
    """Round the Conv weights of ``q`` (a QDQ graph of ``ref`` with symmetric per-channel int8
    weights) in place by GPTQ; return the summed relative output error before and after
    (``{"nearest": e0, "gptq": e1, "convs": n}``, errors relative to ``E ||W x||^2``).

    A Conv is rewritten when its weights come through a DequantizeLinear of an int8 initializer
    with zero zero-points, used by it alone, and ``ref`` has a Conv of the same name."""
    uses: dict[str, int] = {}
    for n in q.graph.node:
        for i in n.input:
            uses[i] = uses.get(i, 0) + 1
    qinits, finits = initializers(q), initializers(ref)
    todo = []
    for c in quantised_convs(q, ref):
        dq = c.weight_dq
        zero = numpy_helper.to_array(qinits[dq.input[2]]) if len(dq.input) > 2 else np.zeros(1)
        if qinits[dq.input[0]].data_type != TensorProto.INT8 or np.any(zero != 0) or uses[dq.input[0]] != 1:
            continue
        todo.append((c, numpy_helper.to_array(finits[c.fp32.input[1]])))
    if not todo:
        return {"nearest": 0.0, "gptq": 0.0, "convs": 0}
    moments = second_moments(
        ref, [(c.fp32, tuple(w.shape[2:])) for c, w in todo], inputs, input_name, threads, positions
    )
    before = after = total = 0.0
    for c, w in todo:
        group = attr(c.node, "group", 1)
        c_out = w.shape[0]
        wg = w.reshape(group, c_out // group, -1).astype(np.float64)
        scale = numpy_helper.to_array(qinits[c.weight_dq.input[1]]).astype(np.float64)
        scale = np.broadcast_to(scale, (c_out,)).reshape(group, c_out // group)
        h = moments[c.node.name]
        t = qinits[c.weight_dq.input[0]]
        old = numpy_helper.to_array(t).reshape(wg.shape).astype(np.float64)
        new = gptq_round(wg, scale, h)
        e_old = output_error(old * scale[..., None], wg, h)
        e_new = output_error(new * scale[..., None], wg, h)
        total += output_error(np.zeros_like(wg), wg, h)
        if e_new >= e_old:  # never worse than nearest rounding on the calibration moments
            new, e_new = old, e_old
        before, after = before + e_old, after + e_new
        t.CopyFrom(numpy_helper.from_array(new.reshape(w.shape).astype(np.int8), t.name))
    return {"nearest": before / total, "gptq": after / total, "convs": len(todo)}


def round_weights(
    fp32: str | os.PathLike, int8: str | os.PathLike, inputs: Sequence[np.ndarray], input_name: str,
    threads: int | None = None, positions: int = POSITIONS,
) -> dict[str, float]:  # fmt: skip
    """Rewrite ``int8`` (a QDQ graph of ``fp32``) with GPTQ-rounded Conv weights (see
    :func:`round_weights_model`); a graph with no such Conv is left as it is."""
    q = onnx.load(str(int8))
    stats = round_weights_model(q, onnx.load(str(fp32)), inputs, input_name, threads, positions)
    if stats["convs"]:
        save_atomic(q, Path(int8))
    return stats
