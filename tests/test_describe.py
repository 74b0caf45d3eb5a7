"""Image + condition -> final descriptor, single- and multi-scale (export contract 4)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nightloc.runtime.core.errors import MismatchError, UnknownConditionError
from nightloc.runtime.describe.describer import Describer
from nightloc.runtime.imaging.preprocess import l2n, power_mean, resize_max_side, to_input
from tiny_model import make_images, make_tiny_model


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    return make_tiny_model(tmp_path_factory.mktemp("single"))


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    return make_tiny_model(tmp_path_factory.mktemp("multi"), scales=(1.0, 0.7071, 0.5), max_side=80)


def test_single_scale_uses_descriptor_output_and_matches_whitening_npz(single):
    d = Describer(single, threads=1)
    img = make_images(1, (60, 90))[0]
    v = d.describe(img, "night-rain")
    assert v.shape == (48,) and v.dtype == np.float32
    assert abs(np.linalg.norm(v) - 1) < 1e-5
    assert d.sessions.loaded == ("night",)  # night-rain -> night bin, nothing else loaded
    # the graph's whitening equals whitening.npz applied to the pooled output
    x = to_input(resize_max_side(img, 64))
    pooled = d.sessions.run("night", x, ["pooled"])[0][0]
    w = d.whitening
    np.testing.assert_allclose(v, l2n(w["proj"] @ (pooled - w["mean"])), atol=1e-5)


def test_multi_scale_is_power_mean_of_pooled_then_whitening(multi):
    d = Describer(multi, threads=1)
    assert d.sides == [80, 57, 40]
    img = make_images(1, (120, 100), seed=3)[0]
    v = d.describe(img, "sun")
    pooled = [d.sessions.run("sun", to_input(resize_max_side(img, s)), ["pooled"])[0][0] for s in d.sides]
    expect = l2n(d.whitening["proj"] @ (power_mean(pooled, 3.0) - d.whitening["mean"]))
    np.testing.assert_allclose(v, expect, atol=1e-5)
    # differs from the single-scale descriptor of the same graph
    single = d.sessions.run("sun", to_input(resize_max_side(img, 80)), ["descriptor"])[0][0]
    assert not np.allclose(v, single, atol=1e-4)


def test_bins_are_different_branches(single):
    d = Describer(single, threads=1)
    img = make_images(1, seed=5)[0]
    a, b = d.describe(img, "night"), d.describe(img, "overcast-reference")
    assert not np.allclose(a, b, atol=1e-4)
    assert set(d.sessions.loaded) == {"night", "overcast"}
    np.testing.assert_allclose(d.describe(img, "overcast"), b, atol=1e-6)  # a bin name works too


def test_unknown_condition_lists_names(single):
    d = Describer(single, threads=1)
    with pytest.raises(UnknownConditionError, match="known bins: night = night"):
        d.describe(make_images(1)[0], "twilight")


def test_tampered_graph_fails_manifest_verification(tmp_path):
    m = make_tiny_model(tmp_path)
    with open(m / "sun.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(MismatchError, match="sun.onnx.*does not match the manifest"):
        Describer(m)


def test_whitening_shape_mismatch(tmp_path):
    m = make_tiny_model(tmp_path)
    man = json.loads((m / "manifest.json").read_text())
    man["descriptor_dim"] = 32
    (m / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(MismatchError, match="whitening shapes"):
        Describer(m)


def test_rejects_non_rgb_array(single):
    d = Describer(single, threads=1)
    with pytest.raises(ValueError, match="RGB uint8"):
        d.describe(np.zeros((10, 10), np.uint8), "night")
