"""Model helpers shared by the benchmarks: build/export model directories, torch-eager describing.

Uses the public pieces of nightloc only: ``nightloc.train.model.build_model``,
``nightloc.train.checkpoint`` and ``nightloc.export.onnx_export.export_model``.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import DATA, cores, torch_threads
from nightloc.runtime.core import DAY_CONDITIONS, PAPER_BINS, BinTable, sha256_file, write_json_atomic
from nightloc.runtime.describe import MANIFEST_NAME, apply_whitening, load_manifest
from nightloc.runtime.imaging import l2n, power_mean, read_image, resize_max_side, scale_sides, to_input

DEMO = DATA / "robotcar-night-demo"
MULTI_SCALES = [1.0, 0.7071, 0.5]


# ----------------------------------------------------------------------------- bins
def bins_with(n: int) -> BinTable:
    """A bin table of ``n`` bins: 1 = one bin for all, 6 = the paper's, else night | overcast | day splits."""
    if n == 1:
        return BinTable.single()
    if n == 6:
        return BinTable.paper()
    rest = [c for c in DAY_CONDITIONS if c not in PAPER_BINS["overcast"]]
    if not 2 <= n <= 2 + len(rest):
        raise ValueError(f"cannot make {n} condition bins (1..{2 + len(rest)})")
    table: dict[str, list[str]] = {
        "night": list(PAPER_BINS["night"]),
        "overcast": list(PAPER_BINS["overcast"]),
    }
    if n == 2:
        table["overcast"] += rest
    else:
        for i, c in enumerate(rest):
            table.setdefault(f"day{i % (n - 2) + 1}", []).append(c)
    return BinTable.from_mapping(table)


# ----------------------------------------------------------------------------- model dirs
def offtheshelf_checkpoint(
    path: str | os.PathLike,
    arch: str,
    n_specific: int = 0,
    bins: BinTable | None = None,
    max_side: int = 1024,
    scales: list[float] | None = None,
    seed: int = 0,
) -> Path:
    """``model.pt`` of an untrained model (ImageNet EfficientNet-Lite0, random-init ResNet-50), unwhitened."""
    import torch

    from nightloc.train.checkpoint import save_checkpoint
    from nightloc.train.model import build_model

    torch.manual_seed(seed)
    model = build_model(arch, n_specific, bins or BinTable.paper(), pretrained=True).eval()
    cfg = {"max_side": int(max_side), "scales": list(scales or MULTI_SCALES), "pretrained": True}
    return save_checkpoint(path, model, cfg, None)


def rewrite_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, **config: Any) -> Path:
    """A copy of a (trained) checkpoint with config fields replaced (e.g. ``max_side``, ``scales``)."""
    from nightloc.train.checkpoint import load_checkpoint, save_checkpoint

    model, cfg, white = load_checkpoint(src)
    cfg.update(config)
    return save_checkpoint(dst, model, cfg, white)


def export_dir(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    int8: bool = False,
    calibration: str | os.PathLike | None = None,
    max_calibration: int = 16,
) -> Path:
    """Export ``checkpoint`` to the model directory ``out`` (overwritten)."""
    from nightloc.export.onnx_export import export_model

    export_model(
        checkpoint,
        out,
        int8=int8,
        calibration=calibration if int8 else None,
        overwrite=True,
        max_calibration=max_calibration,
    )
    return Path(out)


def with_scales(src: str | os.PathLike, dst: str | os.PathLike, scales: list[float]) -> Path:
    """A copy of model directory ``src`` whose manifest runs ``scales`` (same graphs)."""
    src, dst = Path(src), Path(dst)
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    raw = json.loads((dst / MANIFEST_NAME).read_text())
    raw["scales"] = [float(s) for s in scales]
    write_json_atomic(dst / MANIFEST_NAME, raw)
    load_manifest(dst)  # still valid (hashes of the graphs unchanged)
    return dst


def dir_bytes(model_dir: str | os.PathLike, precision: str = "fp32") -> int:
    """Bytes of the ONNX graphs of a model directory at one precision, with their weights files."""
    m = load_manifest(model_dir, verify=False)
    names = {n for b in m.branches.values() for n in b.files(precision)}
    return sum((Path(model_dir) / n).stat().st_size for n in names)


def graph_sha(model_dir: str | os.PathLike, bin_name: str) -> str:
    m = load_manifest(model_dir, verify=False)
    return sha256_file(Path(model_dir) / m.branches[bin_name].file)


# ----------------------------------------------------------------------------- torch eager
class TorchDescriber:
    """What a research codebase runs: the torch model in eager mode, same pixels as the runtime."""

    def __init__(self, model: Any, max_side: int, scales: list[float], whitening: dict | None = None):
        import torch

        torch_threads(cores())
        self.torch = torch
        self.model = model.eval()
        self.sides = scale_sides(int(max_side), list(scales))
        self.p = float(model.gem.p.detach())
        self.whitening = whitening
        self._branches: dict[str, Any] = {}

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, scales: list[float] | None = None) -> TorchDescriber:
        from nightloc.train.checkpoint import load_checkpoint

        model, cfg, white = load_checkpoint(path)
        w = None if white is None else {k: np.asarray(v, dtype=np.float32) for k, v in white.items()}
        return cls(model, int(cfg["max_side"]), list(scales or cfg["scales"]), w)

    def describe_bin(self, img: np.ndarray, bin_name: str) -> np.ndarray:
        br = self._branches.get(bin_name)
        if br is None:
            br = self._branches[bin_name] = self.model.branch(bin_name).eval()
        with self.torch.inference_mode():
            pooled = [
                br(self.torch.from_numpy(to_input(resize_max_side(img, s))))[0].numpy() for s in self.sides
            ]
        d = pooled[0] if len(pooled) == 1 else power_mean(pooled, self.p)
        if self.whitening is not None:
            d = apply_whitening(d, self.whitening)
        return np.asarray(d, dtype=np.float32)


# ----------------------------------------------------------------------------- demo data
@dataclass
class Demo:
    """The RobotCar night demo: 5 day database images, 3 night queries and their pairs."""

    db: list[Path]
    queries: list[Path]
    pairs: dict[str, str]  # query file name -> db file name

    @property
    def all(self) -> list[Path]:
        return [*self.db, *self.queries]


def demo() -> Demo:
    if not DEMO.is_dir():
        raise FileNotFoundError(f"{DEMO}: RobotCar night demo not found (set NIGHTLOC_DATA)")
    with open(DEMO / "pairs.csv", encoding="utf-8") as f:
        pairs = {Path(r["query"]).name: Path(r["db"]).name for r in csv.DictReader(f)}
    return Demo(sorted((DEMO / "db").glob("*.jpg")), sorted((DEMO / "query").glob("*.jpg")), pairs)


#: the capture condition of the demo's database images
DB_CONDITION = "overcast-reference"


def build_demo_index(model_dir: Path, db: list[Path], out: Path, precision: str = "fp32") -> Path:
    """An index of the demo's database images (``db/<name>``, condition overcast-reference)."""
    from nightloc.runtime.core import ImageRecord
    from nightloc.runtime.index import build_index

    recs = [ImageRecord(name=f"db/{p.name}", path=p, condition=DB_CONDITION) for p in db]
    build_index(model_dir, recs, out, precision=precision, threads=cores(), overwrite=True)
    return out


def decode_all(paths: list[Path]) -> list[np.ndarray]:
    return [read_image(p) for p in paths]


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    return np.sum(l2n(a) * l2n(b), axis=1)


def recall_at_1_demo(d: Demo, db_desc: np.ndarray, q_desc: np.ndarray) -> float:
    """Share of the demo's night queries whose top-1 (exact search) is their paired day image."""
    top = np.argmax(q_desc @ db_desc.T, axis=1)
    names = [p.name for p in d.db]
    return float(np.mean([names[t] == d.pairs.get(q.name) for t, q in zip(top, d.queries, strict=True)]))
