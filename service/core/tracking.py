"""Leaf identity over weeks: match each scan's leaves to the plant's leaf tracks (pure: numpy/scipy).

One call per processed scan of one plant::

    result = track_scan(tracks, detections, scan_index=k)
    tracks = updated_tracks(tracks, detections, result, new_id=allocate_id)

Mask labels and detection order carry no identity; a detection is matched on its 3D centroid, its leaf
plane's normal and its size. Because the robot's pose jitters between scans (a small rigid motion, up
to ~15 mm and ~3 degrees) and the plant grows (leaves move a few mm outward/upward and get larger), the
previous->current rigid transform is estimated first, robustly:

1. hypotheses: identity, the pure translation implied by every size-compatible (track, detection)
   pair within ``max_shift_mm``, and RANSAC rigid motions from 3 such pairs (Kabsch);
2. each hypothesis is scored with a truncated quadratic (MSAC) on the nearest-neighbour distances of
   the transformed track centroids; the best is refined by a few rounds of one-to-one assignment plus
   Huber-weighted Kabsch (translation only when the matched centroids are nearly collinear or the
   rotation is implausibly large).

Then the tracks are moved into the current frame and assigned with ``scipy.optimize.linear_sum_assignment``
on a chi-square-like cost (position, normal angle, log size change), with gates and a "new track"
alternative for every detection. The match confidence is the assignment's likelihood share against
every competing explanation of the same detection and track (other tracks, other detections, a new
track); it is 0..1 and falls when two leaves are close together.

Tracks unseen for ``inactive_after_scans`` scans become ``"inactive"``; they are still candidates (with
a wider position gate and a small cost penalty) and come back to ``"active"`` when seen again.

Persistence: every type here is a plain frozen dataclass of floats/strings/tuples with ``to_dict`` /
``from_dict``. The tracker keeps all track states in the frame of the latest scan: unmatched tracks are
moved by the estimated transform in :func:`updated_tracks`.

After a manual correction in the database (merge, split, relink of observations), rebuild the affected
:class:`TrackState` from the track's **latest** observation: ``centroid_mm`` and ``normal`` from that
observation (they are in that scan's frame, which is the frame the next scan is compared against when
that scan is the plant's latest; otherwise use the latest scan's observation or move it with the stored
transforms), ``length_mm``/``width_mm`` from the latest observation that was valid and neither
``border`` nor ``occluded``, ``last_seen_scan`` = that observation's scan index, and ``status`` =
``"active"`` if ``latest_scan_index - last_seen_scan < inactive_after_scans`` else ``"inactive"``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.core.types import LeafMeasurement

Vec3 = tuple[float, float, float]
TrackStatus = Literal["active", "inactive"]

_BIG = 1e9
# Flags under which a detection's size is not trusted (cut off at the border or partly hidden).
_UNRELIABLE_SIZE_FLAGS = frozenset({"border", "occluded", "too_few_points", "fit_failed"})


def _vec3(v: Sequence[float] | np.ndarray) -> Vec3:
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class TrackState:
    """What the tracker remembers about one leaf track (in the frame of the plant's latest scan).

    centroid_mm : (3,) mm; normal : (3,) unit vector (sign is not meaningful);
    length_mm, width_mm : latest reliable size, mm (NaN when never measured);
    last_seen_scan : index (in the plant's scan sequence) of the last scan the leaf was seen in.
    """

    track_id: str
    centroid_mm: Vec3
    normal: Vec3
    length_mm: float
    width_mm: float
    last_seen_scan: int
    status: TrackStatus = "active"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["centroid_mm"] = list(self.centroid_mm)
        d["normal"] = list(self.normal)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackState:
        status = str(d.get("status", "active"))
        if status not in ("active", "inactive"):
            raise ValueError(f"bad track status {status!r}")
        return cls(
            track_id=str(d["track_id"]),
            centroid_mm=_vec3(d["centroid_mm"]),
            normal=_vec3(d["normal"]),
            length_mm=float(d["length_mm"]) if d.get("length_mm") is not None else math.nan,
            width_mm=float(d["width_mm"]) if d.get("width_mm") is not None else math.nan,
            last_seen_scan=int(d["last_seen_scan"]),
            status="active" if status == "active" else "inactive",
        )


@dataclass(frozen=True)
class LeafDetection:
    """One leaf found in the new scan. ``index`` is the caller's key (e.g. position in the scan's leaves).

    centroid_mm : (3,) mm in the new scan's cloud frame; normal : (3,) unit vector;
    valid : the leaf was measured (size usable); flags : the measurement's quality flags
    (``border``/``occluded`` make the size unreliable for matching and for the track state).
    """

    index: int
    centroid_mm: Vec3
    normal: Vec3
    length_mm: float
    width_mm: float
    valid: bool = True
    flags: tuple[str, ...] = ()

    @classmethod
    def from_measurement(cls, index: int, m: LeafMeasurement) -> LeafDetection:
        return cls(
            index=int(index),
            centroid_mm=_vec3(m.centroid_mm),
            normal=_vec3(m.normal),
            length_mm=float(m.length_mm),
            width_mm=float(m.width_mm),
            valid=bool(m.valid),
            flags=tuple(m.flags),
        )

    @property
    def size_reliable(self) -> bool:
        return self.valid and not (_UNRELIABLE_SIZE_FLAGS & set(self.flags)) and math.isfinite(self.length_mm)

    @property
    def locatable(self) -> bool:
        return bool(np.isfinite(self.centroid_mm).all())


@dataclass
class TrackingParams:
    """Tracker settings (all distances in mm, angles in degrees)."""

    # assignment
    sigma_pos_mm: float = 10.0  # position residual scale after pose correction (growth + noise)
    gate_mm: float = 40.0  # max centroid distance to an active track
    reactivate_gate_mm: float = 60.0  # max centroid distance to an inactive track
    sigma_angle_deg: float = 25.0  # normal angle residual scale
    gate_angle_deg: float = 75.0  # max normal angle (sign-insensitive); only between finite normals
    sigma_log_size: float = 0.35  # scale of log(size_new / size_old) around the expected growth
    expected_log_growth: float = 0.1  # leaves grow: expected log size change per scan
    min_size_ratio: float = 0.45  # gate: size_new >= ratio * size_old (skipped for unreliable sizes)
    max_size_ratio: float = 4.0  # gate: size_new <= ratio * size_old
    new_track_cost: float = 20.0  # cost of explaining a detection by a new track (~4.5 sigma)
    reactivation_penalty: float = 2.0  # extra cost for matching an inactive track
    inactive_after_scans: int = 2  # unseen for this many scans -> "inactive"
    max_gap_scans: int = 4  # position/size uncertainty grows with sqrt(scans since seen), up to this
    # rigid pose correction
    estimate_transform: bool = True
    max_shift_mm: float = 60.0  # largest plausible centroid displacement between scans (pose + growth)
    max_rotation_deg: float = 8.0  # larger estimated rotations fall back to translation only
    inlier_mm: float = 12.0  # MSAC inlier scale for the transform
    ransac_iterations: int = 150
    refine_iterations: int = 6
    min_spread_mm: float = 8.0  # 2nd principal spread below which rotation is not estimated
    seed: int = 0  # RANSAC seed: results are deterministic for given inputs

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackingParams:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass(frozen=True)
class Assignment:
    """detection_index -> track_id (None: start a new track), confidence 0..1, cost (chi-square-like)."""

    detection_index: int
    track_id: str | None
    confidence: float
    cost: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrackingResult:
    """Outcome of one :func:`track_scan` call.

    transform : (4, 4) float, estimated rigid motion previous-frame -> current-frame (p_cur = T @ p_prev).
    assignments : one per locatable detection (finite centroid).
    skipped_detections : indices of detections that cannot be placed (no finite centroid) or that are
        unmeasured and matched nothing (they start no track).
    unmatched_tracks : ids of tracks not seen in this scan.
    """

    assignments: list[Assignment]
    transform: np.ndarray
    unmatched_tracks: list[str]
    scan_index: int
    skipped_detections: list[int] = field(default_factory=list)
    n_transform_inliers: int = 0
    inactive_after_scans: int = 2

    def track_of(self, detection_index: int) -> str | None:
        for a in self.assignments:
            if a.detection_index == detection_index:
                return a.track_id
        return None

    def to_dict(self) -> dict[str, Any]:
        return {
            "assignments": [a.to_dict() for a in self.assignments],
            "transform": np.asarray(self.transform, dtype=float).tolist(),
            "unmatched_tracks": list(self.unmatched_tracks),
            "scan_index": int(self.scan_index),
            "skipped_detections": list(self.skipped_detections),
            "n_transform_inliers": int(self.n_transform_inliers),
            "inactive_after_scans": int(self.inactive_after_scans),
        }


# ----------------------------------------------------------------------------------------------------
# rigid transform estimation


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of the rotation matrix ``R`` (3, 3) in degrees."""
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def weighted_kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform (4, 4) with dst ~ R @ src + t for paired points (K, 3), weights (K,)."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    w = np.ones(len(src)) if w is None else np.asarray(w, dtype=float)
    w = w / max(float(w.sum()), 1e-12)
    cs = w @ src
    cd = w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, dtype=float) @ T[:3, :3].T + T[:3, 3]


def _translation(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _msac_score(src_t: np.ndarray, dst: np.ndarray, tau: float) -> float:
    d2 = ((src_t[:, None, :] - dst[None, :, :]) ** 2).sum(-1).min(axis=1)
    return float(np.maximum(0.0, 1.0 - d2 / tau**2).sum())


def _fit_pairs(src: np.ndarray, dst: np.ndarray, w: np.ndarray, params: TrackingParams) -> np.ndarray:
    """Weighted rigid fit of paired points, translation only when rotation is ill-posed or implausible."""
    wn = w / max(float(w.sum()), 1e-12)
    trans = _translation(wn @ dst - wn @ src)
    if len(src) < 3:
        return trans
    c = src - wn @ src
    sv = np.sqrt(np.maximum(np.linalg.eigvalsh((c * wn[:, None]).T @ c), 0.0))  # ascending
    if sv[1] < params.min_spread_mm:
        return trans
    T = weighted_kabsch(src, dst, w)
    if rotation_angle_deg(T[:3, :3]) > params.max_rotation_deg:
        return trans
    return T


def estimate_rigid_transform(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    src_size: np.ndarray | None = None,
    dst_size: np.ndarray | None = None,
    params: TrackingParams | None = None,
) -> tuple[np.ndarray, int]:
    """Robust rigid transform (4, 4) mapping track centroids ``src`` (N, 3) mm onto detections ``dst``
    (M, 3) mm without known correspondences. Sizes (N,), (M,) (NaN = unknown) restrict the tentative
    pairs. Returns (T, number of one-to-one inlier pairs). Identity when nothing can be estimated.
    """
    p = params or TrackingParams()
    src = np.asarray(src, dtype=float).reshape(-1, 3)
    dst = np.asarray(dst, dtype=float).reshape(-1, 3)
    n, m = len(src), len(dst)
    if n == 0 or m == 0:
        return np.eye(4), 0
    diff = dst[None, :, :] - src[:, None, :]  # (n, m, 3): translation hypotheses
    cand = np.linalg.norm(diff, axis=2) <= p.max_shift_mm
    if src_size is not None and dst_size is not None:
        ss = np.asarray(src_size, dtype=float)[:, None]
        ds = np.asarray(dst_size, dtype=float)[None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = ds / ss
        ok = ~np.isfinite(ratio) | ((ratio >= p.min_size_ratio * 0.8) & (ratio <= p.max_size_ratio * 1.25))
        cand &= ok
    pi, pj = np.nonzero(cand)
    tau = p.inlier_mm
    best_T = np.eye(4)
    best = _msac_score(src, dst, tau)
    # 1-pair translation hypotheses, scored all at once
    if len(pi):
        t = diff[pi, pj]  # (H, 3)
        moved = src[None, :, :] + t[:, None, :]  # (H, n, 3)
        d2 = ((moved[:, :, None, :] - dst[None, None, :, :]) ** 2).sum(-1).min(axis=2)  # (H, n)
        scores = np.maximum(0.0, 1.0 - d2 / tau**2).sum(axis=1)
        h = int(np.argmax(scores))
        if scores[h] > best:
            best, best_T = float(scores[h]), _translation(t[h])
    # 3-pair RANSAC rigid hypotheses
    if len(pi) >= 3 and n >= 3 and m >= 3:
        rng = np.random.default_rng(p.seed)
        for _ in range(p.ransac_iterations):
            k = rng.choice(len(pi), size=3, replace=False)
            a, b = pi[k], pj[k]
            if len(set(a.tolist())) < 3 or len(set(b.tolist())) < 3:
                continue
            ds_ = np.linalg.norm(src[a][:, None] - src[a][None], axis=2)
            dd_ = np.linalg.norm(dst[b][:, None] - dst[b][None], axis=2)
            if np.abs(ds_ - dd_).max() > 2.0 * tau:
                continue
            T = _fit_pairs(src[a], dst[b], np.ones(3), p)
            s = _msac_score(_apply(T, src), dst, tau)
            if s > best:
                best, best_T = s, T
    # refinement: one-to-one assignment + Huber-weighted fit (kept unless it clearly loses support)
    T = best_T
    n_in = 0
    for _ in range(p.refine_iterations):
        st = _apply(T, src)
        d = np.linalg.norm(st[:, None, :] - dst[None, :, :], axis=2)
        C = np.where(d <= 2.5 * tau, d, _BIG)
        r, c = linear_sum_assignment(C)
        keep = C[r, c] < _BIG
        r, c = r[keep], c[keep]
        n_in = int((d[r, c] <= tau).sum())
        if len(r) == 0:
            break
        w = np.minimum(1.0, tau / np.maximum(d[r, c], 1e-9))
        T_new = _fit_pairs(src[r], dst[c], w, p)
        done = np.abs(T_new - T).max() < 1e-6
        T = T_new
        if done:
            break
    if _msac_score(_apply(T, src), dst, tau) < 0.9 * best:
        T = best_T
    return T, n_in
    return T, n_in


# ----------------------------------------------------------------------------------------------------
# assignment


def _size(length: float, width: float) -> float:
    if math.isfinite(length) and math.isfinite(width) and length > 0 and width > 0:
        return math.sqrt(length * width)
    if math.isfinite(length) and length > 0:
        return length
    return math.nan


def _unit_rows(a: np.ndarray) -> np.ndarray:
    nrm = np.linalg.norm(a, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return a / nrm


def cost_matrix(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    transform: np.ndarray | None = None,
    params: TrackingParams | None = None,
) -> np.ndarray:
    """(M detections, N tracks) chi-square-like matching costs after moving the tracks by ``transform``;
    ``inf`` where a gate fails."""
    p = params or TrackingParams()
    T = np.eye(4) if transform is None else np.asarray(transform, dtype=float)
    m, n = len(detections), len(tracks)
    if m == 0 or n == 0:
        return np.full((m, n), np.inf)
    tc = _apply(T, np.array([t.centroid_mm for t in tracks], dtype=float))
    tn = _unit_rows(np.array([t.normal for t in tracks], dtype=float) @ T[:3, :3].T)
    dc = np.array([d.centroid_mm for d in detections], dtype=float)
    dn = _unit_rows(np.array([d.normal for d in detections], dtype=float))
    dist = np.linalg.norm(dc[:, None, :] - tc[None, :, :], axis=2)  # (m, n)
    inactive = np.array([t.status == "inactive" for t in tracks])
    # scans since last seen: position and size uncertainty grow with the gap (random-walk growth)
    gap = np.array([max(1, scan_index - t.last_seen_scan) for t in tracks], dtype=float)[None, :]
    gap = np.minimum(gap, p.max_gap_scans)
    gate = np.where(inactive, p.reactivate_gate_mm, p.gate_mm)[None, :]
    cost = (dist / (p.sigma_pos_mm * np.sqrt(gap))) ** 2
    cost = cost + np.where(inactive, p.reactivation_penalty, 0.0)[None, :]
    ok = dist <= gate
    # normals (sign-insensitive)
    cosang = np.abs(dn @ tn.T)
    ang = np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0)))
    ang_ok = np.isfinite(ang)
    cost = cost + np.where(ang_ok, (np.nan_to_num(ang) / p.sigma_angle_deg) ** 2, 0.0)
    ok &= ~ang_ok | (ang <= p.gate_angle_deg)
    # sizes
    ts = np.array([_size(t.length_mm, t.width_mm) for t in tracks])[None, :]
    ds = np.array([_size(d.length_mm, d.width_mm) for d in detections])[:, None]
    reliable = np.array([d.size_reliable for d in detections])[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log(ds / ts)
    lr_ok = np.isfinite(lr)
    dev = np.nan_to_num(lr) - p.expected_log_growth * gap
    # an unreliable (cut-off / hidden) size may look smaller but not larger
    dev = np.where(reliable, dev, np.maximum(dev, 0.0))
    cost = cost + np.where(lr_ok, (dev / (p.sigma_log_size * np.sqrt(gap))) ** 2, 0.0)
    lo, hi = math.log(p.min_size_ratio), math.log(p.max_size_ratio) + math.log(2.0) * (gap - 1)
    ok &= ~lr_ok | (((lr >= lo) | ~reliable) & (lr <= hi))
    cost = np.where(ok, cost, np.inf)
    return cost


def track_scan(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    params: TrackingParams | None = None,
) -> TrackingResult:
    """Match one scan's ``detections`` to the plant's ``tracks`` (see the module docstring).

    Returns assignments (one per locatable detection; ``track_id=None`` = start a new track), the
    estimated (4, 4) previous->current rigid transform and the ids of the tracks not seen.
    Unmeasured (``valid=False``) detections may continue a track but never start one.
    """
    p = params or TrackingParams()
    locatable = [d for d in detections if d.locatable]
    skipped = [d.index for d in detections if not d.locatable]
    T = np.eye(4)
    n_in = 0
    if p.estimate_transform and tracks and locatable:
        src = np.array([t.centroid_mm for t in tracks], dtype=float)
        dst = np.array([d.centroid_mm for d in locatable], dtype=float)
        ss = np.array([_size(t.length_mm, t.width_mm) for t in tracks])
        dsz = np.array([_size(d.length_mm, d.width_mm) if d.size_reliable else math.nan for d in locatable])
        T, n_in = estimate_rigid_transform(src, dst, src_size=ss, dst_size=dsz, params=p)
    C = cost_matrix(tracks, locatable, scan_index=scan_index, transform=T, params=p)
    m, n = C.shape
    assignments: list[Assignment] = []
    matched_tracks: set[int] = set()
    if m:
        # columns: tracks, then one private "new track" column per detection
        big = np.where(np.isfinite(C), C, _BIG)
        dummy = np.full((m, m), _BIG)
        np.fill_diagonal(dummy, p.new_track_cost)
        r, c = linear_sum_assignment(np.hstack([big, dummy]))
        L = np.where(np.isfinite(C), np.exp(-0.5 * np.minimum(C, 700.0)), 0.0)
        L_new = math.exp(-0.5 * p.new_track_cost)
        row_sum = L.sum(axis=1)
        col_sum = L.sum(axis=0)
        for i, j in zip(r.tolist(), c.tolist(), strict=True):
            det = locatable[i]
            if j < n and np.isfinite(C[i, j]):
                lij = float(L[i, j])
                denom = float(row_sum[i] + col_sum[j] - lij) + L_new
                conf = lij / denom if denom > 0 else 0.0
                assignments.append(Assignment(det.index, tracks[j].track_id, float(conf), float(C[i, j])))
                matched_tracks.add(j)
            elif det.valid:
                conf = L_new / (L_new + float(row_sum[i]))
                assignments.append(Assignment(det.index, None, float(conf), float(p.new_track_cost)))
            else:
                skipped.append(det.index)
    unmatched = [t.track_id for j, t in enumerate(tracks) if j not in matched_tracks]
    return TrackingResult(
        assignments=sorted(assignments, key=lambda a: a.detection_index),
        transform=T,
        unmatched_tracks=unmatched,
        scan_index=int(scan_index),
        skipped_detections=sorted(skipped),
        n_transform_inliers=n_in,
        inactive_after_scans=p.inactive_after_scans,
    )


def updated_tracks(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    result: TrackingResult,
    new_id: Callable[[], str],
) -> list[TrackState]:
    """Apply ``result`` to ``tracks``: matched tracks take the detection's centroid and normal (and its
    size when reliable) and become active; unmatched tracks are moved into the current frame by the
    estimated transform and become inactive once unseen for ``inactive_after_scans`` scans; detections
    assigned ``None`` start new tracks with ids from ``new_id()``. Order: existing tracks, then new ones.
    """
    by_index = {d.index: d for d in detections}
    by_track = {a.track_id: a for a in result.assignments if a.track_id is not None}
    T = np.asarray(result.transform, dtype=float)
    k = result.scan_index
    out: list[TrackState] = []
    for t in tracks:
        a = by_track.get(t.track_id)
        if a is not None:
            d = by_index[a.detection_index]
            reliable = d.size_reliable
            out.append(
                TrackState(
                    track_id=t.track_id,
                    centroid_mm=d.centroid_mm,
                    normal=d.normal if np.isfinite(d.normal).all() else _vec3(T[:3, :3] @ np.array(t.normal)),
                    length_mm=d.length_mm if reliable else t.length_mm,
                    width_mm=d.width_mm if reliable and math.isfinite(d.width_mm) else t.width_mm,
                    last_seen_scan=k,
                    status="active",
                )
            )
        else:
            inactive = (k - t.last_seen_scan) >= result.inactive_after_scans or t.status == "inactive"
            out.append(
                TrackState(
                    track_id=t.track_id,
                    centroid_mm=_vec3(_apply(T, np.array(t.centroid_mm))),
                    normal=_vec3(T[:3, :3] @ np.array(t.normal, dtype=float)),
                    length_mm=t.length_mm,
                    width_mm=t.width_mm,
                    last_seen_scan=t.last_seen_scan,
                    status="inactive" if inactive else "active",
                )
            )
    for a in result.assignments:
        if a.track_id is None:
            d = by_index[a.detection_index]
            out.append(
                TrackState(
                    track_id=new_id(),
                    centroid_mm=d.centroid_mm,
                    normal=d.normal,
                    length_mm=d.length_mm,
                    width_mm=d.width_mm,
                    last_seen_scan=k,
                    status="active",
                )
            )
    return out
