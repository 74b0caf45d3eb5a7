"""Small helpers for reading, running and rewriting exported ONNX graphs: the graphs' input and
output names, CPU sessions set up as the runtime's, row-wise cosine, node attributes, probe sessions
that expose intermediate tensors, the quantised Convs of a QDQ graph matched to its fp32 source,
and an atomic save. Shared by :mod:`.onnx_export`, :mod:`.same_padding`, :mod:`.quantize`,
:mod:`.bias_correction` and :mod:`.weight_rounding` (it imports none of them)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from onnx import NodeProto, TensorProto, helper

from nightloc.runtime.core.io_utils import atomic_open
from nightloc.runtime.describe.session import session_options

#: the input of every exported descriptor graph: float32 (N, 3, H, W) RGB in [0, 1]
INPUT_NAME = "image"
#: its outputs: the whitened descriptor and the pooled (GeM + L2) vector
OUTPUT_NAMES = ("descriptor", "pooled")


def session(path: str | os.PathLike, threads: int = 2) -> ort.InferenceSession:
    """A CPU onnxruntime session with ``threads`` intra-op threads, set up as the runtime's
    (:func:`nightloc.runtime.describe.session.session_options`), so export checks run what deploys."""
    return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-12)


def attr(node: NodeProto, name: str, default: Any = None) -> Any:
    """The value of ``node``'s attribute ``name``, or ``default`` when it is not set."""
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def probe(model: onnx.ModelProto, names: Sequence[str], threads: int | None = None):
    """An onnxruntime session of a copy of ``model`` that also outputs the float tensors ``names``
    (no QDQ fusion, so the float tensors between DequantizeLinear and Conv stay readable)."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    extra = [n for n in dict.fromkeys(names) if n not in {o.name for o in copy.graph.output}]
    copy.graph.output.extend(helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in extra)
    opts = session_options(threads)
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    return ort.InferenceSession(copy.SerializeToString(), opts, providers=["CPUExecutionProvider"])


@dataclass
class QuantConv:
    """A Conv of a QDQ graph whose weights come through a DequantizeLinear of an initializer."""

    node: NodeProto
    #: the fp32 graph's Conv of the same name
    fp32: NodeProto
    weight_dq: NodeProto
    #: the DequantizeLinear of its int32 bias, None when the bias is float or absent
    bias_dq: NodeProto | None


def _is_dequantized(node: NodeProto | None, inits: dict[str, TensorProto]) -> bool:
    """True for a DequantizeLinear of an initializer (a quantised weight or bias)."""
    return node is not None and node.op_type == "DequantizeLinear" and node.input[0] in inits


def initializers(model: onnx.ModelProto) -> dict[str, TensorProto]:
    return {t.name: t for t in model.graph.initializer}


def quantised_convs(q: onnx.ModelProto, ref: onnx.ModelProto) -> list[QuantConv]:
    """The Convs of ``q`` (a QDQ graph of ``ref``) with quantised weights and a Conv of the same
    name in ``ref`` whose weights are an initializer, in graph order."""
    producer = {o: n for n in q.graph.node for o in n.output}
    qinits, finits = initializers(q), initializers(ref)
    fconv = {n.name: n for n in ref.graph.node if n.op_type == "Conv"}
    out = []
    for n in q.graph.node:
        if n.op_type != "Conv" or n.name not in fconv or fconv[n.name].input[1] not in finits:
            continue
        wdq = producer.get(n.input[1])
        if not _is_dequantized(wdq, qinits):
            continue
        bdq = producer.get(n.input[2]) if len(n.input) > 2 else None
        out.append(QuantConv(n, fconv[n.name], wdq, bdq if _is_dequantized(bdq, qinits) else None))
    return out


def save_atomic(model: onnx.ModelProto, path: str | os.PathLike) -> None:
    """Write ``model`` (weights inside) at ``path`` through a temporary file and a rename."""
    with atomic_open(path, "wb") as f:
        f.write(model.SerializeToString())
