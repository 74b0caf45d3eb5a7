"""How far two training runs drift apart when only torch's CPU kernels differ (a study).

Runs the first ``--steps`` optimiser steps of the demo's training (``nightloc-demo``'s config on
its synthetic world, the same mined tuples) in this process's kernels and writes each tuple's
loss and the trained weights. Run it twice, under ``ATEN_CPU_CAPABILITY=default`` and
``=avx2``, then ``--compare`` the two outputs: the largest loss difference per ten tuples and
the weights' relative distance. ``--dtype float64`` trains in double precision (the inputs
are exact: uint8 images / 255). ``--optimizer sgd`` swaps Adam for SGD with momentum 0.9.

    ATEN_CPU_CAPABILITY=default python benchmarks/kernel_divergence.py -o /tmp/kd_default.npz
    ATEN_CPU_CAPABILITY=avx2 python benchmarks/kernel_divergence.py -o /tmp/kd_avx2.npz
    python benchmarks/kernel_divergence.py --compare /tmp/kd_default.npz /tmp/kd_avx2.npz

Findings: docs/findings.md ("The same trained model under every kernel").
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import tempfile  # noqa: E402
import time  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402


def train_steps(steps: int, dtype: str, optimizer: str, lr: float) -> dict[str, np.ndarray]:
    """Losses of the first ``steps`` optimiser steps (2 tuples each) and the weights after them."""
    import torch

    from nightloc.synth import cli as synth_cli
    from nightloc.train import extract, fit
    from nightloc.train.config import load_config
    from nightloc.train.demo import DEMO_EXTRA_NIGHT_TEST, DEMO_TRAIN_TOML
    from nightloc.train.distributed import Dist

    with tempfile.TemporaryDirectory(prefix="nl-kd-") as td:
        tmp = Path(td)
        synth_cli.main(
            [str(tmp / "world"), "--extra-night-test", str(DEMO_EXTRA_NIGHT_TEST)], standalone_mode=False
        )
        toml = tmp / "train.toml"
        toml.write_text(
            DEMO_TRAIN_TOML.format(world=tmp / "world", n_specific=1, max_side=160, epochs=1, out=tmp)
        )
        cfg = load_config(toml)
        tr = fit.Trainer(cfg, fit.open_training_data(cfg), tmp, lambda s: None, False, Dist())
        tuples = tr.mine(fit.seed_all(cfg.optim.seed, 0))
        params = [p for p in tr.model.parameters() if p.requires_grad]
        if dtype == "float64":
            tr.model.double()
            to_input = extract.batch_tensor
            fit.forward_images.__globals__["batch_tensor"] = lambda ims: to_input(ims).double()
        if optimizer == "sgd":
            tr.opt = torch.optim.SGD(params, lr=lr, momentum=0.9)
        else:
            tr.opt = torch.optim.Adam(params, lr=lr)
        tr.model.train()
        stats: dict[str, list[float]] = {"loss": [], "d_pos": [], "d_neg": []}
        t0 = time.perf_counter()
        for s in range(0, 2 * steps, 2):
            tr.train_step(tuples[s : s + 2], stats)
        seconds = time.perf_counter() - t0
        weights = torch.cat([p.detach().double().flatten() for p in params]).numpy()
    return {
        "loss": np.asarray(stats["loss"]),
        "weights": weights,
        "seconds_per_step": np.float64(seconds / steps),
        "capability": np.str_(torch.backends.cpu.get_cpu_capability()),
    }


@click.command()
@click.option("-o", "--out", type=click.Path(path_type=Path), help="where to write this run (.npz)")
@click.option("--steps", default=30, show_default=True, help="optimiser steps (2 tuples each)")
@click.option("--dtype", type=click.Choice(["float32", "float64"]), default="float32", show_default=True)
@click.option("--optimizer", type=click.Choice(["adam", "sgd"]), default="adam", show_default=True)
@click.option("--lr", default=1e-4, show_default=True, help="learning rate (the demo's: 1e-4)")
@click.option("--compare", nargs=2, type=click.Path(exists=True, path_type=Path), default=None)
@click.option("--cores", "n_cores", type=int, default=2, show_default=True, help="CPU cores to use")
def main(
    out: Path | None,
    steps: int,
    dtype: str,
    optimizer: str,
    lr: float,
    compare: tuple[Path, Path] | None,
    n_cores: int,
) -> None:
    if compare:
        a, b = (np.load(p) for p in compare)
        d = np.abs(a["loss"] - b["loss"])
        per10 = [float(d[i : i + 10].max()) for i in range(0, len(d), 10)]
        rel = float(np.linalg.norm(a["weights"] - b["weights"]) / np.linalg.norm(a["weights"]))
        click.echo(f"{a['capability']} vs {b['capability']}: loss difference, max per 10 tuples: "
                   + " ".join(f"{x:.2g}" for x in per10))  # fmt: skip
        click.echo(f"weights' relative distance after {len(d) // 2} steps: {rel:.3g}; seconds per step "
                   f"{float(a['seconds_per_step']):.2f} / {float(b['seconds_per_step']):.2f}")  # fmt: skip
        return
    if out is None:
        raise click.UsageError("give -o OUT.npz (or --compare A B)")
    res = train_steps(steps, dtype, optimizer, lr)
    np.savez(out, **res)
    click.echo(
        f"{res['capability']}: {steps} steps, {float(res['seconds_per_step']):.2f} s per step -> {out}"
    )


if __name__ == "__main__":
    main()
