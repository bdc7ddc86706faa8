"""Response and request bodies (pydantic). Units are in the field names."""

from __future__ import annotations

import dataclasses
from datetime import datetime
from typing import Annotated, Any, Literal
from urllib.parse import urlparse

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    create_model,
    field_validator,
)

from service.core.alerts import AlertRules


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


# --- dates as the growth and alert routes write them --------------------------------------------------

IsoDateTime = Annotated[str, Field(json_schema_extra={"format": "date-time"},
                                   description="ISO 8601 with its UTC offset (datetime.isoformat)")]  # fmt: skip


# --- leaves and growth -------------------------------------------------------------------------------

Metric = Literal["length_mm", "width_mm", "area_mm2", "surface_length_mm"]


class LeafObservationOut(BaseModel):
    """One observation of a leaf track (the growth report, a leaf's page)."""

    observation_id: str
    scan_id: str
    captured_at: IsoDateTime
    length_mm: float | None
    width_mm: float | None
    surface_length_mm: float | None
    area_mm2: float | None
    projected_area_mm2: float | None
    length_sigma_mm: float | None
    width_sigma_mm: float | None
    centroid_mm: list[float | None] | None
    flags: list[str]
    match_confidence: float | None
    method: str
    pipeline_version: str


class RelinkedObservation(LeafObservationOut):
    leaf_id: str = Field(description="the leaf the observation now belongs to")


class GrowthModelOut(BaseModel):
    """A leaf's logistic growth model. ``ok`` false: not fitted, ``reason`` says why (the size fields are then
    absent). Keys that are absent are not sent (routes carrying it drop unset fields)."""

    model_config = ConfigDict(extra="allow")
    model: str = "logistic"
    ok: bool
    reason: str | None = None
    n: int | None = Field(None, description="observations fitted")
    final_size: float | None = None
    rate_per_day: float | None = None
    inflection_day: float | None = Field(None, description="days after the first fitted observation")
    inflection_date: IsoDateTime | None = None
    rmse: float | None = None
    weekly_growth_rate: float | None = Field(None, description="metric units per week, over the fitted data")
    metric: str | None = None


class LeafAlertRef(BaseModel):
    id: str
    kind: str
    status: str
    scan_id: str | None
    created_at: IsoDateTime


class LeafViewOut(BaseModel):
    """A scan that could not see the leaf: ``out_of_view`` (its predicted place outside the image) or
    ``hidden`` (behind a nearer surface). No size was measured; no shrink or disappearance was judged."""

    scan_id: str
    captured_at: IsoDateTime
    view: Literal["out_of_view", "hidden"]


class GrowthLeaf(BaseModel):
    leaf_id: str
    number: int | None
    name: str | None = Field(description="L<number>")
    status: str
    observations: list[LeafObservationOut]
    model: GrowthModelOut
    alerts: list[LeafAlertRef]
    out_of_view: list[LeafViewOut] = Field(default_factory=list, description="scans that could not see the leaf")


class HeightPoint(BaseModel):
    scan_id: str
    captured_at: IsoDateTime
    height_mm: float | None
    leaf_count: int


class GrowthReport(BaseModel):
    """Growth curves of a plant: every leaf's observations, model and alerts, and the plant's heights."""

    plant_id: str
    plant_code: str
    metric: Metric
    leaves: list[GrowthLeaf]
    height: list[HeightPoint]
    height_weekly_growth_rate_mm: float | None


class LeafSummary(BaseModel):
    """A leaf track with its latest observation."""

    leaf_id: str
    plant_id: str
    number: int
    name: str = Field(description="L<number>")
    status: str = Field(description="active, inactive or merged")
    merged_into_id: str | None
    first_seen_at: IsoDateTime | None
    last_seen_at: IsoDateTime | None
    observation_count: int
    latest: LeafObservationOut | None


class LeafList(BaseModel):
    items: list[LeafSummary]


class ManualOut(BaseModel):
    id: str
    measured_at: IsoDateTime
    length_mm: float | None
    width_mm: float | None
    note: str | None


class ManualCreated(ManualOut):
    leaf_id: str


class LeafDetail(LeafSummary):
    """A leaf track with all its observations, its length growth model and its caliper measurements."""

    observations: list[LeafObservationOut]
    model: GrowthModelOut
    manual: list[ManualOut]
    out_of_view: list[LeafViewOut] = Field(default_factory=list, description="scans that could not see the leaf")


class SplitOut(BaseModel):
    leaf: LeafSummary = Field(description="the leaf that keeps the earlier observations")
    new_leaf: LeafSummary = Field(description="the new leaf with the observations from the cut on")


class AccuracyMetric(BaseModel):
    n: int = Field(description="manual values paired with an observation within 3 days")
    error_percent: float | None
    rmse_mm: float | None
    r2: float | None = Field(description="with at least 2 pairs")


class AccuracyReport(BaseModel):
    """The service against caliper measurements (the paper's Table 3)."""

    plant_id: str | None
    length_mm: AccuracyMetric
    width_mm: AccuracyMetric


class MergeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    into: str = Field(description="the leaf that keeps the observations")


class SplitIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    from_captured_at: datetime = Field(description="observations captured at or after this go to a new leaf")


class RelinkIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    leaf_id: str | None = Field(None, description="target leaf; null starts a new leaf")


class ManualIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"anyOf": [
            {"required": ["length_mm"], "properties": {"length_mm": {"type": "number"}}},
            {"required": ["width_mm"], "properties": {"width_mm": {"type": "number"}}},
        ]},
    )  # fmt: skip
    measured_at: datetime | None = None
    length_mm: float | None = Field(None, gt=0, lt=5000)
    width_mm: float | None = Field(None, gt=0, lt=5000)
    note: str | None = Field(None, max_length=2000)


# --- alerts ------------------------------------------------------------------------------------------


class AlertOut(BaseModel):
    id: str
    kind: str
    plant_id: str | None
    leaf_id: str | None
    scan_id: str | None
    status: str = Field(description="open, acknowledged or resolved")
    severity: Literal["suspected", "confirmed"] | None = Field(
        None, description="leaf_shrink: suspected (a first significant drop) or confirmed (the width or area "
        "corroborates, or the next scan stays low; upgraded in place); null for the other kinds")
    message: str
    evidence: dict[str, Any] = Field(description="the values the rule judged (kind-specific)")
    created_at: IsoDateTime
    acknowledged_at: IsoDateTime | None
    resolved_at: IsoDateTime | None


class AlertList(BaseModel):
    items: list[AlertOut]


def _rules_model(name: str, *, request: bool) -> type[BaseModel]:
    """A model with AlertRules' fields: for a request all optional (missing ones take the defaults) and
    strict (JSON true/false is not a number here, nor 1 a boolean: lax pydantic would take both); for a
    response all present."""
    strict: dict[Any, Any] = {"float": StrictFloat | StrictInt, "int": StrictInt, "bool": StrictBool,
                              "str": StrictStr, float: StrictFloat | StrictInt, int: StrictInt,
                              bool: StrictBool, str: StrictStr}  # JSON integers are fine for float fields
    plain: dict[Any, Any] = {"float": float, "int": int, "bool": bool, "str": str, float: float, int: int,
                             bool: bool, str: str}
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(AlertRules):
        if request:
            fields[f.name] = (strict[f.type] | None, None)
        else:
            fields[f.name] = (plain[f.type], ...)
    config = ConfigDict(extra="forbid") if request else ConfigDict()
    return create_model(name, __config__=config, **fields)


AlertRulesIn = _rules_model("AlertRulesIn", request=True)
AlertRulesOut = _rules_model("AlertRulesOut", request=False)


# --- webhooks ----------------------------------------------------------------------------------------


class WebhookIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    url: str = Field(max_length=2000, pattern=r"^https?://[^\s/?#]+[^\s]*$", json_schema_extra={"format": "uri"})

    @field_validator("url")
    @classmethod
    def _http(cls, v: str) -> str:
        u = urlparse(v)
        if u.scheme not in ("http", "https") or not u.netloc:
            raise ValueError("must be an http(s) URL")
        return v


class WebhookOut(BaseModel):
    id: str
    url: str
    active: bool
    created_at: IsoDateTime


class WebhookCreated(WebhookOut):
    secret: str = Field(description="the HMAC secret for X-Leafgrow-Signature; shown once, at creation")


class WebhookList(BaseModel):
    items: list[WebhookOut]


class DeliveryOut(BaseModel):
    id: str
    alert_id: str
    status: str = Field(description="pending, delivered or failed")
    attempts: int
    last_status_code: int | None
    last_error: str | None
    created_at: IsoDateTime
    delivered_at: IsoDateTime | None


class DeliveryList(BaseModel):
    items: list[DeliveryOut]


# --- health ------------------------------------------------------------------------------------------


class HealthOut(BaseModel):
    status: str


class ReadyOut(BaseModel):
    status: str = Field(description="ok, or unavailable (503)")
    checks: dict[str, str] = Field(description="database, storage, broker: ok, in-process or error: <type>")
