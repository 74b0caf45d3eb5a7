"""nightloc-eval: the thin command over :func:`nightloc.runtime.evaluation.evaluate.evaluate`."""

from __future__ import annotations

from pathlib import Path

import click

from ..core.io_utils import outputs_or_none, write_json_atomic
from ..core.outputs import Input, Output, check_outputs
from ..evaluation.evaluate import PLOT_FILES, default_jsonl, evaluate, format_table, match_line
from .common import friendly_errors


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("results", type=click.Path(path_type=Path))
@click.option(
    "--gt", required=True, type=click.Path(path_type=Path), help="dataset with the query ground truth"
)
@click.option(
    "--jsonl",
    type=click.Path(path_type=Path),
    default=None,
    help="the run's per-query JSON lines [default: RESULTS with suffix .jsonl]",
)
@click.option("--plots", type=click.Path(path_type=Path), default=None, help="folder for the CDF plots (PNG)")
@click.option(
    "--split",
    type=click.Choice(["all", "train", "test"]),
    default="all",
    show_default=True,
    help="score only the queries of this RobotCar v2 split list",
)
@click.option(
    "--json",
    "json_out",
    type=click.Path(path_type=Path),
    default=None,
    help="write the report as strict JSON; a number without a finite value (the error of a "
    "query with no pose, a median of an empty set) is written as null",
)
@click.option("--overwrite", is_flag=True, help="replace an existing --json report and --plots files")
@friendly_errors
def cli(
    results: Path,
    gt: Path,
    jsonl: Path | None,
    plots: Path | None,
    split: str,
    json_out: Path | None,
    overwrite: bool,
) -> None:
    """Score RESULTS (a nightloc-run / benchmark result file) against the ground truth of --gt.

    Conditions without any result are shown as "not run" and left out of the groups.
    """
    outs = _eval_outputs(json_out, plots)
    check_outputs(outs, _eval_inputs(results, gt, jsonl), overwrite)
    with outputs_or_none(o.path for o in outs):  # a failed write leaves no plot, report or folder
        report = evaluate(results, gt, jsonl, plots, split)
        if json_out is not None:
            write_json_atomic(json_out, report, strict=True)
    click.echo(format_table(report))
    if "poses" in report:
        click.echo(match_line(report["poses"], results))
    rec = report.get("recall") or {}
    if rec.get("rows_not_in_dataset"):
        click.echo(
            f"{rec['rows_not_in_dataset']} line(s) of the JSONL name no query of {gt} (names must match "
            f"exactly): {', '.join(rec['unmatched_examples'])}"
        )
    if "plots_skipped" in report:
        click.echo(f"plots skipped: {report['plots_skipped']}", err=True)
    elif report.get("plots"):
        click.echo(f"plots: {', '.join(report['plots'])}")
    if json_out is not None:
        click.echo(f"report: {json_out}")


def _eval_outputs(json_out: Path | None, plots: Path | None) -> list[Output]:
    """The report and the plot files an evaluation writes."""
    outs = [Output(json_out, "--json")] if json_out is not None else []
    if plots is not None:
        outs += [Output(plots / f, "--plots") for f in PLOT_FILES]
    return outs


def _eval_inputs(results: Path, gt: Path, jsonl: Path | None) -> list[Input]:
    """The result file, the ground truth and the run's JSON lines: no output may touch them."""
    return [("RESULTS", results), ("--gt", gt), ("--jsonl", jsonl or default_jsonl(results))]


if __name__ == "__main__":  # pragma: no cover
    cli()
