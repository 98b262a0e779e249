"""Settings of the streaming face: the embedded router, the worker and the vehicle-side SDK.

Built with ``egomotion.settings.load_settings(cls, config_file, **flags)``: defaults < config file <
``EGOMOTION_*`` environment < flags. docs/streaming.md lists every setting.
"""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field, field_validator, model_validator

from ..estimator_options import EstimatorFields, parse_size
from ..foxglove.address import parse_address
from ..protocol.keys import ID_PATTERN, is_valid_id
from . import ZenohSettings

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _foxglove_address(value: str | None) -> str | None:
    if value is not None:
        parse_address(value)  # checked here so the error names the setting, not when the server starts
    return value


# HOST:PORT of Foxglove's live WebSocket server (egomotion.foxglove.live), or None for none
FoxgloveAddress = Annotated[str | None, AfterValidator(_foxglove_address)]


class RouterSettings(ZenohSettings):
    """``egomotion router``: a zenoh router run from Python (the embedded default deployment)."""

    zenoh_mode: Literal["peer", "client", "router"] = Field(default="router", description="zenoh session mode")
    zenoh_listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT],
                                    description="endpoints the router listens on")


class StreamingZenohSettings(ZenohSettings):
    """Workers and vehicles join a router as zenoh clients by default (no listening sockets of their own)."""

    zenoh_mode: Literal["peer", "client", "router"] = Field(
        default="client", description="zenoh session mode (client: through the routers in zenoh_connect)")
    zenoh_connect: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT],
                                     description="router endpoints to connect to")
    zenoh_lease_ms: int = Field(default=3000, ge=500, le=600_000,
                                description="transport lease: a silent (partitioned) peer is declared dead after this")
    connect_wait_s: float = Field(default=0.0, ge=0.0, le=3600.0,
                                  description="keep retrying to reach the router this long at start (0: fail at once)")


class WorkerSettings(StreamingZenohSettings, EstimatorFields):
    """``egomotion worker``: which estimator to serve and how to treat slow or bad input.

    The estimator's fields (front end, size, RANSAC, device, threads) are ``EstimatorFields``, shared with
    ``EstimatorOptions``."""

    worker_id: str | None = Field(default=None, description="unique id (default: host-pid-random)")
    behind_policy: Literal["newest", "queue"] = Field(
        default="newest", description="newest: skip to the newest pending frame of a vehicle; queue: process in order")
    max_queue: int = Field(default=16, ge=1, le=10_000,
                           description="frames pending per vehicle before the oldest is skipped (either policy)")
    heartbeat_timeout_s: float = Field(default=15.0, ge=0.5, le=3600.0,
                                       description="the processing loop silent this long (a frame stuck in the "
                                                   "estimator): the worker withdraws its token, reports unhealthy "
                                                   "and `egomotion worker` exits with status 3")
    reorder_wait_ms: float = Field(default=50.0, ge=0.0, le=10_000.0,
                                   description="how long a frame that comes after a missing one waits for it "
                                               "(0: serve at once, the hole is a gap)")
    reorder_window: int = Field(default=64, ge=1, le=100_000,
                                description="sequence numbers remembered per vehicle to drop duplicates and tell a "
                                            "late frame from a restarted sequence")
    max_vehicles: int = Field(default=256, ge=1, le=100_000,
                              description="vehicles this worker serves (subscribers, inboxes, state) at most; the "
                                          "ones beyond are refused, named in the status, and not served")
    max_age_ms: float = Field(default=500.0, ge=0.0, le=3_600_000.0,
                              description="a frame that waited longer than this at the worker when its turn comes is "
                                          "answered stale, not estimated (bounds the answered frames' latency; "
                                          "0: never)")
    answer_refused: bool = Field(default=True, description="subscribe to the vehicles beyond max_vehicles too, only "
                                                           "to answer each of their frames refused")
    legacy_drop_status: bool = Field(default=False, description="answer stale, overloaded and refused frames as "
                                                                "skipped, for SDKs from before those statuses")
    batch_size: int = Field(default=1, ge=1, le=256,
                            description="learned front end: run one network forward for up to this many vehicles' "
                                        "frames (1: each frame alone)")
    batch_wait_ms: float = Field(default=5.0, ge=0.0, le=1000.0,
                                 description="how long a batch waits for more vehicles' frames once it has one")
    metrics_port: int | None = Field(default=None, ge=0, le=65535,
                                     description="serve Prometheus metrics (backlog, drop rate) on this port "
                                                 "(unset: off)")
    metrics_host: str = Field(default="0.0.0.0", description="address the metrics endpoint listens on")
    max_frame_bytes: int = Field(default=16 * 1024 * 1024, gt=0, description="larger frame messages are rejected")
    max_image_pixels: int = Field(default=4096 * 4096, gt=0, description="larger images are rejected")
    prepare_ahead: bool = Field(default=True, description="between frames, do the next step's per-frame work "
                                                        "(resize, SGBM disparity) on the last frame")
    send_mask: bool = Field(default=True, description="send the inlier mask with each result")
    send_valid_mask: bool = Field(default=False, description="also send the mask of the pixels the geometry judged "
                                                             "(clients from before this field reject such results)")
    send_depth: bool = Field(default=True, description="send the depth map with each result")
    depth_encoding: Literal["f16-zlib", "f32-zlib"] = Field(default="f16-zlib", description="depth map encoding")
    connect_wait_s: float = Field(default=30.0, ge=0.0, le=3600.0,
                                  description="keep retrying to reach the router this long at start")
    foxglove: FoxgloveAddress = Field(default=None, description="HOST:PORT: run Foxglove's live WebSocket server "
                                                                "there, each vehicle's channels under /VEHICLE")
    adapt_vehicles: bool = Field(default=False, description="learned front end: adapt each vehicle's model in the "
                                                            "background on its own recent frames, swapping the new "
                                                            "weights in only when they lower the photometric loss on "
                                                            "held-back frames (docs/streaming.md, \"Adaptation\")")
    adapt_frames: int = Field(default=48, ge=4, le=1000,
                              description="recent frames kept per vehicle for its adaptation; a round starts once "
                                          "this many new ones were estimated")
    adapt_held_back: int = Field(default=8, ge=1, le=500,
                                 description="the most recent pairs of those, never trained on: the swap is judged "
                                             "on them")
    adapt_steps: int = Field(default=200, ge=1, le=1_000_000, description="training steps of one round at most")
    adapt_minutes: float = Field(default=5.0, gt=0, le=1440.0, description="training time of one round at most")
    adapt_margin: float = Field(default=0.02, ge=0.0, lt=1.0,
                                description="swap only when the held-back photometric loss fell by this share of "
                                            "the old weights' at least")
    adapt_pose_check: bool = Field(default=True, description="swap only when the new weights' motions on the "
                                                             "held-back pairs also agree with the classical front "
                                                             "end's no worse than the old weights' do (a lower "
                                                             "photometric loss alone can come with worse poses)")
    adapt_probation: bool = Field(default=True, description="the round after a swap first judges the swapped-in "
                                                            "weights on its frames, which came after the swap: "
                                                            "motions further from the classical front end's than "
                                                            "the weights' before it roll the swap back")
    adapt_cpu_share: float = Field(default=0.5, gt=0.0, le=1.0,
                                   description="the background training runs this share of the wall time at most "
                                               "(after each step it rests in proportion), on one thread (torch's "
                                               "torch_threads)")
    adapt_dir: str | None = Field(default=None, description="folder for the adapted weights (unset: a temporary "
                                                            "folder, removed when the worker stops)")

    @model_validator(mode="after")
    def _adaptation_fits(self) -> "WorkerSettings":
        if self.adapt_vehicles and self.frontend != "learned":
            raise ValueError("adapt_vehicles adapts the learned front end's model: set frontend to learned")
        if self.adapt_held_back + 3 > self.adapt_frames:
            raise ValueError(f"adapt_frames ({self.adapt_frames}) must leave a pair to train on besides the "
                             f"adapt_held_back pairs: at least adapt_held_back + 3 ({self.adapt_held_back + 3})")
        return self

    @field_validator("worker_id")
    @classmethod
    def _valid_id(cls, value: str | None) -> str | None:
        if value is not None and not is_valid_id(value):
            raise ValueError("use 1-64 characters of A-Z a-z 0-9 _ . - starting with a letter or digit")
        return value


class StreamSettings(StreamingZenohSettings):
    """The vehicle-side SDK and ``egomotion stream``."""

    vehicle_id: str = Field(default="vehicle-1", pattern=ID_PATTERN, description="this vehicle's id")
    image_encoding: Literal["png", "jpeg", "raw"] = Field(default="png", description="image encoding of frames")
    jpeg_quality: int = Field(default=95, ge=1, le=100, description="JPEG quality when image_encoding is jpeg")
    send_size: str | None = Field(default=None, description="resize on the vehicle before sending, e.g. 448x128")
    result_timeout_s: float = Field(default=10.0, gt=0, description="how long to wait for a frame's result")
    worker_wait_s: float = Field(default=10.0, ge=0, description="how long to wait for a worker to serve the vehicle")
    foxglove: FoxgloveAddress = Field(default=None, description="HOST:PORT: run Foxglove's live WebSocket server "
                                                                "there with the vehicle's results (egomotion stream)")

    @field_validator("send_size")
    @classmethod
    def _valid_send_size(cls, value: str | None) -> str | None:
        parse_size(value)  # checked here so the error names the setting, not at the first frame
        return value
