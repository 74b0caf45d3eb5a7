"""How many of the first Conv layers int8 should keep in float: the night graph's error after the
whitening, per count, on real night images (Gardens Point).

The night graph of ``--model`` at one side (``--side``, single scale) is quantised with the
first k Convs in float for each k of ``--first`` (``QuantRecipe.fp32_first``), calibrated on
night_right places 100..156 (every 4th, 15 images) and checked on places 170..199 (never
calibrated on): mean ``1 - cosine`` of the int8 descriptor to fp32's after the model's
whitening, and the share of the graph's multiply-adds the float layers hold. A screening of
the recipe: R@1 and speed come from ``benchmarks/int8_recovery.py`` (recipes 14 and 15).

    python benchmarks/int8_float_layers.py --model runs/gardens_point/N_S_1/seed0/onnx
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

limit_cores_from_argv()

import tempfile  # noqa: E402
import time  # noqa: E402

import click  # noqa: E402
import numpy as np  # noqa: E402
import onnx  # noqa: E402

from benchmarks.common import (  # noqa: E402
    cores,
    log,
    machine_info,
    machine_line,
    portable,
    result_doc,
    write_result,
)
from benchmarks.int8_recovery import calibration, images, places  # noqa: E402
from nightloc.export.onnx_graph import initializers, probe  # noqa: E402
from nightloc.export.quantize import QuantRecipe, quantize_branch  # noqa: E402
from nightloc.runtime.describe import load_whitening  # noqa: E402
from nightloc.runtime.images import read_image  # noqa: E402
from nightloc.runtime.manifest import load_manifest  # noqa: E402
from nightloc.runtime.preprocess import resize_max_side, to_input  # noqa: E402
from nightloc.runtime.session import open_session  # noqa: E402
from nightloc.train.whitening import apply_whitening  # noqa: E402


def whitened(graph: Path, inputs: list[np.ndarray], white: dict | None) -> np.ndarray:
    """The graph's descriptors of ``inputs``, after ``white`` (``mean``, ``proj``) when given."""
    sess = open_session(graph, cores())
    out = "pooled" if white is not None else "descriptor"
    x = np.asarray([sess.run([out], {"image": i})[0][0] for i in inputs], np.float32)
    return apply_whitening(x, white) if white is not None else x


def conv_macs(graph: Path, x: np.ndarray) -> np.ndarray:
    """Multiply-adds of each Conv of ``graph`` (graph order) on input ``x``."""
    m = onnx.load(str(graph))
    dims = {name: list(t.dims) for name, t in initializers(m).items()}
    convs = [n for n in m.graph.node if n.op_type == "Conv"]
    outs = probe(m, [n.output[0] for n in convs]).run([n.output[0] for n in convs], {"image": x})
    pairs = zip(convs, outs, strict=True)
    return np.array([np.prod(o.shape[1:]) * np.prod(dims[n.input[1]][1:]) for n, o in pairs])


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--model",
    "model_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="an exported fp32 model dir with a night bin",
)
@click.option("--side", default=512, show_default=True, help="longest side of the inputs (one scale)")
@click.option(
    "--first",
    "counts",
    default="0,3,6,9,12",
    show_default=True,
    help="comma-separated numbers of first Convs kept in float",
)
@click.option(
    "--bias-correction",
    default="none,empirical",
    show_default=True,
    help="comma-separated bias corrections to sweep (none, analytic, empirical)",
)
@click.option("--cores", "n_cores", default=2, show_default=True, help="CPU cores to use")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None)
def main(model_dir: Path, side: int, counts: str, bias_correction: str, n_cores: int,
         json_out: Path | None) -> None:  # fmt: skip
    """Sweep the number of leading float Convs of the night graph; print and save the errors."""
    t0 = time.time()
    info = machine_info()
    log(machine_line(info))
    m = load_manifest(model_dir)
    graph = model_dir / m.branches["night"].file
    white = None
    if m.whitening:
        white = load_whitening(model_dir / m.whitening["file"], m.pooled_dim, m.descriptor_dim)
    calib = calibration(images("night_right", places(100, 160, 4)), [side])
    test = [to_input(resize_max_side(read_image(p), side)) for p in images("night_right", places(170, 200))]
    ref = whitened(graph, test, white)
    macs = conv_macs(graph, test[0])
    rows = []
    with tempfile.TemporaryDirectory(prefix="nightloc-float-layers-") as td:
        for bias in bias_correction.split(","):
            for k in (int(c) for c in counts.split(",")):
                recipe = QuantRecipe(fp32_first=k, bias_correction="" if bias == "none" else bias)
                t = time.time()
                quantize_branch(graph, Path(td) / "int8.onnx", calib, recipe)
                q = whitened(Path(td) / "int8.onnx", test, white)
                row = {
                    "fp32_first": k,
                    "bias_correction": bias,
                    "cosine_error": round(float(np.mean(1 - np.sum(q * ref, axis=1))), 5),
                    "float_mac_share": round(float(macs[:k].sum() / macs.sum()), 3),
                    "quantise_s": round(time.time() - t, 1),
                }
                rows.append(row)
                log(f"first {k} float, bias {bias}: error {row['cosine_error']:.5f} "
                    f"({row['float_mac_share']:.1%} of the MACs in float)")  # fmt: skip
    if json_out:
        params = {"model": portable(str(model_dir)), "side": side, "whitened": white is not None,
                  "calibration_places": places(100, 160, 4), "test_places": places(170, 200),
                  "cores": n_cores}  # fmt: skip
        write_result(json_out, result_doc("int8_float_layers", params, rows, t0, info))
        log(f"wrote {json_out}")


if __name__ == "__main__":
    main()
