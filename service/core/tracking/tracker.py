"""The tracker's entry points: match one scan's detections to the plant's tracks, then update the tracks."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from service.core.tracking.costs import cost_matrix, cost_terms, leaf_size
from service.core.tracking.droop import droop_moves, with_droop
from service.core.tracking.matching import ambiguous_pairs, local_motion, pair_refine, solve_assignment
from service.core.tracking.params import TrackingParams
from service.core.tracking.pose import apply_transform, estimate_rigid_transform
from service.core.tracking.types import Assignment, LeafDetection, TrackingResult, TrackState, Vec3, vec3

# recorded with stored tracking results so that they say which tracker made them; bumped on every
# change of behaviour or of what a result says
TRACKER_VERSION = "3.2"


def track_scan(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    params: TrackingParams | None = None,
) -> TrackingResult:
    """Match one scan's ``detections`` to the plant's ``tracks`` (see :mod:`service.core.tracking`).

    Returns assignments (one per locatable detection; ``track_id=None`` = start a new track), the
    estimated (4, 4) previous->current rigid transform and the ids of the tracks not seen.
    Unmeasured (``valid=False``) detections may continue a track but never start one.
    """
    p = params or TrackingParams()
    locatable = [d for d in detections if d.locatable]
    skipped = [d.index for d in detections if not d.locatable]
    T, n_in = _pose(tracks, locatable, p)
    terms = cost_terms(tracks, locatable, scan_index=scan_index, transform=T, params=p)
    m, n = terms[0].shape
    assignments: list[Assignment] = []
    matched: set[int] = set()
    carry: dict[str, Vec3] = {}
    if m:
        new_cost = np.full(m, p.matching.new_track_cost)
        C, r, c, via_droop = _match(tracks, locatable, terms, T, scan_index, new_cost, p)
        if p.matching.gap_carry_motion > 0 and n >= 2:
            carry = _carried(tracks, C, terms, r, c, p)
        assignments, matched, unplaced = _assignments(
            tracks, locatable, C, terms[3], r, c, new_cost, via_droop, p
        )
        skipped += unplaced
    unmatched = [t.track_id for j, t in enumerate(tracks) if j not in matched]
    return TrackingResult(
        assignments=sorted(assignments, key=lambda a: a.detection_index),
        transform=T,
        unmatched_tracks=unmatched,
        scan_index=int(scan_index),
        skipped_detections=sorted(skipped),
        n_transform_inliers=n_in,
        inactive_after_scans=p.inactive_after_scans,
        carried_mm=carry,
    )


def _pose(
    tracks: Sequence[TrackState], locatable: Sequence[LeafDetection], p: TrackingParams
) -> tuple[np.ndarray, int]:
    """The previous->current rigid transform (4, 4) and its number of inliers (identity, 0: none)."""
    if not (p.pose.estimate_transform and tracks and locatable):
        return np.eye(4), 0
    src = np.array([t.centroid_mm for t in tracks], dtype=float)
    dst = np.array([d.centroid_mm for d in locatable], dtype=float)
    ss = np.array([leaf_size(t.length_mm, t.width_mm) for t in tracks])
    dsz = np.array([leaf_size(d.length_mm, d.width_mm) if d.size_reliable else math.nan for d in locatable])
    return estimate_rigid_transform(src, dst, src_size=ss, dst_size=dsz, params=p)


def _match(
    tracks: Sequence[TrackState],
    locatable: Sequence[LeafDetection],
    terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    T: np.ndarray,
    scan_index: int,
    new_cost: np.ndarray,
    p: TrackingParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The passes of the assignment: first pass, local motion consensus, pairwise refinement, droop pass.
    Returns (final costs (M, N), rows, cols (cols >= N: a new track), (M, N) bool: the pairs whose cost
    came from the droop pass, or None)."""
    C = terms[0]
    n = C.shape[1]
    r, c = solve_assignment(C, new_cost)
    if p.local.local_motion and n >= 2:
        _, res, pos, _ = terms
        lengths = np.array([t.length_mm for t in tracks], dtype=float)
        for _ in range(p.local.local_iterations):
            sh, sup = local_motion(C, res, pos, lengths, r, c, params=p)
            C = cost_matrix(
                tracks, locatable, scan_index=scan_index, transform=T, params=p, shift=sh, support=sup
            )
            r, c = solve_assignment(C, new_cost)
    dc = np.array([d.centroid_mm for d in locatable], dtype=float)
    unrel = np.array([not d.size_reliable for d in locatable])
    if p.pair.pair_weight > 0 and n >= 2:
        tc = apply_transform(T, np.array([t.centroid_mm for t in tracks], dtype=float))
        r, c = pair_refine(C, tc, dc, r, c, p, unrel, new_cost)
    via_droop: np.ndarray | None = None
    if p.droop.droop_motion and n >= 2:
        moves, open_d = droop_moves(tracks, locatable, C, r, c, T, scan_index, p)
        if moves:
            C, moved_tc, via_droop = with_droop(C, tracks, locatable, moves, open_d, scan_index, T, p)
            r, c = solve_assignment(C, new_cost)
            if p.pair.pair_weight > 0:
                r, c = pair_refine(C, moved_tc, dc, r, c, p, unrel, new_cost)
    return C, r, c, via_droop


def _carried(
    tracks: Sequence[TrackState],
    C: np.ndarray,
    terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    r: np.ndarray,
    c: np.ndarray,
    p: TrackingParams,
) -> dict[str, Vec3]:
    """Unmatched track id -> (3,) mm: ``gap_carry_motion`` x its matched neighbours' unexplained motion."""
    n = C.shape[1]
    lengths = np.array([t.length_mm for t in tracks], dtype=float)
    sh, _ = local_motion(C, terms[1], terms[2], lengths, r, c, params=p)
    got = {int(j) for i, j in zip(r.tolist(), c.tolist(), strict=True) if j < n and np.isfinite(C[i, j])}
    return {
        tracks[j].track_id: vec3(p.matching.gap_carry_motion * sh[j])
        for j in range(n)
        if j not in got and np.isfinite(sh[j]).all()
    }


def _assignments(
    tracks: Sequence[TrackState],
    locatable: Sequence[LeafDetection],
    C: np.ndarray,
    geo: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    new_cost: np.ndarray,
    via_droop: np.ndarray | None,
    p: TrackingParams,
) -> tuple[list[Assignment], set[int], list[int]]:
    """(one Assignment per placed detection, the matched tracks' positions in ``tracks``, the indices
    of the unmeasured detections that matched nothing). A match's confidence is its likelihood share
    against every competing explanation of the same detection and track (other tracks, other
    detections, a new track); ``geo``: the costs without the size terms, for
    :func:`~service.core.tracking.matching.ambiguous_pairs`."""
    n = C.shape[1]
    L = np.where(np.isfinite(C), np.exp(-0.5 * np.minimum(C, 700.0)), 0.0)
    L_new_all = np.exp(-0.5 * new_cost)
    amb = ambiguous_pairs(geo, r, c, p)
    row_sum = L.sum(axis=1)
    col_sum = L.sum(axis=0)
    out: list[Assignment] = []
    matched: set[int] = set()
    unplaced: list[int] = []
    for i, j in zip(r.tolist(), c.tolist(), strict=True):
        det = locatable[i]
        if j < n and np.isfinite(C[i, j]):
            lij = float(L[i, j])
            denom = float(row_sum[i] + col_sum[j] - lij) + float(L_new_all[i])
            conf = lij / denom if denom > 0 else 0.0
            drooped = via_droop is not None and bool(via_droop[i, j])
            out.append(
                Assignment(det.index, tracks[j].track_id, float(conf), float(C[i, j]), drooped=drooped,
                           ambiguous=bool(amb[i, j]))
            )  # fmt: skip
            matched.add(j)
        elif det.valid:
            L_new = float(L_new_all[i])
            conf = L_new / (L_new + float(row_sum[i])) if L_new > 0 else 0.0
            out.append(Assignment(det.index, None, float(conf), float(new_cost[i])))
        else:
            unplaced.append(det.index)
    return out, matched, unplaced


def updated_tracks(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    result: TrackingResult,
    new_id: Callable[[int], str],
) -> list[TrackState]:
    """Apply ``result`` to ``tracks``: matched tracks take the detection's centroid and normal (and its
    size when reliable) and become active; unmatched tracks are moved into the current frame by the
    estimated transform and become inactive once unseen for ``inactive_after_scans`` scans; detections
    assigned ``None`` start new tracks with ids from ``new_id(detection_index)``, so the caller knows
    which detection each new track belongs to. Order: existing tracks, then new ones.
    """
    by_index = {d.index: d for d in detections}
    by_track = {a.track_id: a for a in result.assignments if a.track_id is not None}
    T = np.asarray(result.transform, dtype=float)
    out: list[TrackState] = []
    for t in tracks:
        a = by_track.get(t.track_id)
        out.append(
            _unseen(t, result, T)
            if a is None
            else _seen(t, by_index[a.detection_index], T, result.scan_index)
        )
    for a in result.assignments:
        if a.track_id is None:
            d = by_index[a.detection_index]
            out.append(
                TrackState(
                    track_id=new_id(a.detection_index),
                    centroid_mm=d.centroid_mm,
                    normal=d.normal,
                    length_mm=d.length_mm,
                    width_mm=d.width_mm,
                    last_seen_scan=result.scan_index,
                    status="active",
                    axis=d.axis,
                )
            )
    return out


def _seen(t: TrackState, d: LeafDetection, T: np.ndarray, k: int) -> TrackState:
    """Track ``t`` matched to ``d`` in scan ``k``: the detection's place and normal, its size and axis
    when its size is reliable (else the track's, turned by ``T``)."""
    reliable = d.size_reliable
    return TrackState(
        track_id=t.track_id,
        centroid_mm=d.centroid_mm,
        normal=d.normal if np.isfinite(d.normal).all() else vec3(T[:3, :3] @ np.array(t.normal)),
        length_mm=d.length_mm if reliable else t.length_mm,
        width_mm=d.width_mm if reliable and math.isfinite(d.width_mm) else t.width_mm,
        last_seen_scan=k,
        status="active",
        axis=d.axis
        if np.isfinite(d.axis).all() and reliable
        else vec3(T[:3, :3] @ np.array(t.axis, dtype=float)),
    )


def _unseen(t: TrackState, result: TrackingResult, T: np.ndarray) -> TrackState:
    """Track ``t`` not seen in the scan: moved by ``T`` (and carried along with its neighbours)."""
    inactive = (result.scan_index - t.last_seen_scan) >= result.inactive_after_scans or t.status == "inactive"
    return TrackState(
        track_id=t.track_id,
        centroid_mm=vec3(
            apply_transform(T, np.array(t.centroid_mm))
            + np.array(result.carried_mm.get(t.track_id, (0, 0, 0)))
        ),
        normal=vec3(T[:3, :3] @ np.array(t.normal, dtype=float)),
        length_mm=t.length_mm,
        width_mm=t.width_mm,
        last_seen_scan=t.last_seen_scan,
        status="inactive" if inactive else "active",
        axis=vec3(T[:3, :3] @ np.array(t.axis, dtype=float)),
    )
