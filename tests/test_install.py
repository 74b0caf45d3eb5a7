"""`pip install .` gives the runtime alone: no torch, and nightloc.runtime imports."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(
    os.environ.get("NIGHTLOC_SKIP_INSTALL_TEST") == "1", reason="NIGHTLOC_SKIP_INSTALL_TEST=1"
)
def test_runtime_install_has_no_torch(tmp_path: Path) -> None:
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    # install from a copy of the sources so the build leaves nothing in the checkout
    subprocess.run(
        [py, "-m", "pip", "install", "-q", "--disable-pip-version-check", str(ROOT)],
        check=True,
        cwd=tmp_path,
        env={**os.environ, "PIP_NO_INPUT": "1"},
        timeout=900,
    )
    probe = (
        "import importlib.util, nightloc.runtime.manifest, nightloc.runtime.conditions;"
        "import onnxruntime, hnswlib, cv2, click, numpy;"
        "print('torch' if importlib.util.find_spec('torch') else 'no-torch')"
    )
    out = subprocess.run([py, "-c", probe], check=True, capture_output=True, text=True, cwd=tmp_path)
    assert out.stdout.strip() == "no-torch"
    listed = subprocess.run(
        [py, "-m", "pip", "list", "--format=freeze"], check=True, capture_output=True, text=True
    ).stdout.lower()
    assert "onnxruntime==" in listed and "hnswlib==" in listed
    assert "torch==" not in listed
    # the console scripts are installed; torch-side commands refuse politely without torch
    assert (env_dir / "bin" / "nightloc-run").exists()
    r = subprocess.run([env_dir / "bin" / "nightloc-train", "params"], capture_output=True, text=True)
    assert r.returncode == 3 and "pip install 'nightloc[train]'" in r.stderr
    assert "Traceback" not in r.stderr
    assert sys.executable != str(py)
