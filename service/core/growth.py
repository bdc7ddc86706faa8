"""Growth models for one leaf's (or plant's) size series (pure: numpy/scipy/pandas).

``fit_logistic`` fits size(t) = final_size / (1 + exp(-rate_per_day * (t - inflection_day))) with
``scipy.optimize.curve_fit`` (bounded, several starting points) and returns a :class:`LogisticModel`,
or a falsy :class:`GrowthFitFailure` with fewer than 4 usable points, when no start converges, or when the
best fit is not a growth curve the data determine (:func:`_guard`: its rate on a bound, or its inflection
outside the observed times plus a margin; its final size would be an extrapolation, never a measurement).
``weekly_growth_rate`` is a robust recent slope (Theil-Sen) in mm per week. Helpers convert UTC
timestamps to days and build pandas series for the API/CSV layer.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import OptimizeWarning, curve_fit

MIN_POINTS = 4
RATE_BOUNDS = (1e-3, 5.0)  # rate_per_day
INFLECTION_MARGIN = 0.5  # the inflection may lie this share of the observed span (at least a week) outside it


def logistic(t: np.ndarray, final_size: float, rate_per_day: float, inflection_day: float) -> np.ndarray:
    """Logistic curve at times ``t`` (N,) days; output (N,) in the units of ``final_size``."""
    z = np.clip(-rate_per_day * (np.asarray(t, dtype=float) - inflection_day), -500.0, 500.0)
    out: np.ndarray = final_size / (1.0 + np.exp(z))
    return out


@dataclass(frozen=True)
class GrowthFitFailure:
    """Falsy result of a failed fit; ``reason`` says why."""

    reason: str
    n: int = 0

    def __bool__(self) -> bool:
        return False

    def to_dict(self) -> dict[str, Any]:
        return {"model": "logistic", "ok": False, "reason": self.reason, "n": self.n}


@dataclass(frozen=True)
class LogisticModel:
    """A fitted logistic growth curve. Times are days on the caller's axis (see :func:`days_since`).

    final_size : asymptote (e.g. mm); rate_per_day : 1/day; inflection_day : day of fastest growth;
    rmse : residual root-mean-square (same units as final_size); n : points used;
    cov : (3, 3) parameter covariance as nested tuples (NaN when unknown).
    """

    final_size: float
    rate_per_day: float
    inflection_day: float
    rmse: float
    n: int
    cov: tuple[tuple[float, ...], ...] = ()

    def __bool__(self) -> bool:
        return True

    def predict(self, t: np.ndarray | float) -> np.ndarray:
        """Model value at ``t`` (scalar or (N,)) days -> (N,) array."""
        return logistic(np.atleast_1d(np.asarray(t, dtype=float)), *self.params)

    @property
    def params(self) -> tuple[float, float, float]:
        return (self.final_size, self.rate_per_day, self.inflection_day)

    def prediction_sd(self, t: np.ndarray | float, sigma: np.ndarray | float | None = None) -> np.ndarray:
        """Standard deviation (N,) of a new observation at ``t``: residual scale, parameter
        uncertainty (delta method on ``cov``) and the new observation's own ``sigma`` when given."""
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        var = np.full(tt.shape, self.rmse**2)
        if self.cov:
            C = np.asarray(self.cov, dtype=float)
            if np.isfinite(C).all():
                J = _jacobian(tt, *self.params)  # (N, 3)
                var = var + np.einsum("ni,ij,nj->n", J, C, J)
        if sigma is not None:
            var = var + np.broadcast_to(np.asarray(sigma, dtype=float) ** 2, tt.shape)
        out: np.ndarray = np.sqrt(var)
        return out

    def prediction_band(
        self, t: np.ndarray | float, k: float = 3.0, *, sigma: np.ndarray | float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (N,): prediction +- k standard deviations (see :meth:`prediction_sd`)."""
        mu = self.predict(t)
        sd = self.prediction_sd(t, sigma)
        return mu - k * sd, mu + k * sd

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": "logistic",
            "ok": True,
            "final_size": self.final_size,
            "rate_per_day": self.rate_per_day,
            "inflection_day": self.inflection_day,
            "rmse": self.rmse,
            "n": self.n,
            "cov": [list(r) for r in self.cov],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LogisticModel:
        return cls(
            final_size=float(d["final_size"]),
            rate_per_day=float(d["rate_per_day"]),
            inflection_day=float(d["inflection_day"]),
            rmse=float(d["rmse"]),
            n=int(d["n"]),
            cov=tuple(tuple(float(x) for x in r) for r in d.get("cov", [])),
        )


def _jacobian(t: np.ndarray, K: float, r: float, t0: float) -> np.ndarray:
    z = np.clip(-r * (t - t0), -500.0, 500.0)
    e = np.exp(z)
    s = 1.0 / (1.0 + e)
    ds = s * s * e  # d s / d(-z)
    return np.stack([s, K * ds * (t - t0), -K * ds * r], axis=1)


@dataclass(frozen=True)
class _Problem:
    """A cleaned series (t, y, s: (n,); s None without sigma), its bounds (3,) and starting points (k, 3)."""

    t: np.ndarray
    y: np.ndarray
    s: np.ndarray | None
    lower: list[float]
    upper: list[float]
    starts: list[list[float]]


def _prepare(
    t_days: np.ndarray | Sequence[float],
    values: np.ndarray | Sequence[float],
    sigma: np.ndarray | Sequence[float] | None,
) -> _Problem | GrowthFitFailure:
    """Drop non-finite points, fill bad sigmas, set the bounds and the starting points (see fit_logistic)."""
    t = np.asarray(t_days, dtype=float).ravel()
    y = np.asarray(values, dtype=float).ravel()
    if t.shape != y.shape:
        raise ValueError("t_days and values must have the same length")
    s = None if sigma is None else np.asarray(sigma, dtype=float).ravel()
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    if s is not None:
        s = s[ok]
    n = int(len(t))
    if n < MIN_POINTS:
        return GrowthFitFailure("too_few_points", n)
    span = float(t.max() - t.min())
    ymax = float(y.max())
    if span <= 0 or ymax <= 0:
        return GrowthFitFailure("no_spread", n)
    if s is not None:
        good = np.isfinite(s) & (s > 0)
        fill = float(np.median(s[good])) if good.any() else 1.0
        s = np.where(good, s, fill)
    lower = [1e-9, RATE_BOUNDS[0], float(t.min()) - 3 * span]
    upper = [20.0 * ymax, RATE_BOUNDS[1], float(t.max()) + 3 * span]
    # starting points: plateau near the data max or well above it, inflection at the half-height time
    order = np.argsort(t)
    ts, ys = t[order], y[order]
    starts = []
    for kf in (1.05, 1.5, 3.0):
        K0 = kf * ymax
        half = K0 / 2
        idx = int(np.argmin(np.abs(ys - half)))
        t0 = float(ts[idx]) if kf < 2 else float(ts[-1])
        for r0 in (4.0 / span, 8.0 / span, 1.0 / span):
            starts.append([K0, min(max(r0, 1.1e-3), 4.9), min(max(t0, lower[2] + 1e-6), upper[2] - 1e-6)])
    return _Problem(t, y, s, lower, upper, starts)


def fit_logistic(
    t_days: np.ndarray | Sequence[float],
    values: np.ndarray | Sequence[float],
    *,
    sigma: np.ndarray | Sequence[float] | None = None,
) -> LogisticModel | GrowthFitFailure:
    """Fit a logistic growth curve to ``values`` (N,) observed at ``t_days`` (N,).

    sigma : (N,) per-observation standard deviations (weights; non-finite/<=0 ones are replaced by
    the median). Non-finite points are dropped. Bounds: 0 < final_size <= 20 * max(values),
    1e-3 <= rate <= 5 per day, inflection within 3 spans of the data. Returns GrowthFitFailure
    ("too_few_points", "no_spread", "not_converged", "rate_at_bound", "inflection_outside") instead of
    raising.
    """
    prob = _prepare(t_days, values, sigma)
    if isinstance(prob, GrowthFitFailure):
        return prob
    t, y, s, lower, upper, starts = prob.t, prob.y, prob.s, prob.lower, prob.upper, prob.starts
    n = int(len(t))
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for p0 in starts:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", OptimizeWarning)
                warnings.simplefilter("ignore", RuntimeWarning)
                popt, pcov = curve_fit(
                    logistic, t, y, p0=p0, sigma=s, absolute_sigma=False, bounds=(lower, upper), maxfev=4000
                )
        except (RuntimeError, ValueError):
            continue
        res = y - logistic(t, *popt)
        w = 1.0 if s is None else 1.0 / s**2
        score = float(np.sum(w * res**2))
        if np.isfinite(score) and (best is None or score < best[0] - 1e-12):
            best = (score, popt, pcov)
    if best is None:
        return GrowthFitFailure("not_converged", n)
    _, popt, pcov = best
    rmse = float(np.sqrt(np.mean((y - logistic(t, *popt)) ** 2)))
    cov = tuple(tuple(float(x) for x in row) for row in np.asarray(pcov, dtype=float))
    return _guard(LogisticModel(float(popt[0]), float(popt[1]), float(popt[2]), rmse, n, cov), t)


def _guard(model: LogisticModel, t: np.ndarray) -> LogisticModel | GrowthFitFailure:
    """``model``, or a failure when the data do not determine it as a growth curve: its rate within 0.1 % of
    a bound of :data:`RATE_BOUNDS` ("rate_at_bound": a step or a straight line, whose "final size" is
    arbitrary), or its inflection more than :data:`INFLECTION_MARGIN` of the observed span (at least 7 days)
    before the first or after the last observation at ``t`` (days) ("inflection_outside": the plateau, or
    the rise, was never observed)."""
    lo, hi = RATE_BOUNDS
    if model.rate_per_day <= lo * 1.001 or model.rate_per_day >= hi * 0.999:
        return GrowthFitFailure("rate_at_bound", model.n)
    margin = max(INFLECTION_MARGIN * float(t.max() - t.min()), 7.0)
    if not float(t.min()) - margin <= model.inflection_day <= float(t.max()) + margin:
        return GrowthFitFailure("inflection_outside", model.n)
    return model


Series = tuple[np.ndarray | Sequence[float], np.ndarray | Sequence[float], np.ndarray | Sequence[float] | None]


def fit_logistic_many(series: Sequence[Series], *, max_iter: int = 300) -> list[LogisticModel | GrowthFitFailure]:
    """:func:`fit_logistic` of each ``(t_days (N,), values (N,), sigma (N,) or None)`` in ``series``, all
    starting points of all series solved together (numpy, no Python loop per series).

    Same model, data cleaning, bounds, starting points, best-start choice and covariance as
    :func:`fit_logistic`; the solver is Levenberg-Marquardt on the weighted residuals (steps clipped to
    the bounds) instead of ``curve_fit``'s trust-region reflective, for at most ``max_iter`` iterations.
    Where the best start converged to a minimum inside the bounds (the usual case) that is the minimum
    ``curve_fit`` finds (tested); a series whose best start ends on a bound, has not converged or has
    ill-determined parameters gets ``fit_logistic``'s answer, so the result does not
    differ in those harder cases."""
    out: list[LogisticModel | GrowthFitFailure | None] = [None] * len(series)
    probs: list[tuple[int, _Problem]] = []
    for i, (t, y, sg) in enumerate(series):
        prob = _prepare(t, y, sg)
        if isinstance(prob, GrowthFitFailure):
            out[i] = prob
        else:
            probs.append((i, prob))
    if probs:
        for (i, prob), fit in zip(probs, _solve_batch([p for _, p in probs], max_iter), strict=True):
            out[i] = fit if fit is not None else fit_logistic(prob.t, prob.y, sigma=prob.s)
    return [o for o in out if o is not None]


def _model_and_jacobian(t: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f (M, N) and df/dp (M, N, 3) of the logistic for M parameter rows p (M, 3) at times t (M, N)."""
    K, r, t0 = p[:, 0:1], p[:, 1:2], p[:, 2:3]
    d = t - t0
    e = np.exp(np.clip(-r * d, -500.0, 500.0))
    sg = 1.0 / (1.0 + e)
    ds = sg * sg * e
    return K * sg, np.stack([sg, K * ds * d, -K * ds * r], axis=2)


def _solve_batch(probs: Sequence[_Problem], max_iter: int) -> list[LogisticModel | None]:
    """Solve every start of every problem together; the best start of each problem as a model, or None
    where it did not converge inside the box (a bound active, or still descending after ``max_iter``) or
    its parameters are ill-determined (condition number of the Jacobian scaled by the parameters above
    1e4: typical growth series are below 4e3)."""
    k = len(probs[0].starts)  # the same number of starts for every series
    B, N = len(probs), max(len(p.t) for p in probs)
    M = B * k
    t = np.zeros((B, N))
    y = np.zeros((B, N))
    w = np.zeros((B, N))  # 1 / sigma; 0 pads the shorter series
    for b, pr in enumerate(probs):
        n = len(pr.t)
        t[b, :n], y[b, :n] = pr.t, pr.y
        w[b, :n] = 1.0 if pr.s is None else 1.0 / pr.s
    t, y, w = (np.repeat(a, k, axis=0) for a in (t, y, w))
    lo = np.repeat(np.array([pr.lower for pr in probs]), k, axis=0)
    hi = np.repeat(np.array([pr.upper for pr in probs]), k, axis=0)
    p = np.clip(np.array([st for pr in probs for st in pr.starts], dtype=float), lo, hi)
    f, J = _model_and_jacobian(t, p)
    cost = np.sum((w * (y - f)) ** 2, axis=1)
    lam = np.full(M, 1.0)  # start cautious (short steps), like a small trust region
    done = ~np.isfinite(cost)
    converged = np.zeros(M, dtype=bool)
    eye = np.eye(3)
    idx = np.arange(M)
    with np.errstate(all="ignore"):
        for _ in range(max_iter):
            idx = idx[~done[idx]]
            if not idx.size:
                break
            ti, yi, wi, pi, fi, Ji = t[idx], y[idx], w[idx], p[idx], f[idx], J[idx]
            Jw = Ji * wi[:, :, None]
            r = wi * (yi - fi)
            A = np.einsum("mni,mnj->mij", Jw, Jw)
            g = np.einsum("mni,mn->mi", Jw, r)  # descent direction of the cost (= -gradient / 2)
            dA = np.maximum(np.einsum("mii->mi", A), 1e-300)
            # Gauss-Newton predicted decrease, scaled: tiny -> a minimum (the test curve_fit's gtol makes)
            gn = np.einsum("mi,mi->m", g / dA, g)
            conv = gn <= 1e-14 * cost[idx] + 1e-300
            converged[idx] = conv
            done[idx] = conv
            H = A + eye * (lam[idx, None] * dA)[:, :, None]
            bad = ~np.isfinite(H).all(axis=(1, 2)) | ~np.isfinite(g).all(axis=1)
            H[bad], g[bad] = eye, 0.0
            p_new = np.clip(pi + np.linalg.solve(H, g[:, :, None])[:, :, 0], lo[idx], hi[idx])
            f_new, J_new = _model_and_jacobian(ti, p_new)
            c_new = np.sum((wi * (yi - f_new)) ** 2, axis=1)
            better = (c_new < cost[idx]) & np.isfinite(c_new) & ~conv
            sel = idx[better]
            p[sel], f[sel], J[sel], cost[sel] = p_new[better], f_new[better], J_new[better], c_new[better]
            lam[idx] = np.where(better, np.maximum(lam[idx] / 4.0, 1e-9), lam[idx] * 4.0)
            done[idx] |= lam[idx] > 1e14  # no step improves any more
    # the best start of each series (first one on ties, like fit_logistic)
    cost_b = np.where(np.isfinite(cost), cost, np.inf).reshape(B, k)
    best = np.argmin(cost_b, axis=1)
    rows = np.arange(B) * k + best
    pb, cb = p[rows], cost_b[np.arange(B), best]
    _, Jb = _model_and_jacobian(t[rows], pb)
    span = hi[rows] - lo[rows]
    interior = np.all((pb - lo[rows] > 1e-7 * span) & (hi[rows] - pb > 1e-7 * span), axis=1)
    ok = np.isfinite(cb) & converged[rows] & interior
    out: list[LogisticModel | None] = []
    for b, pr in enumerate(probs):
        if not ok[b]:
            out.append(None)
            continue
        n = len(pr.t)
        Jw = Jb[b, :n] * w[rows[b], :n, None]
        scaled = np.linalg.svd(Jw * np.abs(pb[b]), compute_uv=False)
        if not scaled[-1] > 1e-4 * scaled[0]:  # parameters ill-determined (e.g. a step): curve_fit decides
            out.append(None)
            continue
        # curve_fit's covariance: pseudo-inverse of Jw^T Jw via the SVD, scaled by cost / (n - 3)
        _, sv, VT = np.linalg.svd(Jw, full_matrices=False)
        keep_sv = sv > np.finfo(float).eps * max(Jw.shape) * sv[0]
        sv, VT = sv[keep_sv], VT[keep_sv]
        pcov = (VT.T / sv**2) @ VT
        pcov = pcov * (cb[b] / (n - 3)) if n > 3 else np.full((3, 3), np.inf)
        res = pr.y - logistic(pr.t, *pb[b])
        rmse = float(np.sqrt(np.mean(res**2)))
        cov = tuple(tuple(float(x) for x in row) for row in pcov)
        model = LogisticModel(float(pb[b, 0]), float(pb[b, 1]), float(pb[b, 2]), rmse, n, cov)
        out.append(model if _guard(model, pr.t) else None)
    return out


def weekly_growth_rate(
    t_days: np.ndarray | Sequence[float], values: np.ndarray | Sequence[float], *, window: int = 4
) -> float:
    """Robust recent growth rate in units per week (mm/week for mm): Theil-Sen slope over the last
    ``window`` finite observations (by time). NaN with fewer than 2 points or no time spread."""
    t = np.asarray(t_days, dtype=float).ravel()
    y = np.asarray(values, dtype=float).ravel()
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    order = np.argsort(t, kind="stable")
    t, y = t[order][-window:], y[order][-window:]
    if len(t) < 2 or float(t.max() - t.min()) <= 0:
        return math.nan
    if len(t) == 2:
        return float((y[1] - y[0]) / (t[1] - t[0]) * 7.0)
    return float(_theil_sen_slope(t, y) * 7.0)


def _theil_sen_slope(t: np.ndarray, y: np.ndarray) -> float:
    """Median of the pairwise slopes over pairs with distinct times: ``scipy.stats.theilslopes(y, t)[0]``
    without its confidence interval and wrappers (~100x cheaper for the few points of a growth series)."""
    dt = t[:, None] - t
    pos = dt > 0
    return float(np.median((y[:, None] - y)[pos] / dt[pos]))


UTC_MIN = datetime.min.replace(tzinfo=UTC)
UTC_MAX = datetime.max.replace(tzinfo=UTC)


def as_utc(ts: datetime) -> datetime:
    """Timezone-aware UTC datetime (naive ones are taken as UTC). An instant outside ``datetime``'s range in
    UTC (e.g. 0001-01-01T00:00+14:00, 9999-12-31T23:00-05:00) is clamped to :data:`UTC_MIN` / :data:`UTC_MAX`
    instead of raising OverflowError."""
    if ts.tzinfo is None:
        return ts.replace(tzinfo=UTC)
    try:
        return ts.astimezone(UTC)
    except OverflowError:  # only within a day of either end: the offset pushes it past the range
        return UTC_MIN if ts.year == datetime.min.year else UTC_MAX


def add_days(origin: datetime, days: float) -> datetime | None:
    """``origin`` (UTC, see :func:`as_utc`) plus ``days`` (e.g. a model's ``inflection_day`` on the
    :func:`days_since` axis), or None when ``days`` is not finite or the result is outside ``datetime``'s
    range (a model fitted to far-apart times may put its inflection centuries away)."""
    if not math.isfinite(days):
        return None
    try:
        return as_utc(origin) + timedelta(days=days)
    except OverflowError:
        return None


def days_since(times: Sequence[datetime], origin: datetime | None = None) -> np.ndarray:
    """(N,) float days from ``origin`` (default: the earliest time) to each UTC timestamp."""
    if not times:
        return np.zeros(0)
    tt = [as_utc(x) for x in times]
    o = as_utc(origin) if origin is not None else min(tt)
    return np.array([(x - o).total_seconds() / 86400.0 for x in tt])


def growth_series(times: Sequence[datetime], values: Sequence[float], name: str = "value_mm") -> pd.Series:
    """A pandas Series of ``values`` indexed by a sorted UTC DatetimeIndex (duplicates keep the last)."""
    idx = pd.DatetimeIndex([as_utc(x) for x in times], name="captured_at")
    s = pd.Series(np.asarray(values, dtype=float), index=idx, name=name).sort_index()
    return s[~s.index.duplicated(keep="last")]


def weekly_table(series: pd.Series) -> pd.DataFrame:
    """Weekly (Monday-anchored, UTC) last value and growth per week of a size ``series``:
    columns ``value`` and ``growth_per_week`` (difference to the previous week with data)."""
    wk = series.resample("W-MON", label="left", closed="left").last().dropna()
    return pd.DataFrame({"value": wk, "growth_per_week": wk.diff()})
