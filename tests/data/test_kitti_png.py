"""KITTI flow / disparity PNG and Middlebury .flo readers and writers: exact round trips, the
channel order and encoding the KITTI devkit uses, validity masks, and clear errors."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from egomotion.data.flo import FloError, read_flo, write_flo
from egomotion.data.kitti_png import (
    KittiPngError,
    read_disparity_png,
    read_flow_png,
    write_disparity_png,
    write_flow_png,
)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_flow_png_round_trip_is_exact_with_invalid_mask(tmp_path, rng):
    h, w = 37, 53
    # Representable values: multiples of 1/64 inside the 16-bit range (about +-512 px).
    flow = rng.integers(-500 * 64, 500 * 64, size=(h, w, 2)).astype(np.float64) / 64.0
    valid = rng.random((h, w)) > 0.3
    path = tmp_path / "000000_10.png"
    write_flow_png(path, flow, valid)
    back, back_valid = read_flow_png(path)
    assert back.dtype == np.float32 and back.shape == (h, w, 2)
    np.testing.assert_array_equal(back_valid, valid)
    np.testing.assert_array_equal(back[valid], flow[valid].astype(np.float32))
    assert np.all(back[~valid] == 0)
    # Writing what was read gives the same file content.
    write_flow_png(tmp_path / "again.png", back, back_valid)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED),
                                  cv2.imread(str(tmp_path / "again.png"), cv2.IMREAD_UNCHANGED))


def test_flow_png_layout_matches_the_devkit(tmp_path):
    """R = u * 64 + 2^15, G = v * 64 + 2^15, B = valid (cv2 holds them as B, G, R)."""
    flow = np.zeros((20, 30, 2))
    flow[..., 0], flow[..., 1] = 1.5, -2.25
    valid = np.ones((20, 30), dtype=bool)
    valid[0, 0] = False
    write_flow_png(tmp_path / "f.png", flow, valid)
    raw = cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (20, 30, 3)
    b, g, r = raw[5, 5]
    assert (int(r), int(g), int(b)) == (int(1.5 * 64 + 32768), int(-2.25 * 64 + 32768), 1)
    assert tuple(int(c) for c in raw[0, 0]) == (0, 0, 0)  # invalid pixels are written as zeros


def test_flow_png_quantises_to_one_64th_and_drops_non_finite(tmp_path):
    flow = np.full((16, 16, 2), 0.3)
    flow[3, 4] = (np.nan, 1.0)
    write_flow_png(tmp_path / "q.png", flow)
    back, valid = read_flow_png(tmp_path / "q.png")
    assert not valid[3, 4] and valid.sum() == 16 * 16 - 1
    assert abs(back[0, 0, 0] - 0.3) <= 1 / 128 and back[0, 0, 0] * 64 == round(0.3 * 64)


def test_disparity_png_round_trip_is_exact_with_invalid_mask(tmp_path, rng):
    h, w = 41, 67
    disp = rng.integers(1, 200 * 256, size=(h, w)).astype(np.float64) / 256.0
    valid = rng.random((h, w)) > 0.4
    path = tmp_path / "000000_10.png"
    write_disparity_png(path, disp, valid)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.ndim == 2
    np.testing.assert_array_equal(raw[valid], np.round(disp[valid] * 256).astype(np.uint16))
    assert np.all(raw[~valid] == 0)
    back, back_valid = read_disparity_png(path)
    np.testing.assert_array_equal(back_valid, valid)
    np.testing.assert_array_equal(back[valid], disp[valid].astype(np.float32))
    assert np.all(back[~valid] == 0)


def test_disparity_png_keeps_tiny_valid_values_valid_and_zero_invalid(tmp_path):
    disp = np.full((16, 16), 10.0)
    disp[0, 0] = 1e-4  # rounds to 0 at 1/256 px: written as 1 (devkit), stays valid
    disp[0, 1] = 0.0  # not positive: invalid
    disp[0, 2] = -3.0
    write_disparity_png(tmp_path / "d.png", disp)
    back, valid = read_disparity_png(tmp_path / "d.png")
    assert valid[0, 0] and back[0, 0] == np.float32(1 / 256)
    assert not valid[0, 1] and not valid[0, 2]


def test_png_readers_name_the_problem(tmp_path):
    with pytest.raises(KittiPngError, match="not found"):
        read_flow_png(tmp_path / "missing.png")
    cv2.imwrite(str(tmp_path / "eight_bit.png"), np.zeros((16, 16, 3), dtype=np.uint8))
    with pytest.raises(KittiPngError, match="16-bit"):
        read_flow_png(tmp_path / "eight_bit.png")
    cv2.imwrite(str(tmp_path / "grey16.png"), np.zeros((16, 16), dtype=np.uint16))
    with pytest.raises(KittiPngError, match="3 channels"):
        read_flow_png(tmp_path / "grey16.png")
    cv2.imwrite(str(tmp_path / "colour16.png"), np.zeros((16, 16, 3), dtype=np.uint16))
    with pytest.raises(KittiPngError, match="1 channel"):
        read_disparity_png(tmp_path / "colour16.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(KittiPngError, match="unreadable"):
        read_disparity_png(tmp_path / "junk.png")
    with pytest.raises(KittiPngError, match="HxWx2"):
        write_flow_png(tmp_path / "bad.png", np.zeros((4, 4, 3)))


def test_flo_round_trip_and_unknown_flow(tmp_path, rng):
    flow = rng.normal(0, 5, size=(23, 31, 2)).astype(np.float32)
    valid = rng.random((23, 31)) > 0.2
    write_flo(tmp_path / "a.flo", flow, valid)
    data = (tmp_path / "a.flo").read_bytes()
    assert np.frombuffer(data[:4], "<f4")[0] == np.float32(202021.25)
    assert tuple(np.frombuffer(data[4:12], "<i4")) == (31, 23)
    back, back_valid = read_flo(tmp_path / "a.flo")
    np.testing.assert_array_equal(back_valid, valid)
    np.testing.assert_array_equal(back[valid], flow[valid])
    assert np.all(back[~valid] == 0)


def test_flo_reader_matches_a_plain_numpy_read_of_middlebury_gt(shared_data):
    path = shared_data / "middlebury_flow_other_gt" / "other-gt-flow" / "Hydrangea" / "flow10.flo"
    raw = np.fromfile(path, dtype="<f4")
    width, height = np.fromfile(path, dtype="<i4", count=3)[1:]
    plain = raw[3:].reshape(height, width, 2)
    plain_valid = (np.abs(plain) <= 1e9).all(axis=2)
    flow, valid = read_flo(path)
    assert flow.shape == (388, 584, 2)
    np.testing.assert_array_equal(valid, plain_valid)
    np.testing.assert_array_equal(flow[valid], plain[valid])
    assert abs(valid.mean() - 0.934) < 0.001  # PROVENANCE: 93.4 % valid GT


def test_flo_reader_rejects_corrupt_files(tmp_path):
    with pytest.raises(FloError, match="not found"):
        read_flo(tmp_path / "missing.flo")
    (tmp_path / "magic.flo").write_bytes(np.array([1.0, 0, 0], dtype="<f4").tobytes())
    with pytest.raises(FloError, match="magic"):
        read_flo(tmp_path / "magic.flo")
    write_flo(tmp_path / "ok.flo", np.zeros((16, 16, 2), dtype=np.float32))
    (tmp_path / "short.flo").write_bytes((tmp_path / "ok.flo").read_bytes()[:-8])
    with pytest.raises(FloError, match="bytes, expected"):
        read_flo(tmp_path / "short.flo")
