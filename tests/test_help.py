"""``-h`` works like ``--help`` for every console script (run as the installed entry points run)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
#: what a console script does: import "module:function" and call it with sys.argv = [name, *args]
LAUNCH = (
    "import importlib, sys; m, a = sys.argv[1].split(':'); sys.argv = sys.argv[2:]; "
    "getattr(importlib.import_module(m), a)()"
)


def test_all_seven_commands_are_covered():
    assert len(SCRIPTS) == 7 and all(name.startswith("nightloc-") for name in SCRIPTS)


@pytest.mark.parametrize("argv", [[name] for name in sorted(SCRIPTS)] + [["nightloc-train", "fit"]])
def test_short_help_option(argv):
    target = SCRIPTS[argv[0]]
    p = subprocess.run(
        [sys.executable, "-c", LAUNCH, target, *argv, "-h"], capture_output=True, text=True, timeout=300
    )
    if p.returncode == 3 and "needs the training extra" in p.stderr:
        pytest.skip(f"{argv[0]}: torch is not installed here")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"Usage: {' '.join(argv)} ") and "-h, --help" in p.stdout
