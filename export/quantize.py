"""Static int8 (QDQ) quantisation of an exported graph with onnxruntime.quantization.

Calibration images are fed at every scale of the manifest (as the runtime will feed them);
every 5th image is held out and the mean cosine of int8 to fp32 descriptors on those is reported
(with fewer than 5 images none is held out: the cosine is then measured on the first calibration
input, and ``Calibration.cosine_on`` says so).
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

from nightloc.runtime.core.conditions import BinTable, UnknownConditionError
from nightloc.runtime.core.errors import ImageError, NightlocError
from nightloc.runtime.describe.session import cpu_flags
from nightloc.runtime.imaging.images import IMAGE_SUFFIXES, list_images, read_image
from nightloc.runtime.imaging.preprocess import resize_max_side, scale_sides, to_input
from nightloc.runtime.readers import detect_kind, open_dataset

from .bias_correction import METHODS as BIAS_METHODS
from .bias_correction import correct_bias_model
from .onnx_graph import INPUT_NAME, attr, cosine, save_atomic, session
from .weight_rounding import round_weights_model

#: the weight roundings besides nearest (``QuantRecipe.weight_rounding``)
ROUNDINGS = ("gptq",)

HOLD_OUT_EVERY = 5
#: Conv with its ReLU/ReLU6 (Clip) so activations are calibrated after the clamp; quantising Conv
#: alone (pre-activation ranges) gave cosine 0.89 instead of 0.993 on EfficientNet-Lite0 (SPED, 128 px).
#: GeM, L2 and the whitening MatMul stay in float.
QUANTIZED_OPS = ("Conv", "Clip", "Relu")


def cpu_needs_reduced_range(flags: set[str] | None = None) -> bool:
    """True on x86 CPUs without VNNI (AVX2 or AVX-512 but no avx512_vnni, avx_vnni or amx_int8):
    there onnxruntime's u8s8 int8 kernels add pairs of products in 16 bits with saturation, and
    full 8-bit weights lose accuracy (plain int8 cosine error 0.115 instead of 0.027 with 7-bit
    weights on EfficientNet-Lite0, 160 px, Gardens Point night). ``flags``: default this CPU's."""
    if flags is None:
        flags = cpu_flags()
    x86 = bool(flags & {"avx2", "avx512f"})
    return x86 and not flags & {"avx512_vnni", "avx_vnni", "amx_int8"}


@dataclass(frozen=True)
class QuantRecipe:
    """How a graph is quantised: the activation range estimator and the Conv layers kept in fp32."""

    #: ``minmax`` | ``entropy`` | ``percentile`` (onnxruntime.quantization CalibrationMethod); the
    #: histogram methods see only the calibration inputs of the most common shape (onnxruntime
    #: 1.32 stacks the activations of all inputs and fails on mixed shapes)
    method: str = "minmax"
    #: the percentile of ``percentile`` calibration
    percentile: float = 99.999
    #: the first Conv layers (the stem) kept in float
    fp32_first: int = 0
    #: the last Conv layers (the head before GeM) kept in float
    fp32_last: int = 0
    #: depthwise Conv layers (group == channels) kept in float
    fp32_depthwise: bool = False
    #: ``""`` (none) | ``analytic`` | ``empirical``: Conv biases corrected for int8's mean
    #: output shift on the calibration inputs (:mod:`nightloc.export.bias_correction`)
    bias_correction: str = ""
    #: ``""`` (nearest) | ``gptq``: Conv weights rounded with error compensation on the
    #: calibration inputs' second moments (:mod:`nightloc.export.weight_rounding`)
    weight_rounding: str = ""
    #: Conv weights in 7 bits (onnxruntime's ``reduce_range``), against the saturation of int8
    #: kernels on x86 CPUs without VNNI; default: on exactly when the exporting CPU is one
    reduce_range: bool = field(default_factory=cpu_needs_reduced_range)

    def name(self) -> str:
        parts = [self.method + (f"{self.percentile:g}" if self.method == "percentile" else "")]
        parts += [f"fp32-first{self.fp32_first}"] if self.fp32_first else []
        parts += [f"fp32-last{self.fp32_last}"] if self.fp32_last else []
        parts += ["fp32-depthwise"] if self.fp32_depthwise else []
        parts += [f"round-{self.weight_rounding}"] if self.weight_rounding else []
        parts += [f"bias-{self.bias_correction}"] if self.bias_correction else []
        parts += ["7bit-weights"] if self.reduce_range else []
        return "+".join(parts)

    def excluded(self, graph_path: str | os.PathLike) -> list[str]:
        """Names of the Conv nodes of ``graph_path`` this recipe keeps in float."""
        m = onnx.load(str(graph_path), load_external_data=False)
        convs = [n for n in m.graph.node if n.op_type == "Conv"]
        keep = convs[: self.fp32_first] + (convs[-self.fp32_last :] if self.fp32_last else [])
        if self.fp32_depthwise:
            dims = {t.name: list(t.dims) for t in m.graph.initializer}
            for n in convs:
                group = attr(n, "group", 1)
                w = dims.get(n.input[1])
                if group > 1 and w is not None and w[1] == 1:
                    keep.append(n)
        return sorted({n.name for n in keep})


_METHODS = {
    "minmax": CalibrationMethod.MinMax,
    "entropy": CalibrationMethod.Entropy,
    "percentile": CalibrationMethod.Percentile,
}


@dataclass
class Calibration:
    """Inputs (1, 3, H, W) float32 for calibration and for the held-out cosine check."""

    calibrate: list[np.ndarray] = field(default_factory=list)
    held_out: list[np.ndarray] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    #: what the reported cosine is measured on (the export writes it to the manifest)
    cosine_on: str = "held-out images"


def load_calibration(
    folder: str | os.PathLike,
    max_side: int,
    scales: list[float],
    limit: int = 64,
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Read up to ``limit`` images of ``folder``; unreadable ones are reported and skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NightlocError(f"{folder}: calibration folder not found")
    return load_files(folder, list_images(folder)[:limit], max_side, scales, progress)


def load_files(
    where: Path,
    files: list[Path],
    max_side: int,
    scales: list[float],
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Calibration inputs of ``files`` at every scale (every 5th image held out at scale 1)."""
    calib = Calibration()
    for i, f in enumerate(files):
        try:
            img = read_image(f)
        except ImageError as e:
            calib.skipped.append(str(e))
            if progress:
                progress(f"skipped {e}")
            continue
        inputs = [to_input(resize_max_side(img, s)) for s in scale_sides(max_side, scales)]
        (calib.held_out if (i % HOLD_OUT_EVERY == HOLD_OUT_EVERY - 1) else calib.calibrate).extend(
            inputs[:1] if i % HOLD_OUT_EVERY == HOLD_OUT_EVERY - 1 else inputs
        )
    if not calib.calibrate:
        raise NightlocError(f"{where}: no readable calibration images (need at least 1, ideally 20+)")
    if not calib.held_out:  # too few images to hold any out: check on the calibration set itself
        calib.held_out = calib.calibrate[:1]
        calib.cosine_on = "calibration images (too few images to hold one out)"
    return calib


def calibration_sets(
    path: str | os.PathLike,
    bins: BinTable,
    max_side: int,
    scales: list[float],
    limit: int = 64,
    progress: Callable[[str], None] | None = None,
) -> tuple[dict[str, Calibration], dict[str, str]]:
    """Per-bin calibration of ``path`` and where each bin's images came from.

    ``path`` is a folder of condition (or bin) subfolders (``night/``, ``overcast-reference/``),
    a dataset the readers accept (each record's condition names its bin), or a flat folder of
    images (every bin calibrated on all of them). Up to ``limit`` images per bin; a bin without
    images of its own conditions is calibrated on all the images (and the source says so).
    """
    folder = Path(path)
    if not folder.is_dir():
        raise NightlocError(f"{folder}: calibration folder not found")
    groups = _groups(folder, bins, progress)
    if groups is None:
        flat = load_calibration(folder, max_side, scales, limit, progress)
        return {b: flat for b in bins.names}, {b: "all images (a flat folder)" for b in bins.names}
    pooled = [f for fs in groups.values() for f in fs]
    sets, sources = {}, {}
    for b in bins.names:
        own = groups.get(b, [])
        files = own if own else pooled
        sources[b] = (
            f"{len(own[:limit])} images of its conditions" if own else "all images (none of its conditions)"
        )
        sets[b] = load_files(folder, _spread(files, limit), max_side, scales, progress)
    return sets, sources


def _spread(files: list[Path], limit: int) -> list[Path]:
    """At most ``limit`` of ``files``, evenly spaced (not just the first ones)."""
    if len(files) <= limit:
        return files
    return [files[int(i * len(files) / limit)] for i in range(limit)]


def _groups(
    folder: Path, bins: BinTable, progress: Callable[[str], None] | None
) -> dict[str, list[Path]] | None:
    """Images per bin from condition subfolders or a dataset's records; None for a flat folder."""
    subs = {d: list_images(d) for d in sorted(folder.iterdir()) if d.is_dir()}
    subs = {d: fs for d, fs in subs.items() if fs}
    top = [f for f in folder.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
    bin_of_sub = {d: _bin_of(bins, d.name) for d in subs}
    if any(bin_of_sub.values()) and not top:
        unknown = [d for d, b in bin_of_sub.items() if b is None]
        if unknown:
            raise NightlocError(
                f"{unknown[0]}: not a condition or bin of the model (bins: {bins.describe()}); "
                "name calibration subfolders by condition"
            )
        groups: dict[str, list[Path]] = {}
        for d, fs in subs.items():
            groups.setdefault(str(bin_of_sub[d]), []).extend(fs)
        return groups
    if not subs and not (folder / "poses.csv").is_file():
        return None
    try:
        kind = detect_kind(folder)
    except NightlocError:
        return None
    if kind == "folder" and not (folder / "poses.csv").is_file():
        return None
    groups = {}
    unknown_conditions: set[str] = set()
    for r in open_dataset(folder, kind).all_records():
        b = _bin_of(bins, r.condition)
        if b is None:
            unknown_conditions.add(r.condition)
        else:
            groups.setdefault(b, []).append(r.path)
    if unknown_conditions and progress:
        progress(
            "calibration: conditions not in the model's bins, not used: "
            + ", ".join(sorted(unknown_conditions))
        )
    return groups or None


def _bin_of(bins: BinTable, name: str) -> str | None:
    try:
        return bins.bin_of(name)
    except UnknownConditionError:
        return None


class _Reader(CalibrationDataReader):
    def __init__(self, inputs: list[np.ndarray], name: str):
        self._it = iter([{name: x} for x in inputs])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def quantize_branch(
    fp32: str | os.PathLike, out: str | os.PathLike, calib: Calibration, recipe: QuantRecipe | None = None
) -> float:
    """Write the static QDQ int8 twin of ``fp32`` at ``out``; return the held-out mean cosine."""
    fp32, out = Path(fp32), Path(out)
    recipe = recipe or QuantRecipe()
    if recipe.method not in _METHODS:
        raise NightlocError(
            f"unknown calibration method {recipe.method!r}; choose one of {', '.join(_METHODS)}"
        )
    if recipe.bias_correction and recipe.bias_correction not in BIAS_METHODS:
        raise NightlocError(
            f"unknown bias correction {recipe.bias_correction!r}; choose one of {', '.join(BIAS_METHODS)}"
        )
    if recipe.weight_rounding not in ("", *ROUNDINGS):
        raise NightlocError(
            f"unknown weight rounding {recipe.weight_rounding!r}; choose one of {', '.join(ROUNDINGS)}"
        )
    # not CalibMaxIntermediateOutputs: onnxruntime 1.32 clears the collected outputs every N
    # inputs without computing their ranges (calibrate.py MinMaxCalibrater.collect_data), so it
    # silently calibrates on the last inputs only
    extra: dict = {"CalibPercentile": recipe.percentile} if recipe.method == "percentile" else {}
    inputs = calib.calibrate
    if recipe.method != "minmax":  # onnxruntime's histograms stack every input: one shape only
        common = Counter(x.shape for x in inputs).most_common(1)[0][0]
        inputs = [x for x in inputs if x.shape == common]
    with tempfile.TemporaryDirectory(prefix="nightloc-quant-") as td:
        pre = Path(td) / "pre.onnx"
        try:
            from onnxruntime.quantization.shape_inference import quant_pre_process

            with _quiet():
                quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=False)
        except Exception:  # noqa: BLE001 - pre-processing is an optimisation, not required
            pre = fp32
        with _quiet():
            quantize_static(
                str(pre),
                str(out),
                _Reader(inputs, INPUT_NAME),
                quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                per_channel=True,
                reduce_range=recipe.reduce_range,
                op_types_to_quantize=list(QUANTIZED_OPS),
                nodes_to_exclude=recipe.excluded(pre),
                calibrate_method=_METHODS[recipe.method],
                extra_options=extra,
            )
        if recipe.weight_rounding or recipe.bias_correction:  # against the graph the quantiser saw
            q, ref = onnx.load(str(out)), onnx.load(str(pre))
            if recipe.weight_rounding:  # first: the bias correction measures the rounded weights
                round_weights_model(q, ref, calib.calibrate, INPUT_NAME)
            if recipe.bias_correction:
                correct_bias_model(q, ref, calib.calibrate, INPUT_NAME, recipe.bias_correction)
            save_atomic(q, out)
    ref, q = session(fp32), session(out)
    cos = [
        float(cosine(*(s.run(["descriptor"], {INPUT_NAME: x})[0] for s in (ref, q)))[0])
        for x in calib.held_out
    ]
    return float(np.mean(cos))


@contextlib.contextmanager
def _quiet():
    """Silence onnxruntime.quantization's logging chatter."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)
