"""Droop pass: follow the leaflets of a wilting (or recovering) compound leaf, which swing together.

A wilting compound leaf swings its leaflets down (and back up when it recovers) about a horizontal axis
near its attachment at the stem; its leaflets also pitch and bend on their own, so their normals and long
axes change a lot and the first pass leaves them unmatched. The tracks left unmatched or matched poorly
(cost > ``droop_weak_cost``) and the detections left over are registered in groups: seed motions from
two tentative pairs of mature, size-compatible leaflets (a rotation about the horizontal axis across the
pair's outward direction, plus a translation, :func:`fit_axis_rotation`), scored by their one-to-one
inliers within ``droop_inlier_mm``, refit on them and kept only if the motion is a plausible droop (its
axis passes near the stem, at about the group's height, with little sideways motion,
:func:`droop_geometry`). The group's tracks then compete, with the moved prediction and no orientation
terms (plus ``droop_penalty``), for the left-over detections only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.core.tracking.costs import cost_matrix, expected_log_growth, plant_axis_point, unit_rows
from service.core.tracking.params import TrackingParams
from service.core.tracking.pose import apply_transform
from service.core.tracking.types import BIG, NAN3, LeafDetection, TrackState, vec3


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


def droop_moves(
    tracks: Sequence[TrackState],
    dets: Sequence[LeafDetection],
    C: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    T: np.ndarray,
    scan_index: int,
    p: TrackingParams,
) -> tuple[dict[int, np.ndarray], list[int]]:
    """(track index -> (4, 4) extra motion (current frame) of the groups found by the droop pass; the
    detections open to them: those left unmatched or matched poorly by the first pass, whose assignment
    (``r``, ``c``) on the costs ``C`` (M, N) is given); ({}, []) when none is found."""
    pool_t, pool_d = _open_pools(tracks, C, r, c, scan_index, p)
    if len(pool_t) < p.droop.droop_min_inliers or len(pool_d) < p.droop.droop_min_inliers:
        return {}, []
    search = _DroopSearch([tracks[j] for j in pool_t], [dets[i] for i in pool_d], T, p)
    out: dict[int, np.ndarray] = {}
    for _ in range(p.droop.droop_max_groups):
        group = search.best_group(search.hypotheses())
        if group is None:
            break
        got, Tg = group
        for a_, b_ in got:
            out[pool_t[a_]] = Tg
            search.free_t[a_] = False
            search.free_d[b_] = False
    return out, pool_d


def _open_pools(
    tracks: Sequence[TrackState],
    C: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    scan_index: int,
    p: TrackingParams,
) -> tuple[list[int], list[int]]:
    """(tracks, detections) open to the droop pass: not in a first-pass match costing at most
    ``droop_weak_cost``; the tracks also seen within the last ``inactive_after_scans`` scans."""
    m, n = C.shape
    pairs = [
        (int(i), int(j))
        for i, j in zip(r.tolist(), c.tolist(), strict=True)
        if j < n and np.isfinite(C[i, j])
    ]
    strong = [(i, j) for i, j in pairs if C[i, j] <= p.droop.droop_weak_cost]
    st_t = {j for _, j in strong}
    st_d = {i for i, _ in strong}
    pool_t = [
        j for j in range(n)
        if j not in st_t and scan_index - tracks[j].last_seen_scan <= p.inactive_after_scans
    ]  # fmt: skip
    return pool_t, [i for i in range(m) if i not in st_d]


class _DroopSearch:
    """The open tracks and detections of one scan's droop pass (indices: positions in those lists),
    and which of them are still free."""

    def __init__(
        self, tracks: Sequence[TrackState], dets: Sequence[LeafDetection], T: np.ndarray, p: TrackingParams
    ) -> None:
        self.p = p
        R0 = T[:3, :3]
        self.tc = apply_transform(T, np.array([t.centroid_mm for t in tracks], dtype=float))
        self.tn = unit_rows(np.array([t.normal for t in tracks], dtype=float) @ R0.T)
        self.ta = unit_rows(np.array([t.axis for t in tracks], dtype=float) @ R0.T)
        self.tl = np.array([t.length_mm for t in tracks], dtype=float)
        self.dc = np.array([d.centroid_mm for d in dets], dtype=float)
        self.dn = unit_rows(np.array([d.normal for d in dets], dtype=float))
        rel = np.array([d.size_reliable for d in dets])
        self.da = unit_rows(np.array([d.axis for d in dets], dtype=float))
        self.da[~rel] = np.nan  # a cut-off / hidden leaf's axis is its visible part's: no check
        dl = np.array([d.length_mm for d in dets], dtype=float)
        self.size_ok, self.seed_rel, seed_ok = _size_masks(self.tl, dl, rel, p)
        self.dist = np.linalg.norm(self.tc[:, None, :] - self.dc[None, :, :], axis=2)
        cand = seed_ok & (self.dist <= p.droop.droop_max_shift_mm)
        # each track seeds motions with its droop_pairs_per_track nearest candidate detections only (the
        # seed search is quadratic in the tentative pairs)
        if cand.shape[1] > p.droop.droop_pairs_per_track:
            rank = np.argsort(np.argsort(np.where(cand, self.dist, np.inf), axis=1, kind="stable"), axis=1)
            cand &= rank < p.droop.droop_pairs_per_track
        self.cand = cand
        up = np.asarray(p.up, dtype=float)
        self.up = up / np.linalg.norm(up)
        self.axis_pt = plant_axis_point(self.dc, params=p)
        self.dtt = np.linalg.norm(self.tc[:, None, :] - self.tc[None, :, :], axis=2)
        self.tau = p.droop.droop_inlier_mm
        self.cos_gate = math.cos(math.radians(p.droop.droop_angle_gate_deg))
        self.free_t = np.ones(len(tracks), dtype=bool)
        self.free_d = np.ones(len(dets), dtype=bool)

    def inliers(self, Tg: np.ndarray, members: np.ndarray) -> tuple[list[tuple[int, int]], float]:
        """One-to-one inliers (track, detection) of the motion Tg among the tracks ``members``, and
        their score (a truncated quadratic of the residuals)."""
        mt = apply_transform(Tg, self.tc[members])
        d = np.linalg.norm(mt[:, None, :] - self.dc[None, :, :], axis=2)
        rn = unit_rows(self.tn[members] @ Tg[:3, :3].T)
        ra = unit_rows(self.ta[members] @ Tg[:3, :3].T)
        with np.errstate(invalid="ignore"):
            cn = np.abs(rn @ self.dn.T)
            ca = np.abs(ra @ self.da.T)
        ok = (d <= self.tau) & self.size_ok[members] & self.free_d[None, :]
        ok &= ~np.isfinite(cn) | (cn >= self.cos_gate)
        ok &= ~np.isfinite(ca) | (ca >= self.cos_gate)
        got: list[tuple[int, int]] = []
        score = 0.0
        if ok.any():
            rr, cc = linear_sum_assignment(np.where(ok, d, BIG))
            for a_, b_ in zip(rr.tolist(), cc.tolist(), strict=True):
                if ok[a_, b_]:
                    got.append((int(members[a_]), int(b_)))
                    score += 1.0 - (d[a_, b_] / self.tau) ** 2
        return got, score

    def hypotheses(self) -> list[tuple[float, int, np.ndarray, list[tuple[int, int]], np.ndarray]]:
        """Seed motions from two free tentative pairs of nearby, mature, moving tracks with at least
        ``droop_min_inliers`` inliers: (score, order, member tracks, inliers, motion (4, 4))."""
        dr = self.p.droop
        free = self.cand & self.free_t[:, None] & self.free_d[None, :]
        ct = [(a_, b_) for a_, b_ in zip(*np.nonzero(free), strict=True)]
        hyps: list[tuple[float, int, np.ndarray, list[tuple[int, int]], np.ndarray]] = []
        for x in range(len(ct)):
            j1, i1 = ct[x]
            for y in range(x + 1, len(ct)):
                j2, i2 = ct[y]
                if j1 == j2 or i1 == i2 or self.dtt[j1, j2] > dr.droop_group_radius_mm:
                    continue
                if abs(self.dtt[j1, j2] - float(np.linalg.norm(self.dc[i1] - self.dc[i2]))) > 1.5 * self.tau:
                    continue
                if (
                    min(self.tl[j1], self.tl[j2]) < dr.droop_min_length_mm
                    or min(self.dist[j1, i1], self.dist[j2, i2]) < dr.droop_min_move_mm
                    or not (self.seed_rel[j1, i1] or self.seed_rel[j2, i2])
                ):
                    continue
                Tg = _droop_fit(self.tc[[j1, j2]], self.dc[[i1, i2]], self.axis_pt, self.up, self.p)
                if Tg is None:
                    continue
                near = np.minimum(self.dtt[j1], self.dtt[j2]) <= dr.droop_group_radius_mm
                members = np.nonzero(near & self.free_t)[0]
                got, score = self.inliers(Tg, members)
                if len(got) >= dr.droop_min_inliers:
                    hyps.append((score, len(hyps), members, got, Tg))
        return hyps

    def best_group(
        self, hyps: list[tuple[float, int, np.ndarray, list[tuple[int, int]], np.ndarray]]
    ) -> tuple[list[tuple[int, int]], np.ndarray] | None:
        """The first of the ``droop_tries`` best hypotheses whose motion, refit on all its inliers
        (kept when it keeps at least as many) or as seeded, is a plausible droop: (inliers, motion)."""
        for _, _, members, got, Tg in sorted(hyps, key=lambda h: (-h[0], h[1]))[: self.p.droop.droop_tries]:
            T2 = _droop_fit(
                self.tc[[a_ for a_, _ in got]], self.dc[[b_ for _, b_ in got]], self.axis_pt, self.up, self.p
            )
            options = [(got, Tg)]
            if T2 is not None:
                got2, _ = self.inliers(T2, members)
                if len(got2) >= len(got):
                    options.insert(0, (got2, T2))
            for got_, Tg_ in options:
                a_idx = [a_ for a_, _ in got_]
                b_idx = [b_ for _, b_ in got_]
                if _droop_plausible(Tg_, self.tc[a_idx], self.dc[b_idx], self.axis_pt, self.up, self.p):
                    return got_, Tg_
        return None


def _size_masks(
    tl: np.ndarray, dl: np.ndarray, rel: np.ndarray, p: TrackingParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(size-compatible, a seed pair with a reliable size, a seed pair), each (N, M) bool, for tracks of
    length ``tl`` (N,) and detections of length ``dl`` (M,), ``rel`` (M,): the detection's size is
    reliable; against the size prior's z-score of one scan's growth."""
    e_lr, sd_lr = expected_log_growth(tl, np.ones(len(tl)), params=p)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = (np.log(dl[None, :] / tl[:, None]) - e_lr[:, None]) / sd_lr[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = dl[None, :] / tl[:, None]
    # a cut-off / hidden detection may look smaller, but not much (a missed leaf's track otherwise
    # lands on any small new leaf); the seed pairs of a motion need reliable sizes
    size_ok = ~np.isfinite(z) | (
        ((z >= -3.0) | (~rel[None, :] & (ratio >= p.size.min_size_ratio))) & (z <= 3.0)
    )
    zz = np.nan_to_num(z)
    seed_rel = size_ok & np.isfinite(z) & rel[None, :] & (np.abs(zz) <= p.droop.droop_seed_size_z)
    # a cut-off / hidden seed (one of the two at most) with a size not far below the track's
    seed_unrel = (
        np.isfinite(z)
        & ~rel[None, :]
        & (zz <= p.droop.droop_seed_size_z)
        & (ratio >= p.droop.droop_seed_min_ratio)
    )
    return size_ok, seed_rel, seed_rel | seed_unrel


def with_droop(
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
    of its prediction moved by its group's motion (position only: no orientation terms, no growth
    motion) plus ``droop_penalty``, for the detections ``open_d`` only (a moved track takes no detection
    that the first pass matched well). Returns (costs (M, N), track positions (N, 3) mm in the current
    frame, the moved ones where moved, (M, N) bool: the pairs whose cost is the moved one)."""
    Ti = np.linalg.inv(T)
    js = sorted(moves)
    shifted: list[TrackState] = []
    for j in js:
        t = tracks[j]
        Tm = Ti @ moves[j] @ T  # previous frame -> previous frame, so that cost_matrix's T applies
        shifted.append(
            replace(
                t,
                centroid_mm=vec3(apply_transform(Tm, np.array(t.centroid_mm, dtype=float))),
                normal=NAN3,  # a wilting leaflet also pitches and bends on its own: no orientation terms
                axis=NAN3,
            )
        )
    Cm = cost_matrix(shifted, dets, scan_index=scan_index, transform=T, params=p, moved=True)
    out = C.copy()
    rows, cols = np.asarray(open_d, dtype=int), np.asarray(js, dtype=int)
    own, by_droop = C[np.ix_(rows, cols)], Cm[rows] + p.droop.droop_penalty
    out[np.ix_(rows, cols)] = np.fmin(own, by_droop)
    via = np.zeros(C.shape, dtype=bool)
    via[np.ix_(rows, cols)] = by_droop < own
    tc = apply_transform(T, np.array([t.centroid_mm for t in tracks], dtype=float))
    tc[js] = apply_transform(T, np.array([t.centroid_mm for t in shifted], dtype=float))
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


def _droop_fit(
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
    if abs(deg) > p.droop.droop_max_deg:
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
    hardly moves along it (``droop_max_sideways_mm``); see :func:`droop_geometry`."""
    g = droop_geometry(Tg, src, dst, axis_pt, up)
    if g is None:
        return False
    side, piv_r, piv_dz = g
    return (
        abs(side) <= p.droop.droop_max_sideways_mm
        and piv_r <= p.droop.droop_pivot_radius_mm
        and abs(piv_dz) <= p.droop.droop_pivot_height_mm
    )
