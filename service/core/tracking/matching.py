"""One-to-one assignment of detections to tracks, and its refinements.

* :func:`solve_assignment`: Hungarian assignment with a private "new track" alternative per detection;
* :func:`local_motion`: leaflets of one compound leaf move together (the rachis grows, turns, rises), so
  each track's prediction is shifted by the leave-one-out weighted mean residual of its matched
  neighbours (near in space and size), and the position sigmas shrink where neighbours back the shift;
* :func:`pair_refine`: a local search over swaps and moves on cost + a pairwise term that penalises
  neighbouring tracks whose detections lie in another direction from each other than the tracks did;
* :func:`ambiguous_pairs`: matches that position and orientation alone would make otherwise.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.core.tracking.params import TrackingParams
from service.core.tracking.types import BIG


def solve_assignment(C: np.ndarray, new_track_cost: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment of rows (detections) to columns (tracks) or to a private "new" column;
    ``new_track_cost``: the cost of a new track, one for all or (M,) per detection."""
    m = C.shape[0]
    big = np.where(np.isfinite(C), C, BIG)
    dummy = np.full((m, m), BIG)
    np.fill_diagonal(dummy, np.broadcast_to(np.asarray(new_track_cost, dtype=float), (m,)))
    r, c = linear_sum_assignment(np.hstack([big, dummy]))
    return r, c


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
    ev = [(i, j) for i, j in ev if np.isfinite(C[i, j]) and C[i, j] <= p.local.local_max_cost]
    if not ev:
        return shift, support
    ei = np.array([i for i, _ in ev])
    ej = np.array([j for _, j in ev])
    r_k = res[ei, ej]  # (K, 3)
    w_k = 1.0 / (1.0 + C[ei, ej] / 6.0)
    d2 = ((positions[:, None, :] - positions[None, ej, :]) ** 2).sum(-1)  # (N, K)
    logl = np.log(np.where(np.isfinite(lengths) & (lengths > 0), lengths, np.nan))
    dl = logl[:, None] - logl[None, ej]
    w = np.exp(-0.5 * d2 / p.local.local_radius_mm**2) * np.exp(
        -0.5 * np.nan_to_num(dl / p.local.local_size_log_sigma) ** 2
    )
    w = w * w_k[None, :]
    w[ej, np.arange(len(ej))] = 0.0  # leave one out: a track's own match is no evidence for itself
    ws = w.sum(axis=1)
    shift = (w @ r_k) / (ws + p.local.local_prior_weight)[:, None]
    support = ws / (ws + p.local.local_prior_weight)
    return shift, support


def pair_refine(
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
    relative position and that of their detections (see :class:`~service.core.tracking.params.PairParams`).
    Moves: two matched tracks swap detections; a detection moves to an unmatched track; a new-track
    detection takes a track whose detection then starts a new track. tc : (N, 3) track positions, dc :
    (M, 3) detection positions, both mm in the current frame; unreliable : (M,) bool, cut-off/hidden
    detections (their pair terms count ``pair_unreliable_factor`` times); new_cost : (M,) the cost of a
    new track per detection (default ``new_track_cost`` for all). Returns the improved (rows, cols)."""
    m, n = C.shape
    search = _PairSearch(C, tc, dc, rows, cols, p, unreliable, new_cost)
    for _ in range(3):
        moved_tracks = search.track_moves()
        moved_new = search.new_track_moves()
        if not (moved_tracks or moved_new):
            break
    out_cols = np.array([n + i for i in range(m)])  # default: each detection its own "new" column
    for j, i in search.det_of.items():
        out_cols[i] = j
    return np.arange(m), out_cols


class _PairSearch:
    """The state of :func:`pair_refine`'s local search: ``det_of`` (matched track -> its detection)."""

    def __init__(
        self,
        C: np.ndarray,
        tc: np.ndarray,
        dc: np.ndarray,
        rows: np.ndarray,
        cols: np.ndarray,
        p: TrackingParams,
        unreliable: np.ndarray | None,
        new_cost: np.ndarray | None,
    ) -> None:
        self.C, self.tc, self.dc, self.p = C, tc, dc, p
        self.m, self.n = C.shape
        self.det_of: dict[int, int] = {}
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
            if j < self.n and np.isfinite(C[i, j]):
                self.det_of[int(j)] = int(i)
        d = np.linalg.norm(tc[:, None, :] - tc[None, :, :], axis=2)
        W = np.where(d >= p.pair.pair_min_mm, np.exp(-0.5 * (d / p.pair.pair_radius_mm) ** 2), 0.0)
        np.fill_diagonal(W, 0.0)
        W[W < 1e-3] = 0.0
        self.W = W
        self.nbrs = [np.nonzero(W[j])[0].tolist() for j in range(self.n)]
        self.fin = np.isfinite(C)
        self.unrel = (
            np.zeros(self.m, dtype=bool) if unreliable is None else np.asarray(unreliable, dtype=bool)
        )
        self.nc = (
            np.full(self.m, p.matching.new_track_cost)
            if new_cost is None
            else np.asarray(new_cost, dtype=float)
        )

    def pen(self, j: int, k: int, ij: int, ik: int) -> float:
        """Pair term of tracks j, k matched to detections ij, ik (without ``pair_weight``)."""
        v = self.dc[ij] - self.dc[ik]
        u = self.tc[j] - self.tc[k]
        nv, nu = float(np.linalg.norm(v)), float(np.linalg.norm(u))
        if nv < 1e-9 or nu < 1e-9:
            return 0.0
        f = self.p.pair.pair_unreliable_factor if (self.unrel[ij] or self.unrel[ik]) else 1.0
        return f * float(self.W[j, k]) * (1.0 - float(v @ u) / (nv * nu)) / 2.0

    def energy(self, S: set[int], a: dict[int, int]) -> float:
        """Unary cost of the tracks in S plus the pair terms touching S (each pair once)."""
        e = 0.0
        for j in S:
            if j not in a:
                continue
            e += float(self.C[a[j], j])
            for k in self.nbrs[j]:
                if k in a and (k not in S or k > j):
                    e += self.p.pair.pair_weight * self.pen(j, k, a[j], a[k])
        return e

    def try_move(self, S: set[int], after: dict[int, int], new_delta: float) -> bool:
        """Take ``after`` when it lowers the energy of the tracks ``S`` (plus ``new_delta``)."""
        if self.energy(S, after) + new_delta < self.energy(S, self.det_of) - 1e-9:
            self.det_of = after
            return True
        return False

    def track_moves(self) -> bool:
        """One sweep over the tracks: an unmatched track may take a neighbour's detection, matched
        neighbours may swap detections. Whether anything moved."""
        changed = False
        for j in range(self.n):
            if j not in self.det_of:
                changed = self._take_from_neighbour(j) or changed
            else:
                changed = self._swaps(j) or changed
        return changed

    def _take_from_neighbour(self, j: int) -> bool:
        for k in self.nbrs[j] if self.p.pair.pair_moves else []:
            i = self.det_of.get(k)
            if i is not None and self.fin[i, j]:
                after = dict(self.det_of)
                del after[k]  # the neighbour loses its detection
                after[j] = i
                if self.try_move({j, k}, after, 0.0):
                    return True
        return False

    def _swaps(self, j: int) -> bool:
        changed = False
        i = self.det_of[j]
        for k in self.nbrs[j]:
            mk = self.det_of.get(k)
            if k > j and mk is not None and self.fin[mk, j] and self.fin[i, k]:
                after = dict(self.det_of)
                after[j], after[k] = mk, i
                if self.try_move({j, k}, after, 0.0):
                    changed = True
                    i = self.det_of[j]
        return changed

    def new_track_moves(self) -> bool:
        """A detection that started a new track may take a track whose detection then starts one."""
        changed = False
        taken = set(self.det_of.values())
        for i in range(self.m) if self.p.pair.pair_moves else []:
            if i in taken:
                continue
            for j in np.nonzero(self.fin[i])[0].tolist():
                if j in self.det_of:
                    after = dict(self.det_of)
                    after[j] = i
                    # detection i stops being a new track, j's detection starts one
                    if self.try_move({j}, after, float(self.nc[self.det_of[j]] - self.nc[i])):
                        taken = set(self.det_of.values())
                        changed = True
                        break
        return changed


def ambiguous_pairs(G: np.ndarray, rows: np.ndarray, cols: np.ndarray, p: TrackingParams) -> np.ndarray:
    """(M, N) bool, True at the matched pairs (``rows[k]``, ``cols[k]``) that some other track fits the
    detection, or some other detection the track, better by more than ``ambiguous_margin`` by position
    and orientation alone (``G``: the cost without the size terms, after the pose correction; also
    where geometry alone gates the pair out but not an alternative). A match that only the size terms
    (or a later pass: local motion, droop) prefer carries no identity evidence of its own, so its size
    change is no evidence of a shrink."""
    m, n = G.shape
    out = np.zeros((m, n), dtype=bool)
    if p.matching.ambiguous_margin is None or m == 0 or n < 1:
        return out
    for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
        if j >= n:
            continue
        alt = min(np.delete(G[i, :], j).min(initial=np.inf), np.delete(G[:, j], i).min(initial=np.inf))
        if np.isfinite(alt):
            out[i, j] = bool(alt - G[i, j] < -p.matching.ambiguous_margin)  # G[i, j] = inf: ambiguous too
    return out
