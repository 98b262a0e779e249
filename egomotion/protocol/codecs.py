"""Compact, pickle-free encodings of images, inlier masks and depth maps.

- images: ``png`` (lossless, default), ``jpeg`` (lossy, smaller), ``raw`` (uint8 pixels, row-major, RGB order)
- inlier mask: ``bits-zlib`` (``np.packbits`` row-major, MSB first, then zlib)
- depth: ``f16-zlib`` (float16 little-endian metres, 0 = invalid, then zlib; default) or ``f32-zlib`` (exact)
"""
from __future__ import annotations

import zlib
from typing import Literal

import cv2
import numpy as np

from ..fast_png import decode_png
from ..image_headers import PNG_SIGNATURE, jpeg_size, png_size
from .errors import ProtocolError

ImageEncoding = Literal["png", "jpeg", "raw"]
MaskEncoding = Literal["bits-zlib"]
DepthEncoding = Literal["f16-zlib", "f32-zlib"]
IMAGE_ENCODINGS = ("png", "jpeg", "raw")
DEPTH_ENCODINGS = ("f16-zlib", "f32-zlib")
# Z_RLE at level 1 with the SUB row filter only: on KITTI frames at 448x128 ~2x faster to encode than zlib's
# default strategy with adaptive filters (0.58 against 1.0-1.3 ms an image), 15 % faster to decode, 4-10 % larger.
_PNG_PARAMS = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.10
    _PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]

def encode_image(image: np.ndarray, encoding: str = "png", jpeg_quality: int = 95, png_level: int = 1) -> bytes:
    """Encode a ``uint8`` HxW (grey) or HxWx3 (RGB) image."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"encode_image needs uint8 HxW or HxWx3, got {image.dtype} {image.shape}")
    if encoding == "raw":
        return np.ascontiguousarray(image).tobytes()
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if encoding == "png":
        ok, data = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, int(png_level), *_PNG_PARAMS])
    elif encoding == "jpeg":
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"unknown image encoding {encoding!r}; use one of {', '.join(IMAGE_ENCODINGS)}")
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as {encoding}")
    return data.tobytes()


def decode_image(data: bytes, encoding: str, width: int, height: int, channels: int, name: str) -> np.ndarray:
    """Decode an image blob and check it against its declared size and channel count.

    Raises ``ProtocolError`` (``corrupt`` / ``wrong_shape``) naming ``name`` (e.g. ``"left"``).
    """
    shape = (height, width) if channels == 1 else (height, width, channels)
    if encoding == "raw":
        expected = int(np.prod(shape))
        if len(data) != expected:
            raise ProtocolError("wrong_shape", f"{name}: raw image has {len(data)} bytes, "
                                               f"{width}x{height}x{channels} needs {expected}")
        return np.frombuffer(data, dtype=np.uint8).reshape(shape).copy()
    if encoding == "png":
        size = png_size(data)
        if size is None:
            raise ProtocolError("corrupt", f"{name}: not a PNG (bad signature or IHDR)")
        if size != (width, height):
            raise ProtocolError("wrong_shape", f"{name}: PNG is {size[0]}x{size[1]}, the header declares {width}x{height}")
    elif encoding == "jpeg":
        info = jpeg_size(data)
        if info is None:
            raise ProtocolError("corrupt", f"{name}: not a JPEG (no SOI marker, or no frame header before the scan)")
        if info[:2] != (width, height):
            raise ProtocolError("wrong_shape", f"{name}: JPEG is {info[0]}x{info[1]}, the header declares "
                                               f"{width}x{height}")
        if info[2] != channels:
            raise ProtocolError("wrong_shape", f"{name}: JPEG has {info[2]} colour component(s), the header "
                                               f"declares {channels} channel(s)")
    else:
        raise ProtocolError("malformed", f"{name}: unknown image encoding {encoding!r}")
    image = decode_png(data) if encoding == "png" else None  # RGB already; None: OpenCV decodes it
    if image is None:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ProtocolError("corrupt", f"{name}: {encoding.upper()} data could not be decoded")
        if image.dtype != np.uint8:
            raise ProtocolError("corrupt", f"{name}: expected 8-bit pixels, the {encoding.upper()} holds {image.dtype}")
        if image.ndim == 3 and image.shape[2] == 4:
            image = image[:, :, :3]
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.shape != shape:
        raise ProtocolError("wrong_shape", f"{name}: decoded image is {_describe(image.shape)}, "
                                           f"the header declares {_describe(shape)}")
    return np.ascontiguousarray(image)


def _describe(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}x{shape[0]}" + (f"x{shape[2]}" if len(shape) == 3 else " grey")


def _inflate(data: bytes, expected: int, what: str) -> bytes:
    """zlib-decompress at most ``expected`` bytes (a compressed bomb stops there)."""
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(data, expected + 1)
    except zlib.error as exc:
        raise ProtocolError("corrupt", f"{what}: zlib data does not decompress ({exc})") from None
    if len(raw) != expected or inflater.unconsumed_tail:
        raise ProtocolError("wrong_shape", f"{what}: decompresses to {len(raw)}{'+' if inflater.unconsumed_tail else ''}"
                                           f" bytes, the declared shape needs {expected}")
    return raw


def encode_mask(mask: np.ndarray, level: int = 1) -> bytes:
    """``bits-zlib``: one bit a pixel, row-major, most significant bit first."""
    return zlib.compress(np.packbits(np.asarray(mask, dtype=bool).ravel()).tobytes(), level)


def decode_mask(data: bytes, width: int, height: int, encoding: str = "bits-zlib") -> np.ndarray:
    if encoding != "bits-zlib":
        raise ProtocolError("malformed", f"inlier mask: unknown encoding {encoding!r}")
    n = width * height
    raw = _inflate(data, (n + 7) // 8, "inlier mask")
    return np.unpackbits(np.frombuffer(raw, dtype=np.uint8), count=n).astype(bool).reshape(height, width)


def encode_depth(depth: np.ndarray, encoding: str = "f16-zlib", level: int = 1) -> bytes:
    """Depth in metres (0 = invalid). ``f16-zlib`` keeps ~0.05 % relative precision, clipped at 65504 m."""
    depth = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if encoding == "f16-zlib":
        raw = np.clip(depth, 0.0, 65504.0).astype("<f2").tobytes()
    elif encoding == "f32-zlib":
        raw = depth.astype("<f4").tobytes()
    else:
        raise ValueError(f"unknown depth encoding {encoding!r}; use one of {', '.join(DEPTH_ENCODINGS)}")
    return zlib.compress(raw, level)


def decode_depth(data: bytes, width: int, height: int, encoding: str = "f16-zlib") -> np.ndarray:
    """float32 HxW metres."""
    if encoding not in DEPTH_ENCODINGS:
        raise ProtocolError("malformed", f"depth: unknown encoding {encoding!r}")
    dtype = "<f2" if encoding == "f16-zlib" else "<f4"
    raw = _inflate(data, width * height * np.dtype(dtype).itemsize, "depth")
    return np.frombuffer(raw, dtype=dtype).astype(np.float32).reshape(height, width)
