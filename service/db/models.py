"""The data model. Every table that holds a farm's data carries ``farm_id`` for tenant isolation."""

from __future__ import annotations

from datetime import datetime
from typing import Any, get_args

from sqlalchemy import (
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.core.alerts import AlertKind
from service.db.base import Base, JSONType, UTCDateTime, new_id, utcnow

SCAN_STATUSES = ("queued", "processing", "done", "failed")
ALERT_STATUSES = ("open", "acknowledged", "resolved")
ALERT_KINDS = get_args(AlertKind)  # the core rules' kinds: one list
KEY_SCOPES = ("admin", "upload", "read")


def _id() -> Mapped[str]:
    return mapped_column(String(32), primary_key=True, default=new_id)


class Farm(Base):
    __tablename__ = "farms"
    id: Mapped[str] = _id()
    name: Mapped[str] = mapped_column(String(200))
    auto_create_plants: Mapped[bool] = mapped_column(Boolean, default=True, server_default=text("true"))
    alert_rules: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ApiKey(Base):
    __tablename__ = "api_keys"
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    prefix: Mapped[str] = mapped_column(String(16), index=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    scopes: Mapped[str] = mapped_column(String(64), default="admin")  # comma-separated KEY_SCOPES
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    last_used_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class Plant(Base):
    __tablename__ = "plants"
    __table_args__ = (UniqueConstraint("farm_id", "code"),)
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    code: Mapped[str] = mapped_column(String(100))
    cultivar: Mapped[str | None] = mapped_column(String(200), nullable=True)
    location: Mapped[str | None] = mapped_column(String(200), nullable=True)
    planted_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    next_leaf_number: Mapped[int] = mapped_column(Integer, default=1)


class Scan(Base):
    __tablename__ = "scans"
    __table_args__ = (
        Index("ix_scans_plant_captured", "plant_id", "captured_at"),
        Index("ix_scans_status_updated", "status", "updated_at"),
        UniqueConstraint("plant_id", "content_sha256"),
        UniqueConstraint("farm_id", "idempotency_key"),
    )
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    plant_id: Mapped[str] = mapped_column(ForeignKey("plants.id", ondelete="CASCADE"))
    captured_at: Mapped[datetime] = mapped_column(UTCDateTime)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    stage: Mapped[str] = mapped_column(String(32), default="queued")
    progress: Mapped[float] = mapped_column(Float, default=0.0)  # percent 0..100
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    content_sha256: Mapped[str] = mapped_column(String(64))
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    camera: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    units: Mapped[str] = mapped_column(String(4), default="mm")  # mm | m | auto (point tables: detected)
    # how to read an unorganized cloud: columns, label_property, label_from (None: the defaults)
    input_options: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    pipeline_version: Mapped[str | None] = mapped_column(String(32), nullable=True)
    detector: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    method: Mapped[str | None] = mapped_column(String(32), nullable=True)
    params: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    leaf_count: Mapped[int | None] = mapped_column(Integer, nullable=True)
    plant_height_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    stage_seconds: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # The lease of the worker processing the scan (service.usecases.leases): taken by a conditional UPDATE,
    # renewed by its heartbeat; a 'processing' scan whose lease expired (or has none) was abandoned.
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # The scan row is the outbox of its 'scans.process' message: when the sweeper last sent it, and how
    # many times since a worker last took it (the re-send interval doubles with each).
    last_sent_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    send_count: Mapped[int] = mapped_column(Integer, default=0, server_default=text("0"))

    files: Mapped[list[ScanFile]] = relationship(
        back_populates="scan", cascade="all, delete-orphan", lazy="selectin"
    )


class ScanFile(Base):
    __tablename__ = "scan_files"
    __table_args__ = (UniqueConstraint("scan_id", "kind"),)
    id: Mapped[str] = _id()
    scan_id: Mapped[str] = mapped_column(ForeignKey("scans.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(16))  # cloud | image | masks | depth | camera | overlay
    storage_key: Mapped[str] = mapped_column(String(300))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(Integer)
    content_type: Mapped[str] = mapped_column(String(100))
    scan: Mapped[Scan] = relationship(back_populates="files")


class Leaf(Base):
    """A leaf track: one physical leaf followed over the weeks."""

    __tablename__ = "leaves"
    __table_args__ = (
        UniqueConstraint("plant_id", "number"),
        Index("ix_leaves_plant_status", "plant_id", "status"),
    )
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    plant_id: Mapped[str] = mapped_column(ForeignKey("plants.id", ondelete="CASCADE"))
    number: Mapped[int] = mapped_column(Integer)  # L1, L2, ... per plant
    status: Mapped[str] = mapped_column(String(16), default="active")  # active | inactive | merged
    merged_into_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    first_seen_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    last_seen_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    last_seen_scan_index: Mapped[int] = mapped_column(Integer, default=0)
    # Tracking state (from the latest valid observation).
    centroid_mm: Mapped[list[float] | None] = mapped_column(JSONType, nullable=True)
    normal: Mapped[list[float] | None] = mapped_column(JSONType, nullable=True)
    axis: Mapped[list[float | None] | None] = mapped_column(JSONType, nullable=True)  # leaf long axis
    # Growth models cached per metric: {metric: {"key": <hash of the observations>, "model": {...}}}
    models: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    length_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    width_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class LeafObservation(Base):
    __tablename__ = "leaf_observations"
    __table_args__ = (
        UniqueConstraint("scan_id", "label"),
        Index("ix_leaf_obs_leaf_captured", "leaf_id", "captured_at"),
        Index("ix_leaf_obs_plant_captured", "plant_id", "captured_at"),
    )
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    plant_id: Mapped[str] = mapped_column(ForeignKey("plants.id", ondelete="CASCADE"))
    scan_id: Mapped[str] = mapped_column(ForeignKey("scans.id", ondelete="CASCADE"))
    leaf_id: Mapped[str | None] = mapped_column(ForeignKey("leaves.id", ondelete="SET NULL"), nullable=True)
    captured_at: Mapped[datetime] = mapped_column(UTCDateTime)
    label: Mapped[int] = mapped_column(Integer)
    length_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    width_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    surface_length_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    area_mm2: Mapped[float | None] = mapped_column(Float, nullable=True)
    projected_area_mm2: Mapped[float | None] = mapped_column(Float, nullable=True)
    length_sigma_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    width_sigma_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    centroid_mm: Mapped[list[float | None]] = mapped_column(JSONType)
    normal: Mapped[list[float | None] | None] = mapped_column(JSONType, nullable=True)
    axis: Mapped[list[float | None] | None] = mapped_column(JSONType, nullable=True)
    n_points: Mapped[int] = mapped_column(Integer, default=0)
    inlier_ratio: Mapped[float | None] = mapped_column(Float, nullable=True)
    rms_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    flags: Mapped[list[str]] = mapped_column(JSONType, default=list)
    match_confidence: Mapped[float | None] = mapped_column(Float, nullable=True)
    method: Mapped[str] = mapped_column(String(32))
    pipeline_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class PlantObservation(Base):
    __tablename__ = "plant_observations"
    __table_args__ = (Index("ix_plant_obs_plant_captured", "plant_id", "captured_at"),)
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    plant_id: Mapped[str] = mapped_column(ForeignKey("plants.id", ondelete="CASCADE"))
    scan_id: Mapped[str] = mapped_column(ForeignKey("scans.id", ondelete="CASCADE"), unique=True)
    captured_at: Mapped[datetime] = mapped_column(UTCDateTime)
    height_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    leaf_count: Mapped[int] = mapped_column(Integer, default=0)
    pipeline_version: Mapped[str] = mapped_column(String(32))


class LeafView(Base):
    """A leaf track the scan did not see because the camera could not: its predicted place outside the image,
    or behind a nearer surface (``service.core.visibility.view_status``). Not an observation: no size."""

    __tablename__ = "leaf_views"
    __table_args__ = (
        UniqueConstraint("scan_id", "leaf_id"),
        Index("ix_leaf_views_leaf_captured", "leaf_id", "captured_at"),
    )
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    plant_id: Mapped[str] = mapped_column(ForeignKey("plants.id", ondelete="CASCADE"))
    scan_id: Mapped[str] = mapped_column(ForeignKey("scans.id", ondelete="CASCADE"))
    leaf_id: Mapped[str] = mapped_column(ForeignKey("leaves.id", ondelete="CASCADE"))
    captured_at: Mapped[datetime] = mapped_column(UTCDateTime)
    view: Mapped[str] = mapped_column(String(16))  # out_of_view (outside the image) | hidden (behind a surface)


class Alert(Base):
    __tablename__ = "alerts"
    __table_args__ = (
        Index("ix_alerts_farm_status_created", "farm_id", "status", "created_at"),
        Index("ix_alerts_plant", "plant_id"),
        # No flicker: at most one open alert per leaf (or plant) and kind.
        Index(
            "uq_alerts_open_dedupe",
            "farm_id",
            "dedupe_key",
            unique=True,
            sqlite_where=text("status = 'open'"),
            postgresql_where=text("status = 'open'"),
        ),
    )
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"))
    plant_id: Mapped[str | None] = mapped_column(ForeignKey("plants.id", ondelete="CASCADE"), nullable=True)
    leaf_id: Mapped[str | None] = mapped_column(ForeignKey("leaves.id", ondelete="SET NULL"), nullable=True)
    scan_id: Mapped[str | None] = mapped_column(ForeignKey("scans.id", ondelete="SET NULL"), nullable=True)
    kind: Mapped[str] = mapped_column(String(32))
    dedupe_key: Mapped[str] = mapped_column(String(100))
    status: Mapped[str] = mapped_column(String(16), default="open")
    message: Mapped[str] = mapped_column(Text)
    evidence: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    acknowledged_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    resolved_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class Webhook(Base):
    __tablename__ = "webhooks"
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    url: Mapped[str] = mapped_column(String(2000))
    secret: Mapped[str] = mapped_column(String(128))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class WebhookDelivery(Base):
    __tablename__ = "webhook_deliveries"
    __table_args__ = (UniqueConstraint("webhook_id", "alert_id"),)
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    webhook_id: Mapped[str] = mapped_column(ForeignKey("webhooks.id", ondelete="CASCADE"), index=True)
    alert_id: Mapped[str] = mapped_column(ForeignKey("alerts.id", ondelete="CASCADE"))
    status: Mapped[str] = mapped_column(String(16), default="pending")  # pending | delivered | failed
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    last_status_code: Mapped[int | None] = mapped_column(Integer, nullable=True)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    delivered_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class ManualMeasurement(Base):
    """A caliper measurement by a person, for the accuracy report."""

    __tablename__ = "manual_measurements"
    id: Mapped[str] = _id()
    farm_id: Mapped[str] = mapped_column(ForeignKey("farms.id", ondelete="CASCADE"), index=True)
    leaf_id: Mapped[str] = mapped_column(ForeignKey("leaves.id", ondelete="CASCADE"), index=True)
    measured_at: Mapped[datetime] = mapped_column(UTCDateTime)
    length_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    width_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    note: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
