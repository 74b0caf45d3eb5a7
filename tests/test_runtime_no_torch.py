"""The runtime works where torch cannot be imported: index and localize with torch blocked."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent

SCRIPT = textwrap.dedent(
    """
    import sys, importlib.abc

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"torch is blocked in this test ({name})")
            return None

    sys.meta_path.insert(0, NoTorch())
    sys.path.insert(0, sys.argv[1])
    tmp = sys.argv[2]
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the import hook did not block torch")

    import pkgutil, importlib
    import nightloc.runtime as rt
    for m in pkgutil.walk_packages(rt.__path__, "nightloc.runtime."):
        importlib.import_module(m.name)
    from tiny_model import make_db_folder, make_images, make_tiny_model, noisy
    import nightloc
    from nightloc import Localizer, StreamLocalizer, build_index, evaluate, open_dataset  # noqa: F401
    for name in nightloc.__all__:  # every runtime name of the public API, without torch
        if name not in ("TrainConfig", "load_config", "fit", "export_model"):
            getattr(nightloc, name)
    try:
        nightloc.fit
    except ImportError as e:
        assert "pip install 'nightloc[train]'" in str(e), e
    else:
        raise SystemExit("nightloc.fit imported without torch")

    imgs = make_images(8, seed=4)
    model = make_tiny_model(tmp + "/model")
    build_index(model, make_db_folder(tmp + "/db", imgs), tmp + "/idx", threads=1)
    loc = Localizer(model, tmp + "/idx", threads=1)
    r = loc.localize(noisy(imgs[6]), "night")
    assert r.topk_names[0] == "db/006.png", r.topk_names
    assert not any(k == "torch" or k.startswith("torch.") for k in sys.modules)
    print("OK", r.topk_names[0])
    """
)


def test_runtime_runs_without_torch(tmp_path):
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(HERE), str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert "OK db/006.png" in p.stdout


def test_no_torch_import_in_runtime_sources():
    root = HERE.parent / "runtime"
    offenders = [
        str(f)
        for f in root.rglob("*.py")
        if any(ln.strip().startswith(("import torch", "from torch")) for ln in f.read_text().splitlines())
    ]
    assert offenders == []
