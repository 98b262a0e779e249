"""Wire protocol v1 of the streaming face: key expressions, messages, codecs (docs/protocol.md).

Implemented once here and imported by the worker, the streaming SDK and the service. The batch service's HTTP
models are ``egomotion.protocol.jobs`` (not re-exported here).
"""
from __future__ import annotations

from . import codecs, keys
from .envelope import MAGIC, VERSION
from .errors import ERROR_CODES, ProtocolError
from .messages import (
    DROP_STATUSES,
    Adaptation,
    ArrayInfo,
    CameraModel,
    EncodedDepth,
    Frame,
    FrameHeader,
    FrameLimits,
    ImageInfo,
    ProbationReport,
    RefinedPose,
    ResultHeader,
    ResultMessage,
    decode_frame,
    decode_frame_header,
    decode_result,
    encode_depth_blob,
    encode_frame,
    encode_result,
    pose_list,
)

PROTOCOL_VERSION = VERSION

__all__ = [
    "Adaptation", "ArrayInfo", "CameraModel", "DROP_STATUSES", "ERROR_CODES", "EncodedDepth", "Frame", "FrameHeader", "FrameLimits",
    "ImageInfo", "MAGIC",
    "PROTOCOL_VERSION", "ProbationReport", "ProtocolError", "RefinedPose", "ResultHeader", "ResultMessage", "VERSION", "codecs", "decode_frame",
    "decode_frame_header", "decode_result", "encode_depth_blob", "encode_frame", "encode_result", "keys", "pose_list",
]
