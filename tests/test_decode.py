"""Encoded frames: the header read without Pillow, the limits, EXIF orientation."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from app.errors import InvalidInput, PayloadTooLarge, UnsupportedMedia
from app.vision.decode import decode, probe

from .helpers import HAND_PHOTOS, TABLETOP, need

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


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_is_applied_as_pillow_applies_it(orientation: int) -> None:
    """The frame libjpeg-turbo decodes is turned and mirrored as EXIF says, exactly as Pillow's
    ``exif_transpose`` shows it."""
    from PIL import ImageOps

    exif = Image.Exif()
    exif[0x0112] = orientation
    data = _encoded("JPEG", 60, 40, exif=exif.tobytes(), quality=95)
    with Image.open(io.BytesIO(data)) as img:
        expected = np.asarray(ImageOps.exif_transpose(img).convert("RGB"))
    decoded = decode(data, **LIMITS)
    assert decoded.rgb.shape == expected.shape and decoded.rgb.flags.c_contiguous
    assert np.abs(decoded.rgb.astype(int) - expected.astype(int)).max() <= 1


def _trailed(jpeg: bytes) -> list[bytes]:
    """``jpeg`` with what cameras write after its end-of-image marker: 200 bytes of a maker's
    trailer (a Samsung's ends ``SEFT``), a Motion Photo's MP4, a second, smaller JPEG."""
    seft = (b"\0" * 16 + b"SEFH" + bytes(range(256)) + b"\xff\xd9\xff\xd8")[:196] + b"SEFT"
    mp4 = b"\0\0\0\x18ftypmp42" + bytes(2000)
    return [jpeg + seft, jpeg + mp4, jpeg + _encoded("JPEG", 8, 8)]


def test_data_after_a_jpegs_end_marker_is_not_the_image() -> None:
    jpeg = _encoded("JPEG", 64, 48)
    plain = decode(jpeg, **LIMITS).rgb
    for data in _trailed(jpeg):
        assert np.array_equal(decode(data, **LIMITS).rgb, plain)


def test_a_jpeg_cut_short_is_refused_by_its_decoder() -> None:
    """Cut anywhere in its scan, or only its end marker gone: the decoder's own "premature end"
    is the 422, not a look at the last bytes."""
    jpeg = _encoded("JPEG", 64, 48)
    for cut in (len(jpeg) // 2, len(jpeg) - 2, len(jpeg) - 1):
        with pytest.raises(InvalidInput, match="truncated"):
            decode(jpeg[:cut], **LIMITS)
    png = _encoded("PNG", 64, 48)
    for cut in (len(png) // 2, len(png) - 12):  # into the pixels; IEND gone
        with pytest.raises(InvalidInput, match="truncated"):
            decode(png[:cut], **LIMITS)


def test_the_decoder_decodes_the_real_photos_as_opencv_does() -> None:
    """libjpeg-turbo through simplejpeg and through OpenCV: the same pixels, every photo."""
    need(TABLETOP)
    for path in sorted(TABLETOP.glob("*.jpg")) + sorted(HAND_PHOTOS.glob("*.jpg")):
        data = path.read_bytes()
        theirs = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
        assert np.array_equal(decode(data, **LIMITS).rgb, theirs), path.name
