"""Shared test settings: where the real images live (``NIGHTLOC_DATA``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("NIGHTLOC_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (or $NIGHTLOC_DATA); tests using it skip when it is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real data not found at {DATA} (set NIGHTLOC_DATA)")
    return DATA


def data_dir(name: str) -> Path:
    """A folder of the shared data, or skip the test with the reason."""
    p = DATA / name
    if not p.is_dir():
        pytest.skip(f"{p} not found (set NIGHTLOC_DATA)")
    return p


def gp_night(places: range, side: int) -> list:
    """Gardens Point ``night_right`` images of ``places`` as graph inputs at ``side`` px."""
    from nightloc.runtime.imaging.images import read_image
    from nightloc.runtime.imaging.preprocess import resize_max_side, to_input

    gp = data_dir("gardens-point-100-199")
    return [
        to_input(resize_max_side(read_image(gp / "night_right" / f"Image{p:03d}.jpg"), side)) for p in places
    ]


@pytest.fixture(scope="session")
def offtheshelf_graph(tmp_path_factory) -> Path:
    """The off-the-shelf ImageNet EfficientNet-Lite0 (N_S=0) exported fp32 at 160 px: its graph."""
    from click.testing import CliRunner

    from nightloc.export.cli import main as export_cli
    from nightloc.runtime.describe.manifest import load_manifest
    from nightloc.train.cli import main as train_cli

    tmp = tmp_path_factory.mktemp("offtheshelf")
    ckpt = tmp / "m.pt"
    r = CliRunner().invoke(
        train_cli, ["init", "--arch", "efficientnet_lite0", "--n-specific", "0", "-o", str(ckpt)]
    )
    assert r.exit_code == 0, r.output
    out = tmp / "onnx"
    r = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--max-side", "160", "--scales", "1"])
    assert r.exit_code == 0, r.output
    m = load_manifest(out)
    return out / m.branches[m.bin_table.names[0]].file


def graph_cosines(a_path: Path, b_path: Path, inputs: list):
    """Per input, the cosine between the ``descriptor`` outputs of two graphs."""
    import numpy as np

    from nightloc.runtime.describe.session import open_session

    a, b = open_session(a_path, 2), open_session(b_path, 2)
    out = []
    for x in inputs:
        da, db = (s.run(["descriptor"], {"image": x})[0][0] for s in (a, b))
        out.append(float(da @ db / (np.linalg.norm(da) * np.linalg.norm(db))))
    return np.asarray(out)


#: int8_cosines' results by (fp32 graph, recipe): the int8 twin's path and its cosines
_INT8_RUNS: dict[tuple[Path, object], tuple[Path, object]] = {}


def int8_cosines(graph: Path, recipes: dict, out_dir: Path) -> dict:
    """Per recipe name, the cosines to ``graph`` of its int8 twin (``QuantRecipe``) calibrated on
    Gardens Point night places 100..115, on night places 170..199 (unseen), at 160 px; each
    twin is written to ``out_dir/int8-<name or plain>.onnx``. A recipe already quantised from the
    same graph in this session (plain int8 serves three test files) is copied, not redone."""
    import shutil

    from nightloc.export.quantize import Calibration, quantize_branch

    calib, test = Calibration(), []
    cos = {}
    for name, recipe in recipes.items():
        out = out_dir / f"int8-{name or 'plain'}.onnx"
        done = _INT8_RUNS.get((graph, recipe))
        if done is not None:
            shutil.copyfile(done[0], out)
            cos[name] = done[1]
            continue
        if not calib.calibrate:
            calib.calibrate = gp_night(range(100, 116), 160)
            calib.held_out = calib.calibrate[:1]
            test = gp_night(range(170, 200), 160)
        quantize_branch(graph, out, calib, recipe)
        cos[name] = graph_cosines(graph, out, test)
        _INT8_RUNS[(graph, recipe)] = (out, cos[name])
    return cos


def fail_fsync_of(monkeypatch, name: str) -> None:
    """Make ``os.fsync`` of a temporary of ``name`` fail as on a full disk (ENOSPC)."""
    import errno

    real = os.fsync

    def fsync(fd):
        if f".{name}.pid" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
