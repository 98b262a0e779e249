"""Image loading and validation shared by readers, the worker and the service."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .fast_png import decode_png


class ImageError(ValueError):
    """An image is unreadable, of the wrong type or shape, or holds non-finite values."""


def read_image(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """Read an 8-bit image file as ``uint8`` HxW (grey) or HxWx3 (RGB).

    ``max_pixels``: a PNG or JPEG whose header declares more pixels is refused (``FrameTooLargeError``) before
    it is decoded, so a huge frame allocates nothing; any other format is checked once decoded."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"image not found: {path}")
    data = path.read_bytes()
    if max_pixels is not None:
        from .image_headers import declared_image_size

        check_frame_pixels(declared_image_size(data), max_pixels, str(path))
    image = decode_png(data)  # the common PNGs at about twice OpenCV's speed; None: OpenCV decodes it
    if image is not None:
        return normalize_image(image, str(path))  # RGB already
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:  # an empty file
        image = None
    if image is None:
        raise ImageError(f"unreadable image (corrupt or not an image): {path}")
    if max_pixels is not None:
        check_frame_pixels((image.shape[1], image.shape[0]), max_pixels, str(path))
    return normalize_image(image, str(path), bgr=True)


class FrameTooLargeError(ValueError):
    """An input frame has more pixels than allowed (not an unreadable frame: it is never skipped over)."""


def check_frame_pixels(size: tuple[int, int] | None, max_pixels: int, name: str) -> None:
    """Refuse a frame of ``size`` (width, height; None: not known) larger than ``max_pixels``."""
    if size is not None and size[0] * size[1] > max_pixels:
        raise FrameTooLargeError(f"{name}: frame is {size[0]}x{size[1]} ({size[0] * size[1]} pixels), more than "
                                 f"the {max_pixels} allowed (max_frame_pixels)")


def normalize_image(image: np.ndarray, name: str = "image", bgr: bool = False) -> np.ndarray:
    """Validate an image array and bring it to ``uint8`` HxW or HxWx3 (RGB)."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ImageError(f"{name}: expected HxW or HxWx3, got shape {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise ImageError(f"{name}: image too small ({image.shape[1]}x{image.shape[0]})")
    if image.dtype == np.uint16:
        image = (image / 257.0).round().astype(np.uint8)
    elif image.dtype != np.uint8:
        if not np.issubdtype(image.dtype, np.floating):
            raise ImageError(f"{name}: unsupported dtype {image.dtype}")
        if not np.all(np.isfinite(image)):
            raise ImageError(f"{name}: image has NaN or inf values")
        scale = 255.0 if image.max(initial=0.0) <= 1.0 else 1.0
        image = np.clip(image * scale, 0, 255).round().astype(np.uint8)
    if image.ndim == 3 and bgr:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(image)


def to_gray(image: np.ndarray) -> np.ndarray:
    """``uint8`` HxW grey from grey or RGB."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area-averaging when shrinking (less aliasing), bilinear when enlarging."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrinking = width < image.shape[1] and height < image.shape[0]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
