"""Settings, from ``LEAFGROW_*`` environment variables (pydantic-settings).

The embedded default needs nothing: SQLite and local file storage under ``./var`` and tasks run
in-process. Setting ``LEAFGROW_BROKER_URL`` (e.g. ``redis://localhost:6379/0``) switches to Celery workers.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LEAFGROW_", env_file=None, extra="ignore")

    data_dir: Path = Field(Path("var"), description="base folder for the embedded database and storage")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default sqlite:///<data_dir>/leafgrow.db")
    storage_dir: Path | None = Field(None, description="where uploaded scan files live; default <data_dir>/scans")
    storage_url: str | None = Field(
        None, description="s3://bucket/prefix to keep scan files in an S3-compatible bucket (endpoint, region "
        "and credentials from the AWS_* variables); storage_dir then only holds uploads being received and "
        "temporary downloads. Absent: local files under storage_dir")
    broker_url: str | None = Field(None, description="Celery broker (Redis); absent = tasks run in-process")
    inprocess_workers: int = Field(1, ge=1, le=16, description="background threads for in-process tasks")

    max_upload_mb: float = Field(200.0, gt=0, description="largest accepted file per upload field")
    max_json_bytes: int = Field(
        1024 * 1024, ge=1024, description="largest accepted request body on every route but the scan uploads "
        "(JSON); checked before the body is read, 413 over it")
    max_image_pixels: int = Field(
        16_000_000, ge=1, description="largest image grid of a scan (image, masks, depth, camera, organized "
        "cloud: W x H), refused at upload; a 1920 x 1200 camera has 2.3 M")
    max_cloud_points: int = Field(30_000_000, ge=1, description="largest point cloud accepted at upload")
    max_leaf_labels: int = Field(5000, ge=1, description="most distinct leaf labels in one labelled cloud")
    upload_rate_per_minute: int = Field(120, ge=1, description="uploads per API key per minute")
    rate_limit_url: str | None = Field(
        None, description="Redis holding the upload rate limit shared by all API processes; "
        "default: the broker when it is Redis, else counted in-process")
    detector: str = Field("classical", description="leaf detector: classical | maskrcnn")
    detector_weights: Path | None = Field(None, description="local Mask R-CNN checkpoint for detector=maskrcnn")
    detector_params: dict[str, Any] = Field(
        default_factory=dict,
        description="JSON object of ClassicalParams overrides for detector=classical, "
        'e.g. {"normal_jump_deg": 30, "free_tips": false}')
    method: str = Field("leafgrow", description="plane fitting method used by the pipeline")
    seed: int = Field(0, description="seed for every random choice of the pipeline")

    task_soft_time_limit_s: int = Field(540, ge=10)
    task_time_limit_s: int = Field(600, ge=10)
    visibility_timeout_s: int = Field(3600, ge=60)
    lease_s: int = Field(
        30, ge=5, le=600, description="a worker's lease on the scan it processes: renewed every lease_s / 3 "
        "while it computes; a scan whose lease ran out (its worker died) is re-sent by the sweeper")
    sweep_interval_s: float = Field(
        20.0, ge=1, le=300, description="how often every API and worker process runs the light sweeper "
        "(also once at start): expired leases and queued scans without a live message are re-sent")
    resend_after_s: int = Field(
        60, ge=5, description="a queued scan that no worker took this long after its last send is sent "
        "again (the interval doubles with each send, up to an hour)")
    lease_host: str | None = Field(
        None, description="this machine's name in lease owners (default: hostname and boot id); a process "
        "takes over at once the lease of a dead process of its own machine")
    max_lost_attempts: int = Field(
        2, ge=1, le=20, description="a scan whose worker died this many times while processing it (killed "
        "by the kernel or the memory ceiling, a crash, the hard time limit) is failed, not retried")
    worker_max_memory_mb: int = Field(
        4096, ge=0, description="memory ceiling of one task: the address-space limit of each worker child "
        "process and of the memory a scan is estimated to need before it is processed (refused over it); "
        "0: no ceiling")
    overdue_scan_days: int = Field(8, ge=1)

    webhook_allow_private: bool = Field(
        False, description="allow webhook URLs on loopback/private/link-local addresses (tests, lab set-ups)"
    )

    log_json: bool = Field(False, description="structured JSON logs")

    @field_validator("detector_params")
    @classmethod
    def _known_detector_params(cls, v: dict[str, Any]) -> dict[str, Any]:
        if v:  # checked when the settings load, so a typo stops the service at start, not each scan
            from service.core.detection.classical import ClassicalParams  # noqa: PLC0415

            ClassicalParams.from_overrides(v)
        return v

    @model_validator(mode="after")
    def _params_need_classical(self) -> Settings:
        if self.detector_params and self.detector.strip().lower() != "classical":
            raise ValueError("detector_params applies to detector=classical only")
        return self

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'leafgrow.db').resolve()}"

    @property
    def resolved_storage_dir(self) -> Path:
        return (self.storage_dir or (self.data_dir / "scans")).resolve()

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()


def reset_settings_cache() -> None:
    get_settings.cache_clear()
