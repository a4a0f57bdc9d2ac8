"""Encoded frames (JPEG or PNG) -> RGB arrays, with the limits checked before anything is decoded.

The header gives the format and the size, read here without decoding the pixels (a JPEG's frame
header, a PNG's IHDR chunk; Pillow, slower at it, only names the other formats it knows, for
the 415), so an image that is too large, or has too many pixels, is refused before it costs
memory.

A file cut short is recognised by its decoder: libjpeg-turbo (through simplejpeg) reports a
JPEG whose data ends before its image does ("Premature end of JPEG file"), and libpng a PNG
whose chunks stop short; both are a 422. Bytes after a JPEG's end-of-image marker are not the
image's and are ignored, as every decoder does: a phone's maker trailer (a Samsung's ``SEFT``
block), a Motion Photo's video, a second, smaller JPEG. OpenCV, which decodes a cut JPEG into a
half-grey frame without a word, decodes the JPEGs libjpeg-turbo only warns about (stray bytes
between segments) and those it cannot convert to RGB itself (CMYK), and every PNG.
"""

from __future__ import annotations

import io
import struct
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import InvalidInput, PayloadTooLarge, UnsupportedMedia

FORMATS = {"JPEG": "image/jpeg", "PNG": "image/png"}
# the most MMITF_MAX_IMAGE_PIXELS may be (app.settings): under the 2^30 pixels OpenCV decodes at
# most, at what Pillow opened when it read the headers (twice its Image.MAX_IMAGE_PIXELS)
MAX_PIXELS_CAP = 2 * 89_478_485


@dataclass(frozen=True)
class Decoded:
    rgb: npt.NDArray[np.uint8]  # (H, W, 3)
    format: str  # "JPEG" or "PNG"

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic ...): all of
# 0xC0-0xCF but DHT (C4), JPG (C8) and DAC (CC)
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, walking the segments before it; ``None`` when
    none comes before the scan or the data ends."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # segments without a length
            i += 2
            continue
        if marker < 0xC0:  # no JPEG marker
            return None
        if marker in (0xD9, 0xDA):  # the end, or the scan, before any frame header
            return None
        (length,) = struct.unpack_from(">H", data, i + 2)
        if marker in _SOF:
            if length < 7 or i + 9 > n:
                return None
            height, width = struct.unpack_from(">HH", data, i + 5)
            return width, height
        i += 2 + length
    return None


def _header(data: bytes) -> tuple[str, int, int] | None:
    """(format, width, height) of a JPEG or PNG from its header; ``None`` for anything else."""
    if data[:3] == b"\xff\xd8\xff":
        size = _jpeg_size(data)
        return None if size is None else ("JPEG", *size)
    if data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR" and len(data) >= 24:
        width, height = struct.unpack_from(">II", data, 16)
        return "PNG", width, height
    return None


def _unsupported(data: bytes) -> str | None:
    """What to call an image Pillow knows that is not a JPEG or PNG with a readable header, for
    the 415 ("GIF images"); ``None`` for anything else (a JPEG or PNG here has a broken header:
    a 422)."""
    from PIL import Image, UnidentifiedImageError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow's DecompressionBombWarning: not decoded here
        try:
            with Image.open(io.BytesIO(data)) as img:
                fmt = img.format or ""
        except Image.DecompressionBombError:  # a huge GIF, say: still not served
            return "images of this format"
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError, struct.error):
            return None
    return None if not fmt or fmt in FORMATS else f"{fmt} images"


def probe(data: bytes, *, max_pixels: int, max_side: int) -> tuple[str, int, int]:
    """(format, width, height) from the header alone; refuses what is not a JPEG or PNG image,
    is cut short, or exceeds the limits."""
    if not data:
        raise InvalidInput("the image is empty", code="invalid_image")
    header = _header(data)
    if header is None:
        kind = _unsupported(data)
        if kind is not None:
            raise UnsupportedMedia(f"{kind} are not served; send JPEG or PNG")
        raise InvalidInput("the body is not an image (JPEG or PNG expected)", code="invalid_image")
    fmt, width, height = header
    if width == 0 or height == 0:
        raise InvalidInput(
            f"the image header gives a size of {width}x{height}", code="invalid_image"
        )
    if width > max_side or height > max_side:
        raise PayloadTooLarge(
            f"the image is {width}x{height}; each side may be at most {max_side} px "
            "(MMITF_MAX_IMAGE_SIDE)",
            code="image_too_large",
        )
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"the image has {width * height} pixels; at most {max_pixels} are served "
            "(MMITF_MAX_IMAGE_PIXELS)",
            code="image_too_large",
        )
    return fmt, width, height


# libjpeg's warning when the data ends before the image does (JWRN_JPEG_EOF)
_CUT_SHORT = "Premature end of JPEG file"


def _jpeg(data: bytes) -> npt.NDArray[np.uint8] | None:
    """libjpeg-turbo's RGB frame, turned by the JPEG's EXIF orientation; ``None`` for a JPEG it
    only warns about or cannot convert (OpenCV's then); a 422 for one cut short."""
    import simplejpeg

    try:
        rgb = simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
    except ValueError as exc:
        if _CUT_SHORT in str(exc):
            raise InvalidInput(
                f"the image is truncated (the JPEG decoder: {_CUT_SHORT})", code="invalid_image"
            ) from exc
        return None
    return _oriented(rgb, exif_orientation(data))


def decode(data: bytes, *, max_pixels: int, max_side: int) -> Decoded:
    """Check, then decode to RGB (see the module)."""
    fmt, width, height = probe(data, max_pixels=max_pixels, max_side=max_side)
    rgb: Any = _jpeg(data) if fmt == "JPEG" else None
    if rgb is None:
        import cv2

        # straight to RGB (OpenCV >= 4.10), turned by a JPEG's EXIF orientation as cv2.imread
        # and image viewers do (a phone's portrait photo is stored landscape); None for a PNG
        # cut short (libpng's error) or anything corrupt
        rgb = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
    if rgb is None or rgb.shape[:2] not in ((height, width), (width, height)):
        raise InvalidInput(
            "the image is corrupt or truncated and cannot be decoded", code="invalid_image"
        )
    return Decoded(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), format=fmt)


def exif_orientation(data: bytes) -> int:
    """A JPEG's EXIF orientation (1 to 8, TIFF tag 0x0112 of its first APP1 ``Exif`` segment),
    1 when it has none or it cannot be read."""
    i, n = 2, len(data)
    while i + 4 <= n and data[i] == 0xFF:
        marker = data[i + 1]
        if marker in (0xD9, 0xDA) or marker in _SOF:  # no EXIF before the image itself
            return 1
        (length,) = struct.unpack_from(">H", data, i + 2)
        if marker == 0xE1 and data[i + 4 : i + 10] == b"Exif\0\0":
            return _tiff_orientation(data[i + 10 : i + 2 + length])
        i += 2 + length
    return 1


def _tiff_orientation(tiff: bytes) -> int:
    try:
        order = {b"II": "<", b"MM": ">"}[tiff[:2]]
        (ifd,) = struct.unpack_from(order + "I", tiff, 4)
        (count,) = struct.unpack_from(order + "H", tiff, ifd)
        for k in range(count):
            tag, kind, _n, value = struct.unpack_from(order + "HHIH", tiff, ifd + 2 + 12 * k)
            if tag == 0x0112 and kind == 3:  # SHORT
                return value if 1 <= value <= 8 else 1
    except (KeyError, struct.error):
        pass
    return 1


def _oriented(rgb: npt.NDArray[np.uint8], orientation: int) -> npt.NDArray[np.uint8]:
    """The frame as EXIF ``orientation`` says to show it (views; the caller makes it
    contiguous)."""
    if orientation in (2, 4, 5, 7):  # mirrored: flip first, then turn as its unmirrored twin
        rgb = rgb[:, ::-1]
        orientation = {2: 1, 4: 3, 5: 8, 7: 6}[orientation]
    turns = {3: 2, 6: -1, 8: 1}.get(orientation, 0)  # 6: 90° clockwise; 8: counter-clockwise
    return np.rot90(rgb, k=turns) if turns else rgb


def warm_up() -> None:
    """Decode a small JPEG and PNG once: the first decode in a process pays ≈15 ms of lazy
    initialisation (Pillow's plugins, OpenCV's codecs), which would otherwise land on the first
    request or the first frame of the first stream."""
    import cv2

    tile = np.zeros((16, 16, 3), dtype=np.uint8)
    for ext in (".jpg", ".png"):
        ok, buf = cv2.imencode(ext, tile)
        if ok:
            decode(buf.tobytes(), max_pixels=1 << 20, max_side=1 << 10)
