"""Image decoding with OpenCV: any depth or channel count in, 8-bit RGB out."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import ImageArrayError, ImageError, NightlocError

#: the environment variable that overrides :data:`DEFAULT_MAX_PIXELS`
MAX_PIXELS_ENV = "NIGHTLOC_MAX_PIXELS"
#: refuse images above this many pixels (a decompression bomb guard): 64 MP
DEFAULT_MAX_PIXELS = 64_000_000
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
#: image files that nightloc does not read: listed (and then skipped with a message), not dropped
UNSUPPORTED_IMAGE_SUFFIXES = (
    ".gif", ".heic", ".heif", ".avif", ".jxl", ".jp2", ".j2k", ".ico", ".svg", ".exr", ".hdr",
    ".pbm", ".pnm", ".pam", ".pfm", ".tga", ".psd", ".dng", ".cr2", ".nef", ".arw", ".raw",
)  # fmt: skip


class _EnvMaxPixels(int):
    """The default ``max_pixels``: :func:`max_pixels_limit` reads ``NIGHTLOC_MAX_PIXELS`` when
    an image is checked (so a bad value is a one-line error then, not at import)."""


#: the ``max_pixels`` default of every reader: ``NIGHTLOC_MAX_PIXELS`` or 64 MP, read at use
MAX_PIXELS: int = _EnvMaxPixels(DEFAULT_MAX_PIXELS)


def max_pixels_limit(max_pixels: int | None = MAX_PIXELS) -> int | None:
    """The pixel cap ``max_pixels`` stands for: a number as given, :data:`MAX_PIXELS` the
    environment's ``NIGHTLOC_MAX_PIXELS`` (a whole number >= 1; else a NightlocError naming it)."""
    if not isinstance(max_pixels, _EnvMaxPixels):
        return max_pixels
    raw = os.environ.get(MAX_PIXELS_ENV)
    if raw is None or not raw.strip():
        return DEFAULT_MAX_PIXELS
    try:
        value = int(raw.strip())
    except ValueError:
        value = 0
    if value < 1:
        raise NightlocError(
            f"{MAX_PIXELS_ENV}={raw!r}: expected a whole number of pixels >= 1 "
            f"(e.g. {DEFAULT_MAX_PIXELS}, the default)"
        )
    return value


def to_rgb8(img: np.ndarray, source: object = "<array>") -> np.ndarray:
    """Convert a decoded OpenCV array (gray, BGR, BGRA; 8/16-bit or float) to RGB uint8."""
    if img is None or img.size == 0:
        raise ImageError(f"{source}: empty image")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = (np.clip(img, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"{source}: unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise ImageError(f"{source}: unsupported image shape {img.shape}")


def read_image(path: str | os.PathLike, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read an image file as RGB uint8 ``(H, W, 3)``; raise ImageError naming the file.

    The size is read from the header and checked against ``max_pixels`` before decoding;
    formats whose header this module cannot read are refused (see :func:`header_size`).
    """
    path = Path(path)
    max_pixels = max_pixels_limit(max_pixels) or DEFAULT_MAX_PIXELS
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        if path.is_symlink():
            raise ImageError(
                f"{path}: broken symbolic link (to {os.readlink(path)}, which does not exist)"
            ) from None
        raise ImageError(f"{path}: file not found") from None
    except OSError as e:  # a directory, no permission, a symbolic link loop ...
        raise ImageError(f"{path}: cannot read ({e.strerror or e})") from None
    if data.size == 0:
        raise ImageError(f"{path}: zero-byte file")
    _check_size(data, path, max_pixels)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError(f"{path}: not a readable image (corrupt, truncated or unknown format)")
    if img.shape[0] * img.shape[1] > max_pixels:
        raise ImageError(f"{path}: {img.shape[1]}x{img.shape[0]} exceeds {max_pixels} pixels")
    return to_rgb8(img, path)


def check_array(
    img: np.ndarray,
    source: object = "<array>",
    max_pixels: int | None = MAX_PIXELS,
    dtypes: tuple[type, ...] = (np.uint8,),
) -> np.ndarray:
    """``img`` if it is an image array: ``(H, W)`` or ``(H, W, 1|3|4)``, ``H, W >= 1``, one of
    ``dtypes``, at most ``max_pixels`` pixels (None: no cap); else ImageArrayError (a ValueError)
    naming ``source``."""
    if not isinstance(img, np.ndarray):
        raise ImageArrayError(f"{source}: expected a numpy image array, got {type(img).__name__}")
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3, 4)):
        raise ImageArrayError(
            f"{source}: expected an (H, W), (H, W, 3) or (H, W, 4) image array, got shape {img.shape}"
        )
    if img.dtype not in [np.dtype(d) for d in dtypes]:
        names = " or ".join(np.dtype(d).name for d in dtypes)
        raise ImageArrayError(f"{source}: expected a {names} image array, got {img.dtype}")
    h, w = img.shape[:2]
    if h < 1 or w < 1:
        raise ImageArrayError(f"{source}: empty image array (shape {img.shape})")
    max_pixels = max_pixels_limit(max_pixels)
    if max_pixels is not None and h * w > max_pixels:
        raise ImageArrayError(f"{source}: {w}x{h} exceeds {max_pixels} pixels")
    return img


# -- header sizes ------------------------------------------------------------------------
#: formats whose size the header gives cheaply; OpenCV decodes others, which are refused
HEADER_FORMATS = ("JPEG", "PNG", "TIFF", "WebP", "BMP", "PNM/PPM/PGM/PBM/PAM/PFM")


def _check_size(data: np.ndarray, path: Path, max_pixels: int) -> None:
    """Refuse oversized images from their header, before decoding them."""
    w, h = header_size(data, path)
    if w * h > max_pixels:
        raise ImageError(f"{path}: {w}x{h} exceeds {max_pixels} pixels")


def header_size(data: np.ndarray | bytes, path: object = "<bytes>") -> tuple[int, int]:
    """(width, height) from the header of an encoded image, without decoding its pixels.

    JPEG, PNG, TIFF (and BigTIFF), WebP (VP8, VP8L, VP8X), BMP and the PNM family are read;
    anything else, or a header too broken to give a size, is an ImageError naming ``path``.
    """
    buf = memoryview(np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data).cast("B")
    head = buf[:32].tobytes()
    for name, magic, reader in _READERS:
        if magic(head):
            size = reader(buf)
            if size is None or size[0] < 1 or size[1] < 1:
                raise ImageError(f"{path}: not a readable image (corrupt or truncated {name} header)")
            return size
    what = ("GIF, an " if head[:4] == b"GIF8" else "") + "unknown or unsupported format"
    raise ImageError(f"{path}: not a readable image ({what}; nightloc reads {', '.join(HEADER_FORMATS)})")


def _u(buf: memoryview, at: int, n: int, order: str = "big") -> int | None:
    """Unsigned ``n``-byte integer at ``at``, or None past the end."""
    if at < 0 or at + n > len(buf):
        return None
    return int.from_bytes(buf[at : at + n], order)  # type: ignore[arg-type]


def _png_size(buf: memoryview) -> tuple[int, int] | None:
    if buf[12:16].tobytes() != b"IHDR":
        return None
    w, h = _u(buf, 16, 4), _u(buf, 20, 4)
    return (w, h) if w is not None and h is not None else None


def _jpeg_size(buf: memoryview) -> tuple[int, int] | None:
    """Size from the first SOF segment (fill bytes and standalone markers skipped)."""
    i = 2
    while i + 1 < len(buf):
        if buf[i] != 0xFF:
            return None
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / scan before any frame header
            return None
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = _u(buf, i + 5, 2), _u(buf, i + 7, 2)
            return (w, h) if w is not None and h is not None else None
        seg = _u(buf, i + 2, 2)
        if seg is None or seg < 2:
            return None
        i += 2 + seg
    return None


def _tiff_size(buf: memoryview) -> tuple[int, int] | None:
    """ImageWidth (256) and ImageLength (257) of the first IFD, classic or BigTIFF."""
    order = "little" if buf[:2].tobytes() == b"II" else "big"
    big = _u(buf, 2, 2, order) == 43
    off = _u(buf, 8, 8, order) if big else _u(buf, 4, 4, order)
    count_size, entry, value_at = (8, 20, 12) if big else (2, 12, 8)
    n = _u(buf, off, count_size, order) if off is not None else None
    if off is None or n is None:
        return None
    tags: dict[int, int] = {}
    for k in range(min(n, 4096)):
        e = off + count_size + k * entry
        tag, typ = _u(buf, e, 2, order), _u(buf, e + 2, 2, order)
        if tag is None or typ is None:
            return None
        width = {3: 2, 4: 4, 16: 8}.get(typ)
        if tag in (256, 257) and width is not None:
            v = _u(buf, e + value_at, width, order)
            if v is not None:
                tags[tag] = v
    return (tags[256], tags[257]) if 256 in tags and 257 in tags else None


def _webp_size(buf: memoryview) -> tuple[int, int] | None:
    chunk = buf[12:16].tobytes()
    if chunk == b"VP8 " and buf[23:26].tobytes() == b"\x9d\x01\x2a":
        w, h = _u(buf, 26, 2, "little"), _u(buf, 28, 2, "little")
        return (w & 0x3FFF, h & 0x3FFF) if w is not None and h is not None else None
    if chunk == b"VP8L" and len(buf) > 24 and buf[20] == 0x2F:
        bits = _u(buf, 21, 4, "little")
        return ((bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1) if bits is not None else None
    if chunk == b"VP8X":
        w, h = _u(buf, 24, 3, "little"), _u(buf, 27, 3, "little")
        return (w + 1, h + 1) if w is not None and h is not None else None
    return None


def _bmp_size(buf: memoryview) -> tuple[int, int] | None:
    hs = _u(buf, 14, 4, "little")
    if hs == 12:  # BITMAPCOREHEADER: 16-bit sizes
        w, h = _u(buf, 18, 2, "little"), _u(buf, 20, 2, "little")
        return (w, h) if w is not None and h is not None else None
    if hs is None or hs < 40:
        return None
    w, h = _u(buf, 18, 4, "little"), _u(buf, 22, 4, "little")
    if w is None or h is None:
        return None
    if w >= 1 << 31:  # a negative width is invalid
        return None
    return w, abs(h - (1 << 32) if h >= 1 << 31 else h)  # a negative height: top-down rows


def _is_pnm(head: bytes) -> bool:
    """``P1``..``P7``, ``Pf`` or ``PF`` followed by whitespace."""
    return len(head) > 2 and head[:1] == b"P" and chr(head[1]) in "1234567fF" and head[2:3].isspace()


def _pnm_size(buf: memoryview) -> tuple[int, int] | None:
    """Width and height tokens of a P1-P6 / Pf / PF header, or WIDTH / HEIGHT of a P7 (PAM)."""
    text = buf[:1024].tobytes().decode("latin-1")
    if text[1] == "7":
        fields = dict(ln.split(None, 1) for ln in text.splitlines()[1:] if len(ln.split(None, 1)) == 2)
        try:
            return int(fields["WIDTH"].strip()), int(fields["HEIGHT"].strip())
        except (KeyError, ValueError):
            return None
    tokens = " ".join(ln.split("#", 1)[0] for ln in text[2:].splitlines()).split()
    try:
        return int(tokens[0]), int(tokens[1])
    except (IndexError, ValueError):
        return None


_READERS = (
    ("PNG", lambda h: h[:8] == b"\x89PNG\r\n\x1a\n", _png_size),
    ("JPEG", lambda h: h[:2] == b"\xff\xd8", _jpeg_size),
    ("TIFF", lambda h: h[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"), _tiff_size),
    ("WebP", lambda h: h[:4] == b"RIFF" and h[8:12] == b"WEBP", _webp_size),
    ("BMP", lambda h: h[:2] == b"BM", _bmp_size),
    ("PNM", _is_pnm, _pnm_size),
)


def list_images(root: str | os.PathLike) -> list[Path]:
    """Image files under ``root`` (recursive), sorted: those with a suffix nightloc reads, and
    also, so that the reading step skips them with a message instead of dropping them
    silently, broken or looping symbolic links with such a suffix and image files of formats
    nightloc does not read (:data:`UNSUPPORTED_IMAGE_SUFFIXES`, e.g. GIF)."""
    root = Path(root)
    return sorted(p for p in root.rglob("*") if _listed(p))


def _listed(p: Path) -> bool:
    suffix = p.suffix.lower()
    if suffix in UNSUPPORTED_IMAGE_SUFFIXES:
        return p.is_file()
    return suffix in IMAGE_SUFFIXES and (p.is_file() or (p.is_symlink() and not p.exists()))
