"""Training speed on a CPU: milliseconds per image of one optimiser step (forward + backward).

Four ways of running the same steps, timed side by side (round robin, so machine noise hits
all alike): the network's weights in the default NCHW layout or channels-last (NHWC, what
``nightloc-train fit`` uses on a CPU), and one forward pass per tuple (what fit does:
``train.fit.tuple_loss``) or one pass over all the step's tuples (measured, not used: it was
no faster). The network is the condition-expert model with frozen BatchNorm, as training runs
it; each tuple's images (random pixels at ``--side``) go to random bins, as a step's anchors,
positives and negatives of mixed conditions do.

    python benchmarks/train_speed.py --json benchmarks/results/train_speed.json
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

limit_cores_from_argv()

import copy  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import (  # noqa: E402
    log,
    machine_info,
    machine_line,
    ratio,
    result_doc,
    round_robin,
    summarize,
    torch_threads,
    write_result,
)


def steps(n: int, batch_tuples: int, tuple_images: int, side: int, n_bins: int, seed: int) -> list[list]:
    """``n`` steps of ``batch_tuples`` loaded tuples (images, bins, n_pos) of random pixels."""
    rng = np.random.default_rng(seed)
    n_pos = max(1, (tuple_images - 1) // 3)
    return [
        [
            (
                [rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for _ in range(tuple_images)],
                rng.integers(0, n_bins, tuple_images).tolist(),
                n_pos,
            )
            for _ in range(batch_tuples)
        ]
        for _ in range(n)
    ]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="write results here")
@click.option("--cores", type=int, default=2, show_default=True, help="CPUs to use (pinned)")
@click.option("--arch", default="efficientnet_lite0", show_default=True, help="backbone")
@click.option("--n-specific", default=1, show_default=True, help="condition-specific blocks N_S")
@click.option("--side", default=160, show_default=True, help="training image side (px)")
@click.option("--tuple-images", default=7, show_default=True, help="images per tuple (anchor + pos + neg)")
@click.option("--batch-tuples", default=2, show_default=True, help="tuples per optimiser step")
@click.option("--steps", "n_steps", default=8, show_default=True, help="timed steps per configuration")
@click.option("--seed", default=0, show_default=True, help="seed of the pixels and bins")
def main(
    json_path: str | None,
    cores: int,
    arch: str,
    n_specific: int,
    side: int,
    tuple_images: int,
    batch_tuples: int,
    n_steps: int,
    seed: int,
) -> None:
    """Time NCHW / NHWC weights x one pass per tuple / per step, interleaved."""
    import torch

    from nightloc.runtime.core import BinTable
    from nightloc.train.extract import forward_images
    from nightloc.train.fit import tuple_loss
    from nightloc.train.loss import contrastive_loss
    from nightloc.train.model import build_model, freeze_batchnorm

    started = time.time()
    torch_threads(cores)
    torch.set_flush_denormal(True)
    machine = machine_info()
    log(machine_line(machine))
    bins = BinTable.paper()
    torch.manual_seed(seed)
    base = build_model(arch, n_specific, bins, arch == "efficientnet_lite0")
    freeze_batchnorm(base, train_specific_affine=True).train()
    # the same weights twice: as built (NCHW) and channels-last, as fit holds them on a CPU
    models = {"nchw": base, "nhwc": copy.deepcopy(base).to(memory_format=torch.channels_last)}

    def runner(layout: str, per_step: bool):
        model = models[layout]

        def run(step: list) -> None:
            model.zero_grad(set_to_none=True)
            if not per_step:
                for images, bidx, n_pos in step:
                    tuple_loss(model, images, bidx, n_pos, 0.7, "cpu")[0].backward()
                return
            d = forward_images(model, [im for t in step for im in t[0]], [b for t in step for b in t[1]])
            total, start = d.new_zeros(()), 0
            for images, _, n_pos in step:
                t, start = d[start : start + len(images)], start + len(images)
                total = total + contrastive_loss(t[0], t[1 : 1 + n_pos], t[1 + n_pos :], 0.7)
            total.backward()

        return run

    runners = {
        f"{layout}, {'a pass per step' if per_step else 'a pass per tuple'}": runner(layout, per_step)
        for layout in ("nchw", "nhwc")
        for per_step in (False, True)
    }
    items = steps(n_steps, batch_tuples, tuple_images, side, len(bins), seed)  # the first also warms up
    times = round_robin(runners, items, warmup=1)
    images = batch_tuples * tuple_images
    rows: dict[str, Any] = {}
    first = next(iter(runners))
    for name, ts in times.items():
        per_image = [t / images for t in ts]
        rows[name] = {"per_image": summarize(per_image)}
    for name in rows:
        rows[name]["speedup_vs_" + first.replace(", ", "_").replace(" ", "_")] = round(
            ratio(rows[first]["per_image"]["p50_ms"], rows[name]["per_image"]["p50_ms"]), 3
        )
    click.echo(f"{arch} N_S={n_specific}, {side} px, {batch_tuples} tuples x {tuple_images} images per step:")
    for name, row in rows.items():
        speed = next(v for k, v in row.items() if k.startswith("speedup"))
        click.echo(f"  {name:<28} p50 {row['per_image']['p50_ms']:6.1f} ms/image   x{speed:.2f}")
    params = {
        "arch": arch,
        "n_specific": n_specific,
        "side": side,
        "tuple_images": tuple_images,
        "batch_tuples": batch_tuples,
        "steps": n_steps,
        "seed": seed,
        "cores": cores,
    }
    if json_path:
        log(f"wrote {write_result(json_path, result_doc('train_speed', params, rows, started, machine))}")


if __name__ == "__main__":
    main()
