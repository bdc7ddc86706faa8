import numpy as np

from service.core.leaf_size import (
    delaunay_area,
    end_position,
    grid_tangents,
    lattice_end_gap,
    main_axes,
    plane_basis,
    project_on_plane,
    step_along,
    surface_length,
)


def test_projection_basis_and_axes():
    n = np.array([0.0, 0.6, 0.8])
    e1, e2 = plane_basis(n)
    assert np.allclose([e1 @ n, e2 @ n, e1 @ e2], 0) and np.isclose(np.linalg.norm(e1), 1)
    rng = np.random.default_rng(0)
    uv = rng.uniform([-30, -5], [30, 5], (5000, 2))
    pts = uv[:, :1] * e1 + uv[:, 1:] * e2 + 100 * n
    uv2, h, _ = project_on_plane(pts, n, -100.0)
    assert np.allclose(h, 0, atol=1e-9)
    _, axes = main_axes(uv2)
    assert abs(abs(axes[0] @ np.array([1.0, 0])) - 1) < 1e-3


def test_surface_length_of_an_arc():
    # midrib = circular arc of radius 100 mm over 90 degrees: arc length = 157.08 mm
    rng = np.random.default_rng(1)
    phi = rng.uniform(-np.pi / 4, np.pi / 4, 20000)
    t = rng.uniform(-5, 5, phi.size)
    s = 100 * np.sin(phi)
    h = 100 * np.cos(phi) - 100 * np.cos(np.pi / 4)
    L = surface_length(s, t, h, s.min(), s.max(), spacing=0.3)
    assert abs(L - 100 * np.pi / 2) / (100 * np.pi / 2) < 0.01
    flat = surface_length(s, t, np.zeros_like(s), s.min(), s.max(), spacing=0.3)
    assert abs(flat - np.ptp(s)) < 1e-6


def test_delaunay_area_of_a_sampled_square():
    g = np.arange(0, 20.5, 0.5)
    uu, vv = np.meshgrid(g, g)
    uv = np.c_[uu.ravel(), vv.ravel()]
    pts = np.c_[uv, np.zeros(len(uv))]
    area, proj = delaunay_area(uv, pts, spacing=0.5)
    # triangulated 20 x 20 square + half-spacing band along its 80 mm boundary
    assert abs(area - (400 + 0.25 * 80)) < 1e-6 and abs(proj - area) < 1e-9


def test_step_along():
    jac = np.array([[0.3, 0.0], [0.0, 0.6]])  # 0.3 mm per column, 0.6 mm per row
    assert np.isclose(step_along(jac, np.array([1.0, 0])), 0.3)
    assert np.isclose(step_along(jac, np.array([0.0, 1])), 0.6)


def test_grid_tangents_of_a_frontal_plane_and_the_mask_only_path():
    # pinhole rays (f = 1000 px) onto the plane z = 500 mm: one pixel step moves 0.5 mm in x or y
    h, w = 20, 30
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    v = np.stack([(cc - 15) / 1000, (rr - 10) / 1000, np.ones((h, w))], -1)
    rays = v / np.linalg.norm(v, axis=-1, keepdims=True)
    d = 500 / rays[..., 2]
    gy, gx = np.gradient(d)
    mask = np.zeros((h, w), bool)
    mask[2:18, 0:25] = True  # touches the left edge: one-sided differences there
    pu, pv = grid_tangents(rays, d, gx, gy, mask, at=mask)
    assert np.allclose(pu, [0.5, 0, 0], atol=1e-4) and np.allclose(pv, [0, 0.5, 0], atol=1e-4)
    # the mask-only path equals the full-grid result at the mask pixels, missing rays included
    rng = np.random.default_rng(5)
    rays2 = rays.copy()
    rays2[rng.random((h, w)) < 0.15] = np.nan
    fu, fv = grid_tangents(rays2, d, gx, gy, mask)
    au, av = grid_tangents(rays2, d, gx, gy, mask, at=mask)
    assert np.array_equal(au, fu[mask], equal_nan=True) and np.array_equal(av, fv[mask], equal_nan=True)
    # undefined derivatives are filled from the mask's median: finite wherever the pixel's own ray is
    own = np.isfinite(rays2[mask][:, 0])
    assert np.isfinite(au[own]).all() and np.isfinite(av[own]).all() and np.isnan(au[~own]).all()


def _lattice_end(shape: str, rng: np.random.Generator) -> tuple[float, np.ndarray]:
    """Unit-lattice pixel centres inside an outline end whose extreme is at x = 0 (random orientation and
    sub-pixel offset): (true gap from the outermost centre to the end, the 12 outermost distances)."""
    th, off = rng.uniform(0, np.pi), rng.uniform(0, 1, 2)
    g = np.mgrid[-40:41, -40:41].reshape(2, -1).T + off
    a = np.array([np.cos(th), np.sin(th)])
    x, y = -(g @ a), g @ np.array([-a[1], a[0]])  # x: distance behind the end
    xp = np.maximum(x, 0.0)
    inside = (x >= 0) & (((x - 12) ** 2 + y**2 <= 144) if shape == "round" else (np.abs(y) <= 0.15 * xp**1.3))
    xs = np.sort(x[inside])
    return float(xs[0]), xs[:12] - xs[0]


def test_lattice_end_gap_of_round_ends_and_of_tips_narrower_than_a_pixel():
    rng = np.random.default_rng(0)
    for shape in ("round", "tip"):
        err, err_half = [], []
        for _ in range(200):
            g_true, p = _lattice_end(shape, rng)
            err.append(lattice_end_gap(p) - g_true)
            err_half.append(0.5 - g_true)
        e, e0 = np.array(err), np.array(err_half)
        if shape == "round":  # a round end: the outermost centre lies a fraction of a pixel inside
            assert abs(e.mean()) < 0.4 and np.sqrt(np.mean(e**2)) < 0.45
        else:  # a pointed tip: the half pixel loses ~1.3 px of it, the estimate ~0.2 px on average
            assert e0.mean() < -1.0 and abs(e.mean()) < 0.4
            assert np.sqrt(np.mean(e**2)) < 0.7 * np.sqrt(np.mean(e0**2))
    assert lattice_end_gap(np.zeros(2)) == 0.5  # too few pixels: half a pixel


def test_end_position_averages_depth_noise_and_corrects_a_biased_denoising():
    # a blunt end on a 0.3 mm pixel lattice: the coordinate s of each pixel is pix @ grad exactly
    grad = np.array([0.3, 0.0])  # mm per column / row step along s
    cols, rows = np.meshgrid(np.arange(-30, 1), np.arange(-6, 7))
    keep = cols**2 / 30.0**2 + rows**2 / 6.5**2 <= 1.0
    pix = np.c_[cols[keep], rows[keep]].astype(float) + 30.0
    s_true = pix @ grad
    end_true = s_true.max()
    rng = np.random.default_rng(3)
    errs_mean, errs_max = [], []
    for _ in range(50):
        s_noisy = s_true + rng.normal(0, 0.15, s_true.size)  # in-plane position noise of the points
        o = np.argsort(-s_noisy)[:36]
        errs_mean.append(end_position(s_noisy[o], grad, pix[o], hi=True, k=12) - end_true)
        errs_max.append(s_noisy.max() + 0.15 - end_true)  # outermost point + half a pixel
    assert np.std(errs_mean) < 0.7 * np.std(errs_max)
    assert abs(np.mean(errs_mean)) < 0.1 and np.mean(errs_max) > 0.2  # the maximum of noisy points is biased
    # denoised positions pulled 0.4 mm inwards at the end (a biased fit), raw ones unbiased: corrected
    o = np.argsort(-s_true)[:36]
    biased = s_true[o] - 0.4
    raw = s_true[o] + rng.normal(0, 0.1, o.size)
    e_b = end_position(biased, grad, pix[o], hi=True, k=12) - end_true
    e_c = end_position(biased, grad, pix[o], hi=True, k=12, s_raw=raw) - end_true
    assert e_b < -0.3 and abs(e_c) < 0.15
    # raw points that differ by noise only change nothing much
    e_n = end_position(s_true[o], grad, pix[o], hi=True, k=12, s_raw=s_true[o] + rng.normal(0, 0.3, o.size))
    assert abs(e_n - (end_position(s_true[o], grad, pix[o], hi=True, k=12))) < 0.1


def test_surface_length_noise_weighting_keeps_noisy_tips_from_bending_the_arc():
    # a 21 mm midrib bent 30 degrees (radius 42 mm) on a 0.3 mm grid, heights with a residual correlated
    # over ~4 mm and, over the last 2.5 mm at each end (one-sided denoising fits at a tip), a drift of
    # ~0.7 mm, which the relative variance ``var`` (the fits' leverage) announces
    rng = np.random.default_rng(7)
    radius, half = 22.0 / np.radians(30), np.radians(15)
    s_g, t_g = np.meshgrid(np.arange(-10.6, 10.61, 0.3), np.arange(-2.0, 2.01, 0.3))
    s, t = s_g.ravel(), t_g.ravel()
    true_h = np.sqrt(radius**2 - s**2) - radius * np.cos(half)
    true_len = radius * (np.arcsin(s.max() / radius) + np.arcsin(-s.min() / radius))
    ramp = np.clip((np.abs(s) - 8.0) / 2.5, 0, 1)
    var = 1 / 169 + 0.1 * ramp**2
    errs, errs_plain = [], []
    for _ in range(20):
        knots = np.arange(-12, 13, 4.0)
        smooth = np.interp(s, knots, rng.normal(0, 0.12, knots.size))
        tips = np.where(s > 0, rng.normal(0, 0.7), rng.normal(0, 0.7)) * ramp
        h = true_h + smooth + tips + rng.normal(0, 0.05, s.size)
        errs.append(
            surface_length(s, t, h, s.min(), s.max(), spacing=0.3, var=var, noise_scale_mm=3.9) / true_len - 1
        )
        errs_plain.append(surface_length(s, t, h, s.min(), s.max(), spacing=0.3) / true_len - 1)
    e, e_plain = np.abs(errs), np.abs(errs_plain)
    assert e.max() < 0.015 and e.mean() < 0.005  # the unweighted, 8-bin-knot spline: up to ~4 %
    assert e_plain.max() > 2 * e.max() and e_plain.mean() > 2 * e.mean()
    # noise-free arcs stay exact with the weights and the noise-scale knots (a single cubic here)
    assert (
        abs(
            surface_length(s, t, true_h, s.min(), s.max(), spacing=0.3, var=var, noise_scale_mm=3.9)
            / true_len
            - 1
        )
        < 0.002
    )
