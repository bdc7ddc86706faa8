import numpy as np

from service.core.leaf_size import (
    delaunay_area,
    grid_tangents,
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
