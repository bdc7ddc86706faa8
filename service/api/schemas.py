"""Response and request bodies (pydantic). Units are in the field names."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class PlantIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    code: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    cultivar: str | None = Field(None, max_length=200)
    location: str | None = Field(None, max_length=200)
    planted_at: datetime | None = None


class PlantOut(BaseModel):
    id: str
    code: str
    cultivar: str | None
    location: str | None
    planted_at: datetime | None
    created_at: datetime
    last_scan_at: datetime | None = None
    scan_count: int = 0
    leaf_count: int = 0
    open_alerts: int = 0
    overdue: bool = False


class PlantList(BaseModel):
    items: list[PlantOut]


class ScanAccepted(BaseModel):
    id: str
    status: str
    status_url: str


class ScanFileOut(BaseModel):
    kind: str
    sha256: str
    size_bytes: int
    content_type: str


class ScanOut(BaseModel):
    id: str
    plant_id: str
    plant_code: str | None = None
    captured_at: datetime
    status: str
    stage: str
    progress: float
    error: str | None
    leaf_count: int | None
    plant_height_mm: float | None
    pipeline_version: str | None
    method: str | None
    detector: dict[str, Any] | None
    params: dict[str, Any] | None
    stage_seconds: dict[str, Any] | None
    attempts: int
    flags: list[str] = Field(default_factory=list, description="scan-level notes, e.g. no_colour (no leaves "
                             "detected: the scan has no colour; leaves need masks or labels)")
    units: str | None = Field(None, description="units of the uploaded cloud: mm, m, or auto (detected)")
    input_options: dict[str, Any] | None = Field(None, description="columns / label_property / label_from")
    files: list[ScanFileOut]
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None


class ScanList(BaseModel):
    items: list[ScanOut]


class ObservationOut(BaseModel):
    id: str
    scan_id: str
    leaf_id: str | None
    leaf_number: int | None = None
    label: int
    captured_at: datetime
    length_mm: float | None
    width_mm: float | None
    surface_length_mm: float | None
    area_mm2: float | None
    projected_area_mm2: float | None
    length_sigma_mm: float | None
    width_sigma_mm: float | None
    centroid_mm: list[float | None]
    normal: list[float | None] | None
    n_points: int
    inlier_ratio: float | None
    rms_mm: float | None
    flags: list[str]
    match_confidence: float | None
    method: str
    pipeline_version: str


class ObservationList(BaseModel):
    items: list[ObservationOut]
