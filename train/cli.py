"""nightloc-train: ``params`` (parameter table), ``init`` (untrained checkpoint); ``fit`` is added
by ``train/fit.py`` with ``main.add_command(...)``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from nightloc.runtime.cli.common import friendly_errors, scales_option
from nightloc.runtime.core.conditions import load_bins
from nightloc.runtime.core.outputs import Output, check_outputs
from nightloc.runtime.describe.manifest import MAX_SIDE_RANGE

from .backbones import ARCHS

arch_option = click.option(
    "--arch", type=click.Choice(ARCHS), default="efficientnet_lite0", show_default=True, help="backbone"
)
n_specific_option = click.option(
    "--n-specific",
    "n_specific",
    type=click.IntRange(0, 4),
    default=0,
    show_default=True,
    help="number of condition-specific blocks N_S (0 = condition-agnostic)",
)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Condition-expert descriptor networks: parameter table, checkpoints, training."""
    import torch

    torch.set_num_threads(min(2, torch.get_num_threads()))


@main.command()
@arch_option
@n_specific_option
@friendly_errors
def params(arch: str, n_specific: int) -> None:
    """Print the backbone parameter counts as JSON {"agnostic", "specific_per_condition"}."""
    from nightloc.runtime.core.conditions import BinTable

    from .model import build_model, parameter_counts

    model = build_model(arch, n_specific, BinTable.paper(), pretrained=False)
    click.echo(json.dumps(parameter_counts(model)))


@main.command()
@arch_option
@n_specific_option
@click.option(
    "--bins",
    "bins_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="TOML bin table ([bins] name = [conditions]); default: the paper's 6 bins",
)
@click.option(
    "--max-side",
    type=click.IntRange(*MAX_SIDE_RANGE),
    default=1024,
    show_default=True,
    help="longest image side at scale 1",
)
@click.option(
    "--scales", default="1,0.7071,0.5", show_default=True, callback=scales_option, help="multi-scale factors"
)
@click.option(
    "--weights",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="local backbone weights (torchvision resnet50 / efficientnet-lite0 package layout); "
    "ResNet-50 needs them (or --random-init)",
)
@click.option(
    "--random-init",
    is_flag=True,
    help="random initial weights instead of ImageNet (the checkpoint records pretrained: false)",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="checkpoint to write (model.pt)",
)
@click.option("--overwrite", is_flag=True, help="replace an existing OUTPUT")
@friendly_errors
def init(
    arch: str,
    n_specific: int,
    bins_file: Path | None,
    max_side: int,
    scales: list[float],
    weights: Path | None,
    random_init: bool,
    output: Path,
    overwrite: bool,
) -> None:
    """Write an untrained checkpoint from the pretrained weights (the off-the-shelf baseline)."""
    from .checkpoint import save_checkpoint
    from .model import build_model, parameter_counts

    if random_init and weights is not None:
        raise click.UsageError("--random-init and --weights exclude each other")
    if arch == "resnet50" and weights is None and not random_init:
        raise click.UsageError(
            "--arch resnet50 has no offline ImageNet weights: pass --weights PATH (a torchvision "
            "resnet50 state_dict), or --random-init for an untrained random network"
        )
    inputs = [(flag, p) for flag, p in (("--bins", bins_file), ("--weights", weights)) if p is not None]
    check_outputs([Output(output, "-o/--output")], inputs, overwrite)  # before any work
    bins = load_bins(bins_file)
    pretrained: bool | str = False if random_init else str(weights) if weights is not None else True
    model = build_model(arch, n_specific, bins, pretrained=pretrained)
    save_checkpoint(output, model, {"max_side": max_side, "scales": scales, "pretrained": pretrained})
    counts = parameter_counts(model)
    click.echo(
        f"wrote {output}: {arch}, N_S={n_specific}, {len(bins)} bins ({', '.join(bins.names)}), "
        f"agnostic {counts['agnostic']:,} + {counts['specific_per_condition']:,} per bin"
        + (" (random init)" if random_init else "")
    )


from .fit import fit_command  # noqa: E402

main.add_command(fit_command)

from .daynight import daynight_command  # noqa: E402

main.add_command(daynight_command)

from .classifier import classifier_command  # noqa: E402

main.add_command(classifier_command)

if __name__ == "__main__":  # pragma: no cover  (python -m nightloc.train.cli, e.g. under torchrun)
    main()
