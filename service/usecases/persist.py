"""Writing a scan's results: one short transaction that runs the recording, tracking and alerting steps.

The transaction holds the plant's row lock (``SELECT ... FOR UPDATE`` on PostgreSQL; SQLite serialises
writers), so two workers finishing the same scan, or two scans of one plant, cannot interleave. The
webhook jobs of the alerts it opens go into the caller's :class:`~service.usecases.jobs.JobBuffer`, which
the caller sends once this function has returned (the transaction is committed by then).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from service.core.alerts import AlertRules
from service.core.types import PIPELINE_VERSION, ScanMeasurement
from service.db.models import Farm, Scan
from service.db.repositories import plants as plants_repo
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope
from service.usecases import alerting, recording, tracking
from service.usecases.alerting import Sightline
from service.usecases.jobs import JobBuffer
from service.usecases.recording import StoredFile


def persist_results(
    url: str,
    scan_id: str,
    result: ScanMeasurement,
    *,
    detector_info: dict[str, Any],
    labels_key: str,
    labels_sha: str,
    labels_size: int,
    timer: Any,
    jobs: JobBuffer,
    sightline: Sightline | None = None,
    extra_files: Sequence[StoredFile] = (),
) -> str:
    """Write one scan's results in one transaction: observations, tracks, models, alerts, webhook deliveries
    (their jobs into ``jobs``). Returns 'done', or 'missing' / 'skipped' when the scan is gone or a
    concurrent duplicate finished it first.

    ``sightline(places_mm)`` tells what the camera saw at given places of this scan (see
    :func:`service.core.visibility.line_of_sight`): a leaf track unseen here raises no
    ``leaf_disappeared`` where the camera sees a surface at the leaf's last place (the leaf, undetected),
    nor, unless the farm's rules say ``disappear_if_hidden``, where that place is hidden behind nearer
    leaves (then the alert says so). Without it the rule goes by the scan count alone. ``extra_files``:
    more of the pipeline's PNGs to attach (a labelled cloud's rendered ``view``)."""
    deliveries = JobBuffer()  # handed to ``jobs`` only once the transaction is committed
    with session_scope(url) as s:
        scan = s.get(Scan, scan_id)
        if scan is None:
            return "missing"
        plant = plants_repo.lock(s, scan.plant_id)
        s.refresh(scan)
        if scan.status == "done" and scan.pipeline_version == PIPELINE_VERSION:
            return "skipped"  # a concurrent duplicate of this task finished first
        farm = s.get(Farm, scan.farm_id)
        assert farm is not None
        rules = AlertRules.from_dict(farm.alert_rules or {})

        recording.clear_results(s, scan)
        # the scan's place in its plant's sequence (of visits, with visit_minutes): the tracker and the
        # leaf_disappeared rule both count from it
        scan_index = scans_repo.scan_index(s, plant.id, scan.captured_at, rules.visit_minutes)
        assignments, matched = tracking.track(s, plant, scan, result, scan_index)
        recording.record_observations(s, scan, result, assignments, matched)
        tracking.drop_empty_tracks(s, plant.id)
        tracking.refresh_models(s, {tid for tid, _ in assignments.values()})

        timer.start("alerts")
        drooped_leaves = {assignments[i][0] for i, a in matched.items() if a.drooped}
        new_alerts = alerting.evaluate(s, farm, plant, scan, rules, scan_index, assignments, sightline, drooped_leaves)
        alerting.queue_deliveries(s, farm.id, new_alerts, deliveries, rules)

        recording.record_files(scan, [("labels", labels_key, labels_sha, labels_size), *extra_files])
        timer.start("done")
        recording.mark_done(scan, result, detector_info=detector_info, stage_seconds=timer.seconds)
    jobs.extend(deliveries)
    return "done"
