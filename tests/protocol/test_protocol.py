"""Protocol v1: golden vectors, codecs, and the error each kind of bad message gets; sharding and pairing rules."""
from __future__ import annotations

import hashlib
import importlib.util
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from egomotion.camera import Camera
from egomotion.estimator_options import EstimatorOptions
from egomotion.motion import Motion
from egomotion.odometry import SequenceOdometry
from egomotion.protocol import (FrameLimits, ProtocolError, ResultHeader, codecs, decode_frame, decode_frame_header,
                                decode_result, encode_frame, encode_result, envelope, keys, pose_list)
from stream_support import forge_frame
from worker.sharding import Membership, assignment, owner
from worker.state import VehicleState

GOLDEN = Path(__file__).resolve().parent / "golden"
CAMERA = Camera(fx=90.5, fy=90.5, cx=23.5, cy=15.75, baseline=0.54, width=48, height=32)


def _golden_module():
    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def sha(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def gray(width=48, height=32, shift=0) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width]
    return ((x * 7 + y * 11 + shift) % 256).astype(np.uint8)


def frame_bytes(**kw) -> bytes:
    args = dict(vehicle_id="car-1", seq=5, left=gray(), right=gray(shift=2), camera=CAMERA, capture_time=12.5)
    args.update(kw)
    return encode_frame(**args)


# ------------------------------------------------------------------------------------------------ golden


GOLDEN_NAMES = sorted(p.stem for p in GOLDEN.glob("*.json"))


def test_golden_vectors_are_committed():
    assert {"frame_png_inline", "frame_raw_rgb_ref", "result_ok", "result_reset", "result_skipped",
            "result_error"} <= set(GOLDEN_NAMES)
    for name in GOLDEN_NAMES:
        assert (GOLDEN / f"{name}.bin").is_file()


@pytest.mark.parametrize("name", GOLDEN_NAMES)
def test_golden_vector_decodes_to_expected_message(name):
    payload = (GOLDEN / f"{name}.bin").read_bytes()
    expected = json.loads((GOLDEN / f"{name}.json").read_text())
    assert payload[:4] == b"EGMO" and struct.unpack_from("<H", payload, 4)[0] == 1
    assert len(payload) == expected["size"]
    if expected["kind"] == "frame":
        frame = decode_frame(payload)
        assert frame.header.model_dump(mode="json") == expected["header"]
        arrays = {"left": frame.left, "right": frame.right}
    else:
        result = decode_result(payload)
        assert result.header.model_dump(mode="json") == expected["header"]
        arrays = {k: v for k, v in (("inlier_mask", result.inlier_mask), ("depth", result.depth)) if v is not None}
    assert set(arrays) == set(expected["arrays"])
    for key, array in arrays.items():
        want = expected["arrays"][key]
        assert list(array.shape) == want["shape"] and str(array.dtype) == want["dtype"]
        assert sha(array) == want["sha256"], key
        if "true" in want:
            assert int(array.sum()) == want["true"]


def test_golden_values_are_the_generators_inputs():
    """The golden frames hold exactly the generator's pixels (lossless) and the results its numbers."""
    gen = _golden_module()
    frame = decode_frame((GOLDEN / "frame_png_inline.bin").read_bytes())
    np.testing.assert_array_equal(frame.left, gen.gradient(48, 32))
    np.testing.assert_array_equal(frame.right, gen.gradient(48, 32, shift=3))
    assert frame.header.camera.to_camera() == gen.CAMERA and frame.header.camera_ref == "cam-a"
    rgb = decode_frame((GOLDEN / "frame_raw_rgb_ref.bin").read_bytes())
    np.testing.assert_array_equal(rgb.left, gen.gradient(48, 32, 3))
    assert rgb.header.camera is None and rgb.header.camera_ref == "cam-a"
    ok = decode_result((GOLDEN / "result_ok.bin").read_bytes())
    np.testing.assert_array_equal(ok.pose[:3, 3], [0.01, -0.02, 1.25])
    np.testing.assert_array_equal(ok.inlier_mask, gen.gradient(32, 16) % 3 == 0)
    want_depth = (gen.gradient(32, 16).astype(np.float32) / 4.0 + 1.0) * (gen.gradient(32, 16) % 7 != 0)
    np.testing.assert_allclose(ok.depth, want_depth, rtol=1e-3)
    assert (ok.depth == 0).sum() == (want_depth == 0).sum()
    error = decode_result((GOLDEN / "result_error.bin").read_bytes())
    assert error.status == "error" and error.header.error_code == "corrupt"


@pytest.mark.parametrize("name", ["frame_raw_rgb_ref", "result_ok", "result_reset", "result_skipped", "result_error"])
def test_encoding_is_deterministic_against_golden_bytes(name):
    """Re-encoding a decoded golden message reproduces its bytes (raw pixels and zlib arrays are deterministic)."""
    payload = (GOLDEN / f"{name}.bin").read_bytes()
    if name.startswith("frame"):
        f = decode_frame(payload)
        again = encode_frame(f.header.vehicle_id, f.header.seq, f.left, f.right, camera=None,
                             camera_ref=f.header.camera_ref, capture_time=f.header.capture_time, encoding="raw",
                             sent_time=f.header.sent_time)
    else:
        r = decode_result(payload)
        header = r.header.model_copy(update={"inlier_mask": None, "depth": None})
        again = encode_result(header, r.inlier_mask, r.depth)
    assert again == payload


# ------------------------------------------------------------------------------------------------ codecs


@pytest.mark.parametrize("encoding", ["png", "raw"])
@pytest.mark.parametrize("channels", [1, 3])
def test_lossless_image_round_trip(encoding, channels):
    rng = np.random.default_rng(channels)
    shape = (37, 53) if channels == 1 else (37, 53, 3)
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    data = codecs.encode_image(image, encoding)
    np.testing.assert_array_equal(codecs.decode_image(data, encoding, 53, 37, channels, "left"), image)


def test_jpeg_is_close_and_smaller():
    image = np.repeat(np.linspace(0, 255, 200, dtype=np.uint8)[None], 120, axis=0)
    data = codecs.encode_image(image, "jpeg", jpeg_quality=90)
    back = codecs.decode_image(data, "jpeg", 200, 120, 1, "left")
    assert back.shape == image.shape and np.abs(back.astype(int) - image).mean() < 3
    assert len(data) < image.size


def test_rgb_order_survives_png():
    image = np.zeros((20, 20, 3), np.uint8)
    image[..., 0] = 200  # red
    back = decode_frame(encode_frame("car-1", 0, image, image, camera=CAMERA.scaled(20, 20)))
    assert back.left[0, 0].tolist() == [200, 0, 0]


@pytest.mark.parametrize("shape", [(1, 1), (13, 17), (128, 448)])
def test_mask_round_trip(shape):
    mask = np.random.default_rng(0).random(shape) > 0.4
    np.testing.assert_array_equal(codecs.decode_mask(codecs.encode_mask(mask), shape[1], shape[0]), mask)


def test_depth_codecs():
    depth = np.random.default_rng(1).uniform(2, 80, (16, 24)).astype(np.float32)
    depth[3, 4] = 0.0
    depth[5, 6] = np.nan
    exact = codecs.decode_depth(codecs.encode_depth(depth, "f32-zlib"), 24, 16, "f32-zlib")
    half = codecs.decode_depth(codecs.encode_depth(depth, "f16-zlib"), 24, 16, "f16-zlib")
    valid = np.isfinite(depth)
    np.testing.assert_array_equal(exact[valid], depth[valid])
    assert exact[5, 6] == 0.0 and half[5, 6] == 0.0 and half[3, 4] == 0.0
    np.testing.assert_allclose(half[valid], depth[valid], rtol=1e-3)


def test_result_round_trip_keeps_float64_poses_exactly():
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.9999, -0.0123456789, 0.001], [0.0123, 0.9999, 1e-9], [-0.001, 0.0, 1.0]])
    pose[:3, 3] = [1 / 3, -2 / 7, 1.2345678901234567]
    header = ResultHeader(vehicle_id="v", seq=2, prev_seq=1, status="ok", pose=pose_list(pose), worker_id="w")
    back = decode_result(encode_result(header))
    np.testing.assert_array_equal(back.pose, pose)
    assert back.inlier_mask is None and back.depth is None


def test_the_valid_mask_travels_only_when_sent_and_old_headers_stay_as_they_were():
    """A worker set to ``send_valid_mask`` adds the judged pixels; otherwise the header has no such key at all,
    so receivers that predate it (their schema forbids unknown fields) read every result as before."""
    from egomotion.protocol import envelope

    rng = np.random.default_rng(5)
    valid = rng.random((16, 24)) > 0.3
    inliers = valid & (rng.random((16, 24)) > 0.5)
    header = ResultHeader(vehicle_id="v", seq=2, prev_seq=1, status="ok", worker_id="w")
    plain = encode_result(header, inliers)
    assert "valid_mask" not in envelope.unpack(plain).header
    assert decode_result(plain).valid_mask is None
    sent = decode_result(encode_result(header, inliers, valid_mask=valid))
    np.testing.assert_array_equal(sent.valid_mask, valid)
    np.testing.assert_array_equal(sent.inlier_mask, inliers)
    assert sent.header.valid_mask.encoding == "bits-zlib" and (sent.header.valid_mask.width, sent.header.valid_mask.height) == (24, 16)


# ------------------------------------------------------------------------------------------ bad messages


def code_of(payload: bytes, limits: FrameLimits | None = None) -> tuple[str, str]:
    with pytest.raises(ProtocolError) as info:
        decode_frame(payload, limits)
    return info.value.code, str(info.value)


@pytest.mark.parametrize("cut", [3, 10, 40, -1, -100])
def test_truncated_frames(cut):
    payload = frame_bytes()
    code, text = code_of(payload[:cut])
    assert code == "truncated", text


def test_not_a_message():
    assert code_of(b"GIF89a" + bytes(100))[0] == "malformed"
    assert code_of(b"")[0] == "malformed"


def test_unsupported_version():
    payload = bytearray(frame_bytes())
    payload[4:6] = struct.pack("<H", 2)
    code, text = code_of(bytes(payload))
    assert code == "unsupported_version" and "version 2" in text


def test_flipped_blob_byte_is_corrupt():
    payload = bytearray(frame_bytes())
    payload[-5] ^= 0xFF
    code, text = code_of(bytes(payload))
    assert code == "corrupt" and "'right'" in text and "CRC32" in text


def test_invalid_png_with_valid_crc_is_corrupt():
    header = json.loads(frame_bytes()[12:12 + struct.unpack_from("<I", frame_bytes(), 8)[0]])
    header.pop("blobs")
    junk = codecs.PNG_SIGNATURE + b"\x00\x00\x00\x0dIHDR" + struct.pack(">II", 48, 32) + b"garbage" * 10
    payload = envelope.pack(header, {"left": junk, "right": junk})
    code, text = code_of(payload)
    assert code == "corrupt" and "left" in text and "decoded" in text


def test_header_json_damage_is_malformed():
    payload = bytearray(frame_bytes())
    payload[12] = ord("x")  # the '{' of the JSON header
    assert code_of(bytes(payload))[0] == "malformed"


def test_a_header_nested_deeper_than_the_json_parser_recurses_is_malformed():
    text = b'{"version":1,"kind":"frame","blobs":[],"deep":' + b"[" * 20_000 + b"]" * 20_000 + b"}"
    payload = envelope.PREFIX.pack(envelope.MAGIC, envelope.VERSION, 0, len(text)) + text
    for parse in (decode_frame_header, decode_frame, decode_result):
        with pytest.raises(ProtocolError) as caught:
            parse(payload)
        assert caught.value.code == "malformed" and "nests" in caught.value.detail, parse


def test_any_error_escaping_a_parser_becomes_malformed():
    from egomotion.protocol.errors import reported_as_malformed

    @reported_as_malformed("thing")
    def parse(data: bytes) -> None:
        raise MemoryError("no room")

    with pytest.raises(ProtocolError) as caught:
        parse(b"")
    assert caught.value.code == "malformed"
    assert caught.value.detail == "thing could not be parsed (MemoryError: no room)"


def test_trailing_bytes_are_malformed():
    code, text = code_of(frame_bytes() + b"\x00\x00")
    assert code == "malformed" and "trailing" in text


def test_oversized_by_bytes_and_pixels():
    payload = frame_bytes()
    code, text = code_of(payload, FrameLimits(max_bytes=len(payload) - 1))
    assert code == "oversized" and str(len(payload)) in text
    code, text = code_of(payload, FrameLimits(max_pixels=48 * 32 - 1))
    assert code == "oversized" and "left: 48x32" in text


def test_wrong_shapes():
    # right image of another size than the left one
    code, text = code_of(forge_frame("car-1", 0, gray(), gray(40, 32), None, camera_ref="c"))
    assert code == "wrong_shape" and "right" in text
    # images that do not match the inline calibration
    code, text = code_of(forge_frame("car-1", 0, gray(), gray(), CAMERA.scaled(64, 32)))
    assert code == "wrong_shape" and "calibration" in text
    # grey left, colour right
    code, text = code_of(forge_frame("car-1", 0, gray(), np.dstack([gray()] * 3), CAMERA))
    assert code == "wrong_shape"
    # a raw image whose byte count does not match its declared size
    payload = forge_frame("car-1", 0, gray(), gray(), CAMERA, encoding="raw")
    header, _ = envelope.unpack_header(payload)
    header.pop("blobs")
    code, text = code_of(envelope.pack(header, {"left": bytes(48 * 31), "right": bytes(48 * 32)}))
    assert code == "wrong_shape" and "left" in text
    # a PNG whose own size differs from the header's
    header["left"]["encoding"] = header["right"]["encoding"] = "png"
    blobs = {"left": codecs.encode_image(gray(30, 20)), "right": codecs.encode_image(gray())}
    code, text = code_of(envelope.pack(header, blobs))
    assert code == "wrong_shape" and "30x20" in text


def _jpeg_frame(left_blob: bytes, width=48, height=32, channels=1) -> bytes:
    """A frame whose left image is ``left_blob`` (a JPEG), declared ``width x height x channels``."""
    payload = forge_frame("car-1", 0, gray(), gray(), CAMERA, encoding="jpeg")
    header, _ = envelope.unpack_header(payload)
    header.pop("blobs")
    header["left"].update(width=width, height=height, channels=channels)
    return envelope.pack(header, {"left": left_blob, "right": codecs.encode_image(gray(), "jpeg")})


def test_a_jpeg_larger_than_declared_is_refused_from_its_header_before_decoding():
    """A big JPEG declared small is refused by its frame header (SOFn), as a PNG by its IHDR: nothing decoded."""
    big = codecs.encode_image(np.zeros((2400, 3200), np.uint8), "jpeg")
    code, text = code_of(_jpeg_frame(big))
    assert code == "wrong_shape" and "left: JPEG is 3200x2400, the header declares 48x32" in text, text
    # a header that claims a huge image with no pixel data behind it: refused without allocating for it
    sof = big.index(b"\xff\xc0")
    huge = big[:sof + 5] + struct.pack(">HH", 60000, 60000) + big[sof + 9:sof + 40]
    code, text = code_of(_jpeg_frame(huge))
    assert code == "wrong_shape" and "JPEG is 60000x60000" in text, text
    # colour JPEG declared grey
    colour = codecs.encode_image(np.dstack([gray()] * 3), "jpeg")
    code, text = code_of(_jpeg_frame(colour))
    assert code == "wrong_shape" and "3 colour component(s)" in text, text
    # not a JPEG at all, or a JPEG cut before its frame header
    for junk in (b"GIF89a" + bytes(100), big[:sof]):
        code, text = code_of(_jpeg_frame(junk))
        assert code == "corrupt" and "not a JPEG" in text, text
    # the right size still decodes
    assert decode_frame(_jpeg_frame(codecs.encode_image(gray(), "jpeg"))).left.shape == (32, 48)


def test_sdk_refuses_to_encode_inconsistent_frames():
    with pytest.raises(ValueError, match="differ in shape"):
        frame_bytes(right=gray(40, 32))
    with pytest.raises(ValueError, match="camera"):
        frame_bytes(camera=CAMERA.scaled(64, 32))
    with pytest.raises(ValueError, match="NaN"):
        frame_bytes(left=np.full((32, 48), np.nan, np.float32))


def test_invalid_fields_are_malformed_and_named():
    good = frame_bytes()
    size = struct.unpack_from("<I", good, 8)[0]
    blobs = envelope.unpack(good).blobs
    for change, needle in [({"seq": -1}, "seq"), ({"vehicle_id": "a/b"}, "vehicle_id"), ({"camera": None}, "camera"),
                           ({"capture_time": "soon"}, "capture_time"), ({"extra": 1}, "extra"),
                           ({"kind": "result"}, "kind")]:
        header = json.loads(good[12:12 + size])
        header.pop("blobs")
        header.update(change)
        code, text = code_of(envelope.pack(header, blobs))
        assert code == "malformed" and needle in text, text


def test_nan_in_header_is_rejected():
    good = frame_bytes()
    size = struct.unpack_from("<I", good, 8)[0]
    text = good[12:12 + size].decode().replace('"capture_time":12.5', '"capture_time":NaN')
    payload = good[:8] + struct.pack("<I", len(text)) + text.encode() + good[12 + size:]
    assert code_of(payload)[0] == "malformed"


def test_bad_calibration_is_named():
    header = decode_frame_header(frame_bytes())
    bad = header.camera.model_copy(update={"fx": -1.0})
    with pytest.raises(ProtocolError) as info:
        bad.to_camera()
    assert info.value.code == "bad_calibration" and "fx" in str(info.value)


def test_compressed_mask_bomb_stops_at_the_declared_size():
    bomb = zlib.compress(bytes(50_000_000))
    with pytest.raises(ProtocolError) as info:
        codecs.decode_mask(bomb, 100, 100)
    assert info.value.code == "wrong_shape"


def test_header_only_decode_names_a_frame_cheaply():
    payload = frame_bytes(seq=77)
    assert decode_frame_header(envelope.header_prefix(payload)).seq == 77


# ------------------------------------------------------------------------------------- keys, sharding, state


def test_keys():
    assert keys.frames_key("car-1") == "egomotion/v1/vehicles/car-1/frames"
    assert keys.motion_key("w.1", "car-1") == "egomotion/v1/workers/w.1/vehicles/car-1/motion"
    assert keys.errors_key("w.1", "car-1") == "egomotion/v1/workers/w.1/vehicles/car-1/errors"
    assert keys.vehicle_results("car-1", "motion") == "egomotion/v1/workers/*/vehicles/car-1/motion"
    assert keys.vehicle_results("*", "errors") == keys.ALL_ERRORS
    assert keys.result_origin("egomotion/v1/workers/w.1/vehicles/car-1/errors") == ("w.1", "car-1")
    for key in ("egomotion/v1/workers/*/vehicles/car-1/motion", "egomotion/v1/workers/w.1/vehicles/car-1/frames",
                "egomotion/v1/vehicles/car-1/motion", "egomotion/v1/workers/w.1/vehicles/car-1/motion/x"):
        assert keys.result_origin(key) is None, key
    assert keys.worker_token_key("w.1") == "egomotion/v1/workers/w.1"
    assert keys.vehicle_of("egomotion/v1/vehicles/car-1/frames") == "car-1"
    assert keys.vehicle_of("egomotion/v1/vehicles/car-1") == "car-1"
    assert keys.worker_of("egomotion/v1/workers/w.1") == "w.1"
    assert keys.vehicle_of("other/v1/vehicles/car-1") is None
    for bad in ["", "a/b", "*", "a*", "$x", "-lead", "x" * 65]:
        with pytest.raises(ProtocolError):
            keys.frames_key(bad)


@pytest.mark.parametrize("bad", ["car-1\n", "car-1\r\n", "\ncar-1", "car 1"])
def test_ids_must_match_whole_not_up_to_a_trailing_newline(bad):
    """``re.match`` with ``$`` accepts "car-1\\n": every id check is a full match."""
    assert not keys.is_valid_id(bad)
    with pytest.raises(ProtocolError, match="invalid"):
        keys.check_id(bad)
    with pytest.raises(ProtocolError):
        keys.worker_token_key(bad)
    assert keys.vehicle_of(f"egomotion/v1/vehicles/{bad}/frames") is None
    assert keys.worker_of(f"egomotion/v1/workers/{bad}") is None
    from egomotion.settings.streaming import StreamSettings, WorkerSettings
    with pytest.raises(ValueError, match="worker_id"):
        WorkerSettings(worker_id=bad)
    with pytest.raises(ValueError, match="vehicle_id"):
        StreamSettings(vehicle_id=bad)
    code, text = code_of(forge_frame(bad, 0, gray(), gray(), CAMERA))
    assert code == "malformed" and "vehicle_id" in text


def test_rendezvous_owner_is_deterministic_and_moves_only_the_dead_workers_vehicles():
    vehicles = [f"car-{i}" for i in range(200)]
    workers = ["w-a", "w-b", "w-c"]
    before = assignment(vehicles, workers)
    assert before == assignment(list(reversed(vehicles)), list(reversed(workers)))
    counts = {w: sum(o == w for o in before.values()) for w in workers}
    assert all(40 <= c <= 95 for c in counts.values()), counts
    after = assignment(vehicles, ["w-a", "w-c"])
    for v in vehicles:
        if before[v] != "w-b":
            assert after[v] == before[v]
        else:
            assert after[v] in ("w-a", "w-c")
    assert owner("car-1", []) is None


def test_membership_counts_itself_and_tracks_changes():
    m = Membership("w-a")
    assert m.update("worker", "w-b", True) and not m.update("worker", "w-b", True)
    assert m.update("vehicle", "car-1", True)
    assert not m.update("worker", "w-a", False)  # never forgets itself
    owned = m.owned()
    assert owned == ({"car-1"} if owner("car-1", ["w-a", "w-b"]) == "w-a" else set())
    m.update("worker", "w-b", False)
    assert m.owned() == {"car-1"}


def test_pairing_rules():
    cam = CAMERA
    img = gray()
    odometry = SequenceOdometry(EstimatorOptions().build())
    s = VehicleState("car-1", odometry)
    s.observe(0)
    assert s.reset_reason(0, cam).startswith("start: first frame of the stream")
    s.start_chain(0, img, img, cam)
    s.observe(1)
    assert s.reset_reason(1, cam) is None
    s.advance(1, img, img, cam, Motion.no_estimate("a pair", img.shape[:2]))
    assert s.previous.index == 1 and s.reset_reason(2, cam) is None
    s.observe(2)  # a skipped frame keeps the sequence continuous
    s.observe(3)
    assert s.reset_reason(3, cam) is None
    s.observe(6)
    assert s.reset_reason(6, cam) == "gap: expected seq 4, got 6 (2 frame(s) missing)"
    s.start_chain(6, img, img, cam)
    s.observe(7)
    assert s.reset_reason(7, CAMERA.scaled(24, 16)) == "calibration changed"
    s.observe(2)
    assert s.reset_reason(2, cam).startswith("sequence restarted")
    fresh = VehicleState("car-2", SequenceOdometry(EstimatorOptions().build()), acquired="reassigned: worker w-b left")
    fresh.observe(9)
    assert fresh.reset_reason(9, cam).startswith("new owner") and "w-b left" in fresh.reset_reason(9, cam)
    s.fail("the estimator failed on the previous frame")
    s.observe(3)
    assert "estimator failed" in s.reset_reason(3, cam)



def test_a_depth_encoded_ahead_gives_the_same_result_message():
    """The worker encodes the depth map while the geometry runs (encode_depth_blob): the message is the same."""
    from egomotion.protocol import encode_depth_blob

    rng = np.random.default_rng(3)
    depth = (rng.random((24, 40)) * 80).astype(np.float32)
    mask = rng.random((24, 40)) > 0.5
    header = ResultHeader(vehicle_id="car-1", seq=4, prev_seq=3, status="ok", worker_id="w-1")
    for encoding in ("f16-zlib", "f32-zlib"):
        inline = encode_result(header, mask, depth, encoding)
        ahead = encode_result(header, mask, encode_depth_blob(depth, encoding), "f16-zlib")
        assert ahead == inline
        np.testing.assert_array_equal(decode_result(ahead).depth, decode_result(inline).depth)
