"""Write the protocol v1 golden vectors: ``NAME.bin`` (the exact wire bytes) and ``NAME.json`` (what they mean).

    python tests/protocol/golden/make_golden.py

Run it only when the protocol version changes: the committed ``.bin`` files are the reference that every
implementation (this one included, in tests/protocol/test_protocol.py) must decode to the committed ``.json``.
Images and arrays are described by shape, dtype and the SHA-256 of their decoded C-order bytes.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from egomotion.camera import Camera  # noqa: E402
from egomotion.protocol import (ResultHeader, decode_frame, decode_result, encode_frame,  # noqa: E402
                                encode_result, pose_list)

CAMERA = Camera(fx=90.5, fy=90.5, cx=23.5, cy=15.75, baseline=0.54, width=48, height=32)


def describe(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    return {"shape": list(array.shape), "dtype": str(array.dtype), "sha256": hashlib.sha256(array.tobytes()).hexdigest()}


def gradient(width: int, height: int, channels: int = 1, shift: int = 0) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width]
    base = ((x * 5 + y * 3 + shift) % 256).astype(np.uint8)
    if channels == 1:
        return base
    return np.stack([base, ((base.astype(np.int32) * 2) % 256).astype(np.uint8), 255 - base], axis=2)


def vectors() -> dict[str, bytes]:
    out = {}
    out["frame_png_inline"] = encode_frame(
        "car-7", 42, gradient(48, 32), gradient(48, 32, shift=3), camera=CAMERA, camera_ref="cam-a",
        capture_time=1700000000.125, encoding="png", sent_time=1700000000.25)
    out["frame_raw_rgb_ref"] = encode_frame(
        "car-7", 43, gradient(48, 32, 3), gradient(48, 32, 3, shift=3), camera=None, camera_ref="cam-a",
        capture_time=1700000000.225, encoding="raw", sent_time=None)
    mask = gradient(32, 16) % 3 == 0
    depth = (gradient(32, 16).astype(np.float32) / 4.0 + 1.0) * (gradient(32, 16) % 7 != 0)
    pose = np.eye(4)
    pose[:3, 3] = [0.01, -0.02, 1.25]
    accumulated = np.eye(4)
    accumulated[:3, 3] = [0.02, -0.04, 2.5]
    out["result_ok"] = encode_result(ResultHeader(
        vehicle_id="car-7", seq=43, prev_seq=42, status="ok", capture_time=1700000000.225, pose=pose_list(pose),
        v=[0.01, -0.02, 1.25], w=[0.001, -0.002, 0.0005], accumulated_pose=pose_list(accumulated), origin_seq=41,
        inlier_ratio=0.625, timings_ms={"decode": 1.5, "estimator_total": 80.25, "worker_total": 83.0},
        worker_id="worker-a", frontend="classical", model_id="sgbm+dis", received_time=1700000000.3,
        published_time=1700000000.4), mask, depth)
    out["result_reset"] = encode_result(ResultHeader(
        vehicle_id="car-7", seq=50, status="no_estimate", reason="no previous frame to pair with "
        "(gap: expected seq 44, got 50 (6 frame(s) missing))", reset=True,
        reset_reason="gap: expected seq 44, got 50 (6 frame(s) missing)", accumulated_pose=pose_list(np.eye(4)),
        origin_seq=50, worker_id="worker-a", frontend="classical", model_id="sgbm+dis"))
    out["result_skipped"] = encode_result(ResultHeader(
        vehicle_id="car-7", seq=51, status="skipped", reason="worker behind: superseded by newer frame seq 52",
        worker_id="worker-a"))
    out["result_error"] = encode_result(ResultHeader(
        vehicle_id="car-7", seq=53, status="error", error_code="corrupt",
        reason="blob 'left' fails its CRC32 check (data damaged in transit?)", worker_id="worker-a"))
    return out


def expectation(name: str, payload: bytes) -> dict:
    if name.startswith("frame"):
        frame = decode_frame(payload)
        return {"kind": "frame", "size": len(payload), "header": frame.header.model_dump(mode="json"),
                "arrays": {"left": describe(frame.left), "right": describe(frame.right)}}
    result = decode_result(payload)
    arrays = {}
    if result.inlier_mask is not None:
        arrays["inlier_mask"] = describe(result.inlier_mask) | {"true": int(result.inlier_mask.sum())}
    if result.depth is not None:
        arrays["depth"] = describe(result.depth)
    return {"kind": "result", "size": len(payload), "header": result.header.model_dump(mode="json"), "arrays": arrays}


def main() -> None:
    for name, payload in vectors().items():
        (HERE / f"{name}.bin").write_bytes(payload)
        (HERE / f"{name}.json").write_text(json.dumps(expectation(name, payload), indent=2, sort_keys=True) + "\n")
        print(f"wrote {name}.bin ({len(payload)} bytes) and {name}.json")


if __name__ == "__main__":
    main()
