"""Resizing and graph-input layout shared by train, export and runtime."""

from __future__ import annotations

import numpy as np
import pytest

from nightloc.runtime.imaging.preprocess import l2n, power_mean, resize_max_side, scale_sides, to_input


def test_resize_max_side_keeps_aspect():
    img = np.zeros((100, 200, 3), np.uint8)
    out = resize_max_side(img, 50)
    assert out.shape == (25, 50, 3)
    assert resize_max_side(img, 200) is img
    assert resize_max_side(np.zeros((10, 30, 3), np.uint8), 90).shape == (30, 90, 3)


def test_resize_area_filter_averages():
    img = np.zeros((4, 4, 3), np.uint8)
    img[::2, ::2] = 255  # a checkerboard-ish pattern: 1/4 of the pixels white
    out = resize_max_side(img, 2)
    assert out.shape == (2, 2, 3) and np.allclose(out, 64, atol=1)


def test_to_input_layout_and_range():
    img = np.zeros((3, 4, 3), np.uint8)
    img[..., 0] = 255
    img[1, 2, 1] = 51
    x = to_input(img)
    assert x.shape == (1, 3, 3, 4) and x.dtype == np.float32 and x.flags.c_contiguous
    assert x[0, 0].min() == 1.0 and x[0, 1, 1, 2] == pytest.approx(0.2)


def test_scale_sides():
    assert scale_sides(1024, [1, 0.7071, 0.5]) == [1024, 724, 512]
    assert scale_sides(20, [0.1]) == [16]


def test_l2n_and_power_mean():
    x = np.array([[3.0, 4.0], [0.0, 0.0]])
    n = l2n(x)
    assert np.allclose(n[0], [0.6, 0.8], atol=1e-6) and np.all(np.isfinite(n))
    a, b = l2n(np.array([1.0, 0.0, 1.0])), l2n(np.array([0.0, 1.0, 1.0]))
    m = power_mean([a, b], 3.0)
    assert np.linalg.norm(m) == pytest.approx(1.0, abs=1e-5)
    expect = l2n(((a**3 + b**3) / 2) ** (1 / 3))
    assert np.allclose(m, expect, atol=1e-6)
    assert np.allclose(power_mean([a, a], 3.0), a, atol=1e-5)
