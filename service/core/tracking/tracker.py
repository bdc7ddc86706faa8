"""The tracker (being split into the modules of :mod:`service.core.tracking`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.core.types import UNTRUSTED_SIZE_FLAGS, LeafMeasurement

Vec3 = tuple[float, float, float]
TrackStatus = Literal["active", "inactive"]

# recorded with stored tracking results so that they say which tracker made them; bumped on every
# change of behaviour or of what a result says
TRACKER_VERSION = "3.2"
_BIG = 1e9
_NAN3: tuple[float, float, float] = (math.nan, math.nan, math.nan)
# Flags under which a detection's size is not trusted for matching (cut off at the border or partly
# hidden). An ``end_filled`` size still counts here (unlike in the alert rules); ``drooped`` is the
# tracker's own verdict on a match (Assignment.drooped), not a measurement flag.
TRACKER_UNRELIABLE_FLAGS = UNTRUSTED_SIZE_FLAGS - {"end_filled", "drooped"}


def _vec3(v: Sequence[float] | np.ndarray) -> Vec3:
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class TrackState:
    """What the tracker remembers about one leaf track (in the frame of the plant's latest scan).

    centroid_mm : (3,) mm; normal : (3,) unit vector (sign is not meaningful);
    length_mm, width_mm : latest reliable size, mm (NaN when never measured);
    last_seen_scan : index (in the plant's scan sequence) of the last scan the leaf was seen in.

    The tracker keeps every track state in the frame of the plant's latest scan (:func:`updated_tracks`
    moves unmatched tracks by the estimated transform). After a manual correction in the database
    (merge, split, relink of observations), rebuild the state from the track's **latest** observation:
    ``centroid_mm`` and ``normal`` from that observation (in that scan's frame, the frame the next scan
    is compared against when that scan is the plant's latest; otherwise use the latest scan's
    observation or move it with the stored transforms), ``length_mm``/``width_mm`` from the latest
    observation that was valid and has none of ``TRACKER_UNRELIABLE_FLAGS``, ``axis`` from the latest
    such observation that has one (else NaN), ``last_seen_scan`` = that observation's scan index, and
    ``status`` = ``"active"`` if ``latest_scan_index - last_seen_scan < inactive_after_scans`` else
    ``"inactive"``. No other history is kept in a track state, so a rebuilt state is exactly what the
    tracker would have produced.
    """

    track_id: str
    centroid_mm: Vec3
    normal: Vec3
    length_mm: float
    width_mm: float
    last_seen_scan: int
    status: TrackStatus = "active"
    axis: Vec3 = _NAN3  # leaf's long (base-tip) direction, unit, sign-less; NaN when unknown

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["centroid_mm"] = list(self.centroid_mm)
        d["normal"] = list(self.normal)
        d["axis"] = [x if math.isfinite(x) else None for x in self.axis]
        for k in ("length_mm", "width_mm"):
            d[k] = d[k] if math.isfinite(d[k]) else None  # JSON-safe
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
            axis=_vec3([math.nan if x is None else x for x in d.get("axis") or _NAN3]),
        )


@dataclass(frozen=True)
class LeafDetection:
    """One leaf found in the new scan. ``index`` is the caller's key (e.g. position in the scan's leaves).

    centroid_mm : (3,) mm in the new scan's cloud frame; normal : (3,) unit vector;
    valid : the leaf was measured (size usable); flags : the measurement's quality flags
    (``border``/``occluded`` make the size unreliable for matching and for the track state);
    axis : optional (3,) unit vector along the leaf's length (base->tip or the in-plane major axis,
    sign ignored; ``LeafMeasurement.axis``); it separates neighbouring leaflets (e.g. the left/right
    pair of a compound leaf) far better than the normal does. On a cut-off/hidden detection it is
    the visible part's axis and counts less (``TrackingParams.axis_unreliable_weight``).
    """

    index: int
    centroid_mm: Vec3
    normal: Vec3
    length_mm: float
    width_mm: float
    valid: bool = True
    flags: tuple[str, ...] = ()
    axis: Vec3 = _NAN3  # optional: leaf's long direction (unit, sign-less), a strong identity cue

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
            axis=_vec3(m.axis),
        )

    @property
    def size_reliable(self) -> bool:
        return self.valid and not (TRACKER_UNRELIABLE_FLAGS & set(self.flags)) and math.isfinite(self.length_mm)

    @property
    def locatable(self) -> bool:
        return bool(np.isfinite(self.centroid_mm).all())


@dataclass
class TrackingParams:
    """Tracker settings (all distances in mm, angles in degrees)."""

    # assignment: position residual (after pose correction and growth motion) in the plant's
    # cylindrical directions around its vertical axis: radial (outward), tangential, vertical
    sigma_radial_mm: float = 16.6
    sigma_tangential_mm: float = 16.3
    sigma_vertical_mm: float = 7.5  # stem elongation lifts whole upper parts between scans
    gate_sigmas: float = 5.24  # Mahalanobis gate for active tracks
    reactivate_gate_sigmas: float = 5.0  # ... and for inactive ones
    max_residual_mm: float = 116.0  # absolute cap on the position residual (per sqrt(scan gap))
    sigma_angle_deg: float = 18.0  # normal angle residual scale
    gate_angle_deg: float = 90.0  # max normal angle (sign-insensitive); only between finite normals
    sigma_axis_deg: float = 15.0  # leaf long-axis angle residual scale (when both sides know it)
    gate_axis_deg: float = 50.4
    # a cut-off / hidden detection's axis is that of its visible part: its axis term is weighted by
    # this and never gates (and it does not replace the track's axis)
    axis_unreliable_weight: float = 0.3
    # size prior: expected log(length_new / length_old) per scan falls with the leaf's length L,
    # growth_max_log / (1 + exp((L - growth_mid_mm) / growth_width_mm)): young leaves grow fast, mature
    # ones not at all (defaults fitted to the simulator's tomato leaflets, weekly scans)
    growth_max_log: float = 1.81
    growth_mid_mm: float = 21.9
    growth_width_mm: float = 11.7
    sigma_log_size: float = 0.115  # log-size residual scale of a mature leaf (noise, species spread)
    sigma_log_size_young: float = 0.25  # ... added for a young, fast-growing one
    min_size_ratio: float = 0.44  # gate: size_new >= ratio * size_old (skipped for unreliable sizes)
    max_size_ratio: float = 10.8  # gate: size_new <= ratio * size_old
    new_track_cost: float = 22.3  # cost of explaining a detection by a new track (~4.7 sigma)
    reactivation_penalty: float = 2.0  # extra cost for matching an inactive track
    inactive_after_scans: int = 2  # unseen for this many scans -> "inactive"
    max_gap_scans: int = 4  # position/size uncertainty grows with sqrt(scans since seen), up to this
    # growth motion model: a leaf whose length grew by dL mm is expected dL * radial_per_mm further out
    # from the plant axis and dL * up_per_mm higher, with growth_sigma_* extra sigma per mm of growth
    growth_motion: bool = True
    radial_per_mm: float = 1.22
    up_per_mm: float = 0.65
    growth_sigma_radial: float = 1.2  # extra sigma per mm of growth
    growth_sigma_tangential: float = 0.64
    growth_sigma_vertical: float = 0.45
    # droop pass: a wilting (or recovering) compound leaf swings its leaflets down (up) TOGETHER about
    # a horizontal axis near its attachment, 40-130 mm and 35-60 degrees in a week on the simulator,
    # turning their normals and long axes with it, so the first pass leaves them all unmatched. Tracks
    # left unmatched or matched poorly are grouped (within droop_group_radius_mm) and registered onto
    # the remaining detections with a rotation about the horizontal axis across the group's outward
    # direction plus a translation, from two tentative pairs; a motion is kept when at least
    # droop_min_inliers tracks land within droop_inlier_mm of a size-compatible detection whose normal
    # and axis agree with the ROTATED track's (the orientation check is what rejects chance groups);
    # those tracks are then predicted with the motion (position, normal and axis) and re-assigned
    droop_motion: bool = True
    droop_weak_cost: float = 9.0  # first-pass matches costlier than this are open to the droop pass
    droop_group_radius_mm: float = 120.0  # tracks of one group lie this close to the seed pair
    droop_max_shift_mm: float = 160.0  # largest displacement of a tentative pair
    droop_max_deg: float = 80.0  # largest rotation
    droop_inlier_mm: float = 38.0  # rigid residual of an inlier (the rachis also curls) ...
    # normal and axis agreement of an inlier after the rotation: 90 = none (a wilting leaflet also
    # pitches and bends on its own: after the group rotation its normal is still off by 30-80 degrees
    # and its axis by 40-90 on the training seasons, so orientation tells nothing here)
    droop_angle_gate_deg: float = 90.0
    droop_min_inliers: int = 2
    droop_tries: int = 60  # best-scoring seed motions tried per group
    droop_max_sideways_mm: float = 30.0  # largest translation along the rotation axis
    droop_pivot_radius_mm: float = 60.0  # the rotation axis passes this close to the plant axis
    droop_pivot_height_mm: float = 40.0  # ... within this height of the group's mean (before and after)
    droop_seed_size_z: float = 2.0  # ... and sizes within this many sigmas of the size prior
    droop_seed_min_ratio: float = 0.5  # a cut-off/hidden seed (one of two) measures >= this x the track
    droop_min_length_mm: float = 25.0  # the two seed tracks of a group are at least this long
    droop_min_move_mm: float = 25.0  # ... and each moves at least this far
    droop_max_groups: int = 6
    droop_pairs_per_track: int = 6  # tentative pairs per track that seed motions
    droop_penalty: float = 0.5  # extra cost of a match explained by a droop motion
    # local motion consensus: after a first assignment, each track's prediction is shifted by the
    # (leave-one-out) weighted mean residual of its matched neighbours (near in space and in size:
    # leaflets of one compound leaf move together), and the assignment is solved again
    local_motion: bool = True
    local_iterations: int = 2
    local_radius_mm: float = 66.0  # Gaussian scale of the neighbour weight over track distance
    local_size_log_sigma: float = 1.21  # ... and over the log length ratio of the two tracks
    local_prior_weight: float = 0.108  # pseudo-weight of "no extra motion" (shrinks weak consensus)
    local_max_cost: float = 25.0  # only matches at most this costly are evidence
    local_sigma_shrink: float = 0.47  # growth sigmas x (1 - this x support) when neighbours back the shift
    local_base_shrink: float = 0.035  # position sigmas of the cost x (1 - this x support), gates unchanged
    # second-order refinement: swaps of the detections of two neighbouring tracks are kept when they
    # lower cost + pair_weight x sum over neighbouring matched pairs of w_jk (1 - cos angle) / 2, the
    # angle between the two tracks' relative position and that of their detections (a left/right
    # pair keeps its left/right order while it grows); w_jk = exp(-d^2 / (2 pair_radius^2))
    pair_weight: float = 11.0
    pair_radius_mm: float = 34.2
    pair_min_mm: float = 4.0  # closer tracks give no direction
    pair_moves: bool = True  # besides swaps, also moves to unmatched tracks / from new tracks
    pair_unreliable_factor: float = 6.26  # pair term x this where either detection is cut-off/hidden
    # a track missed in this scan is carried along by this share of its matched neighbours' motion
    # consensus (:func:`local_motion`), so that it is where its compound leaf went when seen again
    gap_carry_motion: float = 0.835
    unreliable_sigma_per_length: float = 0.203  # extra position sigma of a cut-off/hidden detection, x L
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)  # world "up" of the scan frame
    plant_axis_xy: tuple[float, float] | None = None  # stem position (frame x, y); None: estimated
    # rigid pose correction
    estimate_transform: bool = True
    max_shift_mm: float = 60.0  # largest plausible centroid displacement between scans (pose + growth)
    max_rotation_deg: float = 8.0  # larger estimated rotations fall back to translation only
    inlier_mm: float = 12.0  # MSAC inlier scale for the transform
    ransac_iterations: int = 150
    refine_iterations: int = 6
    min_spread_mm: float = 8.0  # 2nd principal spread below which rotation is not estimated
    identity_margin: float = 0.1  # keep the identity unless the estimate scores > this share better
    # a match is "ambiguous" (Assignment.ambiguous) when, by position and orientation alone (the size
    # terms and gate left out, after the rigid pose correction), another track fits its detection, or
    # another detection its track, better by more than this (chi-square units; None: never ambiguous)
    ambiguous_margin: float | None = 2.0
    seed: int = 0  # RANSAC seed: results are deterministic for given inputs

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackingParams:
        known = set(cls.__dataclass_fields__)
        kw: dict[str, Any] = {
            k: (tuple(float(x) for x in v) if isinstance(v, list) else v) for k, v in d.items() if k in known
        }
        return cls(**kw)


@dataclass(frozen=True)
class Assignment:
    """detection_index -> track_id (None: start a new track), confidence 0..1, cost (chi-square-like)."""

    detection_index: int
    track_id: str | None
    confidence: float
    cost: float
    drooped: bool = False  # matched through the droop pass (its compound leaf swung with its neighbours)
    # by position and orientation alone another track or detection fits better (TrackingParams.ambiguous_margin):
    # the link rests on the size terms, so a size change along it is no evidence of a shrink
    ambiguous: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def observation_flags(self, flags: Sequence[str]) -> tuple[str, ...]:
        """The flags to store with the matched observation: its measurement's ``flags``, plus ``drooped``
        when the droop pass made this match and ``ambiguous`` when its identity is ambiguous by geometry."""
        extra = (("drooped",) if self.drooped else ()) + (("ambiguous",) if self.ambiguous else ())
        return (*flags, *extra)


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
    # unmatched track id -> (3,) mm extra displacement (current frame) from its neighbours' motion
    # (``TrackingParams.gap_carry_motion``), applied by :func:`updated_tracks`
    carried_mm: dict[str, Vec3] = field(default_factory=dict)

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
            "carried_mm": {k: list(v) for k, v in self.carried_mm.items()},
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
    # prefer "no motion" unless the estimate explains clearly more (growth is not pose jitter)
    if _msac_score(src, dst, tau) >= (1.0 - p.identity_margin) * _msac_score(_apply(T, src), dst, tau):
        T = np.eye(4)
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


def expected_log_growth(
    length_mm: np.ndarray, gap: np.ndarray, *, params: TrackingParams | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Size prior: (expected log length ratio, its sigma), each (N,), after ``gap`` (N,) scans for
    leaves of ``length_mm`` (N,) (NaN length: no growth expected, young-leaf sigma)."""
    p = params or TrackingParams()
    L = np.asarray(length_mm, dtype=float).copy()
    g = np.asarray(gap, dtype=float)
    unknown = ~np.isfinite(L)
    L[unknown] = p.growth_mid_mm
    total = np.zeros_like(L)
    frac_max = np.zeros_like(L)
    for k in range(int(np.max(g, initial=1))):
        step = p.growth_max_log / (1.0 + np.exp(np.clip((L - p.growth_mid_mm) / p.growth_width_mm, -50, 50)))
        step = np.where(k < g, step, 0.0)
        frac_max = np.maximum(frac_max, step / p.growth_max_log)
        total += step
        L = L * np.exp(step)
    sd = (p.sigma_log_size + p.sigma_log_size_young * np.minimum(1.0, 3.0 * frac_max)) * np.sqrt(g)
    return total, sd


def plant_axis_point(points: np.ndarray, *, params: TrackingParams | None = None) -> np.ndarray:
    """A point (3,) on the plant's vertical axis: ``params.plant_axis_xy`` when given (z = 0), else
    the coordinate-wise median of the leaf centroids ``points`` (N, 3) mm (leaves spiral around the
    stem, so their median is near it)."""
    p = params or TrackingParams()
    if p.plant_axis_xy is not None:
        return np.array([p.plant_axis_xy[0], p.plant_axis_xy[1], 0.0])
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    return np.median(pts, axis=0) if len(pts) else np.zeros(3)


def cost_matrix(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    transform: np.ndarray | None = None,
    params: TrackingParams | None = None,
    moved: bool = False,
    shift: np.ndarray | None = None,
    support: np.ndarray | None = None,
) -> np.ndarray:
    """(M detections, N tracks) chi-square-like matching costs after moving the tracks by ``transform``;
    ``inf`` where a gate fails.

    moved : the tracks' positions are already predictions (the droop pass moved them): no growth-motion
    displacement (growth then only widens the position sigmas) and no reactivation penalty.
    shift : (N, 3) mm, an extra displacement per track added to the prediction (the local motion
    consensus of the neighbouring tracks, see :func:`local_motion`); support : (N,) in [0, 1], how much
    of that shift is backed by neighbours: the growth part of the position sigmas shrinks by
    ``1 - local_sigma_shrink * support``."""
    return _cost_terms(
        tracks, detections, scan_index=scan_index, transform=transform, params=params,
        moved=moved, shift=shift, support=support,
    )[0]  # fmt: skip


def _cost_terms(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    transform: np.ndarray | None = None,
    params: TrackingParams | None = None,
    moved: bool = False,
    shift: np.ndarray | None = None,
    support: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cost_matrix` plus the position residuals (M, N, 3) mm of every pair against its
    prediction *without* ``shift``, the tracks' positions (N, 3) in the current frame, and the cost
    without the size prior's terms and gate (M, N): position and orientation only."""
    p = params or TrackingParams()
    T = np.eye(4) if transform is None else np.asarray(transform, dtype=float)
    m, n = len(detections), len(tracks)
    if m == 0 or n == 0:
        return np.full((m, n), np.inf), np.full((m, n, 3), np.nan), np.zeros((n, 3)), np.full((m, n), np.inf)
    tc = _apply(T, np.array([t.centroid_mm for t in tracks], dtype=float))
    tn = _unit_rows(np.array([t.normal for t in tracks], dtype=float) @ T[:3, :3].T)
    dc = np.array([d.centroid_mm for d in detections], dtype=float)
    dn = _unit_rows(np.array([d.normal for d in detections], dtype=float))
    inactive = np.array([t.status == "inactive" for t in tracks])
    # scans since last seen: position and size uncertainty grow with the gap (random-walk growth)
    gap = np.array([max(1, scan_index - t.last_seen_scan) for t in tracks], dtype=float)[None, :]
    gap = np.minimum(gap, p.max_gap_scans)
    tl = np.array([t.length_mm for t in tracks], dtype=float)[None, :]
    dl_len = np.array([d.length_mm for d in detections], dtype=float)
    # mm of length growth; for a cut-off/hidden detection its (too small) length is a lower bound
    grow = np.nan_to_num(np.maximum(dl_len[:, None] - tl, 0.0))  # (m, n)
    up = np.asarray(p.up, dtype=float)
    up = up / np.linalg.norm(up)
    axis = plant_axis_point(dc, params=p)
    rad = tc - axis[None, :]
    rad = rad - (rad @ up)[:, None] * up[None, :]
    rn = np.linalg.norm(rad, axis=1, keepdims=True)
    any_h = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    u = np.where(rn > 1e-6, rad / np.maximum(rn, 1e-6), any_h / np.linalg.norm(any_h))  # (n, 3) outward
    tang = np.cross(up[None, :], u)  # (n, 3)
    pred = np.broadcast_to(tc[None, :, :], (m, n, 3)).copy()
    if p.growth_motion and not moved:
        # growing leaflets move outward from the stem (and up) roughly in proportion to their growth
        pred = pred + grow[:, :, None] * (p.radial_per_mm * u[None, :, :] + p.up_per_mm * up[None, None, :])
    if not p.growth_motion:
        grow = np.zeros_like(grow)
    res0 = dc[:, None, :] - pred  # (m, n, 3)
    res = res0
    gs = grow
    if shift is not None:
        sh = np.nan_to_num(np.asarray(shift, dtype=float).reshape(n, 3))
        res = res0 - sh[None, :, :]
    if support is not None:
        sup = np.clip(np.nan_to_num(np.asarray(support, dtype=float).reshape(n)), 0.0, 1.0)
        gs = grow * (1.0 - p.local_sigma_shrink * sup)[None, :]
    r_rad = np.einsum("mnk,nk->mn", res, u)
    r_tan = np.einsum("mnk,nk->mn", res, tang)
    r_up = res @ up
    yv = np.zeros((1, n))
    if p.unreliable_sigma_per_length > 0:
        # a cut-off/hidden detection's centroid is its visible part's: off by up to half a leaf
        unrel_d = np.array([not d.size_reliable for d in detections])[:, None]
        yv = yv + np.where(unrel_d, np.nan_to_num(p.unreliable_sigma_per_length * tl) ** 2, 0.0)
    s_rad = np.sqrt(p.sigma_radial_mm**2 + yv + (p.growth_sigma_radial * gs) ** 2)
    s_tan = np.sqrt(p.sigma_tangential_mm**2 + yv + (p.growth_sigma_tangential * gs) ** 2)
    s_up = np.sqrt(p.sigma_vertical_mm**2 + yv + (p.growth_sigma_vertical * gs) ** 2)
    maha2 = (r_rad / s_rad) ** 2 + (r_tan / s_tan) ** 2 + (r_up / s_up) ** 2
    maha2_cost = maha2
    if support is not None and p.local_base_shrink > 0:
        # where neighbours explain the common motion, the rest (the leaf's place in its group) is
        # known better: the cost's sigmas shrink by 1 - local_base_shrink x support (not the gate's)
        f = (1.0 - p.local_base_shrink * sup)[None, :]
        maha2_cost = maha2 / f**2
    gate = np.where(inactive, p.reactivate_gate_sigmas, p.gate_sigmas)[None, :]
    penalty = 0.0 if moved else np.where(inactive, p.reactivation_penalty, 0.0)[None, :]
    cost = maha2_cost + penalty
    ok = (maha2 <= gate**2) & (np.linalg.norm(res, axis=2) <= p.max_residual_mm * np.sqrt(gap))
    # normals (sign-insensitive)
    cosang = np.abs(dn @ tn.T)
    ang = np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0)))
    ang_ok = np.isfinite(ang)
    cost = cost + np.where(ang_ok, (np.nan_to_num(ang) / p.sigma_angle_deg) ** 2, 0.0)
    ok &= ~ang_ok | (ang <= p.gate_angle_deg)
    ta = _unit_rows(np.array([t.axis for t in tracks], dtype=float) @ T[:3, :3].T)
    da = _unit_rows(np.array([d.axis for d in detections], dtype=float))
    with np.errstate(invalid="ignore"):
        aang = np.degrees(np.arccos(np.clip(np.abs(da @ ta.T), 0.0, 1.0)))
    aok = np.isfinite(aang)
    rel_d = np.array([d.size_reliable for d in detections])[:, None]
    aw = np.where(rel_d, 1.0, p.axis_unreliable_weight)
    cost = cost + np.where(aok, aw * (np.nan_to_num(aang) / p.sigma_axis_deg) ** 2, 0.0)
    ok &= ~(aok & rel_d) | (aang <= p.gate_axis_deg)
    geo = np.where(ok, cost, np.inf)
    # sizes: log growth against the size prior of the track's length
    ts = np.array([_size(t.length_mm, t.width_mm) for t in tracks])[None, :]
    ds = np.array([_size(d.length_mm, d.width_mm) for d in detections])[:, None]
    reliable = np.array([d.size_reliable for d in detections])[:, None]
    exp_lr, sd_lr = expected_log_growth(tl[0], gap[0], params=p)
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log(ds / ts)
    lr_ok = np.isfinite(lr)
    dev = np.nan_to_num(lr) - exp_lr[None, :]
    # an unreliable (cut-off / hidden) size may look smaller but not larger
    dev = np.where(reliable, dev, np.maximum(dev, 0.0))
    cost = cost + np.where(lr_ok, (dev / sd_lr[None, :]) ** 2, 0.0)
    lo, hi = math.log(p.min_size_ratio), math.log(p.max_size_ratio) + math.log(2.0) * (gap - 1)
    ok &= ~lr_ok | (((lr >= lo) | ~reliable) & (lr <= hi))
    cost = np.where(ok, cost, np.inf)
    return cost, res0, tc, geo


def _ambiguous(G: np.ndarray, rows: np.ndarray, cols: np.ndarray, p: TrackingParams) -> np.ndarray:
    """(M, N) bool, True at the matched pairs (``rows[k]``, ``cols[k]``) that some other track fits the
    detection, or some other detection the track, better by more than ``p.ambiguous_margin`` by position
    and orientation alone (``G``: :func:`_cost_terms`' cost without the size terms, after the pose
    correction; also where geometry alone gates the pair out but not an alternative). A match that only the size terms (or a later pass: local motion, droop) prefer
    carries no identity evidence of its own, so its size change is no evidence of a shrink: on the
    simulator's held-out seasons (``bench/alerts_pipeline.py``) leaving such observations out of the
    shrink alerts cut the classical detector's false ones from 22.3 to 13.5 per 1000 healthy
    leaf-weeks (precision 0.63 -> 0.73) for one true alert fewer."""
    m, n = G.shape
    out = np.zeros((m, n), dtype=bool)
    if p.ambiguous_margin is None or m == 0 or n < 1:
        return out
    for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
        if j >= n:
            continue
        alt = min(np.delete(G[i, :], j).min(initial=np.inf), np.delete(G[:, j], i).min(initial=np.inf))
        if np.isfinite(alt):
            out[i, j] = bool(alt - G[i, j] < -p.ambiguous_margin)  # G[i, j] = inf: ambiguous too
    return out


def _solve(C: np.ndarray, new_track_cost: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment of rows (detections) to columns (tracks) or to a private "new" column;
    ``new_track_cost``: the cost of a new track, one for all or (M,) per detection."""
    m = C.shape[0]
    big = np.where(np.isfinite(C), C, _BIG)
    dummy = np.full((m, m), _BIG)
    np.fill_diagonal(dummy, np.broadcast_to(np.asarray(new_track_cost, dtype=float), (m,)))
    r, c = linear_sum_assignment(np.hstack([big, dummy]))
    return r, c


def _axis_rotation(a: np.ndarray, theta: float) -> np.ndarray:
    """(3, 3) rotation by ``theta`` radians about the unit axis ``a`` (3,) (Rodrigues)."""
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


def fit_axis_rotation(src: np.ndarray, dst: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares motion dst ~ R(theta) src + t, R a rotation about the fixed unit axis ``a`` (3,),
    for paired points src, dst (K, 3) mm (K >= 2). Returns ((4, 4) transform, theta in degrees)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    x, y = src - cs, dst - cd
    xp = x - (x @ a)[:, None] * a[None, :]
    theta = math.atan2(float((y * np.cross(a[None, :], xp)).sum()), float((y * xp).sum()))
    R = _axis_rotation(a, theta)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T, math.degrees(theta)


def _droop_moves(
    tracks: Sequence[TrackState],
    dets: Sequence[LeafDetection],
    C: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    T: np.ndarray,
    scan_index: int,
    p: TrackingParams,
) -> tuple[dict[int, np.ndarray], list[int]]:
    """(track index -> (4, 4) extra motion (current frame) of the groups found by the droop pass, see
    ``TrackingParams.droop_motion``; the detections open to them: those left unmatched or matched
    poorly by the first pass); ({}, []) when none is found."""
    m, n = C.shape
    weak = p.droop_weak_cost
    pairs = [
        (int(i), int(j))
        for i, j in zip(r.tolist(), c.tolist(), strict=True)
        if j < n and np.isfinite(C[i, j])
    ]
    strong = [(i, j) for i, j in pairs if C[i, j] <= weak]
    st_t = {j for _, j in strong}
    st_d = {i for i, _ in strong}
    pool_t = [
        j for j in range(n)
        if j not in st_t and scan_index - tracks[j].last_seen_scan <= p.inactive_after_scans
    ]  # fmt: skip
    pool_d = [i for i in range(m) if i not in st_d]
    if len(pool_t) < p.droop_min_inliers or len(pool_d) < p.droop_min_inliers:
        return {}, []
    R0 = T[:3, :3]
    tc = _apply(T, np.array([tracks[j].centroid_mm for j in pool_t], dtype=float))
    tn = _unit_rows(np.array([tracks[j].normal for j in pool_t], dtype=float) @ R0.T)
    ta = _unit_rows(np.array([tracks[j].axis for j in pool_t], dtype=float) @ R0.T)
    tl = np.array([tracks[j].length_mm for j in pool_t], dtype=float)
    dc = np.array([dets[i].centroid_mm for i in pool_d], dtype=float)
    dn = _unit_rows(np.array([dets[i].normal for i in pool_d], dtype=float))
    rel = np.array([dets[i].size_reliable for i in pool_d])
    da = _unit_rows(np.array([dets[i].axis for i in pool_d], dtype=float))
    da[~rel] = np.nan  # a cut-off / hidden leaf's axis is its visible part's: no check
    dl = np.array([dets[i].length_mm for i in pool_d], dtype=float)
    e_lr, sd_lr = expected_log_growth(tl, np.ones(len(pool_t)), params=p)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = (np.log(dl[None, :] / tl[:, None]) - e_lr[:, None]) / sd_lr[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = dl[None, :] / tl[:, None]
    # a cut-off / hidden detection may look smaller, but not much (a missed leaf's track otherwise
    # lands on any small new leaf); the seed pairs of a motion need reliable sizes
    size_ok = ~np.isfinite(z) | (((z >= -3.0) | (~rel[None, :] & (ratio >= p.min_size_ratio))) & (z <= 3.0))
    zz = np.nan_to_num(z)
    seed_rel = size_ok & np.isfinite(z) & rel[None, :] & (np.abs(zz) <= p.droop_seed_size_z)
    # a cut-off / hidden seed (one of the two at most) with a size not far below the track's
    seed_unrel = (
        np.isfinite(z) & ~rel[None, :] & (zz <= p.droop_seed_size_z) & (ratio >= p.droop_seed_min_ratio)
    )
    seed_ok = seed_rel | seed_unrel
    dist = np.linalg.norm(tc[:, None, :] - dc[None, :, :], axis=2)
    cand = seed_ok & (dist <= p.droop_max_shift_mm)
    # each track seeds motions with its droop_pairs_per_track nearest candidate detections only (the
    # seed search is quadratic in the tentative pairs)
    if cand.shape[1] > p.droop_pairs_per_track:
        rank = np.argsort(np.argsort(np.where(cand, dist, np.inf), axis=1, kind="stable"), axis=1)
        cand &= rank < p.droop_pairs_per_track
    up = np.asarray(p.up, dtype=float)
    up = up / np.linalg.norm(up)
    axis_pt = plant_axis_point(dc, params=p)
    dtt = np.linalg.norm(tc[:, None, :] - tc[None, :, :], axis=2)
    tau = p.droop_inlier_mm
    cos_gate = math.cos(math.radians(p.droop_angle_gate_deg))
    free_t = np.ones(len(pool_t), dtype=bool)
    free_d = np.ones(len(pool_d), dtype=bool)
    out: dict[int, np.ndarray] = {}

    def inliers(Tg: np.ndarray, members: np.ndarray) -> tuple[list[tuple[int, int]], float]:
        """One-to-one inliers (pool track, pool detection) of the motion Tg among ``members``."""
        mt = _apply(Tg, tc[members])
        d = np.linalg.norm(mt[:, None, :] - dc[None, :, :], axis=2)
        rn = _unit_rows(tn[members] @ Tg[:3, :3].T)
        ra = _unit_rows(ta[members] @ Tg[:3, :3].T)
        with np.errstate(invalid="ignore"):
            cn = np.abs(rn @ dn.T)
            ca = np.abs(ra @ da.T)
        ok = (d <= tau) & size_ok[members] & free_d[None, :]
        ok &= ~np.isfinite(cn) | (cn >= cos_gate)
        ok &= ~np.isfinite(ca) | (ca >= cos_gate)
        got: list[tuple[int, int]] = []
        score = 0.0
        if ok.any():
            rr, cc = linear_sum_assignment(np.where(ok, d, _BIG))
            for a_, b_ in zip(rr.tolist(), cc.tolist(), strict=True):
                if ok[a_, b_]:
                    got.append((int(members[a_]), int(b_)))
                    score += 1.0 - (d[a_, b_] / tau) ** 2
        return got, score

    for _ in range(p.droop_max_groups):
        ct = [(a_, b_) for a_, b_ in zip(*np.nonzero(cand & free_t[:, None] & free_d[None, :]), strict=True)]
        hyps: list[tuple[float, int, np.ndarray, list[tuple[int, int]], np.ndarray]] = []
        for x in range(len(ct)):
            j1, i1 = ct[x]
            for y in range(x + 1, len(ct)):
                j2, i2 = ct[y]
                if j1 == j2 or i1 == i2 or dtt[j1, j2] > p.droop_group_radius_mm:
                    continue
                if abs(dtt[j1, j2] - float(np.linalg.norm(dc[i1] - dc[i2]))) > 1.5 * tau:
                    continue
                if (
                    min(tl[j1], tl[j2]) < p.droop_min_length_mm
                    or min(dist[j1, i1], dist[j2, i2]) < p.droop_min_move_mm
                    or not (seed_rel[j1, i1] or seed_rel[j2, i2])
                ):
                    continue
                Tg = _group_motion_fit(tc[[j1, j2]], dc[[i1, i2]], axis_pt, up, p)
                if Tg is None:
                    continue
                near = np.minimum(dtt[j1], dtt[j2]) <= p.droop_group_radius_mm
                members = np.nonzero(near & free_t)[0]
                got, score = inliers(Tg, members)
                if len(got) >= p.droop_min_inliers:
                    hyps.append((score, len(hyps), members, got, Tg))
        found = False
        for _, _, members, got, Tg in sorted(hyps, key=lambda h: (-h[0], h[1]))[: p.droop_tries]:
            # refit on all the inliers (kept when it keeps at least as many), then the plausibility
            # checks of a droop on the final motion
            T2 = _group_motion_fit(tc[[a_ for a_, _ in got]], dc[[b_ for _, b_ in got]], axis_pt, up, p)
            options = [(got, Tg)]
            if T2 is not None:
                got2, _ = inliers(T2, members)
                if len(got2) >= len(got):
                    options.insert(0, (got2, T2))
            for got_, Tg_ in options:
                a_idx = [a_ for a_, _ in got_]
                b_idx = [b_ for _, b_ in got_]
                if _droop_plausible(Tg_, tc[a_idx], dc[b_idx], axis_pt, up, p):
                    got, Tg = got_, Tg_
                    break
            else:
                continue
            for a_, b_ in got:
                out[pool_t[a_]] = Tg
                free_t[a_] = False
                free_d[b_] = False
            found = True
            break
        if not found:
            break
    return out, pool_d


def _with_droop(
    C: np.ndarray,
    tracks: Sequence[TrackState],
    dets: Sequence[LeafDetection],
    moves: dict[int, np.ndarray],
    open_d: Sequence[int],
    scan_index: int,
    T: np.ndarray,
    p: TrackingParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Costs with the droop pass's groups: each moved track's column is the cheaper of its own and that
    of its prediction moved by its group's motion (position only: no orientation terms, no growth motion) plus
    ``droop_penalty``, for the detections ``open_d`` only (a moved track takes no detection that the
    first pass matched well). Returns (costs (M, N), track positions (N, 3) mm in the current frame, the
    moved ones where moved, (M, N) bool: the pairs whose cost is the moved one)."""
    Ti = np.linalg.inv(T)
    js = sorted(moves)
    shifted: list[TrackState] = []
    for j in js:
        t = tracks[j]
        Tm = Ti @ moves[j] @ T  # previous frame -> previous frame, so that cost_matrix's T applies
        shifted.append(
            replace(
                t,
                centroid_mm=_vec3(_apply(Tm, np.array(t.centroid_mm, dtype=float))),
                normal=_NAN3,  # a wilting leaflet also pitches and bends on its own: no orientation terms
                axis=_NAN3,
            )
        )
    Cm = cost_matrix(shifted, dets, scan_index=scan_index, transform=T, params=p, moved=True)
    out = C.copy()
    rows, cols = np.asarray(open_d, dtype=int), np.asarray(js, dtype=int)
    own, by_droop = C[np.ix_(rows, cols)], Cm[rows] + p.droop_penalty
    out[np.ix_(rows, cols)] = np.fmin(own, by_droop)
    via = np.zeros(C.shape, dtype=bool)
    via[np.ix_(rows, cols)] = by_droop < own
    tc = _apply(T, np.array([t.centroid_mm for t in tracks], dtype=float))
    tc[js] = _apply(T, np.array([t.centroid_mm for t in shifted], dtype=float))
    return out, tc, via


def _droop_axis(src: np.ndarray, axis_pt: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(rotation axis, outward direction) of a droop of the tracks at ``src`` (K, 3) mm: the horizontal
    axis across their mean outward direction from the plant axis through ``axis_pt``; None if that is
    undefined."""
    rad = src.mean(axis=0) - axis_pt
    rad = rad - (rad @ up) * up
    nr = float(np.linalg.norm(rad))
    if nr < 1e-6:
        return None
    u = rad / nr
    return np.cross(up, u), u


def _group_motion_fit(
    src: np.ndarray,
    dst: np.ndarray,
    axis_pt: np.ndarray,
    up: np.ndarray,
    p: TrackingParams,
) -> np.ndarray | None:
    """Droop motion (4, 4) of paired track/detection positions (K, 3) mm: a rotation about the
    horizontal axis across the tracks' mean outward direction plus a translation; None when the
    rotation exceeds ``droop_max_deg`` or the outward direction is undefined."""
    ax = _droop_axis(src, axis_pt, up)
    if ax is None:
        return None
    Tg, deg = fit_axis_rotation(src, dst, ax[0])
    if abs(deg) > p.droop_max_deg:
        return None
    return Tg


def droop_geometry(
    Tg: np.ndarray, src: np.ndarray, dst: np.ndarray, axis_pt: np.ndarray, up: np.ndarray
) -> tuple[float, float, float] | None:
    """How a group motion ``Tg`` (4, 4) of the tracks at ``src`` onto the detections ``dst`` ((K, 3)
    mm) looks as a droop: (mean motion along its rotation axis, mm; horizontal distance of that axis
    from the plant axis through ``axis_pt``, mm; height of the rotation axis above the group's mean
    height before and after, mm); None without a rotation."""
    R, t = Tg[:3, :3], Tg[:3, 3]
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(angle) x axis
    if float(np.linalg.norm(w)) < 1e-9:
        return None
    a = w / float(np.linalg.norm(w))
    u = np.cross(a, up)
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    q = np.linalg.lstsq(np.eye(3) - R, t - float(t @ a) * a, rcond=None)[0]  # a point on the axis
    side = float((dst.mean(axis=0) - src.mean(axis=0)) @ a)
    piv_r = abs(float((q - axis_pt) @ u))
    piv_dz = float((q - 0.5 * (src.mean(axis=0) + dst.mean(axis=0))) @ up)
    return side, piv_r, piv_dz


def _droop_plausible(
    Tg: np.ndarray, src: np.ndarray, dst: np.ndarray, axis_pt: np.ndarray, up: np.ndarray, p: TrackingParams
) -> bool:
    """A droop turns a compound leaf about its attachment: the rotation axis of ``Tg`` passes near the
    plant axis (``droop_pivot_radius_mm``) at about the height of the group (``droop_pivot_height_mm``
    from the mean height of the tracks ``src`` and their detections ``dst``, (K, 3) mm), and the leaf
    hardly moves along it (``droop_max_sideways_mm``); see :func:`droop_geometry`. (On the training
    seasons' true wilting groups: sideways within 23 mm, axis 1-66 mm from the plant axis, mostly
    within 50, and 9 mm below to 26 mm above the group.)"""
    g = droop_geometry(Tg, src, dst, axis_pt, up)
    if g is None:
        return False
    side, piv_r, piv_dz = g
    return (
        abs(side) <= p.droop_max_sideways_mm
        and piv_r <= p.droop_pivot_radius_mm
        and abs(piv_dz) <= p.droop_pivot_height_mm
    )


def local_motion(
    C: np.ndarray,
    res: np.ndarray,
    positions: np.ndarray,
    lengths: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    *,
    params: TrackingParams | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out motion consensus of neighbouring tracks.

    C : (M, N) costs; res : (M, N, 3) mm residuals of every pair against its prediction;
    positions : (N, 3) mm track positions (current frame); lengths : (N,) mm (NaN: unknown);
    rows, cols : an assignment (cols >= N: new track). Matches costing at most ``local_max_cost`` are
    evidence; track j gets shift_j = sum_k w_jk res_k / (sum_k w_jk + local_prior_weight) over the
    other matched tracks k, w_jk = exp(-d_jk^2 / (2 local_radius^2)) exp(-dlogL^2 / (2 s^2)) / (1 +
    cost_k / 6), and support_j = sum_k w_jk / (sum_k w_jk + local_prior_weight).
    Returns (shift (N, 3) mm, support (N,) in [0, 1)).
    """
    p = params or TrackingParams()
    n = C.shape[1]
    shift = np.zeros((n, 3))
    support = np.zeros(n)
    ev = [(int(i), int(j)) for i, j in zip(rows.tolist(), cols.tolist(), strict=True) if j < n]
    ev = [(i, j) for i, j in ev if np.isfinite(C[i, j]) and C[i, j] <= p.local_max_cost]
    if not ev:
        return shift, support
    ei = np.array([i for i, _ in ev])
    ej = np.array([j for _, j in ev])
    r_k = res[ei, ej]  # (K, 3)
    w_k = 1.0 / (1.0 + C[ei, ej] / 6.0)
    d2 = ((positions[:, None, :] - positions[None, ej, :]) ** 2).sum(-1)  # (N, K)
    logl = np.log(np.where(np.isfinite(lengths) & (lengths > 0), lengths, np.nan))
    dl = logl[:, None] - logl[None, ej]
    w = np.exp(-0.5 * d2 / p.local_radius_mm**2) * np.exp(
        -0.5 * np.nan_to_num(dl / p.local_size_log_sigma) ** 2
    )
    w = w * w_k[None, :]
    w[ej, np.arange(len(ej))] = 0.0  # leave one out: a track's own match is no evidence for itself
    ws = w.sum(axis=1)
    shift = (w @ r_k) / (ws + p.local_prior_weight)[:, None]
    support = ws / (ws + p.local_prior_weight)
    return shift, support


def _pair_refine(
    C: np.ndarray,
    tc: np.ndarray,
    dc: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    p: TrackingParams,
    unreliable: np.ndarray | None = None,
    new_cost: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise (second-order) consistency by local search on the first-order assignment.

    Objective: sum of the matched costs + the new-track cost per new track + ``pair_weight`` x sum over
    neighbouring matched tracks j, k of w_jk (1 - cos a_jk) / 2, a_jk the angle between the tracks'
    relative position and that of their detections (see ``TrackingParams.pair_weight``). Moves: two
    matched tracks swap detections; a detection moves to an unmatched track; a new-track detection
    takes a track whose detection then starts a new track. tc : (N, 3) track positions, dc : (M, 3)
    detection positions, both mm in the current frame; unreliable : (M,) bool, cut-off/hidden
    detections (their pair terms count ``pair_unreliable_factor`` times); new_cost : (M,) the cost of
    a new track per detection (default ``new_track_cost`` for all). Returns the improved (rows, cols)."""
    m, n = C.shape
    det_of: dict[int, int] = {}
    for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
        if j < n and np.isfinite(C[i, j]):
            det_of[int(j)] = int(i)
    d = np.linalg.norm(tc[:, None, :] - tc[None, :, :], axis=2)
    W = np.where(d >= p.pair_min_mm, np.exp(-0.5 * (d / p.pair_radius_mm) ** 2), 0.0)
    np.fill_diagonal(W, 0.0)
    W[W < 1e-3] = 0.0
    nbrs = [np.nonzero(W[j])[0].tolist() for j in range(n)]
    fin = np.isfinite(C)
    unrel = np.zeros(m, dtype=bool) if unreliable is None else np.asarray(unreliable, dtype=bool)
    nc = np.full(m, p.new_track_cost) if new_cost is None else np.asarray(new_cost, dtype=float)

    def pen(j: int, k: int, ij: int, ik: int) -> float:
        v = dc[ij] - dc[ik]
        u = tc[j] - tc[k]
        nv, nu = float(np.linalg.norm(v)), float(np.linalg.norm(u))
        if nv < 1e-9 or nu < 1e-9:
            return 0.0
        f = p.pair_unreliable_factor if (unrel[ij] or unrel[ik]) else 1.0
        return f * float(W[j, k]) * (1.0 - float(v @ u) / (nv * nu)) / 2.0

    def energy(S: set[int], a: dict[int, int]) -> float:
        """Unary cost of the tracks in S plus the pair terms touching S (each pair once)."""
        e = 0.0
        for j in S:
            if j not in a:
                continue
            e += float(C[a[j], j])
            for k in nbrs[j]:
                if k in a and (k not in S or k > j):
                    e += p.pair_weight * pen(j, k, a[j], a[k])
        return e

    def try_move(S: set[int], after: dict[int, int], new_delta: float) -> bool:
        nonlocal det_of
        if energy(S, after) + new_delta < energy(S, det_of) - 1e-9:
            det_of = after
            return True
        return False

    for _ in range(3):
        changed = False
        for j in range(n):
            if j not in det_of:
                # an unmatched track may take a neighbour's detection (the neighbour loses it)
                for k in nbrs[j] if p.pair_moves else []:
                    i = det_of.get(k)
                    if i is not None and fin[i, j]:
                        after = dict(det_of)
                        del after[k]
                        after[j] = i
                        if try_move({j, k}, after, 0.0):
                            changed = True
                            break
                continue
            i = det_of[j]
            for k in nbrs[j]:
                mk = det_of.get(k)
                if k > j and mk is not None and fin[mk, j] and fin[i, k]:
                    after = dict(det_of)
                    after[j], after[k] = mk, i
                    if try_move({j, k}, after, 0.0):
                        changed = True
                        i = det_of[j]
        # a detection that started a new track may take a track whose detection then starts one
        taken = set(det_of.values())
        for i in range(m) if p.pair_moves else []:
            if i in taken:
                continue
            for j in np.nonzero(fin[i])[0].tolist():
                if j in det_of:
                    after = dict(det_of)
                    after[j] = i
                    # detection i stops being a new track, j's detection starts one
                    if try_move({j}, after, float(nc[det_of[j]] - nc[i])):
                        taken = set(det_of.values())
                        changed = True
                        break
        if not changed:
            break
    out_cols = np.array([n + i for i in range(m)])  # default: each detection its own "new" column
    for j, i in det_of.items():
        out_cols[i] = j
    return np.arange(m), out_cols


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
    terms = _cost_terms(tracks, locatable, scan_index=scan_index, transform=T, params=p)
    C = terms[0]
    m, n = C.shape
    assignments: list[Assignment] = []
    matched_tracks: set[int] = set()
    carry: dict[str, Vec3] = {}
    if m:
        new_cost = np.full(m, p.new_track_cost)
        r, c = _solve(C, new_cost)
        lengths = np.array([t.length_mm for t in tracks], dtype=float)
        if p.local_motion and n >= 2:
            _, res, pos, _ = terms
            for _ in range(p.local_iterations):
                sh, sup = local_motion(C, res, pos, lengths, r, c, params=p)
                C = cost_matrix(
                    tracks, locatable, scan_index=scan_index, transform=T, params=p, shift=sh, support=sup
                )
                r, c = _solve(C, new_cost)
        if p.pair_weight > 0 and n >= 2:
            dc = np.array([d.centroid_mm for d in locatable], dtype=float)
            tc = _apply(T, np.array([t.centroid_mm for t in tracks], dtype=float))
            unrel = np.array([not d.size_reliable for d in locatable])
            r, c = _pair_refine(C, tc, dc, r, c, p, unrel, new_cost)
        via_droop: np.ndarray | None = None  # (M, N) the pairs whose cost came from the droop pass
        if p.droop_motion and n >= 2:
            moves, open_d = _droop_moves(tracks, locatable, C, r, c, T, scan_index, p)
            if moves:
                C, moved_tc, via_droop = _with_droop(C, tracks, locatable, moves, open_d, scan_index, T, p)
                r, c = _solve(C, new_cost)
                if p.pair_weight > 0:
                    dc = np.array([d.centroid_mm for d in locatable], dtype=float)
                    unrel = np.array([not d.size_reliable for d in locatable])
                    r, c = _pair_refine(C, moved_tc, dc, r, c, p, unrel, new_cost)
        if p.gap_carry_motion > 0 and n >= 2:
            # unmatched tracks follow their matched neighbours' unexplained motion
            sh, _ = local_motion(C, terms[1], terms[2], lengths, r, c, params=p)
            got = {
                int(j) for i, j in zip(r.tolist(), c.tolist(), strict=True) if j < n and np.isfinite(C[i, j])
            }
            for j in range(n):
                if j not in got and np.isfinite(sh[j]).all():
                    carry[tracks[j].track_id] = _vec3(p.gap_carry_motion * sh[j])
        L = np.where(np.isfinite(C), np.exp(-0.5 * np.minimum(C, 700.0)), 0.0)
        L_new_all = np.exp(-0.5 * new_cost)
        amb = _ambiguous(terms[3], r, c, p)
        row_sum = L.sum(axis=1)
        col_sum = L.sum(axis=0)
        for i, j in zip(r.tolist(), c.tolist(), strict=True):
            det = locatable[i]
            if j < n and np.isfinite(C[i, j]):
                lij = float(L[i, j])
                denom = float(row_sum[i] + col_sum[j] - lij) + float(L_new_all[i])
                conf = lij / denom if denom > 0 else 0.0
                drooped = via_droop is not None and bool(via_droop[i, j])
                assignments.append(
                    Assignment(det.index, tracks[j].track_id, float(conf), float(C[i, j]), drooped=drooped,
                               ambiguous=bool(amb[i, j]))
                )
                matched_tracks.add(j)
            elif det.valid:
                L_new = float(L_new_all[i])
                conf = L_new / (L_new + float(row_sum[i])) if L_new > 0 else 0.0
                assignments.append(Assignment(det.index, None, float(conf), float(new_cost[i])))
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
        carried_mm=carry,
    )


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
                    axis=d.axis
                    if np.isfinite(d.axis).all() and reliable
                    else _vec3(T[:3, :3] @ np.array(t.axis, dtype=float)),
                )
            )
        else:
            inactive = (k - t.last_seen_scan) >= result.inactive_after_scans or t.status == "inactive"
            out.append(
                TrackState(
                    track_id=t.track_id,
                    centroid_mm=_vec3(
                        _apply(T, np.array(t.centroid_mm))
                        + np.array(result.carried_mm.get(t.track_id, (0, 0, 0)))
                    ),
                    normal=_vec3(T[:3, :3] @ np.array(t.normal, dtype=float)),
                    length_mm=t.length_mm,
                    width_mm=t.width_mm,
                    last_seen_scan=t.last_seen_scan,
                    status="inactive" if inactive else "active",
                    axis=_vec3(T[:3, :3] @ np.array(t.axis, dtype=float)),
                )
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
                    last_seen_scan=k,
                    status="active",
                    axis=d.axis,
                )
            )
    return out
