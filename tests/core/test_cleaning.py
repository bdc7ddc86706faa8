import numpy as np

from service.core.cleaning import clean_grid, clean_points, local_range_fit


def test_grid_cleaning_drops_spikes_and_stray_cluster():
    rng = np.random.default_rng(0)
    h, w = 60, 80
    rr, cc = np.mgrid[0:h, 0:w]
    z = 500 + 0.1 * cc + rng.normal(0, 0.5, (h, w))
    pts = np.stack([cc * 0.3, rr * 0.3, z], -1)
    mask = np.ones((h, w), bool)
    spikes = [(10, 10), (30, 40), (50, 70)]
    for r, c in spikes:
        pts[r, c, 2] += 40
    pts[0:4, 0:4, 2] -= 80  # stray cluster (background bleed) in a corner
    keep = clean_grid(pts, mask)
    for r, c in spikes:
        assert not keep[r, c]
    assert not keep[0:4, 0:4].any()
    assert keep.sum() >= h * w - 16 - 3 - 20


def test_point_cleaning_drops_far_outliers():
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(0, 50, (2000, 2)), rng.normal(0, 0.3, 2000)]
    out = np.array([[25, 25, 40.0], [0, 0, -30], [80, 80, 0]])
    keep = clean_points(np.vstack([p, out]))
    assert not keep[-3:].any() and keep[:-3].mean() > 0.98


def _linear_ranges() -> tuple[np.ndarray, np.ndarray]:
    """A (30, 40) range image linear in the pixel coordinates (0.5 mm per column, -0.25 per row) and a
    rectangular mask inside it."""
    h, w = 30, 40
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    m = np.zeros((h, w), bool)
    m[5:25, 5:35] = True
    return 400 + 0.5 * cc - 0.25 * rr, m


def test_local_range_fit_is_exact_on_linear_ranges_and_reduces_noise():
    d, m = _linear_ranges()
    fit, gx, gy, _ = local_range_fit(d, m, window=9, where=m)
    assert np.allclose(fit[m], d[m], atol=1e-6)  # edges too: one-sided windows stay unbiased
    assert np.allclose(gx[m], 0.5) and np.allclose(gy[m], -0.25)
    noisy = d + np.random.default_rng(2).normal(0, 1.0, d.shape)
    fit, _, _, _ = local_range_fit(noisy, m, window=9, where=m)
    assert np.std((fit - d)[m]) < 0.3


def test_local_range_fit_without_slopes_gives_the_same_fit():
    rng = np.random.default_rng(4)
    h, w = 25, 31
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    d = 450 + 0.3 * cc + 0.002 * rr**2 + rng.normal(0, 1.0, (h, w))
    m = rng.random((h, w)) < 0.8
    fit, gx, gy, sup = local_range_fit(d, m, window=7, where=m)
    fit2, gx2, gy2, sup2 = local_range_fit(d, m, window=7, where=m, slopes=False)
    assert np.array_equal(fit, fit2, equal_nan=True) and np.array_equal(sup, sup2)
    assert np.isfinite(gx[m]).any() and np.isnan(gx2).all() and np.isnan(gy2).all()


def test_local_range_fit_leverage_is_the_fits_noise_variance_factor():
    d, m = _linear_ranges()
    lev = np.empty(d.shape)
    local_range_fit(d, m, window=9, where=m, out_leverage=lev)
    assert np.isclose(lev[15, 20], 1 / 81)  # a full window: the mean of 81 pixels
    assert lev[5, 20] > 2 / 81 and lev[5, 5] > lev[5, 20]  # one-sided at the edge, more at a corner
    assert np.isinf(lev[0, 0])  # not solved (outside ``where``)
    # the leverage predicts the fit's noise: Monte Carlo over noise draws
    rng = np.random.default_rng(0)
    fits = np.array(
        [local_range_fit(d + rng.normal(0, 1.0, d.shape), m, window=9, where=m)[0] for _ in range(300)]
    )
    for r, c in ((15, 20), (5, 20), (5, 5)):
        assert abs(np.var(fits[:, r, c]) / lev[r, c] - 1) < 0.25
    # a one-pixel-wide strip is degenerate: its mean, variance 1 / n
    strip = np.zeros(d.shape, bool)
    strip[10, 5:30] = True
    local_range_fit(d, strip, window=9, where=strip, out_leverage=lev)
    assert np.isclose(lev[10, 15], 1 / 9)


def test_clean_grid_components_match_the_kept_edge_graph():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(5)
    for _ in range(60):
        h, w = rng.integers(5, 40, 2)
        m = rng.random((h, w)) < rng.uniform(0.4, 1.0)
        rr, cc = np.mgrid[0:h, 0:w].astype(float)
        z = (
            400
            + 0.1 * cc
            + rng.normal(0, 0.5, (h, w))
            + (rng.random((h, w)) < 0.05) * rng.choice([-30.0, 30.0], (h, w))
        )
        g = np.stack([cc, rr, z], -1)
        g[~m] = np.nan
        keep = clean_grid(g, m, min_fraction=0.2)
        # reference: the graph of 4-neighbour edges shorter than the jump, its components
        idx = -np.ones((h, w), int)
        idx[m] = np.arange(m.sum())
        pairs, d_all = [], []
        horizontal = ((slice(None), slice(0, -1)), (slice(None), slice(1, None)))
        vertical = ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))
        for sa, sb in (horizontal, vertical):
            both = m[sa] & m[sb]
            dist = np.linalg.norm(g[sa] - g[sb], axis=-1)[both]
            d_all.append(dist)
            pairs.append((idx[sa][both], idx[sb][both], dist))
        all_d = np.concatenate(d_all)
        if all_d.size == 0:
            continue
        jump = max(4.0 * np.median(all_d), 3.0)
        a = np.concatenate([p[0][p[2] < jump] for p in pairs])
        b = np.concatenate([p[1][p[2] < jump] for p in pairs])
        n = int(m.sum())
        _, comp = connected_components(coo_matrix((np.ones(a.size), (a, b)), shape=(n, n)), directed=False)
        sizes = np.bincount(comp)
        ref = np.zeros_like(m)
        ref[m] = (sizes >= max(1, 0.2 * sizes.max()))[comp]
        assert np.array_equal(keep, ref)
