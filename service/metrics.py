"""Pipeline metrics (Prometheus), shared by the workers, the in-process pool and ``/metrics``."""

from __future__ import annotations

import logging
import math

from prometheus_client import Counter, Histogram

log = logging.getLogger("leafgrow.metrics")
_SCAN_STATUSES = ("done", "failed")

SCANS_PROCESSED = Counter(
    "leafgrow_scans_processed", "scans finished by the pipeline, by final status", ("status",)
)
SCANS_FAILED = Counter("leafgrow_scans_failed", "scans the pipeline marked failed")
STAGE_SECONDS = Histogram(
    "leafgrow_scan_stage_duration_seconds",
    "time spent in each pipeline stage",
    ("stage",),
    buckets=(0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0),
)


def observe_scan(status: str, stage_seconds: dict[str, float] | None) -> None:
    """Record one finished scan: ``status`` 'done' or 'failed'; ``stage_seconds`` {stage: seconds}.

    Never raises (metrics must not break the pipeline); non-finite or negative durations are skipped,
    stage names are cut to 32 characters to bound the label set.
    """
    try:
        st = status if status in _SCAN_STATUSES else "other"
        SCANS_PROCESSED.labels(status=st).inc()
        if st == "failed":
            SCANS_FAILED.inc()
        for stage, seconds in (stage_seconds or {}).items():
            try:
                v = float(seconds)
            except (TypeError, ValueError):
                continue
            if math.isfinite(v) and v >= 0:
                STAGE_SECONDS.labels(stage=str(stage)[:32]).observe(v)
    except Exception:  # noqa: BLE001
        log.exception("observe_scan failed")


