"""Encoded frames (JPEG or PNG) -> RGB arrays, with the limits checked before anything is decoded.

The header gives the format and the size (Pillow reads it without decoding the pixels), so an
image that is too large, or has too many pixels, is refused before it costs memory; a file cut
short is recognised by its missing end marker (JPEG EOI, PNG IEND), since OpenCV decodes a
truncated JPEG into a half-grey frame without complaint.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import InvalidInput, PayloadTooLarge, UnsupportedMedia

FORMATS = {"JPEG": "image/jpeg", "PNG": "image/png"}
# Pillow refuses to open an image whose header claims more pixels than this (twice its
# Image.MAX_IMAGE_PIXELS), so MMITF_MAX_IMAGE_PIXELS may not exceed it (app.settings)
PILLOW_MAX_PIXELS = 2 * 89_478_485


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


def probe(data: bytes, *, max_pixels: int, max_side: int) -> tuple[str, int, int]:
    """(format, width, height) from the header alone; refuses what is not a JPEG or PNG image,
    is cut short, or exceeds the limits."""
    if not data:
        raise InvalidInput("the image is empty", code="invalid_image")
    from PIL import Image, UnidentifiedImageError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow's DecompressionBombWarning: we check ourselves
        try:
            with Image.open(io.BytesIO(data)) as img:
                fmt, (width, height) = img.format or "", img.size
        except Image.DecompressionBombError as exc:  # a header claiming over PILLOW_MAX_PIXELS
            raise PayloadTooLarge(
                f"the image has over {PILLOW_MAX_PIXELS} pixels; at most {max_pixels} are served "
                "(MMITF_MAX_IMAGE_PIXELS)",
                code="image_too_large",
            ) from exc
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
            raise InvalidInput(
                "the body is not an image (JPEG or PNG expected)", code="invalid_image"
            ) from exc
    if fmt not in FORMATS:
        raise UnsupportedMedia(f"{fmt or 'this'} images are not served; send JPEG or PNG")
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
    if not _complete(data, fmt):
        raise InvalidInput(
            "the image is truncated (its end marker is missing)", code="invalid_image"
        )
    return fmt, width, height


def _complete(data: bytes, fmt: str) -> bool:
    if fmt == "JPEG":
        # EOI, possibly followed by padding some encoders append
        return b"\xff\xd9" in data[-64:]
    if fmt == "PNG":
        return b"IEND" in data[-16:]
    return True


def decode(data: bytes, *, max_pixels: int, max_side: int) -> Decoded:
    """Check, then decode with OpenCV to RGB."""
    fmt, width, height = probe(data, max_pixels=max_pixels, max_side=max_side)
    import cv2

    # straight to RGB (OpenCV >= 4.10): no BGR frame to convert and copy
    rgb = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
    if rgb is None or rgb.shape[:2] != (height, width):
        raise InvalidInput("the image is corrupt and cannot be decoded", code="invalid_image")
    return Decoded(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), format=fmt)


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
