"""Image decoding: any depth/channels in, RGB uint8 out; bad files raise ImageError naming them."""

from __future__ import annotations

import re
import struct

import cv2
import numpy as np
import pytest

from conftest import data_dir
from nightloc.runtime.core.errors import ImageArrayError, ImageError
from nightloc.runtime.imaging import images as images_mod
from nightloc.runtime.imaging.images import check_array, header_size, list_images, read_image, to_rgb8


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


# -- sizes from headers, before any decoding ---------------------------------------------
def _tiff(w: int, h: int, big: bool = False, order: str = "<") -> bytes:
    """A TIFF (or BigTIFF) whose first IFD claims w x h (LONG / LONG8 values), a few dozen bytes."""
    bo = b"II" if order == "<" else b"MM"
    if big:
        head = bo + struct.pack(order + "HHHQ", 43, 8, 0, 16)
        ifd = struct.pack(order + "Q", 2)
        ifd += struct.pack(order + "HHQQ", 256, 16, 1, w) + struct.pack(order + "HHQQ", 257, 16, 1, h)
        return head + ifd + struct.pack(order + "Q", 0)
    head = bo + struct.pack(order + "HI", 42, 8)
    ifd = struct.pack(order + "H", 2)
    ifd += struct.pack(order + "HHII", 256, 4, 1, w)  # ImageWidth, LONG
    ifd += struct.pack(order + "HHIHH", 257, 3, 1, h, 0)  # ImageLength, SHORT (left-justified)
    return head + ifd + struct.pack(order + "I", 0) + bytes(64)


def _webp(kind: str, w: int, h: int) -> bytes:
    if kind == "VP8 ":
        body = b"\x00\x00\x00" + b"\x9d\x01\x2a" + struct.pack("<HH", w, h) + bytes(32)
    elif kind == "VP8L":
        body = b"\x2f" + struct.pack("<I", (w - 1) | ((h - 1) << 14)) + bytes(32)
    else:
        body = b"\x00\x00\x00\x00" + (w - 1).to_bytes(3, "little") + (h - 1).to_bytes(3, "little")
    chunk = kind.encode() + struct.pack("<I", len(body)) + body
    return b"RIFF" + struct.pack("<I", 4 + len(chunk)) + b"WEBP" + chunk


def _bmp(w: int, h: int) -> bytes:
    info = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 54 + 64, 0, 0, 54) + info + bytes(64)


HUGE = {
    "tiff_20000.tif": _tiff(20000, 20000),
    "tiff_be.tif": _tiff(20000, 20000, order=">"),
    "bigtiff.tif": _tiff(20000, 20000, big=True),
    "webp_lossy.webp": _webp("VP8 ", 16000, 16000),
    "webp_lossless.webp": _webp("VP8L", 16000, 16000),
    "webp_extended.webp": _webp("VP8X", 16000, 16000),
    "bmp.bmp": _bmp(20000, -20000),  # negative height: top-down rows
    "ppm.ppm": b"P6\n# made by hand\n20000 20000\n255\n" + bytes(64),
    "pgm.pgm": b"P5 20000\n20000 255\n" + bytes(64),
    "pam.ppm": b"P7\nWIDTH 20000\nHEIGHT 20000\nDEPTH 3\nMAXVAL 255\nTUPLTYPE RGB\nENDHDR\n" + bytes(64),
}


@pytest.mark.parametrize("name", sorted(HUGE))
def test_huge_images_refused_from_header_without_decoding(tmp_path, monkeypatch, name):
    p = tmp_path / name
    p.write_bytes(HUGE[name])
    assert p.stat().st_size < 500
    monkeypatch.setattr(images_mod.cv2, "imdecode", lambda *a: pytest.fail("decoded before the size check"))
    w, h = (16000, 16000) if name.startswith("webp") else (20000, 20000)
    assert header_size(p.read_bytes(), p) == (w, h)
    with pytest.raises(ImageError, match=f"{re.escape(str(p))}: {w}x{h} exceeds"):
        read_image(p)


@pytest.mark.parametrize(
    "ext,params,shape",
    [
        (".tif", [], (37, 53, 3)),
        (".tiff", [cv2.IMWRITE_TIFF_COMPRESSION, 1], (37, 53)),
        (".webp", [], (37, 53, 3)),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 101], (37, 53, 3)),  # lossless
        (".webp", [], (5, 300, 4)),  # alpha: extended format
        (".bmp", [], (37, 53, 3)),
        (".ppm", [], (37, 53, 3)),
        (".pgm", [], (37, 53)),
        (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], (37, 53, 3)),
    ],
)
def test_every_accepted_format_gives_its_true_size(tmp_path, ext, params, shape):
    img = np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img, params)
    assert ok
    assert header_size(buf.tobytes()) == (shape[1], shape[0])
    p = tmp_path / f"x{ext}"
    p.write_bytes(buf.tobytes())
    assert read_image(p).shape == (shape[0], shape[1], 3)
    assert read_image(p, max_pixels=shape[0] * shape[1]).shape[:2] == shape[:2]
    with pytest.raises(ImageError, match="exceeds"):
        read_image(p, max_pixels=shape[0] * shape[1] - 1)


def test_formats_without_a_cheap_size_are_refused(tmp_path):
    for name, data in (
        ("a.jp2", b"\x00\x00\x00\x0cjP  \r\n\x87\n" + bytes(64)),  # JPEG 2000
        ("a.exr", b"\x76\x2f\x31\x01" + bytes(64)),  # OpenEXR
        ("a.gif", b"GIF89a" + bytes(64)),
    ):
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(ImageError, match="unknown or unsupported format; nightloc reads JPEG, PNG, TIFF"):
            read_image(p)
    p = tmp_path / "cut.jpg"
    p.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00")  # a JPEG cut before its frame header
    with pytest.raises(ImageError, match="cut.jpg: not a readable image .corrupt or truncated JPEG header"):
        read_image(p)


@pytest.mark.parametrize(
    "arr,problem",
    [
        (np.zeros((0, 0, 3), np.uint8), "empty image array"),
        (np.zeros((3, 0), np.uint8), "empty image array"),
        (np.zeros((4, 4), np.int32), "expected a uint8 image array, got int32"),
        (np.zeros((4, 4, 5), np.uint8), "got shape (4, 4, 5)"),
        (np.broadcast_to(np.zeros(1, np.uint8), (5000, 5000)), "5000x5000 exceeds 1000000"),
        ([[1, 2], [3, 4]], "expected a numpy image array, got list"),
    ],
)
def test_check_array(arr, problem):
    with pytest.raises(ImageArrayError, match=re.escape(problem)):
        check_array(arr, "frame", max_pixels=1_000_000)
    assert check_array(np.zeros((2, 3, 3), np.uint8)).shape == (2, 3, 3)


# -- issue 33 ------------------------------------------------------------------------------
def test_max_pixels_from_the_environment_is_read_when_used(tmp_path, monkeypatch):
    from nightloc.runtime.core.errors import NightlocError

    p = _write(tmp_path / "a.png", np.zeros((20, 30, 3), np.uint8))
    monkeypatch.setenv("NIGHTLOC_MAX_PIXELS", "500")
    with pytest.raises(ImageError, match="30x20 exceeds 500 pixels"):
        read_image(p)
    for bad in ("abc", "-1", "0", "1.5"):
        monkeypatch.setenv("NIGHTLOC_MAX_PIXELS", bad)
        with pytest.raises(
            NightlocError, match=rf"NIGHTLOC_MAX_PIXELS='{re.escape(bad)}': expected a whole"
        ) as e:
            read_image(p)
        assert not isinstance(e.value, ImageError)  # not one skipped image: the whole run stops
    monkeypatch.setenv("NIGHTLOC_MAX_PIXELS", "600")
    assert read_image(p).shape == (20, 30, 3)
    monkeypatch.delenv("NIGHTLOC_MAX_PIXELS")
    assert read_image(p).shape == (20, 30, 3)


def test_bad_max_pixels_is_no_import_traceback_and_help_works(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "NIGHTLOC_MAX_PIXELS": "abc"}
    r = subprocess.run(
        [sys.executable, "-c", "from nightloc.runtime.cli.index import cli; cli()", "-h"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0 and "Traceback" not in r.stderr and "--model" in r.stdout, r.stderr


def test_links_and_unsupported_images_are_listed_to_be_skipped_with_a_message(tmp_path):
    import os

    _write(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "b.gif").write_bytes(b"GIF89a" + bytes(20))
    os.symlink(tmp_path / "nowhere.png", tmp_path / "dangling.png")
    os.symlink(tmp_path / "loop.jpg", tmp_path / "loop.jpg")
    (tmp_path / "notes.txt").write_text("not an image")
    found = [p.name for p in list_images(tmp_path)]
    assert found == ["a.png", "b.gif", "dangling.png", "loop.jpg"]
    with pytest.raises(
        ImageError, match=r"b.gif: not a readable image \(GIF, an unknown or unsupported format"
    ):
        read_image(tmp_path / "b.gif")
    with pytest.raises(ImageError, match=r"dangling.png: broken symbolic link \(to .*nowhere.png"):
        read_image(tmp_path / "dangling.png")
    with pytest.raises(ImageError, match=r"loop.jpg: cannot read \(Too many levels of symbolic links\)"):
        read_image(tmp_path / "loop.jpg")
