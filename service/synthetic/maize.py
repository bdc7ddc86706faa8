"""Maize-like leaves: long strap-shaped blades arched along the midrib, with exact truth.

Surface of one leaf (leaf frame: base at ``base``, ``e_out`` = horizontal direction at ``azimuth``,
``e_z`` up, ``e_across`` = e_z x e_out), parameters s in [0, L] (arc length along the midrib) and y in
[-h(s), h(s)] (arc length across the blade, from the midrib):

* midrib: a planar curve in the (e_out, e_z) plane with tangent angle (elevation above the horizontal)
  theta(s) = theta0 - turn (s / L)^k: it rises from the stem at theta0 and bends down, the total turning
  angle is ``turn_deg``, the curvature grows towards the tip for k > 1. Its arc length is L exactly.
* half-width h(s) = W/2 f(s / L): f = b + (1 - b) sin(pi/2 t / t_m) up to the widest point t_m (0.4-0.6),
  then cos(pi/2 ((t - t_m) / (1 - t_m))^r) down to a pointed tip (finite slope at t = 1); the base is
  narrower (b = 0.45-0.75 of the maximum). The width across the surface is 2 h(s); its maximum is W.
* cross-section: a V whose two halves rise by ``fold_deg`` from the flat (the midrib groove; dihedral
  180 - 2 fold degrees), rotated about the midrib tangent by phi(s) = twist s / L (``twist_deg``):
  p(s, y) = m(s) + y cos(fold) B_phi(s) + |y| sin(fold) N_phi(s), with (T, B, N) the midrib's frame.

Truth (:attr:`MaizeLeaf.truth`): ``length_mm`` = L (the flattened midrib length),
``surface_length_mm`` = arc length of the 3D midrib polyline (= L up to the polyline's discretisation),
``width_mm`` = the largest width across the surface (2 max h = W), ``chord_width_mm`` = the largest
straight margin-to-margin distance of a cross-section (W cos fold), ``area_mm2`` = the true one-sided
area of the surface, integral of |p_s x p_y| = sqrt(a^2 + phi'^2 y^2) with
a = 1 - theta'(s) (y cos(fold) sin(phi) + |y| sin(fold) cos(phi)) (midpoint rule in s, Gauss-Legendre
in y: converged to < 1e-6 relative); ``flat_area_mm2`` = integral of 2 h (the blade pressed flat).

:func:`maize_plant` places several leaves on a vertical stem (label 0) at different heights and
alternating azimuths (distichous, like maize), redrawing a leaf's pose until it keeps clear of the others
and of the stem.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

_N_TABLE = 8001  # midrib table nodes
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


def _rng(rng_or_seed: np.random.Generator | int) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(int(rng_or_seed))


@dataclass(frozen=True)
class MaizeLeaf:
    """One maize-like leaf (see the module docstring for the surface). Lengths in mm, angles in degrees.

    base : (3,) world position of the leaf base (mm); azimuth_deg : direction of the midrib's plane.
    start_elevation_deg : theta0, the midrib's angle above the horizontal at the base.
    turn_exp : k >= 1 of theta(s) = theta0 - turn (s/L)^k. widest_at : t_m. base_fraction : b.
    tip_exp : r > 1 of the tip taper.
    """

    length_mm: float
    width_mm: float
    turn_deg: float
    fold_deg: float = 0.0
    twist_deg: float = 0.0
    start_elevation_deg: float = 55.0
    turn_exp: float = 1.5
    widest_at: float = 0.5
    base_fraction: float = 0.6
    tip_exp: float = 1.6
    base: tuple[float, float, float] = (0.0, 0.0, 0.0)
    azimuth_deg: float = 0.0
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (self.length_mm > 0 and self.width_mm > 0):
            raise ValueError("length_mm and width_mm must be > 0")
        if self.turn_exp < 1 or self.tip_exp <= 1 or not (0 < self.widest_at < 1):
            raise ValueError("turn_exp >= 1, tip_exp > 1 and 0 < widest_at < 1 are required")
        if not (0 <= self.fold_deg < 90) or not (0 < self.base_fraction <= 1):
            raise ValueError("0 <= fold_deg < 90 and 0 < base_fraction <= 1 are required")
        s = np.linspace(0.0, 1.0, 401)[:, None] * self.length_mm
        y = np.linspace(-1.0, 1.0, 81)[None, :] * self.half_width(s)
        if self._a(s, y).min() < 0.1:
            raise ValueError("the blade folds over itself (curvature x width too large)")

    # --- shape functions --------------------------------------------------------------------
    @property
    def frame(self) -> np.ndarray:
        """(3, 3) columns e_out, e_across, e_z (world)."""
        az = np.deg2rad(self.azimuth_deg)
        e_out = np.array([np.cos(az), np.sin(az), 0.0])
        e_z = np.array([0.0, 0.0, 1.0])
        return np.stack([e_out, np.cross(e_z, e_out), e_z], 1)

    def half_width(self, s: np.ndarray) -> np.ndarray:
        """Half-width h(s) across the surface (mm) at arc length s (mm)."""
        t = np.clip(np.asarray(s, dtype=float) / self.length_mm, 0.0, 1.0)
        tm, b = self.widest_at, self.base_fraction
        rise = b + (1 - b) * np.sin(0.5 * np.pi * np.minimum(t, tm) / tm)
        fall = np.cos(0.5 * np.pi * (np.clip(t - tm, 0, None) / (1 - tm)) ** self.tip_exp)
        return 0.5 * self.width_mm * np.where(t <= tm, rise, fall)

    def theta(self, s: np.ndarray) -> np.ndarray:
        """Midrib tangent angle above the horizontal (rad) at arc length s."""
        t = np.clip(np.asarray(s, dtype=float) / self.length_mm, 0.0, 1.0)
        return np.deg2rad(self.start_elevation_deg) - np.deg2rad(self.turn_deg) * t**self.turn_exp

    def dtheta(self, s: np.ndarray) -> np.ndarray:
        """theta'(s), rad/mm (negative: the midrib bends down)."""
        t = np.clip(np.asarray(s, dtype=float) / self.length_mm, 0.0, 1.0)
        k = self.turn_exp
        return -np.deg2rad(self.turn_deg) * k * t ** (k - 1) / self.length_mm

    def phi(self, s: np.ndarray) -> np.ndarray:
        return np.deg2rad(self.twist_deg) * np.asarray(s, dtype=float) / self.length_mm

    def _a(self, s: np.ndarray, y: np.ndarray) -> np.ndarray:
        f = np.deg2rad(self.fold_deg)
        ph = self.phi(s)
        return 1.0 - self.dtheta(s) * (y * np.cos(f) * np.sin(ph) + np.abs(y) * np.sin(f) * np.cos(ph))

    def _jacobian(self, s: np.ndarray, y: np.ndarray) -> np.ndarray:
        """|p_s x p_y|: surface area per unit (s, y) parameter area."""
        dphi = np.deg2rad(self.twist_deg) / self.length_mm
        return np.sqrt(self._a(s, y) ** 2 + (dphi * y) ** 2)

    # --- midrib -----------------------------------------------------------------------------
    def _table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if "table" not in self._cache:
            s = np.linspace(0.0, self.length_mm, _N_TABLE)
            th = self.theta(s)
            ds = np.diff(s)
            cx = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(th[1:]) + np.cos(th[:-1])) * ds)])
            cz = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(th[1:]) + np.sin(th[:-1])) * ds)])
            self._cache["table"] = (s, cx, cz)
        return self._cache["table"]

    def _frames(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Midrib points m, tangent T, twisted across B_phi and normal N_phi at s: each (..., 3)."""
        st, cx, cz = self._table()
        s = np.asarray(s, dtype=float)
        fr = self.frame
        e_out, e_ac, e_z = fr[:, 0], fr[:, 1], fr[:, 2]
        x, z = np.interp(s, st, cx), np.interp(s, st, cz)
        th = self.theta(s)[..., None]
        m = np.asarray(self.base) + x[..., None] * e_out + z[..., None] * e_z
        t = np.cos(th) * e_out + np.sin(th) * e_z
        n = -np.sin(th) * e_out + np.cos(th) * e_z
        ph = self.phi(s)[..., None]
        b_phi = np.cos(ph) * e_ac + np.sin(ph) * n
        n_phi = -np.sin(ph) * e_ac + np.cos(ph) * n
        return m, t, b_phi, n_phi

    def points(self, s: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface points (..., 3) world mm at arc length s along the midrib, y across (mm, signed)."""
        s, y = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(y, dtype=float))
        m, _, b_phi, n_phi = self._frames(s)
        f = np.deg2rad(self.fold_deg)
        return m + (y * np.cos(f))[..., None] * b_phi + (np.abs(y) * np.sin(f))[..., None] * n_phi

    def normals(self, s: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit surface normals (..., 3) (adaxial side: up where the blade is horizontal)."""
        s, y = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(y, dtype=float))
        _, t, b_phi, n_phi = self._frames(s)
        f = np.deg2rad(self.fold_deg)
        dphi = np.deg2rad(self.twist_deg) / self.length_mm
        sg = np.where(y < 0, -1.0, 1.0)[..., None]
        p_y = np.cos(f) * b_phi + sg * np.sin(f) * n_phi
        q = dphi * ((y * np.cos(f))[..., None] * n_phi - (np.abs(y) * np.sin(f))[..., None] * b_phi)
        p_s = self._a(s, y)[..., None] * t + q
        nrm = np.cross(p_s, p_y)
        return nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)

    # --- truth and sampling -----------------------------------------------------------------
    @cached_property
    def truth(self) -> dict[str, Any]:
        """Exact sizes (mm, mm²) and the shape parameters (see the module docstring)."""
        n_s = 4000
        L = self.length_mm
        s = (np.arange(n_s) + 0.5) / n_s * L
        h = self.half_width(s)
        area = 0.0
        for sign in (1.0, -1.0):
            y = sign * 0.5 * (_GL_X[None, :] + 1.0) * h[:, None]
            j = self._jacobian(s[:, None], y)
            area += float((j * _GL_W[None, :] * 0.5 * h[:, None]).sum() * L / n_s)
        flat = float(2 * h.sum() * L / n_s)
        st, cx, cz = self._table()
        sl = float(np.hypot(np.diff(cx), np.diff(cz)).sum())
        t_fine = np.linspace(0, L, 20001)
        hmax = float(self.half_width(t_fine).max())
        tip = self.points(np.array(L), np.array(0.0))
        return {
            "length_mm": round(float(L), 4),
            "width_mm": round(2 * hmax, 4),
            "chord_width_mm": round(2 * hmax * float(np.cos(np.deg2rad(self.fold_deg))), 4),
            "surface_length_mm": round(sl, 4),
            "area_mm2": round(area, 3),
            "flat_area_mm2": round(flat, 3),
            "turn_deg": round(float(self.turn_deg), 4),
            "fold_deg": round(float(self.fold_deg), 4),
            "twist_deg": round(float(self.twist_deg), 4),
            "start_elevation_deg": round(float(self.start_elevation_deg), 4),
            "widest_at": round(float(self.widest_at), 5),
            "azimuth_deg": round(float(self.azimuth_deg), 4),
            "base_mm": [round(float(c), 4) for c in self.base],
            "tip_mm": [round(float(c), 4) for c in tip],
        }

    def sample(self, spacing_mm: float, *, noise_mm: float = 0.0, seed: int = 0) -> np.ndarray:
        """(N, 3) float64 world points: a uniform random sampling of the surface with about one point per
        ``spacing_mm``² of surface (a jittered grid in (s, y), thinned by the area element), each moved
        along the surface normal by Gaussian noise of sigma ``noise_mm``. Deterministic given ``seed``."""
        if spacing_mm <= 0:
            raise ValueError("spacing_mm must be > 0")
        rng = np.random.default_rng(seed)
        L, W = self.length_mm, self.width_mm
        sg = np.linspace(0, L, 401)[:, None]
        jmax = float(self._jacobian(sg, np.linspace(-1, 1, 81)[None, :] * self.half_width(sg)).max()) * 1.02
        d = spacing_mm / np.sqrt(jmax)
        ns, ny = int(np.ceil(L / d)), int(np.ceil(W / d))
        i, k = np.meshgrid(np.arange(ns), np.arange(ny), indexing="ij")
        s = np.minimum((i.ravel() + rng.random(i.size)) * d, L)
        y = (k.ravel() + rng.random(k.size)) * d - 0.5 * ny * d
        thin = rng.random(s.size)
        keep = np.abs(y) <= self.half_width(s)
        s, y, thin = s[keep], y[keep], thin[keep]
        keep = thin * jmax < self._jacobian(s, y)
        s, y = s[keep], y[keep]
        p = self.points(s, y)
        if noise_mm > 0:
            p = p + rng.normal(0.0, noise_mm, len(s))[:, None] * self.normals(s, y)
        return p


def maize_leaf(
    rng_or_seed: np.random.Generator | int,
    length_mm: float,
    width_mm: float,
    turn_deg: float,
    fold_deg: float = 0.0,
    twist_deg: float = 0.0,
    *,
    base: tuple[float, float, float] = (0.0, 0.0, 0.0),
    azimuth_deg: float = 0.0,
) -> MaizeLeaf:
    """A maize-like leaf with the given size and arch; the rest of its shape is drawn from ``rng_or_seed``:
    widest point at 40-60 % of the length, base 45-75 % of the maximum width, tip taper exponent 1.3-2.0,
    start elevation 35-70 degrees, curvature exponent 1.0-2.0. Typical ranges: length 200-900 mm, width
    40-110 mm, turn 60-160 degrees, fold 5-25 degrees, twist within +-30 degrees."""
    rng = _rng(rng_or_seed)
    return MaizeLeaf(
        length_mm=float(length_mm),
        width_mm=float(width_mm),
        turn_deg=float(turn_deg),
        fold_deg=float(fold_deg),
        twist_deg=float(twist_deg),
        widest_at=float(rng.uniform(0.4, 0.6)),
        base_fraction=float(rng.uniform(0.45, 0.75)),
        tip_exp=float(rng.uniform(1.3, 2.0)),
        start_elevation_deg=float(rng.uniform(35.0, 70.0)),
        turn_exp=float(rng.uniform(1.0, 2.0)),
        base=tuple(float(c) for c in base),  # type: ignore[arg-type]
        azimuth_deg=float(azimuth_deg),
    )


# ----------------------------------------------------------------------------------------------
# plant
# ----------------------------------------------------------------------------------------------

LEAF_RGB = np.array([62, 128, 40], dtype=np.float64)
STEM_RGB = np.array([150, 160, 70], dtype=np.uint8)


def stem_radius(z: np.ndarray | float, r0: float, height: float) -> np.ndarray:
    """Stem radius (mm) at height z: r0 at the soil, tapering linearly to 0.6 r0 at the top."""
    return r0 * (1.0 - 0.4 * np.clip(np.asarray(z, dtype=float) / height, 0, 1))


def _coarse(leaf: MaizeLeaf, step: float = 6.0) -> np.ndarray:
    s = np.linspace(0, leaf.length_mm, max(int(leaf.length_mm / step), 8))[:, None]
    y = np.linspace(-1, 1, 9)[None, :] * leaf.half_width(s)
    return leaf.points(np.broadcast_to(s, y.shape), y).reshape(-1, 3)


def maize_plant(
    seed: int,
    n_leaves: int,
    *,
    spacing_mm: float = 2.0,
    noise_mm: float = 0.3,
    clearance_mm: float = 10.0,
) -> tuple[np.ndarray, np.ndarray, dict[int, dict[str, Any]]]:
    """A maize-like plant: ``n_leaves`` arched strap leaves on a vertical stem standing at the origin.

    Leaves: bases on the stem surface 120-200 mm apart in height from 120 mm up, azimuths alternating by
    180 +- 25 degrees; length peaking on the middle leaves (200-900 mm), width 40-110 mm, turn 60-160,
    fold 5-25, twist +-25 degrees. A leaf whose coarse samples come closer than ``clearance_mm`` to a
    leaf placed before it, or enter the stem, is redrawn (up to 200 times). Stem: a cylinder of radius
    r0 = 9-14 mm tapering to 0.6 r0, up to 150 mm above the top leaf base (label 0).

    Returns (xyz (N, 3) float64 mm, z up, stem axis the z axis, soil at z = 0; labels (N,) int32, leaf
    i from the bottom has label i + 1, 0 = stem; truth label -> MaizeLeaf.truth + {label, leaf_id,
    visible_fraction 1.0, border False, n_points}). Sampling: ``spacing_mm`` between points, Gaussian
    noise along the normals of sigma ``noise_mm``. Deterministic given ``seed``.
    """
    from scipy.spatial import cKDTree

    if n_leaves < 0:
        raise ValueError("n_leaves must be >= 0")
    rng = np.random.default_rng(seed)
    r0 = float(rng.uniform(9.0, 14.0))
    l_max = float(rng.uniform(650.0, 900.0))
    w_max = float(rng.uniform(80.0, 110.0))
    az0 = float(rng.uniform(0, 360))
    heights = 120.0 + np.concatenate([[0.0], np.cumsum(rng.uniform(120.0, 200.0, max(n_leaves - 1, 0)))])
    stem_h = float(heights[-1] + 150.0) if n_leaves else 300.0
    leaves: list[MaizeLeaf] = []
    placed: list[np.ndarray] = []
    for i in range(n_leaves):
        rel = np.sin(np.pi * (i + 0.5) / n_leaves)
        for _attempt in range(200):
            length = float(np.clip(l_max * (0.4 + 0.6 * rel) * rng.uniform(0.9, 1.1), 200, 900))
            width = float(np.clip(w_max * (0.55 + 0.45 * rel) * rng.uniform(0.9, 1.1), 40, 110))
            az = (az0 + 180.0 * i + float(rng.uniform(-25, 25))) % 360.0
            z = float(heights[i])
            rb = float(stem_radius(z, r0, stem_h)) + 1.0
            a = np.deg2rad(az)
            try:
                leaf = maize_leaf(
                    rng,
                    length,
                    width,
                    float(rng.uniform(60, 160)),
                    float(rng.uniform(5, 25)),
                    float(rng.uniform(-25, 25)),
                    base=(rb * np.cos(a), rb * np.sin(a), z),
                    azimuth_deg=az,
                )
            except ValueError:
                continue
            c = _coarse(leaf)
            if c[:, 2].min() < 20.0:  # keep above the soil
                continue
            r = np.hypot(c[:, 0], c[:, 1])
            if (r < stem_radius(c[:, 2], r0, stem_h) + 0.5).any():
                continue
            if (
                placed
                and cKDTree(np.concatenate(placed)).query(c, distance_upper_bound=clearance_mm)[0].min()
                < clearance_mm
            ):
                continue
            break
        else:
            raise RuntimeError(f"could not place maize leaf {i} without intersections")
        leaves.append(leaf)
        placed.append(c)
    pts, labs = [], []
    truth: dict[int, dict[str, Any]] = {}
    for i, leaf in enumerate(leaves):
        p = leaf.sample(spacing_mm, noise_mm=noise_mm, seed=int(rng.integers(2**31)))
        pts.append(p)
        labs.append(np.full(len(p), i + 1, dtype=np.int32))
        t = dict(leaf.truth)
        t.update(
            {"label": i + 1, "leaf_id": f"M{seed}-L{i + 1:02d}", "visible_fraction": 1.0, "border": False}
        )
        t["n_points"] = len(p)
        truth[i + 1] = t
    # stem: the tapering cylinder's side, a jittered grid of rings (one point per cell, random in it)
    n_z = int(np.ceil(stem_h / spacing_mm))
    ring = np.arange(n_z)
    n_a = np.maximum(np.round(2 * np.pi * stem_radius((ring + 0.5) * spacing_mm, r0, stem_h) / spacing_mm), 6)
    n_a = n_a.astype(int)
    cell = np.concatenate([np.arange(k) for k in n_a])
    zz = (np.repeat(ring, n_a) + rng.random(len(cell))) * spacing_mm
    ang = (cell + rng.random(len(cell))) / np.repeat(n_a, n_a) * 2 * np.pi
    keep = zz < stem_h
    zz, ang = zz[keep], ang[keep]
    rad = stem_radius(zz, r0, stem_h) + rng.normal(0, noise_mm, len(zz))
    pts.append(np.stack([rad * np.cos(ang), rad * np.sin(ang), zz], 1))
    labs.append(np.zeros(len(zz), dtype=np.int32))
    return np.concatenate(pts), np.concatenate(labs), truth


def plant_rgb(labels: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """(N, 3) uint8 colours for :func:`maize_plant` points: a green per leaf, the stem yellow-green."""
    labels = np.asarray(labels)
    n = int(labels.max(initial=0))
    tint = 1.0 + 0.15 * np.random.default_rng(seed).uniform(-1, 1, n + 1)
    pal = np.clip(LEAF_RGB[None, :] * tint[:, None], 0, 255).astype(np.uint8)
    pal[0] = STEM_RGB
    return pal[labels]
