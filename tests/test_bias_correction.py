"""export/bias_correction.py: the weight error's mean shift, and int8 graphs corrected on real images."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import gp_night, int8_cosines
from nightloc.export.bias_correction import correct_bias, weight_shift
from nightloc.export.cli import main as export_cli
from nightloc.export.quantize import QuantRecipe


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


def test_bias_correction_brings_int8_closer_to_fp32_on_real_night_images(offtheshelf_graph, tmp_path):
    """Calibrated on Gardens Point night places 100..115, checked on places 170..199 (unseen)."""
    recipes = {bc: QuantRecipe(bias_correction=bc) for bc in ("", "analytic", "empirical")}
    cos = int8_cosines(offtheshelf_graph, recipes, tmp_path)
    err = {k: float(np.mean(1.0 - v)) for k, v in cos.items()}
    # both corrections cut the mean cosine error of plain int8 by a clear factor on unseen images
    assert err["analytic"] < 0.8 * err[""], err
    assert err["empirical"] < 0.8 * err[""], err
    assert min(cos["empirical"]) > min(cos[""]) - 0.005, err


def test_bias_correction_leaves_a_graph_without_quantised_convs_alone(offtheshelf_graph, tmp_path):
    import shutil

    shutil.copytree(offtheshelf_graph.parent, tmp_path / "onnx")  # the graph and its external weights
    copy = tmp_path / "onnx" / offtheshelf_graph.name
    before = copy.read_bytes()
    assert correct_bias(offtheshelf_graph, copy, gp_night(range(100, 102), 160), "image") == 0
    assert copy.read_bytes() == before
    with pytest.raises(ValueError, match="unknown bias correction 'median'"):
        correct_bias(offtheshelf_graph, copy, [], "image", method="median")


def test_export_cli_choices_are_the_methods():
    from nightloc.export.bias_correction import METHODS

    opt = next(o for o in export_cli.params if o.name == "int8_bias_correction")
    assert list(opt.type.choices) == ["none", *METHODS]
