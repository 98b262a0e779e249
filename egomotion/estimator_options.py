"""``EstimatorOptions``: what an Estimator is made of, and THE one recipe that builds it.

Every face builds its Estimator here: the CLI (``EstimatorOptions.from_args``), the zenoh worker (from its
``WorkerSettings``), the batch service (from a job's ``JobOptions``), its Ray actors (from ``model_dump()``),
the report and the benchmarks. The model is plain JSON (``model_dump()`` / ``model_validate``), so it travels
to other processes as it is.

This module imports only pydantic: torch and the front ends are imported by the validators and ``build()``.
"""
from __future__ import annotations

import re
import sys
from typing import TYPE_CHECKING, Any, Callable, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

if TYPE_CHECKING:
    from .estimator import Estimator

MAX_SIZE_SIDE = 4096  # 4K frames; a typo like 99999x99999 would otherwise allocate tens of GB before failing


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``"448x128"`` -> (448, 128); ``"native"`` or ``None`` -> ``None`` (keep the camera's size)."""
    if text is None or text == "native":
        return None
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must be WIDTHxHEIGHT (e.g. 448x128) or 'native', got {text!r}") from None
    if width < 32 or height < 32:
        raise ValueError(f"size {width}x{height} is too small (at least 32x32)")
    if max(width, height) > MAX_SIZE_SIDE:
        raise ValueError(f"size {width}x{height} is too large (at most {MAX_SIZE_SIDE} pixels on a side)")
    return (width, height)


DEVICE_PATTERN = re.compile(r"^(cpu|auto|cuda(:[0-9]+)?)$")
DEVICE_HELP = "cpu (onnxruntime), cuda, cuda:N (torch on that GPU) or auto (cuda if available, else cpu)"


def validation_message(exc: ValidationError, label: Callable[[str], str] = str) -> str:
    """Pydantic's errors as one line, each option named by ``label(field)`` (a flag, a setting)."""
    problems = []
    for err in exc.errors():
        message = err["msg"].removeprefix("Value error, ")
        # a check across options (no location) names its option in the message itself
        problems.append(f"{label(str(err['loc'][0]))}: {message}" if err["loc"] else message)
    return "; ".join(problems)


class EstimatorOptionsError(ValueError):
    """Options that do not describe an Estimator that can be built here; the message names the option."""


def check_device(value: str) -> str:
    """``value`` if it is a device name ``EstimatorOptions`` accepts (availability is checked by ``build()``)."""
    if not isinstance(value, str) or not DEVICE_PATTERN.match(value):
        raise ValueError(f"device must be {DEVICE_HELP}, got {value!r}")
    return value


class StageThreads(BaseModel):
    """How many threads torch, OpenCV and BLAS may use: set by ``EstimatorOptions.build()`` (process-wide).

    One each by default: a sequence runs decoding, the front end and the geometry on three threads at once
    (``egomotion.pipeline.estimate_sequence``), and on 2 cores single-threaded stages measured fastest (448x128:
    33-36 against 22-25 frames/s with 2 threads each; docs/benchmarks.md); in the worker, torch's and numpy's
    OpenBLAS threads otherwise kept spinning after each op on the core the zenoh and codec threads need (numpy's
    BLAS at native size: CPU a frame 260-292 -> 191-201 ms, ``benchmarks.odometry --blas-threads``). ``WorkerSettings``
    has them too (through ``EstimatorFields``).
    """

    torch_threads: int | None = Field(default=1, ge=1,
                                      description="torch intra-op threads, set when building (None: torch's default)")
    opencv_threads: int | None = Field(default=1, ge=0,
                                       description="OpenCV threads, set when building (None: OpenCV's default)")
    blas_threads: int | None = Field(default=1, ge=1,
                                     description="BLAS (OpenBLAS/MKL) threads, set when building (None: the library's default)")


class EstimationFields(BaseModel):
    """How to estimate: the front end, the processing size, RANSAC and the refinement. Every bound of these options
    is declared here once; a batch job's options (``egomotion.protocol.jobs.JobOptions``), the worker's settings
    and the CLI flags (``egomotion.cli.options``) are made from these fields."""

    frontend: Literal["classical", "learned"] = Field(default="classical", description="front end")
    checkpoint: str | None = Field(default=None, description="learned front end weights (file path; none: the model "
                                                             "shipped in the package)")
    size: str = Field(default="448x128", description=f"processing size WIDTHxHEIGHT (32 to {MAX_SIZE_SIDE} pixels a "
                                                     f"side) or 'native'")
    linear_only: bool = Field(default=False, description="the paper's first-order motion field only (no exact SE(3) "
                                                        "refinement; every pair on its own, without the motion prior)")
    motion_prior: bool = Field(default=True, description="guide each pair's flow by the previous pair's motion "
                                                         "(off: every pair on its own)")
    window: int = Field(default=0, ge=0, le=16, description="windowed refinement: refine each pair's pose with the "
                                                            "pairs after it over the dense inliers' tracks, this "
                                                            "many pairs together (0: off)")
    # bounded: the hypotheses are drawn and solved in one batch, so a huge count is a memory bomb, not more accuracy
    hypotheses: int = Field(default=100, ge=1, le=10_000, description="RANSAC hypotheses")
    threshold: float = Field(default=1.0, gt=0, le=1000, description="RANSAC inlier threshold (px)")
    seed: int | None = Field(default=0, ge=0, le=2**31 - 1, description="RANSAC seed (None: nondeterministic)")

    @field_validator("size")
    @classmethod
    def _valid_size(cls, value: str) -> str:
        parse_size(value)  # ValueError with the rule that was broken
        return value


class DeviceField(BaseModel):
    """Where the learned front end runs: one declaration for the Estimator, the worker's and the service's
    settings (one config file, or ``EGOMOTION_DEVICE``, serves them all)."""

    device: str = Field(default="cpu", description=f"where the learned front end runs: {DEVICE_HELP}")

    @field_validator("device")
    @classmethod
    def _valid_device(cls, value: str) -> str:
        return check_device(value)  # availability is checked by build() (and by the service at start)


class RuntimeFields(StageThreads, DeviceField):
    """Where an Estimator runs: the device of the learned front end and the threads of each stage (chosen by whoever
    runs it: the CLI's user, the worker's settings, the service's settings; never by a batch job)."""


class EstimatorFields(EstimationFields, RuntimeFields):
    """The fields an Estimator is made of, checked one by one: ``EstimatorOptions`` and the worker's settings
    (``egomotion.settings.streaming.WorkerSettings``, which adds environment variables and a config file) both
    have them, from this one definition."""


class EstimatorOptions(EstimatorFields):
    """Front end, processing size, RANSAC and refinement settings, and where the networks run."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="after")
    def _learned_has_a_model(self) -> "EstimatorOptions":
        if self.frontend == "learned" and not self.checkpoint:
            from .models.default_model import DEFAULT_MODEL_PATH

            if not DEFAULT_MODEL_PATH.is_file():
                raise ValueError(f"checkpoint: none named, and this installation has no default model "
                                 f"({DEFAULT_MODEL_PATH} is missing)")
        return self

    @classmethod
    def from_args(cls, args: Any) -> "EstimatorOptions":
        """The options of an argparse namespace (``egomotion.cli.run.add_estimator_options``'s flags); an
        attribute the namespace lacks keeps its default. Raises ``EstimatorOptionsError`` naming the flag."""
        return cls._checked(args, lambda name: f"--{name.replace('_', '-')}")

    @classmethod
    def from_fields(cls, values: Any) -> "EstimatorOptions":
        """The options of a mapping or of any object with these attributes (``WorkerSettings``, a ``model_dump()``);
        other keys are ignored, missing ones keep their defaults. Raises ``EstimatorOptionsError`` naming the field."""
        if isinstance(values, dict):
            values = {name: value for name, value in values.items() if name in cls.model_fields}
        return cls._checked(values, str)

    @classmethod
    def _checked(cls, values: Any, label: Callable[[str], str]) -> "EstimatorOptions":
        try:
            return cls.model_validate(values, from_attributes=not isinstance(values, dict))
        except ValidationError as exc:
            raise EstimatorOptionsError(validation_message(exc, label)) from None

    def resolved_device(self) -> str:
        """The device to run on: ``auto`` resolved, CUDA availability checked (``EstimatorOptionsError``)."""
        if self.device == "cpu":
            return "cpu"  # nothing to check, and no reason to import torch
        import torch

        if self.device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        if self.device.startswith("cuda"):
            where = "setting device (--device, EGOMOTION_DEVICE)"
            if not torch.cuda.is_available():
                build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
                raise EstimatorOptionsError(f"{where} is {self.device!r}, but CUDA is not available here "
                                            f"(torch {torch.__version__}, {build}); use cpu or auto")
            index = int(self.device.partition(":")[2] or 0)
            if index >= torch.cuda.device_count():
                raise EstimatorOptionsError(f"{where} is {self.device!r}, but only {torch.cuda.device_count()} "
                                            f"CUDA device(s) are visible")
        return self.device

    def frontend_options(self, device: str) -> dict:
        """Keyword options of ``make_frontend`` for ``device`` (a resolved device)."""
        if self.frontend != "learned":
            return {}  # the classical front end is OpenCV on the CPU
        if device.startswith("cuda"):
            return {"runtime": "torch", "device": device}  # onnxruntime here is CPU-only
        return {"runtime": "onnx"}

    @property
    def uses_motion_prior(self) -> bool:
        """What ``build().uses_motion_prior`` will say, without building: both front ends take the prior, unless it
        is off or ``linear_only`` (tests/odometry/test_motion_prior.py checks the two agree)."""
        return self.motion_prior and not self.linear_only

    def build(self) -> "Estimator":
        """The Estimator these options describe."""
        from .estimator import Estimator, EstimatorConfig
        from .frontends import make_frontend
        from .geometry.ransac import RansacConfig

        device = self.resolved_device()
        # The classical estimator never imports torch (its start-up is the cost); set torch's threads where it runs.
        if self.torch_threads is not None and (self.frontend == "learned" or "torch" in sys.modules):
            import torch

            torch.set_num_threads(self.torch_threads)
        if self.opencv_threads is not None:
            import cv2

            cv2.setNumThreads(self.opencv_threads)
        if self.blas_threads is not None:
            from threadpoolctl import threadpool_limits

            threadpool_limits(limits=self.blas_threads, user_api="blas")
        config = EstimatorConfig(
            size=parse_size(self.size),
            ransac=RansacConfig(hypotheses=self.hypotheses, threshold_px=self.threshold, seed=self.seed),
            linear_only=self.linear_only,
            motion_prior=self.motion_prior,
            window=self.window,
        )
        frontend = make_frontend(self.frontend, checkpoint=self.checkpoint, **self.frontend_options(device))
        return Estimator(frontend, config)
