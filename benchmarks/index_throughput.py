"""Throughput of ``nightloc-index`` (``nightloc.runtime.index.build.build_index``) in images per second.

The database is the RobotCar night demo's 1024x1024 images, repeated under distinct names to
``--images`` records (decode + describe + HNSW insert + atomic write, as the CLI does).

    python benchmarks/index_throughput.py --json benchmarks/results/index_throughput.json
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import click  # noqa: E402

from benchmarks import models as bm  # noqa: E402
from benchmarks.common import log, machine_info, machine_line, result_doc, write_result  # noqa: E402


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--quick", is_flag=True, help="efficientnet_lite0 only, longest side 160, 16 images.")
@click.option(
    "--archs", default=None, help="Backbones [efficientnet_lite0,resnet50; quick efficientnet_lite0]."
)
@click.option(
    "--model-dir",
    "model_dirs",
    multiple=True,
    type=click.Path(exists=True, file_okay=False),
    help="Use these exported model directories instead of exporting off-the-shelf models.",
)
@click.option("--images", "n_images", default=None, type=int, help="Database records [48; quick 16].")
@click.option("--max-side", default=None, type=int, help="Longest side fed to the network [1024; quick 160].")
@click.option("--int8/--no-int8", default=True, show_default=True)
@click.option("--cores", default=2, show_default=True)
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None)
def main(quick, archs, model_dirs, n_images, max_side, int8, cores, json_out) -> None:
    """Images per second of build_index, per backbone and precision."""
    from nightloc.runtime.core import ImageRecord
    from nightloc.runtime.describe import load_manifest
    from nightloc.runtime.index import build_index

    started = time.time()
    machine = machine_info()
    print(machine_line(machine), flush=True)
    max_side = max_side or (160 if quick else 1024)
    n_images = n_images or (16 if quick else 48)
    alist = [
        a for a in (archs or ("efficientnet_lite0" if quick else "efficientnet_lite0,resnet50")).split(",")
    ]
    d = bm.demo()
    recs = [
        ImageRecord(
            name=f"r{i // len(d.all):03d}/{d.all[i % len(d.all)].name}",
            path=d.all[i % len(d.all)],
            condition="overcast-reference",
        )
        for i in range(n_images)
    ]
    results = []
    with tempfile.TemporaryDirectory(prefix="nightloc-throughput-") as td:
        work = Path(td)
        dirs = [Path(p) for p in model_dirs]
        if not dirs:
            for arch in alist:
                ck = bm.offtheshelf_checkpoint(work / f"{arch}.pt", arch, 0, max_side=max_side, scales=[1.0])
                dirs.append(bm.export_dir(ck, work / arch, int8=int8, calibration=bm.DEMO, max_calibration=8))
        for mdir in dirs:
            m = load_manifest(mdir)
            precs = ["fp32"] + (["int8"] if int8 and all(b.int8_file for b in m.branches.values()) else [])
            for prec in precs:
                out = work / f"{mdir.name}_{prec}.index"
                t0 = time.perf_counter()
                s = build_index(mdir, recs, out, precision=prec, threads=cores)
                sec = time.perf_counter() - t0
                shutil.rmtree(out, ignore_errors=True)
                row = {
                    "arch": m.arch,
                    "model_dir": str(mdir) if model_dirs else None,
                    "precision": prec,
                    "n_images": s.indexed,
                    "image_size": "1024x1024",
                    "max_side": m.max_side,
                    "scales": m.scales,
                    "seconds": sec,
                    "images_per_s": s.indexed / sec,
                    "ms_per_image": 1000 * sec / max(1, s.indexed),
                }
                results.append(row)
                print(
                    f"{m.arch:<20} {prec:<5} {s.indexed} images in {sec:.1f} s: {row['images_per_s']:.2f} "
                    f"images/s ({row['ms_per_image']:.0f} ms/image)",
                    flush=True,
                )
    params = {
        "quick": quick,
        "archs": alist,
        "images": n_images,
        "max_side": max_side,
        "int8": int8,
        "cores": cores,
        "source": str(bm.DEMO),
    }
    if json_out:
        write_result(json_out, result_doc("index_throughput", params, results, started, machine))
        log(f"wrote {json_out}")


if __name__ == "__main__":
    main()
