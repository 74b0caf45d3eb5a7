"""`pip install .` gives the runtime alone: no torch, and nightloc.runtime imports.

The test builds and installs a copy of the project's files (``git ls-files``: tracked and
untracked-but-not-ignored) into a fresh virtualenv, so the build leaves nothing in the checkout.
It needs a package index (or local wheels, e.g. pip's ``find-links``) for setuptools and the
runtime dependencies: it skips, saying why, when pip cannot reach one or find a wheel there.
Marked ``install`` (``-m "not install"`` leaves it out; by default it runs).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: pip's words for "no index reachable" or "the index has no such wheel" (then the test skips)
NO_INDEX = re.compile(
    r"No matching distribution found for .*|Could not find a version that satisfies the requirement .*|"
    r"Failed to establish a new connection.*|Temporary failure in name resolution.*|"
    r"Network is unreachable.*|Max retries exceeded.*|ProxyError.*|Could not fetch URL .*"
)

pytestmark = [
    pytest.mark.install,
    pytest.mark.skipif(
        os.environ.get("NIGHTLOC_SKIP_INSTALL_TEST") == "1", reason="NIGHTLOC_SKIP_INSTALL_TEST=1"
    ),
]


def project_files() -> list[str]:
    """Relative paths of the project's files: git's tracked and untracked-but-not-ignored ones."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            check=True,
            capture_output=True,
            timeout=60,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"cannot list the project's files with git ls-files ({e})")
    return [f for f in out.decode().split("\0") if f and (ROOT / f).is_file()]


def copy_project(dest: Path) -> Path:
    for rel in project_files():
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, target)
    return dest


def _build_artefacts() -> dict[str, int]:
    """Files a build would write in the checkout (build/, *.egg-info/), with their mtimes."""
    found = {}
    for top in [ROOT / "build", *ROOT.glob("*.egg-info")]:
        for p in [top, *top.rglob("*")] if top.exists() else []:
            found[str(p.relative_to(ROOT))] = p.stat().st_mtime_ns
    return found


def test_runtime_install_has_no_torch(tmp_path: Path) -> None:
    src = copy_project(tmp_path / "src")
    assert (src / "pyproject.toml").is_file() and (src / "runtime" / "cli" / "run.py").is_file()
    assert not (src / ".venv").exists() and not (src / ".git").exists()
    before = _build_artefacts()
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    inst = subprocess.run(
        [py, "-m", "pip", "install", "-q", "--disable-pip-version-check", str(src)],
        cwd=tmp_path,
        env={**os.environ, "PIP_NO_INPUT": "1"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    if inst.returncode != 0:
        why = NO_INDEX.search(inst.stderr)
        if why:
            pytest.skip(f"pip cannot install the dependencies here (no index or wheel): {why.group(0)}")
        pytest.fail(f"pip install of the project copy failed:\n{inst.stderr[-4000:]}")
    assert _build_artefacts() == before  # the build ran in the copy, not in the checkout
    probe = (
        "import importlib.util, nightloc.runtime.describe.manifest, nightloc.runtime.core.conditions;"
        "import onnxruntime, hnswlib, cv2, click, numpy;"
        "from nightloc.runtime.describe.classifier import BuiltinDayNight;"
        "BuiltinDayNight(nightloc.runtime.core.conditions.BinTable.paper());"
        "from nightloc import Localizer, StreamLocalizer, build_index, evaluate, open_dataset;"
        "print(nightloc.runtime.describe.manifest.__file__);"
        "print('torch' if importlib.util.find_spec('torch') else 'no-torch')"
    )
    out = subprocess.run([py, "-c", probe], check=True, capture_output=True, text=True, cwd=tmp_path)
    where, torch_state = out.stdout.splitlines()
    assert torch_state == "no-torch"
    assert Path(where).resolve().is_relative_to(env_dir.resolve())  # a real install in the new venv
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
