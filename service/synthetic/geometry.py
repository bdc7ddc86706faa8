"""Geometry of the simulated greenhouse: triangle meshes, tubes, leaflet surfaces, rotations.

All coordinates are in millimetres in the WORLD frame: z up, origin at the centre of the pot's soil
surface (the soil top is the plane z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Material codes (per object); the renderer picks a colour model by material.
MAT_LEAF = 1
MAT_STEM = 2
MAT_PETIOLE = 3
MAT_SOIL = 4
MAT_POT = 5
MAT_TARGET = 6  # calibration plate (matte white)


@dataclass
class Mesh:
    """A triangle mesh of one object.

    vertices : (N, 3) float, mm, world frame.
    faces : (M, 3) int, vertex indices.
    uv : (N, 2) float, surface parameters (leaflets: u along the midrib in [0, 1], v across in [-1, 1]).
    material : one of the MAT_* codes.
    leaf_index : index of the leaflet in the scene's leaf list, -1 for non-leaf objects.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    material: int
    leaf_index: int = -1
    params: dict[str, float] = field(default_factory=dict)  # material parameters (serration, tint)


def rotation_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def euler_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) rotation Rz @ Ry @ Rx, angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    rxm = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rym = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rzm = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rzm @ rym @ rxm


def grid_faces(nu: int, nv: int) -> np.ndarray:
    """Faces of a (nu, nv) vertex grid (row-major, u slow): (2 (nu-1)(nv-1), 3) int."""
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
    a = (i * nv + j).ravel()
    b = a + 1
    c = a + nv
    d = c + 1
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int64)


def tube_mesh(
    path: np.ndarray, radius: np.ndarray | float, *, sides: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """A tube (generalised cylinder) along a polyline.

    path : (K, 3) float, mm. radius : scalar or (K,) mm. Returns (vertices (K*sides, 3), faces).
    """
    path = np.asarray(path, dtype=float)
    k = len(path)
    r = np.broadcast_to(np.asarray(radius, dtype=float), (k,))
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
    ref = np.where(np.abs(tang[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]]), np.array([[1.0, 0, 0]]))
    n1 = np.cross(tang, ref)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tang, n1)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * n1[:, None, :] + np.sin(ang)[None, :, None] * n2[:, None, :]
    verts = path[:, None, :] + r[:, None, None] * ring
    i, j = np.meshgrid(np.arange(k - 1), np.arange(sides), indexing="ij")
    a = (i * sides + j).ravel()
    b = (i * sides + (j + 1) % sides).ravel()
    c = a + sides
    d = b + sides
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return verts.reshape(-1, 3), faces.astype(np.int64)


# ----------------------------------------------------------------------------------------------
# Leaflet shape
# ----------------------------------------------------------------------------------------------


def leaflet_halfwidth(u: np.ndarray, base_exp: float = 0.55, tip_exp: float = 1.15) -> np.ndarray:
    """Normalised half-width profile (max 1) of an ovate leaflet with a pointed tip; u in [0, 1]."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    umax = base_exp / (base_exp + tip_exp)
    peak = umax**base_exp * (1 - umax) ** tip_exp
    return (u**base_exp * (1 - u) ** tip_exp) / peak


def serration(
    u: np.ndarray, teeth: np.ndarray | float, depth: np.ndarray | float, seed: np.ndarray | float = 0.0
) -> np.ndarray:
    """Fraction (<= 1) of the half-width kept at u: saw-tooth notches cut into the margin.

    Each tooth's depth varies irregularly (0.5x .. 1.5x) with a hash of its index and ``seed``.
    """
    ut = np.asarray(u) * teeth
    phase = np.mod(ut, 1.0)
    tooth = np.where(phase < 0.75, phase / 0.75, (1.0 - phase) / 0.25)  # slow rise, fast fall
    h = np.sin(np.floor(ut) * 12.9898 + np.asarray(seed) * 78.233) * 43758.5453
    irregular = 0.5 + (h - np.floor(h))
    s = 1.0 - depth * irregular * (1.0 - tooth)
    # no teeth on the basal 12 % and the last 8 % (smooth base, clean tip)
    fade = np.clip((np.asarray(u) - 0.12) / 0.1, 0, 1) * np.clip((0.92 - np.asarray(u)) / 0.05, 0, 1)
    return 1.0 - fade * (1.0 - s)


@dataclass
class LeafletGeometry:
    """The shape and pose of one leaflet (a "leaf" of the service) at one moment.

    length_mm / width_mm : true flattened midrib length and maximum width.
    bend : curvature along the midrib, 1/mm (positive: tip droops below the leaflet's plane).
    cup : curvature across the midrib, 1/mm (positive: margins curl up, adaxial side concave).
    base : (3,) base point (petiolule junction), world mm.
    frame : (3, 3) columns = (e_midrib, e_across, e_normal) at the base, world frame.
    """

    length_mm: float
    width_mm: float
    bend: float
    cup: float
    base: np.ndarray
    frame: np.ndarray
    base_exp: float = 0.55
    tip_exp: float = 1.15
    teeth: float = 9.0
    tooth_depth: float = 0.06
    twist: float = 0.0  # radians of roll from base to tip
    wrinkle_mm: float = 0.0  # amplitude of the puckering between secondary veins
    tooth_seed: float = 0.0  # irregularity of the serration

    def local_points(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Surface points in the leaflet frame for parameters u in [0,1] (along), v in [-1,1] (across).

        The flat leaflet has x = u L, y = v w(u) (w the half-width profile). The bent surface wraps the
        midrib on a circle of curvature ``bend`` and each cross-section on a circle of curvature ``cup``
        (arc-length preserving along the midrib and along each cross-section).
        """
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        x = u * self.length_mm
        y = v * 0.5 * self.width_mm * leaflet_halfwidth(u, self.base_exp, self.tip_exp)
        kc = self.cup
        if abs(kc) > 1e-9:
            yc = np.sin(kc * y) / kc
            zc = (1 - np.cos(kc * y)) / kc
        else:
            yc, zc = y, np.zeros_like(y)
        kb = self.bend
        if abs(kb) > 1e-9:
            mx = np.sin(kb * x) / kb
            mz = -(1 - np.cos(kb * x)) / kb
            # midrib tangent (cos, -sin), normal (sin, cos) in the x-z plane
            tx, tz = np.cos(kb * x), -np.sin(kb * x)
        else:
            mx, mz = x, np.zeros_like(x)
            tx, tz = np.ones_like(x), np.zeros_like(x)
        nx, nz = -tz, tx
        if self.wrinkle_mm > 0:
            # blisters between the secondary veins (zero on the midrib and at the margin)
            spacing = max(self.length_mm / 7.5, 2.0)
            q = (x - 0.8 * np.abs(y)) / spacing
            av = np.abs(v)
            zc = zc + self.wrinkle_mm * np.sin(np.pi * q) ** 2 * 4 * av * (1 - av) * np.sin(np.pi * u)
        # optional twist: rotate the cross-section about the midrib tangent
        if abs(self.twist) > 1e-9:
            a = self.twist * u
            yc, zc = yc * np.cos(a) - zc * np.sin(a), yc * np.sin(a) + zc * np.cos(a)
        px = mx + zc * nx
        pz = mz + zc * nz
        return np.stack([px, yc, pz], axis=-1)

    def world_points(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Surface points, world frame (..., 3) mm."""
        p = self.local_points(u, v)
        return p @ self.frame.T + self.base

    def serration_keep(self, u: np.ndarray) -> np.ndarray:
        return serration(u, self.teeth, self.tooth_depth, self.tooth_seed)

    def mesh(self, nu: int = 30, nv: int = 9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (nu*nv, 3) world, faces, uv (nu*nv, 2)): the unserrated envelope.

        The renderer cuts the serration out per pixel (|v| <= serration_keep(u)), so the rendered
        leaflet is exactly this mesh restricted to the serrated outline.
        """
        # denser rows near base and tip where the outline turns quickly
        s = np.linspace(0, 1, nu)
        u = 0.5 - 0.5 * np.cos(np.pi * s)
        u = 0.5 * (u + s)
        v = np.linspace(-1, 1, nv)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        verts = self.world_points(uu, vv).reshape(-1, 3)
        uv = np.stack([uu.ravel(), vv.ravel()], 1)
        return verts, grid_faces(nu, nv), uv

    def dense_samples(self, nu: int = 240, nv: int = 41) -> tuple[np.ndarray, np.ndarray]:
        """Points inside the serrated outline and their area weights (flattened mm²).

        Returns (points (nu*nv, 3) world mm, weights (nu*nv,) mm²); the weights sum to the true area.
        """
        u = (np.arange(nu) + 0.5) / nu
        keep = self.serration_keep(u)
        v = np.linspace(-1, 1, nv)
        uu = np.repeat(u[:, None], nv, 1)
        vv = v[None, :] * keep[:, None]
        pts = self.world_points(uu, vv).reshape(-1, 3)
        w_full = self.width_mm * leaflet_halfwidth(u, self.base_exp, self.tip_exp) * keep  # full width
        row_area = w_full * self.length_mm / nu
        wts = np.repeat(row_area[:, None] / nv, nv, 1).ravel()
        return pts, wts

    def outline_points(self, nu: int = 400) -> np.ndarray:
        """Points on the serrated margin and the midrib ends, world frame (2 nu + 2, 3)."""
        u = np.linspace(0, 1, nu)
        keep = self.serration_keep(u)
        left = self.world_points(u, keep)
        right = self.world_points(u, -keep)
        ends = self.world_points(np.array([0.0, 1.0]), np.array([0.0, 0.0]))
        return np.concatenate([left, right, ends])

    def true_area_mm2(self, nu: int = 4000) -> float:
        u = (np.arange(nu) + 0.5) / nu
        w = self.width_mm * leaflet_halfwidth(u, self.base_exp, self.tip_exp) * self.serration_keep(u)
        return float(w.sum() * self.length_mm / nu)

    def true_width_mm(self, nu: int = 4000) -> float:
        u = (np.arange(nu) + 0.5) / nu
        w = self.width_mm * leaflet_halfwidth(u, self.base_exp, self.tip_exp) * self.serration_keep(u)
        return float(w.max())

    def surface_length_mm(self, nu: int = 400) -> float:
        """Arc length of the deformed midrib (equals the flattened length up to discretisation)."""
        u = np.linspace(0, 1, nu)
        p = self.world_points(u, np.zeros_like(u))
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def projected_size(self) -> dict[str, object]:
        """What an ideal plane-projection method measures on the leaflet as it stands.

        The best plane is the area-weighted least-squares plane of the whole (serrated) surface; the
        outline is projected onto it; length = extent along the projected base->tip direction, width =
        extent perpendicular to it (in the plane), area = projected area (flattened weights times
        |cos| of the local tilt is approximated by the projected dense-sample triangle areas).
        """
        pts, wts = self.dense_samples(160, 31)
        c = (pts * wts[:, None]).sum(0) / wts.sum()
        d = (pts - c) * np.sqrt(wts[:, None])
        _, _, vt = np.linalg.svd(d, full_matrices=False)
        n = vt[2]
        if n @ self.frame[:, 2] < 0:
            n = -n
        tip = self.world_points(np.array(1.0), np.array(0.0))
        base = self.world_points(np.array(0.0), np.array(0.0))
        ax = (tip - base) - ((tip - base) @ n) * n
        if np.linalg.norm(ax) < 1e-9:
            ax = vt[0]
        ax = ax / np.linalg.norm(ax)
        ay = np.cross(n, ax)
        outline = self.outline_points()
        q = outline - c
        s, t = q @ ax, q @ ay
        # projected area: triangles of a grid inside the outline, projected on the plane
        nu, nv = 120, 21
        u = np.linspace(0, 1, nu)
        keep = self.serration_keep(u)
        vv = np.linspace(-1, 1, nv)[None, :] * keep[:, None]
        g = self.world_points(np.repeat(u[:, None], nv, 1), vv) - c
        g2 = np.stack([g @ ax, g @ ay], -1)
        a = g2[:-1, :-1]
        b = g2[1:, :-1]
        cc = g2[1:, 1:]
        dd = g2[:-1, 1:]

        def tri_area(p, q2, r):
            return 0.5 * np.abs(
                (q2[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                - (q2[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
            )

        parea = float((tri_area(a, b, cc) + tri_area(a, cc, dd)).sum())
        return {
            "length_mm": float(s.max() - s.min()),
            "width_mm": float(t.max() - t.min()),
            "area_mm2": parea,
            "normal": n,
            "centroid": c,
        }
