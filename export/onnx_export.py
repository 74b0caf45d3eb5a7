"""Export a checkpoint to one ONNX graph per condition bin, with GeM, L2 and whitening fused.

Each graph: ``image`` float32 (N, 3, H, W) RGB in [0, 1] (dynamic N, H, W) -> normalisation ->
the bin's condition-specific blocks -> shared blocks -> GeM -> L2 -> ``pooled`` (N, D), and
``descriptor`` (N, d) = L2(pooled @ W + b) with ``W = proj.T``, ``b = -proj @ mean`` (one MatMul
plus bias), or ``pooled`` again when the checkpoint has no whitening. Multi-scale descriptors
are separate runs driven by the manifest (see :data:`MULTISCALE_NOTE`).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from nightloc.runtime.core.errors import NightlocError
from nightloc.runtime.core.io_utils import atomic_dir, sha256_file, write_json_atomic
from nightloc.runtime.describe.manifest import (
    MANIFEST_NAME,
    BranchFile,
    Manifest,
    max_side_problem,
    scales_problem,
)
from nightloc.train.checkpoint import checkpoint_parts, nightloc_version, read_checkpoint
from nightloc.train.functional import l2n
from nightloc.train.model import ConditionExpertNet

from .classifier_export import export_classifier
from .external import SHARED_DATA, SHARED_INT8_DATA, share_weights
from .onnx_graph import INPUT_NAME, OUTPUT_NAMES, cosine, session
from .quantize import QUANTIZED_OPS, QuantRecipe, calibration_sets, quantize_branch
from .same_padding import fold_same_padding

DEFAULT_OPSET = 17
WHITENING_FILE = "whitening.npz"
#: why multi-scale is run as separate graph runs rather than an in-graph Resize
MULTISCALE_NOTE = (
    "scales run as separate single-scale runs at preprocess.scale_sides(max_side, scales), combined by "
    "power_mean(pooled, gem_p), then whitening.npz and L2 in the runtime. Measured with "
    "benchmarks/export_parity.py --multiscale (EfficientNet-Lite0, RobotCar photo, max_side 512): separate "
    "ONNX runs match the torch recipe to max-abs 1.4e-7 (cosine 1.0000000); one graph with an in-graph "
    "bilinear Resize drifts to max-abs 4.7e-3 (cosine 0.99974) because a float Resize cannot reproduce "
    "the cv2 INTER_AREA resize of the uint8 image (the exporter itself adds only 4e-7), and int(h*s) "
    "sizes would be baked in. Separate runs also let int8 calibration see every scale."
)
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

Progress = Callable[[str], None]


class DescriptorGraph(nn.Module):
    """The whole single-scale descriptor of one bin: ``image -> (descriptor, pooled)``."""

    def __init__(self, branch: nn.Module, whitening: dict[str, np.ndarray] | None = None):
        super().__init__()
        self.branch = branch
        self.whiten = whitening is not None
        if whitening is not None:
            proj = torch.as_tensor(np.asarray(whitening["proj"], dtype=np.float64))
            mean = torch.as_tensor(np.asarray(whitening["mean"], dtype=np.float64))
            self.register_buffer("weight", proj.t().contiguous().float())  # (D, d)
            self.register_buffer("bias", (-(proj @ mean)).float())  # (d,)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pooled = self.branch(image)
        if not self.whiten:
            return pooled.clone(), pooled
        return l2n(pooled @ self.weight + self.bias), pooled


def export_graph(graph: nn.Module, path: str | os.PathLike, opset: int = DEFAULT_OPSET) -> Path:
    """Trace ``graph`` (legacy TorchScript exporter) with dynamic batch/height/width; check it."""
    path = Path(path)
    graph = graph.eval()
    dummy = torch.rand(1, 3, 96, 128)
    dyn = {INPUT_NAME: {0: "batch", 2: "height", 3: "width"}}
    dyn.update({name: {0: "batch"} for name in OUTPUT_NAMES})
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            (dummy,),
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=[INPUT_NAME],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=dyn,
            do_constant_folding=True,
        )
    model = onnx.load(str(path))
    if fold_same_padding(model):  # EfficientNet's TF-"same" Pad nodes -> Conv auto_pad
        onnx.save_model(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    return path


def parity(graph: nn.Module, sess: ort.InferenceSession, x: np.ndarray) -> dict[str, float]:
    """Torch vs onnxruntime on input ``x``: min cosine and max-abs difference of both outputs."""
    with torch.no_grad():
        ref = [t.numpy() for t in graph(torch.from_numpy(x))]
    got = sess.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
    return {
        "min_cosine": float(min(cosine(r, g).min() for r, g in zip(ref, got, strict=True))),
        "max_abs": float(max(np.abs(r - g).max() for r, g in zip(ref, got, strict=True))),
    }


def check_finite_weights(
    model: nn.Module, white: dict[str, np.ndarray] | None, checkpoint: str | os.PathLike
) -> None:
    """NightlocError naming the first tensor of the checkpoint (weights, buffers, whitening)
    that holds NaN or inf: its graphs would describe every image as non-finite."""
    tensors = [(k, v.detach().cpu().numpy()) for k, v in model.state_dict().items() if v.is_floating_point()]
    tensors += [(f"whitening {k}", np.asarray(v)) for k, v in (white or {}).items()]
    for name, arr in tensors:
        if not np.isfinite(arr).all():
            raise NightlocError(
                f"{checkpoint}: tensor {name!r} has non-finite values (NaN or inf): the checkpoint is "
                "corrupt or its training diverged; nothing exported"
            )


def _check_bin_names(names: tuple[str, ...]) -> None:
    for b in names:
        if not _SAFE_NAME.match(b) or b.lower() == MANIFEST_NAME or b == "whitening":
            raise NightlocError(f"bin name {b!r} cannot be a file name (use letters, digits, '.', '_', '-')")


def _preprocessing(model: ConditionExpertNet) -> dict[str, Any]:
    return {
        "resize": "longest side to each of scale_sides(max_side, scales) with runtime.preprocess."
        "resize_max_side (cv2 INTER_AREA when shrinking, INTER_LINEAR when enlarging)",
        "to_input": "RGB uint8 HxWx3 -> float32 1x3xHxW in [0, 1] (runtime.preprocess.to_input)",
        "normalization_in_graph": {
            "mean": [round(float(v), 6) for v in model.norm.mean.flatten()],
            "std": [round(float(v), 6) for v in model.norm.std.flatten()],
        },
        "multiscale_combine": "power_mean(pooled per scale, gem_p), then whitening and L2",
    }


def _store_weights(
    folder: Path, branches: dict[str, BranchFile], self_contained: bool, say: Progress
) -> dict[str, str]:
    """Move the graphs' weights to shared external data (unless ``self_contained``); hash every
    file into ``branches``; return ``{data file: sha256}``."""
    if not self_contained:
        fp32 = share_weights(folder, [br.file for br in branches.values()], SHARED_DATA)
        int8 = {}
        if all(br.int8_file for br in branches.values()):
            int8 = share_weights(folder, [str(br.int8_file) for br in branches.values()], SHARED_INT8_DATA)
        for br in branches.values():
            br.data = fp32[br.file]
            br.int8_data = int8.get(str(br.int8_file), [])
    for br in branches.values():
        br.sha256 = sha256_file(folder / br.file)
        if br.int8_file:
            br.int8_sha256 = sha256_file(folder / br.int8_file)
    names = sorted({n for br in branches.values() for n in (*br.data, *br.int8_data)})
    if names:
        sizes = ", ".join(f"{n} {(folder / n).stat().st_size / 1e6:.1f} MB" for n in names)
        say(f"weights stored once: {sizes}")
    return {n: sha256_file(folder / n) for n in names}


def export_model(
    checkpoint: str | os.PathLike,
    out_dir: str | os.PathLike,
    opset: int = DEFAULT_OPSET,
    int8: bool = False,
    calibration: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: Progress | None = None,
    max_calibration: int = 64,
    max_side: int | None = None,
    scales: list[float] | None = None,
    self_contained: bool = False,
    bias_correction: str = "analytic",
    weight_rounding: str = "",
    fp32_first: int = 0,
) -> Manifest:
    """Write ``out_dir`` (atomically): ``<bin>.onnx`` per bin, ``whitening.npz``, ``manifest.json``.

    The weights of the graphs are stored once (:mod:`.external`): tensors every branch shares in
    ``_shared.onnx.data``, each bin's own in ``<bin>.onnx.data``; ``self_contained`` keeps the
    weights inside every graph instead (N_c full copies).

    With ``int8`` also ``<bin>.int8.onnx`` (static QDQ, calibrated on images of ``calibration``),
    and the manifest records each bin's mean cosine to fp32 on held-out calibration images;
    ``bias_correction`` (``analytic`` | ``empirical`` | ``""``) corrects their Conv biases for
    int8's mean shift (:mod:`.bias_correction`); ``weight_rounding`` ``gptq`` rounds their Conv
    weights with error compensation first (:mod:`.weight_rounding`); the first ``fp32_first``
    Conv layers stay in float.
    ``max_side`` / ``scales`` override the checkpoint's test recipe (its ``max_side`` and
    ``scales``: the deployed descriptor, by default the paper's 1024 px at 1, 1/sqrt2, 1/2).
    Nothing is written when the checkpoint or calibration folder is bad.
    """
    say = progress or (lambda _msg: None)
    out_dir = Path(out_dir)
    checkpoint = Path(checkpoint)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: already exists (use --overwrite to replace it)")
    if int8 and calibration is None:
        raise ValueError("--int8 needs --calibration DIR (a folder of representative images)")
    raw = read_checkpoint(checkpoint)  # read once: the network, its config and its classifier
    model, cfg, white = checkpoint_parts(raw, checkpoint)
    classifier = raw.get("classifier")
    ckpt_sha = sha256_file(checkpoint)
    names = model.bins.names
    _check_bin_names(names)
    given = {"max_side": max_side is not None, "scales": scales is not None}
    max_side = max_side if max_side is not None else cfg.get("max_side", 1024)
    scales = list(scales if scales is not None else cfg.get("scales", [1.0]))
    for key, why in (("max_side", max_side_problem(max_side)), ("scales", scales_problem(scales))):
        if why is not None:  # what the runtime would refuse in manifest.json
            raise ValueError(f"{key} {why}" + ("" if given[key] else f" (the test recipe of {checkpoint})"))
    scales = [float(s) for s in scales]
    check_finite_weights(model, white, checkpoint)
    calib = None
    if int8:
        calib, calib_sources = calibration_sets(
            calibration, model.bins, max_side, scales, limit=max_calibration, progress=say
        )

    check_x = np.random.default_rng(0).random((2, 3, 80, 112), dtype=np.float32)
    check_odd = np.random.default_rng(1).random((1, 3, 77, 101), dtype=np.float32)  # odd sizes pad 1 + 1
    branches: dict[str, BranchFile] = {}
    checks: dict[str, dict[str, float]] = {}
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        first: Path | None = None
        for b in names:
            fname = f"{b}.onnx"
            graph = DescriptorGraph(model.branch(b), white).eval()
            if model.n_specific == 0 and first is not None:
                shutil.copyfile(first, tmp / fname)  # every bin is the same network
                say(f"{fname}: same network as {first.name} (N_S=0)")
            else:
                say(f"exporting {fname}")
                export_graph(graph, tmp / fname, opset)
                first = tmp / fname
            branches[b] = BranchFile(file=fname, sha256="")
        whitening_entry = None
        if white is not None:
            arrays = {k: white[k].astype(np.float32) for k in ("mean", "proj")}
            np.savez(tmp / WHITENING_FILE, **arrays)
            whitening_entry = {
                "file": WHITENING_FILE,
                "sha256": sha256_file(tmp / WHITENING_FILE),
                "dim": int(white["proj"].shape[0]),
                "input_dim": int(white["proj"].shape[1]),
                "apply": "l2n(proj @ (x - mean))",
            }
        extra: dict[str, Any] = {
            "multiscale_note": MULTISCALE_NOTE,
            "exporter": f"torch.onnx legacy exporter; torch {torch.__version__}, onnx {onnx.__version__}",
            "train": cfg.get("train"),
            "train_max_side": cfg.get("train_max_side"),
            "checkpoint_recipe": {"max_side": cfg.get("max_side"), "scales": cfg.get("scales")},
            "pretrained": cfg.get("pretrained"),
        }
        if calib is not None:
            first_set = calib[names[0]]
            extra["int8"] = {
                "calibration": str(calibration),
                "calibration_per_bin": {
                    b: {
                        "images": calib_sources[b],
                        "calibration_inputs": len(calib[b].calibrate),
                        "held_out_images": len(calib[b].held_out),
                    }
                    for b in names
                },
                "calibration_inputs": len(first_set.calibrate),
                "held_out_images": len(first_set.held_out),
                "cosine_on": first_set.cosine_on,
                "skipped": sorted({e for c in calib.values() for e in c.skipped}),
                "quantized_ops": list(QUANTIZED_OPS),
                "format": "QDQ (static, per-channel weights)",
                "bias_correction": bias_correction or None,
                "weight_rounding": weight_rounding or "nearest",
                "fp32_first": fp32_first,
            }
            recipe = QuantRecipe(
                bias_correction=bias_correction, weight_rounding=weight_rounding, fp32_first=fp32_first
            )
            extra["int8"]["weight_bits"] = 7 if recipe.reduce_range else 8  # 7: x86 without VNNI
            done: dict[tuple[str, int], tuple[str, float]] = {}
            for b in names:
                int8_name = f"{b}.int8.onnx"
                say(f"quantising {int8_name} ({calib_sources[b]})")
                key = (sha256_file(tmp / branches[b].file), id(calib[b]))
                if key in done:  # identical fp32 graph and calibration (N_S=0, flat folder)
                    shutil.copyfile(tmp / done[key][0], tmp / int8_name)
                    cos = done[key][1]
                else:
                    cos = quantize_branch(tmp / branches[b].file, tmp / int8_name, calib[b], recipe)
                    done[key] = (int8_name, cos)
                branches[b].int8_file = int8_name
                branches[b].int8_cosine = cos
        data_files = _store_weights(tmp, branches, self_contained, say)
        for b in names:  # the graphs as written: torch vs onnxruntime on a random batch
            graph = DescriptorGraph(model.branch(b), white).eval()
            sess = session(tmp / branches[b].file)
            checks[b] = parity(graph, sess, check_x)
            odd = parity(graph, sess, check_odd)
            checks[b] = {
                k: min(checks[b][k], odd[k]) if k == "min_cosine" else max(checks[b][k], odd[k]) for k in odd
            }
            cos, gap = checks[b]["min_cosine"], checks[b]["max_abs"]
            if not (cos >= 0.9999 and math.isfinite(gap)):  # NaN compares false: refused too
                raise NightlocError(
                    f"{branches[b].file}: onnxruntime disagrees with torch (cosine {cos:.6f}, max abs "
                    f"{gap:.1e})"
                )
        # torch vs onnxruntime per branch graph, as measured on the files written
        extra["export_check"] = {"inputs": [list(check_x.shape), list(check_odd.shape)], "branches": checks}
        classifier_entry = None
        if classifier is not None:
            say("exporting condition.onnx (the condition classifier)")
            classifier_entry = export_classifier(classifier, model.bins, tmp, opset, checkpoint)
        out_dim = int(white["proj"].shape[0]) if white is not None else model.out_dim
        manifest = Manifest(
            arch=model.arch,
            n_specific=model.n_specific,
            bins=model.bins.to_dict(),
            branches=branches,
            descriptor_dim=out_dim,
            pooled_dim=model.out_dim,
            max_side=max_side,
            scales=scales,
            gem_p=float(model.gem.p.detach()),
            whitening=whitening_entry,
            classifier=classifier_entry,
            source_checkpoint={"file": checkpoint.name, "sha256": ckpt_sha},
            preprocessing=_preprocessing(model),
            opset=opset,
            nightloc_version=nightloc_version(),
            multiscale="runs",
            data_files=data_files,
            recipe=cfg.get("recipe"),
            extra=extra,
        )
        write_json_atomic(tmp / MANIFEST_NAME, manifest.to_dict())
    return manifest
