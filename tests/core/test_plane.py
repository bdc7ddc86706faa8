import numpy as np
import pytest

from service.core.plane import (
    FitFailure,
    PlaneFit,
    degenerate_points,
    fit_leaf_plane,
    fit_plane,
    fit_plane_pca,
)


def _plane_points(rng, n=3000, noise=0.5, normal=(0.3, -0.2, 0.93), offset=-480.0):
    nrm = np.asarray(normal, float)
    nrm /= np.linalg.norm(nrm)
    e1 = np.cross(nrm, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    uv = rng.uniform(-40, 40, (n, 2))
    p = uv[:, :1] * e1 + uv[:, 1:] * e2 - offset * nrm + rng.normal(0, noise, (n, 1)) * nrm
    return p, nrm, offset


def _angle_deg(a, b):
    return np.degrees(np.arccos(min(1.0, abs(float(a @ b)))))


@pytest.mark.parametrize("fitter", [fit_plane, fit_leaf_plane, fit_plane_pca])
def test_tilted_noisy_plane_recovered(fitter):
    rng = np.random.default_rng(1)
    p, n, d = _plane_points(rng)
    fit = fitter(p, threshold_mm=2.0, rng=rng)
    assert isinstance(fit, PlaneFit)
    assert _angle_deg(fit.normal, n) < 0.3
    assert abs(abs(fit.offset_mm) - abs(d)) < 0.2
    assert abs(np.linalg.norm(fit.normal) - 1) < 1e-9
    assert np.allclose(fit.distances(p[:5]), p[:5] @ fit.normal + fit.offset_mm)


def test_outliers_at_known_places_are_not_inliers():
    rng = np.random.default_rng(2)
    p, n, d = _plane_points(rng, noise=0.3)
    bad = rng.choice(len(p), 600, replace=False)
    p[bad] += n * rng.choice([-1, 1], 600)[:, None] * rng.uniform(10, 80, (600, 1))
    fit = fit_plane(p, threshold_mm=2.0, rng=rng)
    assert fit
    assert not fit.inliers[bad].any()
    good = np.setdiff1d(np.arange(len(p)), bad)
    assert fit.inliers[good].mean() > 0.99
    assert _angle_deg(fit.normal, n) < 0.2
    # least squares through everything is pulled off by the outliers; MSAC is not
    pca = fit_plane_pca(p)
    assert abs(abs(pca.offset_mm) - abs(d)) > abs(abs(fit.offset_mm) - abs(d))
    leaf = fit_leaf_plane(p, threshold_mm=2.0, rng=rng)
    assert not leaf.inliers[bad].any() and _angle_deg(leaf.normal, n) < 0.2


def test_adaptive_iterations_stop_early_on_clean_data():
    rng = np.random.default_rng(3)
    p, _, _ = _plane_points(rng, noise=0.2)
    fit = fit_plane(p, threshold_mm=2.0, rng=rng, max_iterations=1000)
    assert fit and fit.n_iterations <= 128


def test_seeded_fit_is_reproducible():
    p, _, _ = _plane_points(np.random.default_rng(4))
    a = fit_plane(p, rng=np.random.default_rng(7))
    b = fit_plane(p, rng=np.random.default_rng(7))
    assert np.array_equal(a.normal, b.normal) and np.array_equal(a.inliers, b.inliers)


@pytest.mark.parametrize("fitter", [fit_plane, fit_leaf_plane, fit_plane_pca])
@pytest.mark.parametrize(
    "pts",
    [
        np.zeros((0, 3)),
        np.array([[0.0, 0, 0], [1, 1, 1]]),
        np.c_[np.arange(50.0), 2 * np.arange(50.0), np.arange(50.0) - 3],
        np.full((20, 3), np.nan),
        np.ones((10, 3)),
    ],
    ids=["empty", "two", "collinear", "nan", "coincident"],
)
def test_degenerate_inputs_give_failure(fitter, pts):
    res = fitter(pts, threshold_mm=2.0, rng=np.random.default_rng(0))
    assert isinstance(res, FitFailure) and not res and res.reason
    pre = degenerate_points(pts)  # the same verdict without fitting
    assert isinstance(pre, FitFailure) and not pre and pre.reason


def test_degenerate_points_accepts_a_plane():
    p, _, _ = _plane_points(np.random.default_rng(6))
    assert degenerate_points(p) is None
    assert degenerate_points(p[:3]) is None  # three points in general position span a plane
