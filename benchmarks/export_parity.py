"""ONNX parity at deployment sizes, and the multi-scale decision (in-graph Resize vs separate runs).

    .venv/bin/python benchmarks/export_parity.py --arch efficientnet_lite0 --n-specific 0 2 4
    .venv/bin/python benchmarks/export_parity.py --arch efficientnet_lite0 --multiscale --max-side 724

Parity: one bin's graph (weights of the specific blocks perturbed so bins differ) is exported
and onnxruntime's ``pooled``/``descriptor`` compared with torch at 512, 724, 1024 and a
non-square size; prints min cosine, max-abs difference and per-image times (2 threads).
Multi-scale: a real photo (RobotCar demo, else a synthetic image) at scales 1, 0.7071, 0.5;
the reference is the runtime recipe in torch (cv2 resize per scale, power mean). Compared:
separate ONNX runs, and one graph with an in-graph bilinear Resize (legacy exporter).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nightloc.export.onnx_export import DescriptorGraph, cosine, export_graph, session
from nightloc.runtime.core import BinTable
from nightloc.runtime.imaging import power_mean, read_image, resize_max_side, scale_sides, to_input
from nightloc.train.functional import power_mean as torch_power_mean
from nightloc.train.model import build_model

BINS = BinTable.from_mapping({"day": ["overcast-reference", "sun"], "night": ["night", "night-rain"]})
SIZES = [(512, 512), (724, 724), (1024, 1024), (768, 1024)]
SCALES = [1.0, 0.7071, 0.5]
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _model(arch: str, n: int) -> nn.Module:
    torch.manual_seed(0)
    model = build_model(arch, n, BINS, pretrained=arch == "efficientnet_lite0").eval()
    if n:
        with torch.no_grad():
            for p in model.specific[1].parameters():
                p.mul_(1 + 0.05 * torch.randn_like(p))
    return model


def _timed(fn, reps: int = 2) -> tuple[object, float]:
    out, best = fn(), float("inf")
    for _ in range(reps - 1):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def parity(arch: str, ns: list[int], sizes: list[tuple[int, int]], tmp: Path) -> None:
    cols = ["arch".ljust(18), "N_S", "size".rjust(10), "min cos".rjust(10), "max abs".rjust(9)]
    cols += ["torch s", "ort s"]
    print(" ".join(cols))
    rng = np.random.default_rng(0)
    white = {"mean": rng.normal(0, 0.01, 2048 if arch == "resnet50" else 1280).astype(np.float32)}
    white["proj"] = rng.normal(0, 1, (256, white["mean"].size)).astype(np.float32)
    for n in ns:
        graph = DescriptorGraph(_model(arch, n).branch("night"), white).eval()
        sess = session(export_graph(graph, tmp / f"{arch}-{n}.onnx"))
        for h, w in sizes:
            x = rng.random((1, 3, h, w), dtype=np.float32)
            with torch.no_grad():
                ref, tt = _timed(lambda x=x, g=graph: [t.numpy() for t in g(torch.from_numpy(x))])
            got, to = _timed(lambda x=x, s=sess: s.run(["descriptor", "pooled"], {"image": x}))
            cos = min(cosine(a, b).min() for a, b in zip(ref, got, strict=True))
            mab = max(np.abs(a - b).max() for a, b in zip(ref, got, strict=True))
            print(f"{arch:18s} {n:3d} {h:4d}x{w:<5d} {cos:10.7f} {mab:9.2e} {tt:8.2f} {to:7.2f}", flush=True)


class InGraphMultiScale(nn.Module):
    """All scales in one graph: bilinear Resize by each factor, branch, power mean."""

    def __init__(self, branch: nn.Module, scales: list[float], p: float):
        super().__init__()
        self.branch, self.scales, self.p = branch, scales, p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        for s in self.scales:
            xs = x if s == 1 else F.interpolate(x, scale_factor=s, mode="bilinear", align_corners=False)
            outs.append(self.branch(xs))
        return torch_power_mean(outs, self.p)


def multiscale(arch: str, max_side: int, tmp: Path) -> None:
    photo = DATA / "robotcar-night-demo" / "query" / "query1.jpg"
    noise = (np.random.default_rng(0).random((768, 1024, 3)) * 255).astype(np.uint8)
    img = read_image(photo) if photo.is_file() else noise
    branch = _model(arch, 0).branch("day")
    sides = scale_sides(max_side, SCALES)
    inputs = [to_input(resize_max_side(img, s)) for s in sides]
    with torch.no_grad():
        ref = torch_power_mean([branch(torch.from_numpy(x)) for x in inputs], 3.0).numpy()
    sess = session(export_graph(DescriptorGraph(branch), tmp / "single.onnx"))
    runs = power_mean([sess.run(["pooled"], {"image": x})[0] for x in inputs], 3.0)
    ig = InGraphMultiScale(branch, SCALES, 3.0).eval()
    path = tmp / "ingraph.onnx"
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            ig,
            (torch.from_numpy(inputs[0]),),
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["image"],
            output_names=["pooled"],
            dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"}},
        )
    ig_sess = session(path)
    with torch.no_grad():
        ig_torch = ig(torch.from_numpy(inputs[0])).numpy()
    ig_onnx = ig_sess.run(["pooled"], {"image": inputs[0]})[0]
    src = photo.name if photo.is_file() else "noise"
    print(f"multi-scale {arch} at max_side {max_side} (sides {sides}) on {src}")
    for name, v in [
        ("separate ONNX runs", runs),
        ("in-graph Resize, ONNX", ig_onnx),
        ("in-graph Resize, torch", ig_torch),
    ]:
        cos, mab = cosine(v, ref)[0], np.abs(v - ref).max()
        print(f"  {name:24s} vs runtime recipe: cosine {cos:.7f}  max-abs {mab:.2e}")
    drift = np.abs(ig_onnx - ig_torch).max()
    print(f"  in-graph ONNX vs in-graph torch (exporter drift): max-abs {drift:.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", nargs="+", default=["efficientnet_lite0", "resnet50"])
    ap.add_argument("--n-specific", nargs="+", type=int, default=[0, 2, 4])
    ap.add_argument("--sizes", nargs="+", default=None, help="HxW, e.g. 512x512 768x1024")
    ap.add_argument("--multiscale", action="store_true", help="only the multi-scale comparison")
    ap.add_argument("--max-side", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes] if args.sizes else SIZES
    with tempfile.TemporaryDirectory() as td:
        for arch in args.arch:
            if args.multiscale:
                multiscale(arch, args.max_side, Path(td))
            else:
                parity(arch, args.n_specific, sizes, Path(td))


if __name__ == "__main__":
    main()
