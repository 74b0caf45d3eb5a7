"""Resident memory of a fresh runtime process: load a Localizer, localize one image, print JSON.

Runs without torch (the deployed runtime), in its own process so nothing else is resident:

    python benchmarks/_probe.py MODEL_DIR INDEX_DIR IMAGE CONDITION [--cores 2] [--precision fp32]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

limit_cores_from_argv()

import json  # noqa: E402

import click  # noqa: E402

from benchmarks.common import cores, peak_rss_bytes, rss_bytes  # noqa: E402


@click.command()
@click.argument("model_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("index_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("image", type=click.Path(exists=True, dir_okay=False))
@click.argument("condition")
@click.option("--precision", default="fp32")
@click.option("--cores", "n_cores", default=2, help="Applied before import (limit_cores_from_argv).")
def main(model_dir: str, index_dir: str, image: str, condition: str, precision: str, n_cores: int) -> None:
    """Print {rss_*_bytes, sessions_loaded, loaded_onnx_bytes, torch_imported} as JSON."""
    import numpy  # noqa: F401  (baseline: the interpreter plus numpy)

    base = rss_bytes()
    from nightloc.runtime.localize import Localizer

    loc = Localizer(model_dir, index_dir, precision=precision, threads=cores())
    loaded_init = rss_bytes()
    loc.localize(image, condition)
    after = rss_bytes()
    sess = loc.describer.sessions
    br = loc.describer.manifest.branches
    files = {Path(model_dir) / n for b in sess.loaded for n in br[b].files(sess.precision)}
    out = {
        "rss_baseline_bytes": base,
        "rss_after_init_bytes": loaded_init,
        "rss_bytes": after,
        "rss_peak_bytes": peak_rss_bytes(),
        "rss_growth_bytes": after - base,
        "sessions_loaded": list(sess.loaded),
        "loaded_onnx_bytes": sum(f.stat().st_size for f in files),
        "torch_imported": "torch" in sys.modules,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
