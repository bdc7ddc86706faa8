"""Alert rules on leaf and plant series (pure: numpy/scipy via service.core.growth).

``leaf_shrink`` judges each leaf size against what the leaf was expected to be by then: the reference size
(one of the last ``lookback_scans`` usable sizes before it) times the plant's growth since then
(:class:`PeerGrowth`: the median size ratio of the plant's other co-tracked, trusted leaves, with the
spread of the ratios below it), or the leaf's own logistic curve when it has ``curve_min_points`` trusted
sizes before. ``z = (expected - observed) / sigma``, sigma combining both sizes' sigmas and the growth's
uncertainty. While the plant grows, the size is also judged against the reference itself (a healthy leaf
does not shrink), so a wide spread of growth never hides a drop below the last size. A drop is
significant at ``min_drop_fraction`` below the expectation and ``z >= shrink_min_z``; the length alone
raises it. Severity ``"suspected"``: the first significant drop; ``"confirmed"``: the width or area is
below its expectation too (``z >= corroborate_min_z``), or the next trusted size stays low (a candidate
about that scan: the caller upgrades the open alert in place). With ``confirm_scans`` N > 0 a drop is only
proposed, confirmed, once N later trusted sizes stay low.

Sizes flagged ``occluded``, ``border`` or ``end_filled`` are lower bounds of the true size: as a
reference they may still show a drop, as the current size they make at most a ``suspected`` drop and
never corroborate. ``drooped``, ``too_few_points`` and ``fit_failed`` sizes are not used; ``ambiguous``
ones (the tracker's link rests on the size) raise nothing but stay references.

``height_drop``: the plant height fell by ``max(height_drop_fraction, sigma_factor sigmas)``.
``leaf_disappeared``: a track unseen for ``disappear_after_scans`` scans, unless the scan shows that it
could not be seen there (:func:`service.core.visibility.view_status`: ``out_of_view`` or ``hidden``).
``overdue_scan``: no scan for ``overdue_days``. ``leaf_wilting``: ``wilt_min_leaflets`` leaflets linked
by the tracker's droop pass in one scan.

The functions propose candidates about the newest point (``newest_only``) or every point (benchmarks);
they keep no state: one open alert per leaf and kind belongs to the database layer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from datetime import datetime
from typing import Any, Literal

import numpy as np

from service.core.growth import (
    GrowthFitFailure,
    LogisticModel,
    as_utc,
    days_since,
    fit_logistic,
    fit_logistic_many,
    weekly_growth_rate,
)
from service.core.types import UNTRUSTED_SIZE_FLAGS

AlertKind = Literal["leaf_shrink", "height_drop", "leaf_disappeared", "overdue_scan", "leaf_wilting"]
Severity = Literal["suspected", "confirmed"]
SEVERITIES: tuple[Severity, ...] = ("suspected", "confirmed")

LOWER_BOUND_FLAGS = frozenset({"occluded", "border", "end_filled"})
"""Flags under which a length is a lower bound of the leaf's true length (cut off or partly hidden)."""

_Z_P10 = 1.2816  # a normal distribution's 10th percentile, in standard deviations below the median


@dataclass(frozen=True)
class AlertRules:
    """Thresholds of the alert rules (see the module docstring). Stored per farm."""

    min_drop_fraction: float = 0.10  # a shrink is at least this far below the expected size ...
    shrink_min_z: float = 4.0  # ... and this many sigmas below it
    corroborate_min_z: float = 2.0  # width or area below their expectation, or the next size still low
    curve_min_points: int = 5  # trusted sizes before a point for the leaf's own curve to give its expectation
    peer_min_leaves: int = 5  # co-tracked leaves of a like size needed for a growth step of the plant ...
    peer_size_ratio: float = 1.5  # ... like: their size within this factor of the judged leaf's
    lookback_scans: int = 2  # references: the last N usable sizes (and the last trusted one)
    # a drop is proposed only once the next N trusted sizes stay low too (as "confirmed"); 0: at once
    confirm_scans: int = 0
    send_suspected: bool = True  # the farm's webhooks also get "suspected" shrinks (else only confirmed)
    sigma_factor: float = 3.0  # height drop: sigmas
    height_drop_fraction: float = 0.10
    disappear_after_scans: int = 2
    disappear_min_observations: int = 2  # a track seen fewer times is a stray detection, not a leaf to miss
    # also report a leaf whose last place is now hidden behind nearer leaves (it may still be there)
    disappear_if_hidden: bool = False
    overdue_days: float = 8.0
    min_sigma_mm: float = 0.5  # floor for missing/zero per-observation sigmas
    wilt_min_leaflets: int = 3  # leaf_wilting: leaflets linked by the droop pass in one scan; 0: off
    ignore_ambiguous: bool = True  # an observation flagged "ambiguous" raises no leaf_shrink
    # scans of a plant at most this many minutes after the first scan of a visit belong to that visit: the
    # rules take one size per leaf and visit, the tracker counts visits; 0: every scan is a visit of its own
    visit_minutes: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_drop_fraction < 1.0 and 0.0 <= self.height_drop_fraction < 1.0):
            raise ValueError("drop fractions must be in [0, 1)")
        if min(self.sigma_factor, self.shrink_min_z, self.corroborate_min_z, self.min_sigma_mm) < 0:
            raise ValueError("sigma factors (sigma_factor, shrink_min_z, corroborate_min_z) must be >= 0")
        if self.disappear_min_observations < 1:
            raise ValueError("disappear_min_observations >= 1 required")
        if self.disappear_after_scans < 1 or self.lookback_scans < 1:
            raise ValueError("disappear_after_scans >= 1 and lookback_scans >= 1 required")
        if self.curve_min_points < 4 or self.peer_min_leaves < 1 or self.peer_size_ratio < 1:
            raise ValueError("curve_min_points >= 4, peer_min_leaves >= 1 and peer_size_ratio >= 1 required")
        if self.confirm_scans < 0 or self.wilt_min_leaflets < 0:
            raise ValueError("confirm_scans >= 0 and wilt_min_leaflets >= 0 required")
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
    """One observation of a leaf size or plant height. captured_at: UTC; sigmas: 1-sigma, mm (NaN: unknown;
    a missing width sigma is taken as the length's). width_mm, area_mm2: the same observation's (NaN: none)."""

    scan_id: str
    captured_at: datetime
    value_mm: float
    sigma_mm: float
    flags: tuple[str, ...] = ()
    width_mm: float = math.nan
    width_sigma_mm: float = math.nan
    area_mm2: float = math.nan

    @property
    def valid(self) -> bool:
        """A trusted size: finite, none of the untrusted flags."""
        return math.isfinite(self.value_mm) and not (UNTRUSTED_SIZE_FLAGS & set(self.flags))

    @property
    def lower_bound(self) -> bool:
        """A finite size that is only a lower bound of the true one (cut off or partly hidden)."""
        bad = UNTRUSTED_SIZE_FLAGS & set(self.flags)
        return math.isfinite(self.value_mm) and bool(bad) and bad <= LOWER_BOUND_FLAGS

    @property
    def usable(self) -> bool:
        return self.valid or self.lower_bound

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
    """A proposed alert. ``evidence`` is JSON-ready; ``severity`` is set for ``leaf_shrink``."""

    kind: AlertKind
    message: str
    evidence: dict[str, Any] = field(default_factory=dict)
    scan_id: str | None = None
    severity: Severity | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "message": self.message,
            "evidence": self.evidence,
            "scan_id": self.scan_id,
            "severity": self.severity,
        }


def evidence_severity(evidence: Mapping[str, Any] | None) -> Severity | None:
    """The tier a stored alert's evidence records (``leaf_shrink``), or None."""
    sev = (evidence or {}).get("severity")
    return sev if sev in SEVERITIES else None


# ---------------------------------------------------------------------------------------------------- visits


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
    """The one size of a visit's views (``points``, at least one) that the shrink rule judges: of the trusted
    ones, the one with the smallest sigma; else the largest lower bound; else the newest."""
    usable = [p for p in points if p.valid]
    if usable:
        return min(usable, key=lambda p: p.sigma_mm if math.isfinite(p.sigma_mm) else math.inf)
    bounds = [p for p in points if p.lower_bound]
    if bounds:
        return max(bounds, key=lambda p: p.value_mm)
    return _sorted(points)[-1]


def one_per_visit(points: Sequence[SeriesPoint], rules: AlertRules) -> list[SeriesPoint]:
    """``points`` in time order with one point per visit (``rules.visit_minutes``; 0: all of them)."""
    pts = _sorted(points)
    if rules.visit_minutes <= 0 or len(pts) < 2:
        return pts
    groups: dict[int, list[SeriesPoint]] = {}
    for v, p in zip(visit_index([p.captured_at for p in pts], rules.visit_minutes), pts, strict=True):
        groups.setdefault(v, []).append(p)
    return [visit_representative(g, rules) for _v, g in sorted(groups.items())]


# ---------------------------------------------------------------------------------------------------- growth


@dataclass(frozen=True)
class GrowthStep:
    """The plant's growth from one visit (starting at ``start``) to the next (starting at ``end``, UTC):
    ``ratios`` = (leaf id, its size at ``start`` in mm, its size ratio next / previous) of each leaf trusted in
    both."""

    start: datetime
    end: datetime
    ratios: tuple[tuple[str, float, float], ...]


@dataclass(frozen=True)
class GrowthFactor:
    """The growth expected of a leaf between two times: ``value`` (ratio), ``spread`` (1-sigma of the ratio,
    from the peers' lower tail: median to 10th percentile), ``n`` (fewest peers in a step), ``source`` ("peers",
    "curve", or "none": no step known, no growth assumed)."""

    value: float = 1.0
    spread: float = 0.0
    n: int = 0
    source: str = "none"

    def to_dict(self) -> dict[str, Any]:
        return {
            "value": round(self.value, 4),
            "spread": round(self.spread, 4),
            "n": self.n,
            "source": self.source,
        }


@dataclass(frozen=True)
class PeerGrowth:
    """A plant's growth between its visits, from its co-tracked leaves (the input of the shrink rule's
    expectation). Build it with :func:`peer_growth`, or from ratios known otherwise.

    min_leaves : peers needed for a step to count; size_ratio : only peers whose size at the step's start is
    within this factor of the judged leaf's (expected) size count -- leaves of a size grow alike, a young
    leaf's doubling says nothing of a mature one's."""

    steps: tuple[GrowthStep, ...] = ()
    min_leaves: int = 5
    size_ratio: float = 1.5

    def factor(
        self, start: datetime, end: datetime, *, exclude: str | None = None, size_mm: float | None = None
    ) -> GrowthFactor:
        """The growth from ``start`` to ``end`` of a leaf of ``size_mm`` at ``start`` (None: any peer): the
        product of the steps' median ratios over the steps between (a step ends at a visit after ``start``
        and at or before ``end``), their relative spreads added in quadrature; ``exclude``: a leaf id left out
        (the judged leaf). A step with fewer than ``min_leaves`` such peers is left out (no growth assumed)."""
        a, b = as_utc(start), as_utc(end)
        g, var, n, known = 1.0, 0.0, 10**9, False
        for st in self.steps:
            if not (as_utc(st.start) >= a and as_utc(st.end) <= b and as_utc(st.end) > a):
                continue
            size = None if size_mm is None else size_mm * g
            r = np.array(
                [
                    x
                    for lid, s0, x in st.ratios
                    if lid != exclude
                    and math.isfinite(x)
                    and x > 0
                    and (size is None or size / self.size_ratio <= s0 <= size * self.size_ratio)
                ]
            )
            if r.size < self.min_leaves:
                continue
            med = float(np.median(r))
            lo = float(np.percentile(r, 10))
            g *= med
            var += ((med - lo) / _Z_P10 / med) ** 2
            n = min(n, int(r.size))
            known = True
        if not known:
            return GrowthFactor()
        return GrowthFactor(g, g * math.sqrt(var), n, "peers")


def peer_growth(series: Mapping[str, Sequence[SeriesPoint]], rules: AlertRules | None = None) -> PeerGrowth:
    """The plant's :class:`PeerGrowth` from all its leaves' length series (leaf id -> points): for each pair
    of consecutive visits (``rules.visit_minutes``), the ratio of every leaf with a trusted, unambiguous
    size in both (one size per leaf and visit, :func:`visit_representative`)."""
    r = rules or AlertRules()
    times = sorted({as_utc(p.captured_at) for pts in series.values() for p in pts})
    if len(times) < 2:
        return PeerGrowth((), r.peer_min_leaves, r.peer_size_ratio)
    vis = visit_index(times, r.visit_minutes)
    starts: dict[int, datetime] = {}
    for t, v in zip(times, vis, strict=True):
        starts.setdefault(v, t)
    of_time = dict(zip(times, vis, strict=True))
    per_visit: dict[int, dict[str, float]] = {}
    for lid, pts in series.items():
        groups: dict[int, list[SeriesPoint]] = {}
        for p in pts:
            groups.setdefault(of_time[as_utc(p.captured_at)], []).append(p)
        for v, g in groups.items():
            rep = visit_representative(g, r)
            if rep.valid and "ambiguous" not in rep.flags and rep.value_mm > 0:
                per_visit.setdefault(v, {})[lid] = rep.value_mm
    steps = []
    for v in range(1, vis[-1] + 1):
        a, b = per_visit.get(v - 1, {}), per_visit.get(v, {})
        ratios = tuple((lid, a[lid], b[lid] / a[lid]) for lid in sorted(a.keys() & b.keys()))
        steps.append(GrowthStep(starts[v - 1], starts[v], ratios))
    return PeerGrowth(tuple(steps), r.peer_min_leaves, r.peer_size_ratio)


# ---------------------------------------------------------------------------------------------------- shrink


@dataclass(frozen=True)
class _Test:
    """One comparison of a size with its expectation."""

    ref: SeriesPoint
    cur: SeriesPoint
    expected: float
    sigma: float
    growth: GrowthFactor
    basis: str  # "growth" (peers or curve) or "previous" (the reference itself)

    @property
    def z(self) -> float:
        return (self.expected - self.cur.value_mm) / self.sigma if self.sigma > 0 else math.inf

    @property
    def fraction(self) -> float:
        return 1.0 - self.cur.value_mm / self.expected if self.expected > 0 else 0.0

    def passes(self, frac: float, z: float) -> bool:
        return self.fraction >= frac and self.z >= z


def _compare(
    ref: SeriesPoint, cur: SeriesPoint, g: GrowthFactor, curve: tuple[float, float] | None, r: AlertRules
) -> list[_Test]:
    """The tests of ``cur`` against ``ref``: against the growth expectation (``curve``: the leaf's own
    (expected, sd) at ``cur``, else ``g``), and, while that expects growth, against ``ref`` itself."""
    s_ref, s_cur = _sigma(ref, r), _sigma(cur, r)
    if curve is not None:
        exp, sd = curve
        g = GrowthFactor(
            exp / ref.value_mm if ref.value_mm > 0 else 1.0, sd / max(ref.value_mm, 1e-9), 0, "curve"
        )
        sig = math.hypot(sd, s_cur)
    else:
        exp = ref.value_mm * g.value
        sig = math.sqrt((g.value * s_ref) ** 2 + s_cur**2 + (ref.value_mm * g.spread) ** 2)
    out = [_Test(ref, cur, exp, sig, g, "growth" if g.source != "none" else "previous")]
    if exp > ref.value_mm:
        out.append(_Test(ref, cur, ref.value_mm, math.hypot(s_ref, s_cur), g, "previous"))
    return out


def _corroboration(t: _Test, r: AlertRules) -> dict[str, float]:
    """z of the width and of the area below their expectations (the length's growth ratio; area squared),
    where both observations are trusted and have them."""
    out: dict[str, float] = {}
    ref, cur, g = t.ref, t.cur, t.growth
    if not (ref.valid and cur.valid):
        return out
    if t.basis == "previous":
        g = GrowthFactor()  # judged against the reference itself: no growth, no growth spread
    ratio = t.expected / ref.value_mm if ref.value_mm > 0 else 1.0
    if math.isfinite(ref.width_mm) and math.isfinite(cur.width_mm) and ref.width_mm > 0:
        sw = [x.width_sigma_mm if math.isfinite(x.width_sigma_mm) else _sigma(x, r) for x in (ref, cur)]
        sw = [max(x, r.min_sigma_mm) for x in sw]
        e = ref.width_mm * ratio
        s = math.sqrt((ratio * sw[0]) ** 2 + sw[1] ** 2 + (ref.width_mm * g.spread) ** 2)
        out["width"] = (e - cur.width_mm) / s
    if math.isfinite(ref.area_mm2) and math.isfinite(cur.area_mm2) and ref.area_mm2 > 0:
        rel = [
            math.hypot(
                _sigma(x, r) / max(x.value_mm, 1e-9),
                (x.width_sigma_mm if math.isfinite(x.width_sigma_mm) else _sigma(x, r))
                / max(x.width_mm, 1e-9)
                if math.isfinite(x.width_mm)
                else _sigma(x, r) / max(x.value_mm, 1e-9),
            )
            for x in (ref, cur)
        ]
        e = ref.area_mm2 * ratio**2
        s = math.sqrt(
            (e * rel[0]) ** 2 + (cur.area_mm2 * rel[1]) ** 2 + (2 * e * g.spread / max(ratio, 1e-9)) ** 2
        )
        out["area"] = (e - cur.area_mm2) / s
    return out


def _point_ev(p: SeriesPoint, rules: AlertRules) -> dict[str, Any]:
    ev: dict[str, Any] = {
        "scan_id": p.scan_id,
        "captured_at": as_utc(p.captured_at).isoformat(),
        "value_mm": round(float(p.value_mm), 3),
        "sigma_mm": round(_sigma(p, rules), 3),
        "flags": list(p.flags),
    }
    if math.isfinite(p.width_mm):
        ev["width_mm"] = round(float(p.width_mm), 3)
    if math.isfinite(p.area_mm2):
        ev["area_mm2"] = round(float(p.area_mm2), 1)
    return ev


def _fmt_date(p: SeriesPoint) -> str:
    return as_utc(p.captured_at).date().isoformat()


class _Judge:
    """The shrink tests of one leaf's points (one per visit, time order)."""

    def __init__(
        self, pts: list[SeriesPoint], r: AlertRules, peers: PeerGrowth | None, leaf_id: str | None
    ) -> None:
        self.pts, self.r, self.peers, self.leaf_id = pts, r, peers, leaf_id
        self.t = days_since([p.captured_at for p in pts])
        self._curves: dict[int, tuple[float, float] | None] = {}
        self._drops: dict[int, _Test | None] = {}

    def growth(self, a: SeriesPoint, b: SeriesPoint) -> GrowthFactor:
        if self.peers is None:
            return GrowthFactor()
        return self.peers.factor(a.captured_at, b.captured_at, exclude=self.leaf_id, size_mm=a.value_mm)

    def refs(self, i: int) -> list[int]:
        """Indices of the references of point ``i``: the last ``lookback_scans`` usable points before it and
        the last trusted one."""
        usable = [j for j in range(i) if self.pts[j].usable and self.pts[j].value_mm > 0]
        out = usable[-self.r.lookback_scans :]
        trusted = [j for j in usable if self.pts[j].valid]
        if trusted and trusted[-1] not in out:
            out.insert(0, trusted[-1])
        return out

    def curve(self, i: int) -> tuple[float, float] | None:
        """(expected size, its sd) of point ``i`` by the leaf's own logistic curve fitted to the trusted
        points before it: with at least ``curve_min_points`` of them, when the point is below the last one
        times the peers' growth (no curve is needed for a leaf that grew like its peers); else None."""
        if i not in self._curves:
            self.prefit([i])
        return self._curves[i]

    def prefit(self, targets: Sequence[int]) -> None:
        """Fit, in one batch, the leaf's own curve for each target with enough trusted points before it."""
        need, series = [], []
        for i in targets:
            before = [j for j in range(i) if self.pts[j].valid]
            cur = self.pts[i]
            low = (
                bool(before)
                and cur.usable
                and (
                    cur.value_mm
                    < self.pts[before[-1]].value_mm * max(1.0, self.growth(self.pts[before[-1]], cur).value)
                )
            )
            if low and len(before) >= self.r.curve_min_points:
                need.append(i)
                series.append(
                    (
                        self.t[before],
                        [self.pts[j].value_mm for j in before],
                        [_sigma(self.pts[j], self.r) for j in before],
                    )
                )
            else:
                self._curves[i] = None
        for i, m in zip(need, fit_logistic_many(series) if series else [], strict=True):
            if isinstance(m, LogisticModel):
                self._curves[i] = (float(m.predict(self.t[i])[0]), float(m.prediction_sd(self.t[i])[0]))
            else:
                self._curves[i] = None

    def tests(self, i: int, refs: Sequence[int] | None = None) -> list[_Test]:
        cur = self.pts[i]
        out: list[_Test] = []
        for j in self.refs(i) if refs is None else refs:
            ref = self.pts[j]
            last_trusted = ref.valid and not any(self.pts[k].valid for k in range(j + 1, i))
            curve = self.curve(i) if last_trusted else None
            out += _compare(ref, cur, self.growth(ref, cur), curve, self.r)
        return out

    def drop(self, i: int) -> _Test | None:
        """The most significant passing test of point ``i`` as a first drop (None: not a drop)."""
        if i not in self._drops:
            cur, r = self.pts[i], self.r
            best = None
            if cur.usable and not (r.ignore_ambiguous and "ambiguous" in cur.flags):
                passing = [t for t in self.tests(i) if t.passes(r.min_drop_fraction, r.shrink_min_z)]
                best = max(passing, key=lambda t: t.z, default=None)
            self._drops[i] = best
        return self._drops[i]

    def stays_low(self, drop: _Test, k: int) -> _Test | None:
        """The test of trusted point ``k`` (after the drop) against the drop's reference, when still low."""
        cur, r = self.pts[k], self.r
        if not cur.valid:
            return None
        j = self.pts.index(drop.ref)
        ok = [t for t in self.tests(k, [j]) if t.passes(r.min_drop_fraction, r.corroborate_min_z)]
        return max(ok, key=lambda t: t.z, default=None)


def _message(t: _Test, severity: Severity, extra: str = "") -> str:
    ref, cur = t.ref, t.cur
    what = f" expected from {ref.value_mm:.1f} mm" if t.basis == "growth" else ""
    grow = f", the plant grew x{t.growth.value:.2f}" if t.growth.source == "peers" else ""
    grow = ", by its own growth curve" if t.growth.source == "curve" else grow
    w = ""
    if math.isfinite(ref.width_mm) and math.isfinite(cur.width_mm):
        w = f"; width {ref.width_mm:.1f} -> {cur.width_mm:.1f} mm"
    return (
        f"Leaf shrank ({severity}): {cur.value_mm:.1f} mm on {_fmt_date(cur)} against {t.expected:.1f} mm"
        f"{what} on {_fmt_date(ref)}{grow} ({100 * t.fraction:.0f} % below, "
        f"z {t.z:.1f}){w}{extra}"
    )


def _evidence(t: _Test, severity: Severity, corro: dict[str, float], r: AlertRules) -> dict[str, Any]:
    return {
        "rule": "expected_size",
        "severity": severity,
        "previous": _point_ev(t.ref, r),
        "current": _point_ev(t.cur, r),
        "expected_mm": round(t.expected, 3),
        "observed_mm": round(float(t.cur.value_mm), 3),
        "drop_fraction": round(t.fraction, 4),
        "z": round(t.z, 2),
        "combined_sigma_mm": round(t.sigma, 3),
        "basis": t.basis,
        "growth": t.growth.to_dict(),
        "corroboration_z": {k: round(v, 2) for k, v in corro.items()},
        "current_is_lower_bound": t.cur.lower_bound,
        "previous_is_lower_bound": t.ref.lower_bound,
        "min_drop_fraction": r.min_drop_fraction,
        "shrink_min_z": r.shrink_min_z,
    }


def evaluate_leaf(
    points: Sequence[SeriesPoint],
    rules: AlertRules | None = None,
    *,
    newest_only: bool = True,
    peers: PeerGrowth | None = None,
    leaf_id: str | None = None,
) -> list[AlertCandidate]:
    """``leaf_shrink`` candidates for one leaf's length series (any order; one size per visit).

    peers : the plant's growth between its visits (:func:`peer_growth`); None: no growth assumed.
    leaf_id : this leaf's id in ``peers`` (its own ratios are left out).
    newest_only : only candidates about the newest point; False: about every point (benchmarks).
    A point gets at most one candidate: a first drop (``suspected``, or ``confirmed`` when the width or
    area corroborates), or the confirmation of a drop at the trusted point before it (``confirmed``,
    evidence ``confirmed_by``). With ``confirm_scans`` N > 0 only confirmations by N later trusted points.
    """
    r = rules or AlertRules()
    pts = one_per_visit(points, r)
    targets = list(range(len(pts) - 1, len(pts))) if newest_only else list(range(len(pts)))
    if not pts:
        return []
    jd = _Judge(pts, r, peers, leaf_id)
    trusted = [i for i, p in enumerate(pts) if p.valid]
    if not newest_only:
        jd.prefit(range(len(pts)))
    out: list[AlertCandidate] = []
    for i in targets:
        c = _candidate(jd, i, trusted)
        if c is not None:
            out.append(c)
    return out


def _candidate(jd: _Judge, i: int, trusted: list[int]) -> AlertCandidate | None:
    r, pts = jd.r, jd.pts
    cur = pts[i]
    if r.confirm_scans == 0:
        if cur.valid:  # the confirmation of a drop at the point before (judged against a trusted size)
            usable_before = [j for j in range(i) if pts[j].usable]
            if usable_before:
                d = jd.drop(usable_before[-1])
                if d is not None and d.ref.valid:
                    still = jd.stays_low(d, i)
                    if still is not None:
                        ev = _evidence(d, "confirmed", _corroboration(d, r), r)
                        ev["confirmed_by"] = [_point_ev(cur, r)]
                        ev["confirmed_expected_mm"] = round(still.expected, 3)
                        ev["confirmed_z"] = round(still.z, 2)
                        msg = _message(d, "confirmed", f"; still {cur.value_mm:.1f} mm on {_fmt_date(cur)}")
                        return AlertCandidate("leaf_shrink", msg, ev, cur.scan_id, "confirmed")
                    return None  # a drop that did not last
        d = jd.drop(i)
        if d is None or not cur.valid:
            return None  # a lower bound alone shows no drop: a trusted size after it that stays low does
        corro = _corroboration(d, r)
        sev: Severity = (
            "confirmed"
            if cur.valid and any(z >= r.corroborate_min_z for z in corro.values())
            else "suspected"
        )
        return AlertCandidate("leaf_shrink", _message(d, sev), _evidence(d, sev, corro, r), cur.scan_id, sev)
    # confirm_scans = N: raised at the N-th trusted point after a drop, when all N stay low
    if not cur.valid:
        return None
    later = [k for k in trusted if k <= i][-r.confirm_scans :]
    if len(later) < r.confirm_scans or later[-1] != i:
        return None
    before = [j for j in range(later[0]) if pts[j].usable]
    if not before:
        return None
    d = jd.drop(before[-1])
    if d is None or not d.ref.valid:
        return None
    stills = [jd.stays_low(d, k) for k in later]
    if any(s is None for s in stills):
        return None
    ev = _evidence(d, "confirmed", _corroboration(d, r), r)
    ev["confirmed_by"] = [_point_ev(pts[k], r) for k in later]
    msg = _message(d, "confirmed", f"; still {cur.value_mm:.1f} mm on {_fmt_date(cur)}")
    return AlertCandidate("leaf_shrink", msg, ev, cur.scan_id, "confirmed")


# ---------------------------------------------------------------------------------------------------- status


LeafStatus = Literal["shrinking", "growing", "stable", "not_enough_data"]


@dataclass(frozen=True)
class LeafGrowthStatus:
    """What the growth view says about a leaf, consistent with its alerts.

    status : "shrinking" (a confirmed shrink it has not grown back from), "growing", "stable" or
    "not_enough_data"; model : the logistic fitted on the trusted sizes before the shrink (all trusted sizes
    without one), or the fit's failure ("model: not enough data"); fitted_until : the newest size the model
    saw; expected_mm : the model's size at the newest point (NaN without a model); shrink : the confirmed
    shrink's candidate, or None.
    """

    status: LeafStatus
    model: LogisticModel | GrowthFitFailure
    fitted_until: datetime | None
    expected_mm: float
    shrink: AlertCandidate | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "model": self.model.to_dict(),
            "fitted_until": as_utc(self.fitted_until).isoformat() if self.fitted_until else None,
            "expected_mm": round(self.expected_mm, 3) if math.isfinite(self.expected_mm) else None,
            "shrink": self.shrink.to_dict() if self.shrink else None,
        }


def growth_status(
    points: Sequence[SeriesPoint],
    rules: AlertRules | None = None,
    *,
    peers: PeerGrowth | None = None,
    leaf_id: str | None = None,
    stable_per_week: float = 0.02,
) -> LeafGrowthStatus:
    """The leaf's status and growth model, never contradicting its shrink alerts: with a confirmed shrink
    (:func:`evaluate_leaf` over the whole series) whose leaf has not since come back to the size before it,
    "shrinking", with the model fitted on the trusted sizes before the drop; else "growing" when the recent
    robust rate (Theil-Sen, :func:`service.core.growth.weekly_growth_rate`) exceeds ``stable_per_week`` of
    the newest size per week, "stable" otherwise ("not_enough_data" with fewer than 2 trusted sizes)."""
    r = rules or AlertRules()
    pts = one_per_visit(points, r)
    good = [p for p in pts if p.valid]
    shrink = None
    for c in evaluate_leaf(pts, r, newest_only=False, peers=peers, leaf_id=leaf_id):
        if c.severity == "confirmed":
            shrink = c
    if shrink is not None:
        ref = shrink.evidence["previous"]
        drop_at = as_utc(datetime.fromisoformat(shrink.evidence["current"]["captured_at"]))
        after = [p for p in good if as_utc(p.captured_at) > drop_at]
        if any(p.value_mm >= float(ref["value_mm"]) for p in after):
            shrink = None  # grown back past its size before the drop
        else:
            good = [p for p in good if as_utc(p.captured_at) < drop_at]
    if len(good) < 2 and shrink is None:
        return LeafGrowthStatus(
            "not_enough_data", GrowthFitFailure("too_few_points", len(good)), None, math.nan
        )
    t = days_since([p.captured_at for p in pts])
    idx = {id(p): k for k, p in enumerate(pts)}
    tg = np.array([t[idx[id(p)]] for p in good])
    model = fit_logistic(tg, [p.value_mm for p in good], sigma=[_sigma(p, r) for p in good])
    expected = float(model.predict(t[-1])[0]) if isinstance(model, LogisticModel) else math.nan
    until = good[-1].captured_at if good else None
    if shrink is not None:
        return LeafGrowthStatus("shrinking", model, until, expected, shrink)
    rate = weekly_growth_rate(tg, [p.value_mm for p in good])
    grow = math.isfinite(rate) and rate > stable_per_week * good[-1].value_mm
    return LeafGrowthStatus("growing" if grow else "stable", model, until, expected)


# ---------------------------------------------------------------------------------------------------- others


def evaluate_height(
    points: Sequence[SeriesPoint], rules: AlertRules | None = None, *, newest_only: bool = True
) -> list[AlertCandidate]:
    """``height_drop`` candidates for a plant-height series: between the two newest trusted points, a drop
    by more than ``max(height_drop_fraction * previous, sigma_factor * sqrt(s1^2 + s2^2))``."""
    r = rules or AlertRules()
    pts = _sorted(points)
    out: list[AlertCandidate] = []
    targets = range(len(pts) - 1, len(pts)) if newest_only else range(len(pts))
    for i in targets:
        cur = pts[i]
        earlier = [p for p in pts[:i] if p.valid]
        if not cur.valid or not earlier:
            continue
        prev = earlier[-1]
        s = math.hypot(_sigma(prev, r), _sigma(cur, r))
        thr = max(r.height_drop_fraction * prev.value_mm, r.sigma_factor * s)
        drop = prev.value_mm - cur.value_mm
        if drop > thr:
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
    view: str | None = None,
) -> list[AlertCandidate]:
    """``leaf_disappeared`` when the track was unseen in the last ``disappear_after_scans`` scans
    (``current - last_seen >= disappear_after_scans``) after being seen at least
    ``disappear_min_observations`` times (``times_seen``; unknown = enough): a track seen once is far more
    likely a stray detection than a leaf that fell. ``view``: the current scan's verdict on the track's
    predicted place (:func:`service.core.visibility.view_status`): ``"out_of_view"`` never raises (the
    camera could not see it), ``"hidden"`` only with ``disappear_if_hidden``; None or ``"visible"``: the
    rule alone. Indices are positions in the plant's scan sequence; ``scan_id`` and ``track_id`` only go into
    the evidence."""
    r = rules or AlertRules()
    if view == "out_of_view" or (view == "hidden" and not r.disappear_if_hidden):
        return []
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
    if view is not None:
        ev["view"] = view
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
