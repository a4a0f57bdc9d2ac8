"""Encoded frames: the header read without Pillow, the limits, EXIF orientation."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from app.errors import InvalidInput, PayloadTooLarge, UnsupportedMedia
from app.vision.decode import decode, probe

from .conftest import HAND_PHOTOS, TABLETOP, need

LIMITS = {"max_pixels": 10**8, "max_side": 10**5}


def _encoded(fmt: str, width: int = 40, height: int = 30, **save: object) -> bytes:
    rng = np.random.default_rng(0)
    img = Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    buf = io.BytesIO()
    img.save(buf, format=fmt, **save)
    return buf.getvalue()


@pytest.mark.parametrize(
    "save",
    [{}, {"progressive": True}, {"quality": 30, "subsampling": 0}, {"optimize": True},
     {"icc_profile": b"\0" * 3000}, {"exif": Image.Exif().tobytes(), "comment": b"x" * 500}],
)  # fmt: skip
def test_jpeg_sizes_from_the_frame_header(save: dict[str, object]) -> None:
    assert probe(_encoded("JPEG", 41, 29, **save), **LIMITS) == ("JPEG", 41, 29)


def test_png_size_from_ihdr() -> None:
    assert probe(_encoded("PNG", 17, 70), **LIMITS) == ("PNG", 17, 70)


def test_the_real_photos_sizes_agree_with_pillows() -> None:
    need(TABLETOP)
    paths = sorted(TABLETOP.glob("*.jpg")) + sorted(HAND_PHOTOS.glob("*.jpg"))[:10]
    for path in paths:
        data = path.read_bytes()
        with Image.open(path) as img:
            assert probe(data, **LIMITS) == (img.format, *img.size), path.name
        ok, png = cv2.imencode(".png", cv2.imread(str(path)))
        assert ok and probe(png.tobytes(), **LIMITS)[1:] == img.size


def test_headers_that_are_cut_or_broken_are_invalid() -> None:
    jpeg = _encoded("JPEG")
    sof = jpeg.index(b"\xff\xc0")
    for bad in (jpeg[:sof], jpeg[: sof + 6], b"\xff\xd8\xff", b"\xff\xd8\xffx" + jpeg[4:],
                _encoded("PNG")[:20], b"\xff\xd8\xff\xda\x00\x02" + jpeg[2:]):  # fmt: skip
        with pytest.raises(InvalidInput):
            probe(bad, **LIMITS)
    zero = bytearray(jpeg)
    zero[sof + 5 : sof + 7] = b"\0\0"  # height 0: given later by a DNL marker, not served
    with pytest.raises(InvalidInput, match="0"):
        probe(bytes(zero), **LIMITS)


def test_other_formats_are_named_in_the_415() -> None:
    for fmt in ("GIF", "BMP", "WEBP", "TIFF"):
        with pytest.raises(UnsupportedMedia, match=fmt):
            probe(_encoded(fmt), **LIMITS)
    with pytest.raises(InvalidInput, match="not an image"):
        probe(b"GIF89a but not really", **LIMITS)


def test_the_limits_are_checked_on_the_header() -> None:
    with pytest.raises(PayloadTooLarge, match="MMITF_MAX_IMAGE_SIDE"):
        probe(_encoded("JPEG", 300, 20), max_pixels=10**6, max_side=200)
    with pytest.raises(PayloadTooLarge, match="MMITF_MAX_IMAGE_PIXELS"):
        probe(_encoded("PNG", 100, 100), max_pixels=9_999, max_side=200)


def test_a_jpeg_is_turned_by_its_exif_orientation() -> None:
    """A phone stores a portrait photo landscape with orientation 6 (turn 90° clockwise): the
    frame served is the turned one, as OpenCV's imread and image viewers show it. It was
    refused as corrupt."""
    exif = Image.Exif()
    exif[0x0112] = 6
    data = _encoded("JPEG", 200, 100, exif=exif.tobytes())
    assert probe(data, **LIMITS) == ("JPEG", 200, 100)
    decoded = decode(data, **LIMITS)
    assert (decoded.width, decoded.height) == (100, 200)
    plain = decode(_encoded("JPEG", 200, 100), **LIMITS)
    turned = np.rot90(plain.rgb, k=-1)  # 90° clockwise
    assert np.abs(decoded.rgb.astype(int) - turned.astype(int)).mean() < 1.0
