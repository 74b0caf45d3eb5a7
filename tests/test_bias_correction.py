"""export/bias_correction.py: the weight error's mean shift, and int8 graphs corrected on real images."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from conftest import data_dir
from nightloc.export.bias_correction import correct_bias, weight_shift
from nightloc.export.cli import main as export_cli
from nightloc.export.quantize import Calibration, QuantRecipe, quantize_branch
from nightloc.runtime.images import read_image
from nightloc.runtime.manifest import load_manifest
from nightloc.runtime.preprocess import resize_max_side, to_input
from nightloc.runtime.session import open_session


@pytest.mark.parametrize("c_in, c_out, group", [(6, 4, 1), (6, 6, 6), (6, 4, 2)])
def test_weight_shift_is_the_conv_of_the_weight_error_on_the_mean_input(c_in, c_out, group):
    rng = np.random.default_rng(0)
    w = rng.standard_normal((c_out, c_in // group, 3, 3))
    w_q = w + 0.01 * rng.standard_normal(w.shape)
    mean = rng.random(c_in)
    # an input constant per channel: every output position sees exactly the channel means
    x = torch.tensor(np.broadcast_to(mean[None, :, None, None], (1, c_in, 7, 7)).copy())
    conv = torch.nn.functional.conv2d
    diff = conv(x, torch.tensor(w_q), groups=group) - conv(x, torch.tensor(w), groups=group)
    want = diff.mean(dim=(0, 2, 3))
    np.testing.assert_allclose(weight_shift(w_q, w, mean, group), want.numpy(), rtol=1e-10, atol=1e-12)


def _night(places: range, side: int) -> list[np.ndarray]:
    gp = data_dir("gardens-point-100-199")
    paths = [gp / "night_right" / f"Image{p:03d}.jpg" for p in places]
    return [to_input(resize_max_side(read_image(p), side)) for p in paths]


@pytest.fixture(scope="module")
def fp32_graph(tmp_path_factory):
    """The off-the-shelf ImageNet EfficientNet-Lite0 (N_S=0) exported fp32 at 160 px."""
    from nightloc.train.cli import main as train_cli

    tmp = tmp_path_factory.mktemp("bc")
    ckpt = tmp / "m.pt"
    r = CliRunner().invoke(
        train_cli, ["init", "--arch", "efficientnet_lite0", "--n-specific", "0", "-o", str(ckpt)]
    )
    assert r.exit_code == 0, r.output
    out = tmp / "onnx"
    r = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--max-side", "160", "--scales", "1"])
    assert r.exit_code == 0, r.output
    m = load_manifest(out)
    return out / m.branches[m.bin_table.names[0]].file


def _cosines(a_path, b_path, inputs) -> np.ndarray:
    a, b = open_session(a_path, 2), open_session(b_path, 2)
    out = []
    for x in inputs:
        da, db = (s.run(["descriptor"], {"image": x})[0][0] for s in (a, b))
        out.append(float(da @ db / (np.linalg.norm(da) * np.linalg.norm(db))))
    return np.asarray(out)


def test_bias_correction_brings_int8_closer_to_fp32_on_real_night_images(fp32_graph, tmp_path):
    """Calibrated on Gardens Point night places 100..115, checked on places 170..199 (unseen)."""
    calib = Calibration()
    calib.calibrate = _night(range(100, 116), 160)
    calib.held_out = calib.calibrate[:1]
    test = _night(range(170, 200), 160)
    cos = {}
    for bc in ("", "analytic", "empirical"):
        out = tmp_path / f"int8-{bc or 'none'}.onnx"
        quantize_branch(fp32_graph, out, calib, QuantRecipe(bias_correction=bc))
        cos[bc] = _cosines(fp32_graph, out, test)
    err = {k: float(np.mean(1.0 - v)) for k, v in cos.items()}
    # both corrections cut the mean cosine error of plain int8 by a clear factor on unseen images
    assert err["analytic"] < 0.8 * err[""], err
    assert err["empirical"] < 0.8 * err[""], err
    assert min(cos["empirical"]) > min(cos[""]) - 0.005, err


def test_bias_correction_leaves_a_graph_without_quantised_convs_alone(fp32_graph, tmp_path):
    import shutil

    shutil.copytree(fp32_graph.parent, tmp_path / "onnx")  # the graph and its external weights
    copy = tmp_path / "onnx" / fp32_graph.name
    before = copy.read_bytes()
    assert correct_bias(fp32_graph, copy, _night(range(100, 102), 160), "image") == 0
    assert copy.read_bytes() == before
    with pytest.raises(ValueError, match="unknown bias correction 'median'"):
        correct_bias(fp32_graph, copy, [], "image", method="median")


def test_export_cli_choices_are_the_methods():
    from nightloc.export.bias_correction import METHODS

    opt = next(o for o in export_cli.params if o.name == "int8_bias_correction")
    assert list(opt.type.choices) == ["none", *METHODS]
