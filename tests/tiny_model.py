"""A tiny but genuine exported model directory, built with onnx.helper (no torch).

Graph per bin: ``image`` (N,3,H,W) -> per-bin channel gain -> Resize to 8x8 (antialiased)
-> Flatten -> +eps -> L2 = ``pooled`` (D = 192); ``pooled`` -> (x - mean) @ proj^T -> L2 =
``descriptor`` (d). Each bin has its own gain, so every bin is a different graph file.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from nightloc.runtime.core.io_utils import sha256_file
from nightloc.runtime.describe.manifest import MANIFEST_NAME, BranchFile, Manifest

GRID = 8
POOLED_DIM = 3 * GRID * GRID
TINY_BINS = {
    "night": ["night", "night-rain"],
    "overcast": ["overcast-reference", "overcast-summer"],
    "sun": ["sun"],
}


def _graph(gain: np.ndarray, mean: np.ndarray | None, proj: np.ndarray | None) -> onnx.ModelProto:
    inits = [
        numpy_helper.from_array(gain.reshape(1, 3, 1, 1).astype(np.float32), "gain"),
        numpy_helper.from_array(np.array([GRID, GRID], dtype=np.int64), "sizes"),
        numpy_helper.from_array(np.array([1e-3], dtype=np.float32), "eps"),
    ]
    nodes = [
        helper.make_node("Mul", ["image", "gain"], ["g"]),
        helper.make_node("Resize", ["g", "", "", "sizes"], ["r"], mode="linear", antialias=1, axes=[2, 3]),
        helper.make_node("Flatten", ["r"], ["f"], axis=1),
        helper.make_node("Add", ["f", "eps"], ["fe"]),
        helper.make_node("LpNormalization", ["fe"], ["pooled"], axis=1, p=2),
    ]
    d = POOLED_DIM
    if mean is not None and proj is not None:
        d = proj.shape[0]
        inits += [
            numpy_helper.from_array(mean.astype(np.float32), "wmean"),
            numpy_helper.from_array(proj.T.astype(np.float32).copy(), "wprojT"),
        ]
        nodes += [
            helper.make_node("Sub", ["pooled", "wmean"], ["c"]),
            helper.make_node("MatMul", ["c", "wprojT"], ["w"]),
            helper.make_node("LpNormalization", ["w"], ["descriptor"], axis=1, p=2),
        ]
    else:
        nodes.append(helper.make_node("Identity", ["pooled"], ["descriptor"]))
    graph = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])],
        [
            helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, ["N", d]),
            helper.make_tensor_value_info("pooled", TensorProto.FLOAT, ["N", POOLED_DIM]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def make_tiny_model(
    out_dir: str | Path,
    bins: dict[str, list[str]] | None = None,
    scales: tuple[float, ...] = (1.0,),
    max_side: int = 64,
    dim: int = 48,
    whiten: bool = True,
    int8: bool = False,
    seed: int = 0,
) -> Path:
    """Write ``<bin>.onnx`` per bin, ``whitening.npz`` and ``manifest.json``; return the dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bins = bins or TINY_BINS
    rng = np.random.default_rng(seed)
    mean = proj = None
    whitening = None
    if whiten:
        mean = rng.uniform(0.0, 0.1, POOLED_DIM).astype(np.float32)
        q, _ = np.linalg.qr(rng.standard_normal((POOLED_DIM, POOLED_DIM)))
        proj = q[:dim].astype(np.float32)
        np.savez(out / "whitening.npz", mean=mean, proj=proj)
        whitening = {"file": "whitening.npz", "sha256": sha256_file(out / "whitening.npz"), "dim": dim}
    branches = {}
    for i, b in enumerate(bins):
        gain = np.array([1.0, 1.0 + 0.05 * i, 1.0 - 0.05 * i], dtype=np.float32)
        f = out / f"{b}.onnx"
        onnx.save(_graph(gain, mean, proj), f)
        br = BranchFile(file=f.name, sha256=sha256_file(f))
        if int8:
            from onnxruntime.quantization import QuantType, quantize_dynamic

            q8 = out / f"{b}.int8.onnx"
            quantize_dynamic(str(f), str(q8), weight_type=QuantType.QInt8)
            br.int8_file, br.int8_sha256, br.int8_cosine = q8.name, sha256_file(q8), None
        branches[b] = br
    m = Manifest(
        arch="tiny",
        n_specific=1,
        bins={k: list(v) for k, v in bins.items()},
        branches=branches,
        descriptor_dim=dim if whiten else POOLED_DIM,
        pooled_dim=POOLED_DIM,
        max_side=max_side,
        scales=list(scales),
        gem_p=3.0,
        whitening=whitening,
        source_checkpoint={},
    )
    (out / MANIFEST_NAME).write_text(json.dumps(m.to_dict(), indent=2) + "\n", encoding="utf-8")
    return out


def make_images(n: int, size: tuple[int, int] = (48, 64), seed: int = 0) -> list[np.ndarray]:
    """``n`` distinct smooth RGB uint8 images (random low-frequency colour fields)."""
    rng = np.random.default_rng(seed)
    h, w = size
    out = []
    for _ in range(n):
        small = rng.uniform(0, 255, (4, 4, 3)).astype(np.float32)
        out.append(np.clip(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8))
    return out


def noisy(img: np.ndarray, sigma: float = 12.0, seed: int = 0) -> np.ndarray:
    """A noisy copy of an image."""
    rng = np.random.default_rng(seed)
    return np.clip(img.astype(np.float32) + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)


def write_rgb(path: str | Path, img: np.ndarray) -> Path:
    """Write an RGB uint8 image with OpenCV (BGR on disk)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")
    return path


def make_pose(i: int) -> list[float]:
    """A distinct world-to-camera pose ``[qw, qx, qy, qz, tx, ty, tz]`` for image ``i``."""
    a = 0.1 * i
    return [float(np.cos(a / 2)), 0.0, float(np.sin(a / 2)), 0.0, 2.0 * i, 0.5 * i, -1.0]


def make_db_folder(
    root: str | Path, images: list[np.ndarray], condition: str = "overcast-reference", poses: bool = True
) -> Path:
    """A user folder ``db/<i>.png`` with ``poses.csv`` (readable by open_dataset)."""
    root = Path(root)
    lines = ["name,condition,qw,qx,qy,qz,tx,ty,tz,camera,place,role"]
    for i, img in enumerate(images):
        write_rgb(root / "db" / f"{i:03d}.png", img)
        p = ",".join(map(repr, make_pose(i))) if poses else ",,,,,,"
        lines.append(f"db/{i:03d}.png,{condition},{p},rear,{i},db")
    (root / "poses.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return root
