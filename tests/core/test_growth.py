"""Growth models: known-parameter recovery, bands, failures, robust weekly rate (fixed seeds)."""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from service.core.growth import (
    GrowthFitFailure,
    LogisticModel,
    days_since,
    fit_logistic,
    fit_logistic_many,
    growth_series,
    logistic,
    weekly_growth_rate,
    weekly_table,
)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_logistic_fit_recovers_known_parameters(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = np.arange(0, 71, 7.0)  # weekly scans, 11 points
    y = logistic(t, 120.0, 0.12, 30.0) + rng.normal(0, 1.0, t.size)
    m = fit_logistic(t, y, sigma=np.full(t.size, 1.0))
    assert isinstance(m, LogisticModel) and m
    assert m.final_size == pytest.approx(120.0, rel=0.03)
    assert m.rate_per_day == pytest.approx(0.12, rel=0.15)
    assert m.inflection_day == pytest.approx(30.0, abs=2.0)
    assert 0.4 < m.rmse < 1.6 and m.n == 11


def test_fit_from_early_part_only_and_far_guess() -> None:
    # only the first, accelerating half of the curve, on a different time origin
    t = np.linspace(100, 130, 7)
    y = logistic(t, 80.0, 0.2, 128.0)
    m = fit_logistic(t, y)
    assert isinstance(m, LogisticModel)
    assert np.allclose(m.predict(t), y, atol=0.2)


def test_band_covers_noise_and_excludes_a_real_drop() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(0, 64, 7.0)
    y = logistic(t, 100.0, 0.15, 25.0) + rng.normal(0, 1.5, t.size)
    m = fit_logistic(t, y, sigma=np.full(t.size, 1.5))
    assert isinstance(m, LogisticModel)
    lo, hi = m.prediction_band(t, k=3.0, sigma=1.5)
    assert np.all((y >= lo) & (y <= hi))
    t_next = 70.0
    truth = float(logistic(np.array([t_next]), 100.0, 0.15, 25.0)[0])
    lo1, hi1 = m.prediction_band(t_next, k=3.0, sigma=1.5)
    assert lo1[0] < truth < hi1[0]
    assert 0.85 * truth < lo1[0]  # a 15 % shrink falls below the band
    assert hi1[0] - lo1[0] < 0.2 * truth


def test_failures_are_falsy_not_exceptions() -> None:
    r = fit_logistic([0, 7, 14], [10, 20, 30])
    assert isinstance(r, GrowthFitFailure) and not r and r.reason == "too_few_points" and r.n == 3
    r = fit_logistic([0, 7, 14, 21, math.nan], [10, 20, math.nan, 30, 40])
    assert not r and r.n == 3
    r = fit_logistic([5, 5, 5, 5], [1, 2, 3, 4])
    assert not r and r.reason == "no_spread"
    assert r.to_dict()["ok"] is False


def test_model_round_trip() -> None:
    t = np.arange(0, 50, 5.0)
    m = fit_logistic(t, logistic(t, 50.0, 0.3, 20.0) + np.random.default_rng(0).normal(0, 0.3, t.size))
    assert isinstance(m, LogisticModel)
    back = LogisticModel.from_dict(m.to_dict())
    assert back == m
    assert np.allclose(back.prediction_band(10.0)[0], m.prediction_band(10.0)[0])


def test_weekly_growth_rate_is_robust() -> None:
    t = np.arange(0, 42, 7.0)
    y = 10.0 + 2.0 * t  # 14 mm per week
    assert weekly_growth_rate(t, y) == pytest.approx(14.0)
    y2 = y.copy()
    y2[-2] = 5.0  # one occluded/garbage value among the last four
    assert weekly_growth_rate(t, y2, window=5) == pytest.approx(14.0, rel=0.1)
    assert math.isnan(weekly_growth_rate([0.0], [1.0]))
    assert weekly_growth_rate([0.0, 7.0], [1.0, 4.0]) == pytest.approx(3.0)


def test_time_helpers() -> None:
    t0 = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)  # a Monday
    times = [t0 + timedelta(days=7 * i, hours=i) for i in range(4)]
    d = days_since(times)
    assert d[0] == 0.0 and d[1] == pytest.approx(7 + 1 / 24)
    naive = [x.replace(tzinfo=None) for x in times]
    assert np.allclose(days_since(naive), d)
    s = growth_series(times[::-1], [40.0, 30.0, 20.0, 10.0])
    assert list(s.values) == [10.0, 20.0, 30.0, 40.0] and str(s.index.tz) == "UTC"
    tab = weekly_table(s)
    assert len(tab) == 4 and tab["growth_per_week"].iloc[1:].tolist() == [10.0, 10.0, 10.0]


def test_weekly_growth_rate_equals_scipy_theil_sen() -> None:
    from scipy.stats import theilslopes

    rng = np.random.default_rng(11)
    for n in (3, 4, 5, 8):
        for _ in range(50):
            t = np.sort(rng.choice(np.arange(0, 70, 3.5), size=n, replace=True))  # repeated times too
            if t.max() == t.min():
                continue
            y = 20 + 1.5 * t + rng.normal(0, 4, n)
            y[rng.integers(n)] += rng.choice([-30.0, 30.0])  # an outlier
            assert weekly_growth_rate(t, y, window=n) == pytest.approx(7.0 * theilslopes(y, t)[0], rel=1e-12)


def _random_series(
    rng: np.random.Generator, count: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """Weekly series of 4-11 points from logistic curves in every phase (early exponential, middle,
    plateau), 0.5-8 % noise, with and without sigmas."""
    out = []
    for _ in range(count):
        n = int(rng.integers(4, 12))
        t = np.sort(rng.choice(np.arange(0, 90, 7.0), n, replace=False)) + rng.uniform(0, 0.5, n)
        K, r, t0 = rng.uniform(20, 300), rng.uniform(0.03, 0.6), rng.uniform(-10, 80)
        y = logistic(t, K, r, t0) * (1 + rng.normal(0, rng.choice([0.005, 0.02, 0.08]), n))
        y = np.abs(y + rng.normal(0, 0.5, n)) + 0.1
        out.append((t, y, None if rng.random() < 0.3 else rng.uniform(0.3, 2.0, n)))
    return out


def test_batch_fit_agrees_with_fit_logistic() -> None:
    rng = np.random.default_rng(3)
    series = _random_series(rng, 40)
    series += [
        ([0, 7, 14], [1, 2, 3], None),
        ([3, 3, 3, 3], [1, 2, 3, 4], None),
        ([0, 7, math.nan, 21], [1, 2, 3, 4], None),
    ]
    got = fit_logistic_many(series)
    assert len(got) == len(series)
    for (t, y, sg), m in zip(series, got, strict=True):
        ref = fit_logistic(t, y, sigma=sg)
        assert type(m) is type(ref)
        if not isinstance(ref, LogisticModel):
            assert m == ref
            continue
        assert isinstance(m, LogisticModel) and m.n == ref.n
        w = 1.0 if sg is None else 1.0 / np.asarray(sg) ** 2
        score = [float(np.sum(w * (np.asarray(y) - x.predict(t)) ** 2)) for x in (m, ref)]
        assert score[0] <= score[1] * (1 + 1e-6) + 1e-12
        assert np.allclose(m.params, ref.params, rtol=2e-3, atol=1e-6)
        assert m.rmse == pytest.approx(ref.rmse, rel=1e-3, abs=1e-9)
        c, cr = np.asarray(m.cov), np.asarray(ref.cov)
        assert np.allclose(c, cr, rtol=0.05, atol=1e-4 * np.abs(cr).max())


def test_batch_fit_recovers_known_curves_of_a_plant() -> None:
    rng = np.random.default_rng(5)
    t = np.arange(0, 71, 7.0)
    truth = [(rng.uniform(60, 200), rng.uniform(0.08, 0.2), rng.uniform(20, 45)) for _ in range(30)]
    series = [(t, logistic(t, *p) + rng.normal(0, 0.5, t.size), np.full(t.size, 0.5)) for p in truth]
    assert fit_logistic_many([]) == []
    for m, (K, r, t0) in zip(fit_logistic_many(series), truth, strict=True):
        assert isinstance(m, LogisticModel)
        assert m.final_size == pytest.approx(K, rel=0.03) and m.rate_per_day == pytest.approx(r, rel=0.15)
        assert m.inflection_day == pytest.approx(t0, abs=2.0) and m.rmse < 1.0


def test_a_fit_the_data_do_not_determine_is_no_growth_model() -> None:
    from service.core.growth import _guard

    t = np.arange(6) * 7.0
    # only the plateau was observed: the inflection lies long before the season, "not fitted"
    plateau = [50.1, 49.8, 50.2, 50.0, 49.9, 50.1]
    # only the steady early rise: the inflection and the final size lie beyond the season, "not fitted"
    rise = [5.0, 6.0, 7.2, 8.6, 10.3, 12.4]
    for y in (plateau, rise):
        for fit in (fit_logistic(t, y), *fit_logistic_many([(t, y, None)])):
            assert isinstance(fit, GrowthFitFailure) and fit.reason == "inflection_outside" and not fit
            assert fit.to_dict()["ok"] is False
    # a rise and its plateau: fitted, its inflection inside the season
    m = fit_logistic(t, [20.0, 35.0, 45.0, 49.0, 50.0, 50.2])
    assert (
        isinstance(m, LogisticModel)
        and 0 <= m.inflection_day <= 35
        and m.final_size == pytest.approx(50.5, abs=1)
    )
    # a rate on its bound (a step, or a straight line) is no fit either; the margin is half the span, >= 7 days
    assert _guard(replace(m, rate_per_day=5.0), t).reason == "rate_at_bound"  # type: ignore[union-attr]
    assert _guard(replace(m, rate_per_day=1e-3), t).reason == "rate_at_bound"  # type: ignore[union-attr]
    assert isinstance(_guard(replace(m, inflection_day=35.0 + 17.0), t), LogisticModel)
    assert _guard(replace(m, inflection_day=35.0 + 18.0), t).reason == "inflection_outside"  # type: ignore[union-attr]
    assert isinstance(_guard(replace(m, inflection_day=-17.0), t), LogisticModel)
