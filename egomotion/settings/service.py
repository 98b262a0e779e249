"""Settings of the batch service (``egomotion serve``, ``python -m service``).

Every field reads ``EGOMOTION_<NAME>`` (e.g. ``EGOMOTION_API_KEYS=key1,key2``); the database URL also reads
plain ``DATABASE_URL``. See ``docs/service.md``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from ..estimator_options import DeviceField
from . import EgomotionSettings, split_list

MiB = 1024 * 1024


class ServiceSettings(EgomotionSettings, DeviceField):
    """API keys, storage, upload limits and the executor of the batch service; ``device`` (``DeviceField``) is
    where every job's learned front end runs."""

    model_config = SettingsConfigDict(env_prefix="EGOMOTION_", extra="forbid", validate_default=True,
                                      populate_by_name=True)

    host: str = Field(default="127.0.0.1", description="address the HTTP API binds to")
    port: int = Field(default=8000, ge=0, le=65535, description="HTTP port (0 = any free port)")

    api_keys: list[SecretStr] = Field(
        default_factory=list, description="bearer keys of ordinary users (comma-separated in the environment)")
    admin_api_keys: list[SecretStr] = Field(
        default_factory=list, description="bearer keys that see and cancel every job")

    state_dir: Path = Field(default=Path("service-data"),
                            description="where the default SQLite database and results live")
    database_url: str | None = Field(
        default=None, validation_alias=AliasChoices("database_url", "EGOMOTION_DATABASE_URL", "DATABASE_URL"),
        description="SQLAlchemy URL; default sqlite:///STATE_DIR/jobs.sqlite3 (postgresql+psycopg://... works too)")
    results_dir: Path | None = Field(default=None, description="job inputs and results; default STATE_DIR/jobs")
    data_root: Path | None = Field(default=None,
                                   description="server-side datasets a job may name by path (None: path jobs refused)")
    models_dir: Path | None = Field(default=None, description="where job checkpoints are looked up by name")

    max_upload_bytes: int = Field(default=512 * MiB, gt=0, description="largest accepted request body")
    request_read_timeout_s: float = Field(default=30.0, gt=0,
                                          description="a request body that sends nothing for this long is "
                                                      "answered 408 and its connection closed")
    max_extracted_bytes: int = Field(default=2048 * MiB, gt=0, description="largest total size an archive may expand to")
    max_archive_members: int = Field(default=20000, gt=0, description="most entries an archive may have")
    max_compression_ratio: float = Field(default=200.0, gt=1, description="largest expansion: of one zip member, of a whole tar archive")

    executor: Literal["local", "ray"] = Field(default="local", description="where jobs run")
    ray_address: str | None = Field(default=None, description="Ray cluster address; None starts a local Ray")
    ray_actors: int = Field(default=2, ge=1, le=1024, description="Ray actors (Estimators) per job")
    ray_chunk_frames: int = Field(default=40, ge=3, description="frames per Ray chunk")
    ray_overlap_frames: int = Field(default=2, ge=1, description="frames two neighbouring chunks share")
    concurrency: int = Field(default=1, ge=1, le=64, description="jobs running at once")
    max_queued: int = Field(default=1000, ge=1, description="queued jobs beyond which submissions get 503")
    max_active_per_user: int = Field(default=100, ge=1,
                                     description="jobs one principal may have queued or running at once "
                                                 "(429 past it); jobs are claimed in fair share between users")
    job_lease_s: float = Field(default=60.0, gt=0,
                               description="a running job whose heartbeat is older than this is taken over")
    max_frame_pixels: int = Field(default=4096 * 4096, ge=256,
                                  description="largest input frame (width x height, read from the image header "
                                              "before decoding): a larger one is refused at submission, or fails "
                                              "its job when met later")
    job_timeout_s: float | None = Field(default=3600.0, gt=0,
                                        description="a job attempt running longer is stopped and the job failed; "
                                                    "None: no limit")
    max_attempts: int = Field(default=3, ge=1, le=100,
                              description="a job interrupted this many times (its process died, the server "
                                          "stopped) is failed instead of queued again")
    job_retention_s: float | None = Field(default=None, gt=0,
                                          description="delete a finished job (its record and its files) this long "
                                                      "after it finished; None keeps every job")

    metrics_public: bool = Field(default=False, description="serve /metrics without an API key")
    save_frames: bool = Field(default=True, description="keep every frame's inlier mask and depth for the API")
    session_ttl_s: float = Field(default=8 * 3600.0, gt=0, le=30 * 86400,
                                 description="a dashboard sign-in lasts this long (the session cookie's expiry)")
    session_cookie_secure: bool = Field(default=False,
                                        description="mark the dashboard's session cookie Secure (set it when the "
                                                    "service is reached over HTTPS)")

    @field_validator("api_keys", "admin_api_keys", mode="before")
    @classmethod
    def _comma_separated(cls, value: Any) -> Any:
        return split_list(value) if isinstance(value, str) else value  # "a,b" in a config file too

    @model_validator(mode="after")
    def _chunks_overlap(self) -> "ServiceSettings":
        if self.ray_overlap_frames >= self.ray_chunk_frames - 1:
            raise ValueError(f"ray_overlap_frames ({self.ray_overlap_frames}) must be smaller than "
                             f"ray_chunk_frames - 1 ({self.ray_chunk_frames - 1})")
        return self

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file in ``state_dir``."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.state_dir / 'jobs.sqlite3').resolve()}"

    @property
    def resolved_results_dir(self) -> Path:
        return (self.results_dir or self.state_dir / "jobs").resolve()

    def keys(self) -> dict[str, bool]:
        """Every accepted key -> whether it is an admin key."""
        keys = {k.get_secret_value(): False for k in self.api_keys}
        keys.update({k.get_secret_value(): True for k in self.admin_api_keys})
        return keys
