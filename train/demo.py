"""nightloc-demo: the whole pipeline on the built-in synthetic day/night world.

synthesize -> train (fit) -> export -> index -> run -> eval, each step through the same
command a user would type, printed before it runs; the off-the-shelf ImageNet model goes
through the same export/index/run/eval path as the baseline, and the trained model runs a
second time with ``--condition auto`` (its own condition classifier picks each query's bin).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import click

from nightloc.runtime.cli.common import friendly_errors
from nightloc.runtime.core.errors import OutputError
from nightloc.runtime.core.io_utils import write_json_atomic, write_text_atomic

#: held-out test frames added to each night condition of the demo's world (nightloc-synth
#: --extra-night-test): 6 + 30 per night condition, 72 night test queries, one query 1.4 points
DEMO_EXTRA_NIGHT_TEST = 30
#: what the demo guarantees with its default options, on any CPU: trained night-all at
#: (5 m, 10 deg) at least this many points above off-the-shelf (8 of 72 queries); measured
#: +33.3 with the demo's AVX2 training kernels, and with a CPU's own (--native-kernels) +33.3
#: (AVX2), +27.8 (AVX-512), +20.8 (torch's default kernels)
DEMO_NIGHT_MARGIN = 10.0
#: the numeric kernels the demo trains with (``--native-kernels``: this CPU's own): torch's and
#: oneDNN's AVX2 ones, and numpy's up to AVX2 (:func:`training_pins`), so that the trained
#: weights are the same on any x86-64 CPU with AVX2 (an AVX-512 one too) and whatever
#: ``ATEN_CPU_CAPABILITY`` says: two CPUs' own kernels train networks that end up to 9 of 72
#: night queries apart (docs/findings.md)
DEMO_KERNELS = {"ATEN_CPU_CAPABILITY": "avx2", "DNNL_MAX_CPU_ISA": "AVX2"}


def training_pins() -> dict[str, str]:
    """The environment of the demo's training step: :data:`DEMO_KERNELS` and numpy's SIMD
    targets beyond AVX2 switched off (``NPY_DISABLE_CPU_FEATURES``; the hard negatives are
    mined with numpy); nothing on a CPU without AVX2, which trains with its own kernels."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return {}
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # another numpy layout: torch's and oneDNN's pins only
        return dict(DEMO_KERNELS)
    if not __cpu_features__.get("AVX2"):
        return {}
    beyond = (f for f in __cpu_dispatch__ if f == "X86_V4" or f.startswith("AVX512"))
    above = [f for f in beyond if __cpu_features__.get(f)]
    return {**DEMO_KERNELS, **({"NPY_DISABLE_CPU_FEATURES": " ".join(above)} if above else {})}


#: the first line of the training config the demo writes: how it knows a folder is its own
DEMO_HEADER = "# nightloc-demo training config (every other field keeps its default; see train/config.py)"
#: what the demo writes in OUT_DIR
DEMO_OUTPUTS = ("train.toml", "world", "train", "offtheshelf", "test_queries.txt", "demo.json")
DEMO_TRAIN_TOML = (
    DEMO_HEADER
    + """
[recipe]
name = "demo"
description = "the CPU recipe, sized for the synthetic world"

[data]
path = "{world}"
val_fraction = 0.0  # the held-out test split (robotcar_v2_test.txt) is what the demo scores

[model]
arch = "efficientnet_lite0"
n_specific = {n_specific}
max_side = {max_side}

[test]  # the synthetic world is rendered at {max_side} px: deploy at that size
max_side = {max_side}
scales = [1.0, 0.7071]

[tuples]
n_pos = 2
n_neg = 4
n_ref_per_epoch = 60
n_query_per_epoch = 60
neg_pool_size = 160
neg_min_m = 15.0
neg_place_m = 5.0

[optim]
lr = 1e-4
epochs = {epochs}
batch_tuples = 2
seed = 0

[whitening]
dim = 256

[output]
dir = "{out}"
"""
)


def _is_demo_config(path: Path) -> bool:
    """Whether ``path`` is a training config that nightloc-demo wrote (its first line)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.readline().rstrip("\n") == DEMO_HEADER
    except OSError:
        return False


def check_demo_folder(out_dir: Path, overwrite: bool) -> None:
    """Refuse (OutputError) an OUT_DIR that holds a file or folder the demo would write but that
    no earlier demo wrote (a ``train.toml`` of the user's), unless ``overwrite``."""
    if overwrite or _is_demo_config(out_dir / "train.toml"):
        return
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: exists and is a file, not a folder; choose another")
    taken = [n for n in DEMO_OUTPUTS if (out_dir / n).exists() or (out_dir / n).is_symlink()]
    if taken:
        raise OutputError(
            f"{out_dir / taken[0]}: exists and nightloc-demo did not write it (no demo train.toml in "
            f"{out_dir}); choose another folder or pass --overwrite to replace it"
        )


def _step(name: str, command: click.Command, args: list[str]) -> None:
    """Run a click command in-process, printing it as a shell line first."""
    click.secho(f"$ {name} {shlex.join(args)}", fg="cyan", err=True)
    command.main(args=args, prog_name=name, standalone_mode=False)


def _pinned_step(name: str, module: str, args: list[str], pins: dict[str, str]) -> None:
    """Run ``python -m module args`` with the environment ``pins`` (the libraries read them when
    they start, so in a process of its own), printing it as a shell line first."""
    shown = " ".join(f"{k}={shlex.quote(v)}" for k, v in pins.items())
    click.secho(f"$ {shown} {name} {shlex.join(args)}", fg="cyan", err=True)
    rc = subprocess.run([sys.executable, "-m", module, *args], env={**os.environ, **pins}).returncode
    if rc != 0:  # the command printed its own error line
        raise SystemExit(rc)


def _test_queries(world: Path, out: Path) -> Path:
    """A list file of the held-out rear test queries (robotcar_v2_test.txt)."""
    from nightloc.runtime.readers.robotcar import split_names

    names = sorted(split_names(world)["test"])
    lst = out / "test_queries.txt"
    write_text_atomic(lst, "".join(f"{n}\n" for n in names))  # relative to world/images
    return lst


def auto_bins(jsonl: Path, model_dir: Path) -> dict:
    """How often ``--condition auto`` chose each query's true bin (condition from its path)."""
    from nightloc.runtime.describe.manifest import load_manifest
    from nightloc.runtime.localize.queries import condition_of_path

    table = load_manifest(model_dir).bin_table
    confusion: dict[str, dict[str, int]] = {}
    for line in jsonl.read_text(encoding="utf-8").splitlines():
        row = json.loads(line)
        if "bin" not in row:
            continue
        true = table.bin_of(condition_of_path(row["path"], table))
        confusion.setdefault(true, {}).setdefault(row["bin"], 0)
        confusion[true][row["bin"]] += 1
    n = sum(sum(c.values()) for c in confusion.values())
    right = sum(c.get(b, 0) for b, c in confusion.items())
    return {"n": n, "right": right, "confusion": confusion}


def night_margin(reports: dict, n_night: int, defaults: bool) -> dict:
    """Trained minus off-the-shelf night-all % at (5 m, 10 deg), and the line saying it against
    :data:`DEMO_NIGHT_MARGIN` (the guarantee holds for the default options only)."""
    pct = [
        reports[k]["poses"]["summary"]["night-all"]["localized_pct"][2] for k in ("trained", "off-the-shelf")
    ]
    margin = pct[0] - pct[1]
    line = (
        f"trained - off-the-shelf, night-all at (5m,10deg): {margin:+.1f} points "
        f"(one night query is {100 / max(n_night, 1):.1f})"
    )
    held = None
    if defaults:
        held = margin >= DEMO_NIGHT_MARGIN - 1e-6
        line += f"; guaranteed on any CPU: at least +{DEMO_NIGHT_MARGIN:.0f}" + (
            "" if held else " -- NOT MET: this install does not train as it should, please report it"
        )
    else:
        line += f"; the +{DEMO_NIGHT_MARGIN:.0f} guarantee is for the default options only"
    return {
        "points": margin,
        "guaranteed": DEMO_NIGHT_MARGIN,
        "defaults": defaults,
        "held": held,
        "line": line,
    }


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path), default="runs/demo")
@click.option("--epochs", default=4, show_default=True, help="training epochs")
@click.option("--n-specific", default=1, show_default=True, help="condition-specific blocks N_S")
@click.option("--max-side", default=160, show_default=True, help="image side used for training and runtime")
@click.option("--seed", default=0, show_default=True, help="synthetic world seed")
@click.option(
    "--quick",
    is_flag=True,
    help="a smaller world (nightloc-synth --quick: 96 px, 16 reference and 4 query frames per "
    "condition, the same extra night test frames), trained and run at 96 px; for tests",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="replace files in OUT_DIR that an earlier nightloc-demo did not write (train.toml, world/, ...)",
)
@click.option(
    "--native-kernels",
    is_flag=True,
    help="train with this CPU's own torch, oneDNN and numpy kernels instead of the AVX2 ones "
    f"({', '.join(f'{k}={v}' for k, v in DEMO_KERNELS.items())}, numpy's AVX-512 off) that train "
    "the same model on every x86-64 CPU with AVX2; the trained rows then differ between CPUs by "
    "several queries",
)
@friendly_errors
def main(
    out_dir: Path,
    epochs: int,
    n_specific: int,
    max_side: int,
    seed: int,
    quick: bool,
    overwrite: bool,
    native_kernels: bool,
) -> None:
    """Run the whole pipeline on a synthetic RobotCar-Seasons-style world in OUT_DIR.

    OUT_DIR is new, empty or an earlier demo's folder; the demo never writes over a file it did
    not write (a train.toml of your own) unless --overwrite."""
    from nightloc.export.cli import main as export_cli
    from nightloc.runtime.cli.evaluate import cli as eval_cli
    from nightloc.runtime.cli.index import cli as index_cli
    from nightloc.runtime.cli.run import cli as run_cli
    from nightloc.synth import cli as synth_cli

    from .cli import main as train_cli

    t0 = time.perf_counter()
    check_demo_folder(out_dir, overwrite)  # before any work
    ctx = click.get_current_context()
    defaults = all(  # the options that change the result keep their defaults: the guarantee applies
        ctx.get_parameter_source(n) == click.core.ParameterSource.DEFAULT
        for n in ("epochs", "n_specific", "max_side", "seed", "quick")
    )
    if quick:
        max_side = min(max_side, 96)
    out_dir.mkdir(parents=True, exist_ok=True)
    world, base, run = out_dir / "world", out_dir / "offtheshelf", out_dir / "train"
    toml = out_dir / "train.toml"  # first: it marks OUT_DIR as the demo's, also if interrupted
    write_text_atomic(
        toml,
        DEMO_TRAIN_TOML.format(world=world, n_specific=n_specific, max_side=max_side, epochs=epochs, out=run),
    )
    world_size = ["--quick"] if quick else []
    _step(
        "nightloc-synth",
        synth_cli,
        [str(world), "--seed", str(seed), *world_size, "--extra-night-test", str(DEMO_EXTRA_NIGHT_TEST)]
        + ["--overwrite"],
    )
    fit_args = ["fit", "--config", str(toml), "--overwrite", "--quiet"]
    pins = {} if native_kernels else training_pins()
    if pins:
        _pinned_step("nightloc-train", "nightloc.train.cli", fit_args, pins)
    else:
        _step("nightloc-train", train_cli, fit_args)
    _step(
        "nightloc-train",
        train_cli,
        [
            "init",
            "--arch",
            "efficientnet_lite0",
            "--n-specific",
            "0",
            "--max-side",
            str(max_side),
            "--scales",
            "1,0.7071",
            "-o",
            str(base / "model.pt"),
            "--overwrite",
        ],
    )
    queries = _test_queries(world, out_dir)
    reports = {}
    runs = (
        ("off-the-shelf", base / "model.pt", base, "results.txt"),
        ("trained", run / "model.pt", run, "results.txt"),
        ("trained, auto", run / "model.pt", run, "results_auto.txt"),
    )
    for label, ckpt, work, name in runs:
        model, index, results = work / "onnx", work / "index", work / name
        if name == "results.txt":
            _step("nightloc-export", export_cli, [str(ckpt), "-o", str(model), "--overwrite"])
            _step(
                "nightloc-index",
                index_cli,
                ["--model", str(model), "--db", str(world), "-o", str(index), "--overwrite", "-q"],
            )
        condition = ["--condition", "auto"] if "auto" in label else ["--condition-from-path"]
        _step(
            "nightloc-run",
            run_cli,
            [
                str(queries),
                *condition,
                "--root",
                str(world / "images"),
                "--model",
                str(model),
                "--index",
                str(index),
                "-o",
                str(results),
                "--overwrite",
                "-q",
            ],
        )
        _step(
            "nightloc-eval",
            eval_cli,
            [
                str(results),
                "--gt",
                str(world),
                "--split",
                "test",
                "--json",
                str(results.with_suffix(".eval.json")),
                "--overwrite",
            ],
        )
        reports[label] = json.loads(results.with_suffix(".eval.json").read_text())
    counts = reports["off-the-shelf"]["poses"]["summary"]
    n_day, n_night = (counts.get(k, {}).get("n", 0) for k in ("day-all", "night-all"))
    click.echo(
        f"\nheld-out rear test queries ({n_day} day, {n_night} night), "
        "% localized at (0.25m,2deg) / (0.5m,5deg) / (5m,10deg):"
    )
    for label, rep in reports.items():
        summ = rep["poses"]["summary"]
        cells = "   ".join(
            f"{k}: " + " / ".join(f"{v:.1f}" for v in summ[k]["localized_pct"])
            for k in ("day-all", "night-all")
            if k in summ
        )
        click.echo(f"  {label:>13}  {cells}")
    reports["training_kernels"] = pins or "native"
    reports["night_margin"] = night_margin(reports, n_night, defaults)
    click.echo(reports["night_margin"]["line"])
    auto = auto_bins(run / "results_auto.jsonl", run / "onnx")
    reports["auto_bins"] = auto
    click.echo(
        f"--condition auto put {auto['right']}/{auto['n']} test queries in their condition's bin "
        f"(confusion, true -> chosen: {auto['confusion']})"
    )
    write_json_atomic(out_dir / "demo.json", reports)
    click.echo(f"demo finished in {time.perf_counter() - t0:.0f} s; outputs in {out_dir}")


if __name__ == "__main__":
    main()
