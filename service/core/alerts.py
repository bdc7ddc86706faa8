"""Alert rules on leaf and plant series (pure: numpy/scipy via service.core.growth).

Rules (thresholds in :class:`AlertRules`, stored per farm as ``to_dict()`` JSON):

``leaf_shrink``
    Between the two newest VALID observations of a leaf (valid: finite value and none of the flags
    ``border``, ``occluded``, ``too_few_points``, ``fit_failed``, ``end_filled``; invalid ones in between
    are skipped),
    the size dropped by more than ``max(min_drop_fraction * previous, sigma_factor * sqrt(s1^2 + s2^2))``
    (rule ``"drop"``; with ``lookback_scans`` = N > 1 the newest value is also compared with the mean
    -- or the largest, ``lookback_mode`` -- of the last N valid values, which catches a shrink spread
    over two scans; on by default with N = 2 and the mean, which on the simulator raised the recall of
    >= 10 % shrinks from 0.84 to 0.90 at the same precision; ``lookback_scans=1`` is the strict
    consecutive-pair rule); or, with ``use_model_band`` and at least ``band_min_points`` earlier valid
    observations, the newest value lies below the ``sigma_factor`` prediction band of a logistic model
    fitted to the earlier valid observations AND is lower than the previous valid value by more than
    ``band_min_drop_sigmas`` combined sigmas (rule ``"below_band"``; the second condition keeps a leaf
    that merely grows slower than predicted, or stays at an already-alerted low size, from raising).
    An occluded or truncated (border) observation never raises an alert: a drop whose newer point is
    flagged is ignored, and a flagged point is never the "previous" value either.
    An observation flagged ``ambiguous`` by the tracker (another leaf fits it better by position and
    orientation: the link rests on the size terms, ``service.core.tracking.Assignment.ambiguous``) raises
    no alert either, unless ``ignore_ambiguous`` is off; it still counts as the previous value and in
    the growth models. Through the whole pipeline (held-out seeds 0/5/6) this cut false shrink alerts
    from 22.3 to 13.5 per 1000 healthy leaf-weeks with the classical detector (precision 0.63 -> 0.73,
    recall 0.40 -> 0.39) and from 1.1 to 0.5 with true masks (precision 0.97 -> 0.99, recall unchanged).
    Both rules also want the leaf's WIDTH (``SeriesPoint.width_mm``, where both observations have one)
    to have dropped by at least ``width_drop_ratio`` (0.5) x the length's drop fraction against the same
    reference: a curling, wilting or damaged leaf gets narrower as it gets shorter, whereas a mask that
    lost the leaf's tip, or took a piece of a neighbour the week before, changes the length but hardly the
    width. On simulated seasons through the whole pipeline (``bench/alerts_pipeline.py``, held-out seeds
    0/5/6) this cut false shrink alerts from 44.0 to 21.7 per 1000 healthy leaf-weeks with the classical
    detector (precision 0.49 -> 0.64, recall 0.43 -> 0.41) and from 3.7 to 1.1 with true masks
    (precision 0.91 -> 0.97, recall unchanged). It misses a leaf that only loses its tip (a broken or
    eaten tip keeps the width): a farm that wants those sets ``width_drop_ratio`` 0 (length alone).
    With ``confirm_scans`` = N > 0 (off by default) a drop is raised only at the N-th valid scan after
    it, when those scans stay below the previous value by the rule's margin too: a one-scan dip (a mask
    error, a wilting leaf that recovers) then raises nothing, at the cost of a week's delay and of the
    shrinks whose next scans are flagged (``bench/alerts_pipeline.py``, held-out seasons: false alerts
    29.9 -> 4.9 per 1000 healthy leaf-weeks with the classical detector, recall 0.28 -> 0.14).
    With ``visit_minutes`` > 0 (off by default) the scans of a plant within that many minutes of a
    visit's first scan are one visit (a robot that shoots several views per round): the rule takes one size
    per leaf and visit, of the sizes it trusts the one with the smallest sigma, so two views of one visit
    are never compared (on the simulator's three-view seasons, 89 of 274 classical candidates would be).
``height_drop``
    The plant height dropped between the two newest valid points by more than
    ``max(height_drop_fraction * previous, sigma_factor * sqrt(s1^2 + s2^2))``.
``leaf_disappeared``
    A track has not been seen for ``disappear_after_scans`` scans (matches the tracker's
    ``inactive_after_scans``).
``overdue_scan``
    No scan of the plant for more than ``overdue_days`` days.
``leaf_wilting``
    At least ``wilt_min_leaflets`` leaflets of the plant were linked in the newest scan by the tracker's
    droop pass (their compound leaf swung down, or back up, about the stem with them): wilting or
    recovering. Those observations carry the flag ``drooped`` and raise no ``leaf_shrink``.

The functions only *propose* candidates about the newest point (``newest_only=True``, the worker's
use), or about every point of a series (``newest_only=False``, for benchmarks and back-fills). They keep
no state: flicker control -- at most one OPEN alert per (leaf or plant, kind), a new candidate while one
is open only updates its evidence, closing when the condition clears -- belongs to the database layer.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from datetime import datetime
from typing import Any, Literal

import numpy as np

from service.core.growth import LogisticModel, as_utc, days_since, fit_logistic
from service.core.types import UNTRUSTED_SIZE_FLAGS

AlertKind = Literal["leaf_shrink", "height_drop", "leaf_disappeared", "overdue_scan", "leaf_wilting"]


@dataclass(frozen=True)
class AlertRules:
    """Thresholds of the alert rules (see the module docstring). Stored per farm."""

    min_drop_fraction: float = 0.10
    sigma_factor: float = 3.0
    use_model_band: bool = True
    height_drop_fraction: float = 0.10
    disappear_after_scans: int = 2
    disappear_min_observations: int = 2  # a track seen fewer times is a stray detection, not a leaf to miss
    # also report a leaf whose last place is now hidden behind nearer leaves (it may still be there):
    # finds twice the pruned leaves on simulated seasons, at half the precision (bench/disappear.py)
    disappear_if_hidden: bool = False
    overdue_days: float = 8.0
    band_min_points: int = 5  # earlier valid observations needed before the model band is used
    band_min_drop_sigmas: float = 1.0  # a below-band value must also drop by this many sigmas
    min_sigma_mm: float = 0.5  # floor for missing/zero per-observation sigmas
    lookback_scans: int = 2  # also compare with a reference over the last N valid values (1: off)
    lookback_mode: str = "mean"  # that reference: "mean" (with the mean's sigma) or "max"
    # raise a shrink only once the next N valid observations stay below the previous size too (a week
    # later per scan; mask errors and wilting pass, a shrink stays); 0: raise on the drop itself
    confirm_scans: int = 0
    # a length drop (rules "drop" and "below_band") is raised only when the leaf's width, where both
    # observations have one, dropped too, by at least this share of the length's drop fraction: a curling,
    # wilting or damaged leaf gets narrower as it gets shorter, while a mask that lost a leaf's tip (or
    # took a neighbour's piece the week before) changes its length, not its width. 0: length alone
    width_drop_ratio: float = 0.5
    # leaf_wilting: at least this many leaflets of a plant linked by the tracker's droop pass in one scan
    # (they swung down, or back up, together); 0: off
    wilt_min_leaflets: int = 3  # (2: more wilting onsets found, more false ones; chosen on training seeds)
    # an observation the tracker linked to its leaf against the geometry (flag "ambiguous": another
    # leaf fits it better by position and orientation, the link rests on its size) raises no leaf_shrink;
    # False: it does
    ignore_ambiguous: bool = True
    # a robot that shoots several views of a plant per round: scans of a plant at most this many minutes
    # after the first scan of a visit belong to that visit. The shrink rule then takes one size per leaf and
    # visit (``visit_representative``) and the tracker counts visits, not scans (its unseen-scan counts,
    # the leaf_disappeared rule). 0 (the default): every scan is a visit of its own
    visit_minutes: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_drop_fraction < 1.0 and 0.0 <= self.height_drop_fraction < 1.0):
            raise ValueError("drop fractions must be in [0, 1)")
        if self.sigma_factor < 0 or self.band_min_drop_sigmas < 0 or self.min_sigma_mm < 0:
            raise ValueError("sigma factors must be >= 0")
        if self.disappear_min_observations < 1:
            raise ValueError("disappear_min_observations >= 1 required")
        if self.disappear_after_scans < 1 or self.band_min_points < 4 or self.lookback_scans < 1:
            raise ValueError("disappear_after_scans >= 1, lookback_scans >= 1, band_min_points >= 4 required")
        if not 0.0 <= self.width_drop_ratio <= 2.0:
            raise ValueError("width_drop_ratio must be in [0, 2]")
        if self.confirm_scans < 0 or self.wilt_min_leaflets < 0:
            raise ValueError("confirm_scans >= 0 and wilt_min_leaflets >= 0 required")
        if self.lookback_mode not in ("mean", "max"):
            raise ValueError("lookback_mode must be 'mean' or 'max'")
        if self.overdue_days <= 0:
            raise ValueError("overdue_days must be > 0")
        if not 0.0 <= self.visit_minutes <= 24 * 60:
            raise ValueError("visit_minutes must be in [0, 1440]")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AlertRules:
        """Build from stored JSON; unknown keys are ignored, missing ones take the defaults."""
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in d and d[f.name] is not None:
                v = d[f.name]
                if f.type in ("bool", bool):
                    if not isinstance(v, bool):
                        raise ValueError(f"{f.name} must be a boolean")
                    kw[f.name] = v
                elif f.type in ("int", int):
                    kw[f.name] = int(v)
                elif f.type in ("str", str):
                    kw[f.name] = str(v)
                else:
                    kw[f.name] = float(v)
        return cls(**kw)


@dataclass(frozen=True)
class SeriesPoint:
    """One observation of a leaf size or plant height. captured_at: UTC; sigma_mm: 1-sigma uncertainty."""

    scan_id: str
    captured_at: datetime
    value_mm: float
    sigma_mm: float
    flags: tuple[str, ...] = ()
    width_mm: float = math.nan  # the leaf's width in the same observation (leaf series; NaN: unknown)

    @property
    def valid(self) -> bool:
        return math.isfinite(self.value_mm) and not (UNTRUSTED_SIZE_FLAGS & set(self.flags))

    def to_dict(self) -> dict[str, Any]:
        return {
            "scan_id": self.scan_id,
            "captured_at": as_utc(self.captured_at).isoformat(),
            "value_mm": self.value_mm if math.isfinite(self.value_mm) else None,
            "sigma_mm": self.sigma_mm if math.isfinite(self.sigma_mm) else None,
            "flags": list(self.flags),
        }


@dataclass(frozen=True)
class AlertCandidate:
    """A proposed alert. ``evidence`` is JSON-ready (values, ISO dates, scan ids, sigmas, threshold)."""

    kind: AlertKind
    message: str
    evidence: dict[str, Any] = field(default_factory=dict)
    scan_id: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "message": self.message,
            "evidence": self.evidence,
            "scan_id": self.scan_id,
        }


# ----------------------------------------------------------------------------------------------------


def _sigma(p: SeriesPoint, rules: AlertRules) -> float:
    s = p.sigma_mm
    return max(s, rules.min_sigma_mm) if math.isfinite(s) else rules.min_sigma_mm


def _sorted(points: Sequence[SeriesPoint]) -> list[SeriesPoint]:
    return sorted(points, key=lambda p: as_utc(p.captured_at))


def visit_index(times: Sequence[datetime], minutes: float) -> list[int]:
    """0-based visit of each of ``times`` (ascending): a visit starts at the first scan more than
    ``minutes`` after the start of the one before (0: scans at the same instant share a visit)."""
    out: list[int] = []
    start: datetime | None = None
    for t in times:
        u = as_utc(t)
        if start is None or (u - start).total_seconds() > 60.0 * minutes:
            start = u
            out.append(out[-1] + 1 if out else 0)
        else:
            out.append(out[-1])
    return out


def visit_representative(points: Sequence[SeriesPoint], rules: AlertRules) -> SeriesPoint:
    """The one size of a visit's views (``points``, at least one) that the shrink rule judges: of the valid
    ones, the one with the smallest sigma; the newest when none is valid."""
    usable = [p for p in points if p.valid]
    if not usable:
        return _sorted(points)[-1]
    return min(usable, key=lambda p: p.sigma_mm if math.isfinite(p.sigma_mm) else math.inf)


def one_per_visit(points: Sequence[SeriesPoint], rules: AlertRules) -> list[SeriesPoint]:
    """``points`` in time order with one point per visit (``rules.visit_minutes``; 0: all of them)."""
    pts = _sorted(points)
    if rules.visit_minutes <= 0 or len(pts) < 2:
        return pts
    groups: dict[int, list[SeriesPoint]] = {}
    for v, p in zip(visit_index([p.captured_at for p in pts], rules.visit_minutes), pts, strict=True):
        groups.setdefault(v, []).append(p)
    return [visit_representative(g, rules) for _v, g in sorted(groups.items())]


def _point_ev(p: SeriesPoint, rules: AlertRules) -> dict[str, Any]:
    ev = {
        "scan_id": p.scan_id,
        "captured_at": as_utc(p.captured_at).isoformat(),
        "value_mm": round(float(p.value_mm), 3),
        "sigma_mm": round(_sigma(p, rules), 3),
        "flags": list(p.flags),
    }
    if math.isfinite(p.width_mm):
        ev["width_mm"] = round(float(p.width_mm), 3)
    return ev


def _width_check(
    prev: SeriesPoint, cur: SeriesPoint, drop_fraction: float, rules: AlertRules
) -> tuple[bool, float]:
    """(the width agrees with the length's drop, the width's drop fraction or NaN). Agrees when the rule is
    off, when either width is unknown, or when the width dropped by >= ``width_drop_ratio`` x the length's
    drop fraction."""
    if not (math.isfinite(prev.width_mm) and math.isfinite(cur.width_mm) and prev.width_mm > 0):
        return True, math.nan
    w_drop = (prev.width_mm - cur.width_mm) / prev.width_mm
    return rules.width_drop_ratio <= 0 or w_drop >= rules.width_drop_ratio * drop_fraction, w_drop


def _width_text(prev: SeriesPoint, cur: SeriesPoint) -> str:
    """``"; width 27.3 -> 23.0 mm"`` for an alert message, or "" when a width is unknown."""
    if math.isfinite(prev.width_mm) and math.isfinite(cur.width_mm):
        return f"; width {prev.width_mm:.1f} -> {cur.width_mm:.1f} mm"
    return ""


def _drop_check(
    prev: SeriesPoint, cur: SeriesPoint, fraction: float, rules: AlertRules
) -> tuple[bool, float, float, float]:
    """(raised, drop_mm, threshold_mm, combined_sigma_mm)."""
    s = math.hypot(_sigma(prev, rules), _sigma(cur, rules))
    thr = max(fraction * prev.value_mm, rules.sigma_factor * s)
    drop = prev.value_mm - cur.value_mm
    return drop > thr, drop, thr, s


def _lookback_ref(recent: list[SeriesPoint], rules: AlertRules) -> SeriesPoint:
    """Reference over the last valid points: the largest (``lookback_mode="max"``) or their mean with
    the mean's sigma (``"mean"``; unbiased by a single high outlier)."""
    if rules.lookback_mode == "max":
        return max(recent, key=lambda p: p.value_mm)
    sig = math.sqrt(sum(_sigma(p, rules) ** 2 for p in recent)) / len(recent)
    last = recent[-1]
    val = float(np.mean([p.value_mm for p in recent]))
    width = float(np.mean([p.width_mm for p in recent]))  # NaN when one is unknown
    return SeriesPoint("+".join(p.scan_id for p in recent), last.captured_at, val, sig, (), width)


def _iter_targets(pts: list[SeriesPoint], newest_only: bool) -> range:
    return range(len(pts) - 1, len(pts)) if newest_only else range(len(pts))


def _judged(
    pts: list[SeriesPoint], newest_only: bool
) -> Iterator[tuple[int, SeriesPoint, list[SeriesPoint]]]:
    """(index, point, earlier valid points) for each valid point to judge that has a valid predecessor."""
    for i in _iter_targets(pts, newest_only):
        cur = pts[i]
        if not cur.valid:
            continue
        earlier = [p for p in pts[:i] if p.valid]
        if earlier:
            yield i, cur, earlier


def _fmt_date(p: SeriesPoint) -> str:
    return as_utc(p.captured_at).date().isoformat()


def evaluate_leaf(
    points: Sequence[SeriesPoint], rules: AlertRules | None = None, *, newest_only: bool = True
) -> list[AlertCandidate]:
    """``leaf_shrink`` candidates for one leaf's size series (any order; sorted by ``captured_at``).

    newest_only : only judge the newest point (the alert is about the latest scan); False judges every
    point against the points before it (benchmarks). At most one candidate per judged point.
    With ``rules.confirm_scans`` = N > 0 a drop found at a point is proposed at the N-th valid point
    after it, and only when those N points all stay below the drop's previous value by the rule's margin
    (evidence ``confirmed_by``). With ``rules.visit_minutes`` > 0 the points of one visit (several views
    of the plant in one round) count as one, :func:`visit_representative`: a candidate is then about that
    point's scan, which need not be the visit's newest.
    """
    r = rules or AlertRules()
    pts = one_per_visit(points, r)  # sorted; several views of one visit: one size
    if r.confirm_scans == 0:
        return [c for i, _cur, earlier in _judged(pts, newest_only) if (c := _judge(pts, i, earlier, r))]
    valid = [i for i, p in enumerate(pts) if p.valid]
    rank = {i: k for k, i in enumerate(valid)}
    out: list[AlertCandidate] = []
    for i in _iter_targets(pts, newest_only):
        k = rank.get(i)
        if k is None or k < r.confirm_scans + 1:
            continue
        d = valid[k - r.confirm_scans]
        c = _judge(pts, d, [pts[j] for j in valid[: k - r.confirm_scans]], r)
        if c is None:
            continue
        later = [pts[j] for j in valid[k - r.confirm_scans + 1 : k + 1]]
        ref = float(c.evidence["previous"]["value_mm"])
        margin = float(c.evidence["confirm_margin_mm"])
        if all(ref - q.value_mm > margin for q in later):
            last = later[-1]
            msg = f"{c.message}; still {last.value_mm:.1f} mm on {_fmt_date(last)}"
            ev = {**c.evidence, "confirmed_by": [_point_ev(q, r) for q in later]}
            out.append(replace(c, message=msg, evidence=ev, scan_id=last.scan_id))
    return out


def _judge(
    pts: list[SeriesPoint], i: int, earlier: list[SeriesPoint], r: AlertRules
) -> AlertCandidate | None:
    """The shrink candidate (or None) of the valid point ``pts[i]`` against ``earlier`` (the valid points
    before it, at least one)."""
    cur = pts[i]
    if r.ignore_ambiguous and "ambiguous" in cur.flags:
        return None  # the link to this leaf rests on the size itself: no evidence of a shrink
    prev = earlier[-1]
    raised, drop, thr, s = _drop_check(prev, cur, r.min_drop_fraction, r)
    if not raised and r.lookback_scans > 1 and len(earlier) > 1:
        ref = _lookback_ref(earlier[-r.lookback_scans :], r)
        raised2, drop2, thr2, s2 = _drop_check(ref, cur, r.min_drop_fraction, r)
        if raised2:
            prev, raised, drop, thr, s = ref, raised2, drop2, thr2, s2
    width_ok, w_drop = _width_check(prev, cur, drop / prev.value_mm if prev.value_mm > 0 else 0.0, r)
    if not width_ok:
        return None  # shorter but not narrower: a measurement (mask) change more likely than a shrink
    skipped = [p.scan_id for p in pts[:i] if not p.valid and as_utc(p.captured_at) > as_utc(prev.captured_at)]
    base: dict[str, Any] = {
        "previous": _point_ev(prev, r),
        "current": _point_ev(cur, r),
        "drop_mm": round(drop, 3),
        "drop_fraction": round(drop / prev.value_mm, 4) if prev.value_mm > 0 else None,
        "threshold_mm": round(thr, 3),
        "combined_sigma_mm": round(s, 3),
        "min_drop_fraction": r.min_drop_fraction,
        "sigma_factor": r.sigma_factor,
        "skipped_invalid_scans": skipped,
    }
    if math.isfinite(w_drop):
        base["width_drop_fraction"] = round(w_drop, 4)
        base["width_drop_ratio"] = r.width_drop_ratio
    if raised:
        msg = (
            f"Leaf shrank from {prev.value_mm:.1f} mm ({_fmt_date(prev)}) to {cur.value_mm:.1f} mm "
            f"({_fmt_date(cur)}): -{drop:.1f} mm ({100 * drop / max(prev.value_mm, 1e-9):.0f} %), "
            f"threshold {thr:.1f} mm{_width_text(prev, cur)}"
        )
        if r.confirm_scans:
            base["confirm_margin_mm"] = round(thr, 3)
        return AlertCandidate("leaf_shrink", msg, {"rule": "drop", **base}, cur.scan_id)
    if not r.use_model_band or len(earlier) < r.band_min_points:
        return None
    if drop <= r.band_min_drop_sigmas * s:
        return None
    t = days_since([p.captured_at for p in earlier] + [cur.captured_at])
    model = fit_logistic(t[:-1], [p.value_mm for p in earlier], sigma=[_sigma(p, r) for p in earlier])
    if not isinstance(model, LogisticModel):
        return None
    lo, hi = model.prediction_band(t[-1], k=r.sigma_factor, sigma=_sigma(cur, r))
    if cur.value_mm >= float(lo[0]):
        return None
    pred = float(model.predict(t[-1])[0])
    msg = (
        f"Leaf measured {cur.value_mm:.1f} mm on {_fmt_date(cur)}, below the growth model's band "
        f"({float(lo[0]):.1f}-{float(hi[0]):.1f} mm, expected {pred:.1f} mm) and "
        f"{drop:.1f} mm below the previous scan{_width_text(prev, cur)}"
    )
    if r.confirm_scans:
        base["confirm_margin_mm"] = round(r.band_min_drop_sigmas * s, 3)
    ev = {
        "rule": "below_band",
        **base,
        "band": {
            "lo_mm": round(float(lo[0]), 3),
            "hi_mm": round(float(hi[0]), 3),
            "predicted_mm": round(pred, 3),
            "k": r.sigma_factor,
        },
        "model": model.to_dict(),
    }
    return AlertCandidate("leaf_shrink", msg, ev, cur.scan_id)


def evaluate_height(
    points: Sequence[SeriesPoint], rules: AlertRules | None = None, *, newest_only: bool = True
) -> list[AlertCandidate]:
    """``height_drop`` candidates for a plant-height series (same validity and drop rule as leaves,
    with ``height_drop_fraction``)."""
    r = rules or AlertRules()
    pts = _sorted(points)
    out: list[AlertCandidate] = []
    for _, cur, earlier in _judged(pts, newest_only):
        prev = earlier[-1]
        raised, drop, thr, s = _drop_check(prev, cur, r.height_drop_fraction, r)
        if raised:
            msg = (
                f"Plant height dropped from {prev.value_mm:.1f} mm ({_fmt_date(prev)}) to "
                f"{cur.value_mm:.1f} mm ({_fmt_date(cur)}): -{drop:.1f} mm, threshold {thr:.1f} mm"
            )
            ev = {
                "rule": "drop",
                "previous": _point_ev(prev, r),
                "current": _point_ev(cur, r),
                "drop_mm": round(drop, 3),
                "threshold_mm": round(thr, 3),
                "combined_sigma_mm": round(s, 3),
                "height_drop_fraction": r.height_drop_fraction,
                "sigma_factor": r.sigma_factor,
            }
            out.append(AlertCandidate("height_drop", msg, ev, cur.scan_id))
    return out


def evaluate_wilting(
    drooped: Sequence[str],
    rules: AlertRules | None = None,
    *,
    scan_id: str | None = None,
    captured_at: datetime | None = None,
) -> list[AlertCandidate]:
    """``leaf_wilting`` when at least ``wilt_min_leaflets`` leaflets of one plant (``drooped``: their names
    or ids) were linked in this scan by the tracker's droop pass: they swung down (or back up) together
    about the stem since the last scan, as the leaflets of a wilting (or recovering) compound leaf do.
    A sign to check the plant's water, not a diagnosis."""
    r = rules or AlertRules()
    names = sorted(dict.fromkeys(str(x) for x in drooped))
    if r.wilt_min_leaflets == 0 or len(names) < r.wilt_min_leaflets:
        return []
    on = f" on {as_utc(captured_at).date().isoformat()}" if captured_at is not None else ""
    msg = (
        f"{len(names)} leaflets ({', '.join(names[:6])}{', ...' if len(names) > 6 else ''}) swung down or up "
        f"together since the last scan{on}: a compound leaf wilting, or recovering"
    )
    ev = {
        "rule": "droop",
        "leaves": names,
        "n_leaflets": len(names),
        "wilt_min_leaflets": r.wilt_min_leaflets,
    }
    return [AlertCandidate("leaf_wilting", msg, ev, scan_id)]


def evaluate_disappearance(
    track_last_seen_scan_index: int,
    current_scan_index: int,
    rules: AlertRules | None = None,
    *,
    scan_id: str | None = None,
    track_id: str | None = None,
    times_seen: int | None = None,
) -> list[AlertCandidate]:
    """``leaf_disappeared`` when the track was unseen in the last ``disappear_after_scans`` scans
    (``current - last_seen >= disappear_after_scans``) after being seen at least
    ``disappear_min_observations`` times (``times_seen``; unknown = enough): a track seen once is far more
    likely a stray detection than a leaf that fell. Indices are positions in the plant's scan sequence;
    ``scan_id`` (the current scan) and ``track_id`` only go into the evidence."""
    r = rules or AlertRules()
    missed = int(current_scan_index) - int(track_last_seen_scan_index)
    if missed < r.disappear_after_scans:
        return []
    if times_seen is not None and times_seen < r.disappear_min_observations:
        return []
    who = f"Leaf {track_id}" if track_id else "A leaf"
    msg = f"{who} has not been seen for {missed} scans"
    ev = {
        "track_id": track_id,
        "last_seen_scan_index": int(track_last_seen_scan_index),
        "current_scan_index": int(current_scan_index),
        "missed_scans": missed,
        "threshold_scans": r.disappear_after_scans,
        "times_seen": times_seen,
    }
    return [AlertCandidate("leaf_disappeared", msg, ev, scan_id)]


def evaluate_overdue(
    last_captured_at: datetime | None, now: datetime, rules: AlertRules | None = None
) -> list[AlertCandidate]:
    """``overdue_scan`` when the plant's newest scan is older than ``overdue_days`` at ``now`` (UTC;
    naive datetimes are taken as UTC). A plant never scanned yields nothing."""
    r = rules or AlertRules()
    if last_captured_at is None:
        return []
    last, nw = as_utc(last_captured_at), as_utc(now)
    days = (nw - last).total_seconds() / 86400.0
    if days <= r.overdue_days:
        return []
    msg = f"No scan for {days:.1f} days (last {last.date().isoformat()}, allowed {r.overdue_days:g})"
    ev = {
        "last_captured_at": last.isoformat(),
        "now": nw.isoformat(),
        "days_since_last": round(days, 3),
        "overdue_days": r.overdue_days,
    }
    return [AlertCandidate("overdue_scan", msg, ev, None)]


def valid_values(points: Sequence[SeriesPoint]) -> tuple[np.ndarray, np.ndarray]:
    """(days since first point, values) of the valid points, sorted by time: input for growth fits."""
    pts = [p for p in _sorted(points) if p.valid]
    return days_since([p.captured_at for p in pts]), np.array([p.value_mm for p in pts], dtype=float)
