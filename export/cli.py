"""nightloc-export: checkpoint -> MODEL_DIR with one ONNX graph per condition bin."""

from __future__ import annotations

from pathlib import Path

import click

from nightloc.runtime.cli.common import friendly_errors, scales_option
from nightloc.runtime.core.outputs import Output, check_outputs
from nightloc.runtime.describe.manifest import MAX_SIDE_RANGE


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--output",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="model directory to write (<bin>.onnx, whitening.npz, manifest.json)",
)
@click.option("--int8", is_flag=True, help="also write static int8 (QDQ) graphs <bin>.int8.onnx")
@click.option(
    "--calibration",
    type=click.Path(path_type=Path),
    default=None,
    help="folder of representative images for --int8 (every 5th is held out for the cosine check)",
)
@click.option(
    "--int8-bias-correction",
    type=click.Choice(["none", "analytic", "empirical"]),  # export.bias_correction.METHODS
    default="analytic",
    show_default=True,
    help="correct each int8 Conv's bias for its mean output shift on the calibration images: "
    "analytic = the weight error, one pass; empirical = measured Conv by Conv, one pass per Conv",
)
@click.option(
    "--int8-weight-rounding",
    type=click.Choice(["nearest", "gptq"]),  # export.quantize.ROUNDINGS
    default="nearest",
    show_default=True,
    help="round each int8 Conv's weights to the nearest grid point, or with GPTQ error "
    "compensation on the calibration images (slower to export; same graph speed)",
)
@click.option(
    "--int8-fp32-first",
    type=click.IntRange(0, None),
    default=0,
    show_default=True,
    help="keep the first N Conv layers in float (the stem and first blocks: the most sensitive "
    "to int8 on night images). EfficientNet-Lite0: 6 with --int8-bias-correction empirical was "
    "level with fp32 R@1 over five trained models, at plain int8's speed (README)",
)
@click.option(
    "--max-side",
    type=click.IntRange(*MAX_SIDE_RANGE),
    default=None,
    help="longest image side at scale 1 of the deployed descriptor (default: the checkpoint's test recipe)",
)
@click.option(
    "--scales",
    default=None,
    callback=scales_option,
    help="multi-scale factors such as 1,0.7071,0.5 (default: the checkpoint's test recipe)",
)
@click.option(
    "--self-contained",
    is_flag=True,
    help="keep every graph's weights inside it (N_c full copies) instead of storing shared blocks once",
)
@click.option("--opset", type=click.IntRange(13, 21), default=17, show_default=True, help="ONNX opset")
@click.option("--overwrite", is_flag=True, help="replace OUTPUT once the new one is complete")
@friendly_errors
def main(
    checkpoint: Path,
    out_dir: Path,
    int8: bool,
    calibration: Path | None,
    int8_bias_correction: str,
    int8_weight_rounding: str,
    int8_fp32_first: int,
    max_side: int | None,
    scales: list[float] | None,
    self_contained: bool,
    opset: int,
    overwrite: bool,
) -> None:
    """Export CHECKPOINT (model.pt) to ONNX: normalisation -> branch -> GeM -> L2 -> whitening -> L2."""
    # before any work: OUTPUT is no input, its parent a writable folder, an existing one needs --overwrite
    ins = [("CHECKPOINT", checkpoint)] + ([("--calibration", calibration)] if calibration is not None else [])
    check_outputs([Output(out_dir, "-o/--output", is_dir=True)], ins, overwrite)
    import torch

    from .onnx_export import export_model

    torch.set_num_threads(min(2, torch.get_num_threads()))
    m = export_model(
        checkpoint,
        out_dir,
        opset=opset,
        int8=int8,
        calibration=calibration,
        bias_correction="" if int8_bias_correction == "none" else int8_bias_correction,
        weight_rounding="" if int8_weight_rounding == "nearest" else int8_weight_rounding,
        fp32_first=int8_fp32_first,
        overwrite=overwrite,
        progress=lambda msg: click.echo(msg, err=True),
        max_side=max_side,
        scales=scales,
        self_contained=self_contained,
    )
    summary = f"wrote {out_dir}: {len(m.branches)} graphs ({', '.join(m.branches)}), "
    summary += f"{m.arch} N_S={m.n_specific}, "
    summary += f"descriptor {m.descriptor_dim}-D" + (" whitened" if m.whitening else " (no whitening)")
    summary += f", {m.max_side} px at scales {', '.join(f'{s:g}' for s in m.scales)}"
    parity = m.extra["export_check"]["branches"].values()
    summary += f"; onnxruntime vs torch: min cosine {min(c['min_cosine'] for c in parity):.6f}"
    summary += f", max abs {max(c['max_abs'] for c in parity):.1e}"
    if int8:
        cos = ", ".join(f"{b} {br.int8_cosine:.4f}" for b, br in m.branches.items())
        summary += f"; int8 cosine to fp32 on {m.extra['int8']['cosine_on']}: {cos}"
    size = sum(p.stat().st_size for p in out_dir.iterdir() if p.is_file())
    summary += f"; {size / 1e6:.1f} MB on disk"
    click.echo(summary)


if __name__ == "__main__":  # pragma: no cover
    main()
