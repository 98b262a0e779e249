"""Image validation at the edges."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.images import ImageError, normalize_image, read_image, resize


def test_normalize_accepts_common_layouts():
    grey = np.full((32, 40), 7, np.uint8)
    assert normalize_image(grey) is not None and normalize_image(grey[..., None]).shape == (32, 40)
    assert normalize_image(np.zeros((32, 40, 4), np.uint8)).shape == (32, 40, 3)
    assert normalize_image(np.full((32, 40), 0.5, np.float32)).max() == 128
    assert normalize_image(np.full((32, 40), 65535, np.uint16)).max() == 255


@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((32, 40, 2), np.uint8), "expected HxW"),
        (np.zeros((4, 4), np.uint8), "too small"),
        (np.full((32, 40), np.nan, np.float32), "NaN"),
        (np.zeros((32, 40), np.int64), "unsupported dtype"),
    ],
)
def test_normalize_rejects_bad_arrays(image, message):
    with pytest.raises(ImageError, match=message):
        normalize_image(image, "left_t")


def test_read_image_errors(tmp_path):
    with pytest.raises(ImageError, match="not found"):
        read_image(tmp_path / "x.png")
    (tmp_path / "x.png").write_bytes(b"garbage")
    with pytest.raises(ImageError, match="unreadable"):
        read_image(tmp_path / "x.png")


def test_resize():
    image = np.arange(64 * 32, dtype=np.uint8).reshape(32, 64)
    assert resize(image, 32, 16).shape == (16, 32)
    assert resize(image, 64, 32) is image
