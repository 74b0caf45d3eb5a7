"""Image decoding: any depth/channels in, RGB uint8 out; bad files raise ImageError naming them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import data_dir
from nightloc.runtime.errors import ImageError
from nightloc.runtime.images import list_images, read_image, to_rgb8


def _write(path, arr):
    assert cv2.imwrite(str(path), arr)
    return path


def test_colour_png_is_rgb(tmp_path):
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 0] = 200  # blue in OpenCV order
    img = read_image(_write(tmp_path / "a.png", bgr))
    assert img.shape == (4, 5, 3) and img.dtype == np.uint8
    assert (img[..., 2] == 200).all() and (img[..., 0] == 0).all()


def test_gray_rgba_and_16bit(tmp_path):
    gray = np.arange(20, dtype=np.uint8).reshape(4, 5)
    g = read_image(_write(tmp_path / "g.png", gray))
    assert g.shape == (4, 5, 3) and (g[..., 0] == gray).all() and (g[..., 1] == gray).all()
    rgba = np.zeros((3, 3, 4), np.uint8)
    rgba[..., 2] = 255  # red
    rgba[..., 3] = 7
    r = read_image(_write(tmp_path / "r.png", rgba))
    assert r.shape == (3, 3, 3) and (r[..., 0] == 255).all()
    deep = np.full((3, 3), 65535, np.uint16)
    deep[0, 0] = 257 * 10
    d = read_image(_write(tmp_path / "d.png", deep))
    assert d.dtype == np.uint8 and d[1, 1, 0] == 255 and d[0, 0, 0] == 10


def test_to_rgb8_float_and_bad_types():
    f = to_rgb8(np.full((2, 2, 3), 0.5, np.float32))
    assert (f == 128).all()
    with pytest.raises(ImageError, match="unsupported pixel type"):
        to_rgb8(np.zeros((2, 2), np.int32))
    with pytest.raises(ImageError, match="empty"):
        to_rgb8(np.zeros((0, 0), np.uint8))


def test_zero_byte_truncated_and_non_image(tmp_path):
    z = tmp_path / "zero.jpg"
    z.write_bytes(b"")
    with pytest.raises(ImageError) as e:
        read_image(z)
    assert str(z) in str(e.value) and "zero-byte" in str(e.value)
    ok, buf = cv2.imencode(".png", np.full((64, 64, 3), 90, np.uint8))
    t = tmp_path / "trunc.png"
    t.write_bytes(buf.tobytes()[:60])
    with pytest.raises(ImageError, match="trunc.png"):
        read_image(t)
    n = tmp_path / "notes.jpg"
    n.write_text("this is not an image\n")
    with pytest.raises(ImageError, match="not a readable image"):
        read_image(n)
    with pytest.raises(ImageError, match="not found"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(ImageError, match="cannot read"):
        read_image(tmp_path)


def test_oversized_refused_from_header(tmp_path):
    ok, png = cv2.imencode(".png", np.zeros((10, 10), np.uint8))
    p = tmp_path / "big.png"
    data = bytearray(png.tobytes())
    data[16:20] = (100_000).to_bytes(4, "big")  # claims 100000 x 100000 in the IHDR
    data[20:24] = (100_000).to_bytes(4, "big")
    p.write_bytes(bytes(data))
    with pytest.raises(ImageError, match="exceeds"):
        read_image(p)
    ok, jpg = cv2.imencode(".jpg", np.zeros((40, 30, 3), np.uint8))
    j = _write(tmp_path / "small.jpg", cv2.imdecode(jpg, cv2.IMREAD_COLOR))
    with pytest.raises(ImageError, match="30x40 exceeds 1000"):
        read_image(j, max_pixels=1000)
    assert read_image(j).shape == (40, 30, 3)


def test_list_images_sorted_recursive(tmp_path):
    for rel in ["b/2.png", "a/1.JPG", "a/x.txt", "c.jpeg"]:
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    found = [p.relative_to(tmp_path).as_posix() for p in list_images(tmp_path)]
    assert found == ["a/1.JPG", "b/2.png", "c.jpeg"]


def test_real_robotcar_jpeg():
    d = data_dir("robotcar-night-demo")
    img = read_image(d / "query" / "query1.jpg")
    assert img.shape == (1024, 1024, 3) and img.dtype == np.uint8
