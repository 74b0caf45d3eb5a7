"""The exported model directory's manifest: what each ONNX graph is and how to feed it.

``MODEL_DIR/manifest.json`` is written by ``nightloc-export`` and read by the runtime.
Every file it names carries a sha256 that :func:`load_manifest` verifies.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..core.conditions import BinTable
from ..core.errors import FormatError, MismatchError
from ..core.io_utils import read_json, sha256_file

MANIFEST_NAME = "manifest.json"
#: the external-data file of the tensors every branch graph shares (a bin name cannot start with
#: "_", so it never collides with a bin's own ``<bin>.onnx.data``)
SHARED_DATA = "_shared.onnx.data"
#: the same for the int8 graphs (their shared weights are quantised per channel, bin-independent)
SHARED_INT8_DATA = "_shared.int8.onnx.data"
FORMAT = "nightloc-model"
#: 2 added external-data weights (``data_files``, ``BranchFile.data``); version 1 still loads
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
#: the longest image side at scale 1 that ``nightloc-export --max-side`` takes and a manifest may hold
MAX_SIDE_RANGE = (16, 8192)


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def max_side_problem(max_side: object) -> str | None:
    """Why ``max_side`` is not a whole number in :data:`MAX_SIDE_RANGE`, or None."""
    lo, hi = MAX_SIDE_RANGE
    if not isinstance(max_side, int) or isinstance(max_side, bool) or not lo <= max_side <= hi:
        return f"must be a whole number of pixels in {lo}..{hi}, got {max_side!r}"
    return None


def scales_problem(scales: object) -> str | None:
    """Why ``scales`` is not a non-empty list of finite positive numbers, or None."""
    if not isinstance(scales, (list, tuple)) or not scales:
        return f"must be a non-empty list of positive numbers such as [1.0, 0.7071, 0.5], got {scales!r}"
    bad = [s for s in scales if not _number(s) or not math.isfinite(s) or s <= 0]
    if bad:
        return f"must be finite positive numbers, got {bad[0]!r}"
    return None


@dataclass
class BranchFile:
    """One ONNX graph of a bin (fp32, optionally an int8 twin)."""

    file: str
    sha256: str
    int8_file: str | None = None
    int8_sha256: str | None = None
    #: mean cosine of int8 to fp32 descriptors on held-out images, when quantised
    int8_cosine: float | None = None
    #: ONNX external-data files the fp32 graph reads (shared blocks first); empty = self-contained
    data: list[str] = field(default_factory=list)
    #: the same for the int8 graph
    int8_data: list[str] = field(default_factory=list)

    def files(self, precision: str = "fp32") -> list[str]:
        """Every file the graph of ``precision`` needs: the graph and its external data."""
        if precision == "int8":
            return [str(self.int8_file), *self.int8_data] if self.int8_file else []
        return [self.file, *self.data]


@dataclass
class Manifest:
    """Everything the runtime needs to turn an image into a descriptor."""

    arch: str
    n_specific: int
    bins: dict[str, list[str]]
    branches: dict[str, BranchFile]
    descriptor_dim: int
    pooled_dim: int
    #: the longest image side fed at scale 1.0; images are resized to ``max_side * s``
    max_side: int
    scales: list[float]
    gem_p: float
    #: ``{"file": "whitening.npz", "sha256": ..., "dim": D}`` or None (no whitening)
    whitening: dict[str, Any] | None
    source_checkpoint: dict[str, str]
    #: graph input: float32 NCHW RGB in [0, 1]; normalisation is folded into the graph
    input: dict[str, Any] = field(
        default_factory=lambda: {
            "name": "image",
            "dtype": "float32",
            "layout": "NCHW",
            "color": "RGB",
            "range": [0.0, 1.0],
            "dynamic": ["batch", "height", "width"],
        }
    )
    outputs: dict[str, str] = field(
        default_factory=lambda: {
            "descriptor": "whitened, L2-normalised descriptor (single-scale final)",
            "pooled": "GeM-pooled, L2-normalised features before whitening",
        }
    )
    preprocessing: dict[str, Any] = field(default_factory=dict)
    opset: int = 17
    nightloc_version: str = "0.1.0"
    multiscale: str = "runs"
    #: ``{"file": "condition.onnx", "sha256", "bins": [...], "side": 128, "stats_version": 2}``:
    #: the model's own condition classifier for ``--condition auto`` (None: none)
    classifier: dict[str, Any] | None = None
    #: ``{external-data file: sha256}``: the weights the branch graphs share or own
    data_files: dict[str, str] = field(default_factory=dict)
    #: the named training recipe the checkpoint came from (``[recipe] name``, e.g.
    #: ``paper-resnet50``); None for a checkpoint no recipe trained (``nightloc-train init``)
    recipe: str | None = None
    format: str = FORMAT
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def bin_table(self) -> BinTable:
        return BinTable.from_dict(self.bins)

    def bin_for(self, condition: str) -> str:
        """Bin of a condition or bin name (raises UnknownConditionError listing the names)."""
        return self.bin_table.bin_of(condition)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Manifest:
        d = dict(d)
        d["branches"] = {k: BranchFile(**v) for k, v in d["branches"].items()}
        return cls(**d)


def manifest_sha256(model_dir: str | os.PathLike) -> str:
    """Hash of the manifest file: what an index records as the model it was built with."""
    return sha256_file(Path(model_dir) / MANIFEST_NAME)


def load_manifest(model_dir: str | os.PathLike, verify: bool = True) -> Manifest:
    """Read ``MODEL_DIR/manifest.json``; with ``verify`` check every file's sha256."""
    model_dir = Path(model_dir)
    path = model_dir / MANIFEST_NAME
    if not model_dir.is_dir():
        raise FormatError(model_dir, "model directory not found")
    raw = read_json(path, "no manifest.json: is this a nightloc-export output?")
    if raw.get("format") != FORMAT:
        raise FormatError(path, f"not a nightloc model manifest (format={raw.get('format')!r})")
    if raw.get("format_version") not in READABLE_VERSIONS:
        raise FormatError(path, f"unsupported format_version {raw.get('format_version')!r}")
    try:
        m = Manifest.from_dict(raw)
    except (TypeError, KeyError) as e:
        raise FormatError(path, f"malformed manifest ({e})") from None
    _check_values(m, path)
    if verify:
        for b, br in m.branches.items():
            _check_hash(model_dir, br.file, br.sha256, f"bin {b!r}")
            if br.int8_file:
                _check_hash(model_dir, br.int8_file, br.int8_sha256 or "", f"bin {b!r} int8")
        if m.whitening:
            _check_hash(model_dir, m.whitening["file"], m.whitening["sha256"], "whitening")
        if m.classifier:
            _check_hash(model_dir, m.classifier["file"], m.classifier["sha256"], "condition classifier")
        for name, sha in m.data_files.items():
            _check_hash(model_dir, name, sha, "weights")
    for b, br in m.branches.items():
        unknown = [n for n in (*br.data, *br.int8_data) if n not in m.data_files]
        if unknown:
            raise FormatError(path, f"bin {b!r} reads {', '.join(unknown)}, which data_files does not hash")
    return m


def _check_values(m: Manifest, path: Path) -> None:
    """The deployed recipe's values (an edited manifest): FormatError naming the file and key."""
    p = m.gem_p
    gem = (
        None if _number(p) and math.isfinite(p) and p > 0 else f"must be a finite positive number, got {p!r}"
    )
    for key, why in (
        ("max_side", max_side_problem(m.max_side)),
        ("scales", scales_problem(m.scales)),
        ("gem_p", gem),
    ):
        if why is not None:
            raise FormatError(path, f"{key!r} {why}")


def _check_hash(model_dir: Path, name: str, expected: str, what: str) -> None:
    p = model_dir / name
    if not p.is_file():
        raise FormatError(p, f"{what}: file named in manifest.json is missing")
    got = sha256_file(p)
    if got != expected:
        raise MismatchError(f"{p}: {what}: sha256 {got[:12]}... does not match the manifest")
