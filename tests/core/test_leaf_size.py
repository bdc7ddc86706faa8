import numpy as np

from service.core.leaf_size import (
    delaunay_area,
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
