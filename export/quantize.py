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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

from nightloc.runtime.errors import ImageError, NightlocError
from nightloc.runtime.images import list_images, read_image
from nightloc.runtime.preprocess import resize_max_side, scale_sides, to_input

HOLD_OUT_EVERY = 5
#: Conv with its ReLU/ReLU6 (Clip) so activations are calibrated after the clamp; quantising Conv
#: alone (pre-activation ranges) gave cosine 0.89 instead of 0.993 on EfficientNet-Lite0 (SPED, 128 px).
#: GeM, L2 and the whitening MatMul stay in float.
QUANTIZED_OPS = ("Conv", "Clip", "Relu")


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
    files = list_images(folder)[:limit]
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
        raise NightlocError(f"{folder}: no readable calibration images (need at least 1, ideally 20+)")
    if not calib.held_out:  # too few images to hold any out: check on the calibration set itself
        calib.held_out = calib.calibrate[:1]
        calib.cosine_on = "calibration images (too few images to hold one out)"
    return calib


class _Reader(CalibrationDataReader):
    def __init__(self, inputs: list[np.ndarray], name: str):
        self._it = iter([{name: x} for x in inputs])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def quantize_branch(fp32: str | os.PathLike, out: str | os.PathLike, calib: Calibration) -> float:
    """Write the static QDQ int8 twin of ``fp32`` at ``out``; return the held-out mean cosine."""
    from .onnx_export import INPUT_NAME, cosine, session

    fp32, out = Path(fp32), Path(out)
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
                _Reader(calib.calibrate, INPUT_NAME),
                quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                per_channel=True,
                op_types_to_quantize=list(QUANTIZED_OPS),
            )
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
