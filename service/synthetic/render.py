"""Render one plant state as a Zivid-like scan: organized point cloud, colour image, instance labels.

Rasterization is a vectorized numpy z-buffer: every triangle's bounding box is expanded into candidate
pixels (chunked), barycentric coordinates decide coverage, 1/z is interpolated linearly in screen
space (exact for planar triangles), ``np.minimum.at`` keeps the nearest fragment per pixel. Large
flat background objects (bench, wall, floor) are intersected analytically per pixel.

Frames: the cloud is in the WORLD frame (z up, origin at the pot's soil centre, mm);
``SimScan.camera.pose`` maps camera coordinates (OpenCV: x right, y down, z forward) to the world.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np

from service.core.types import CameraModel, ScanCloud

from .camera import camera_model, jittered_pose
from .config import SimConfig
from .geometry import (
    MAT_LEAF,
    MAT_PETIOLE,
    MAT_POT,
    MAT_SOIL,
    MAT_STEM,
    MAT_TARGET,
    Mesh,
    grid_faces,
    leaflet_halfwidth,
    serration,
    tube_mesh,
)
from .plant import PlantState, PotSpec

MAT_BENCH = 10
MAT_WALL = 11
MAT_FLOOR = 12


@dataclass
class SimScan:
    """One simulated scan with its ground truth.

    cloud.xyz : (H, W, 3) float32 mm, WORLD frame, NaN where missing; cloud.rgb = image.
    image : (H, W, 3) uint8. labels : (H, W) uint16 instance mask (0 background; values per scan are a
    shuffled order, ``truth["label_to_leaf_id"]`` maps them to leaf ids).
    depth_mm : (H, W) float32 camera-frame z of the (noisy) points, NaN where missing.
    """

    plant_id: str
    week: int
    captured_at: datetime
    cloud: ScanCloud
    image: np.ndarray
    labels: np.ndarray
    camera: CameraModel
    truth: dict[str, Any]
    depth_mm: np.ndarray | None = None
    plant_code: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Plane:
    origin: np.ndarray
    a1: np.ndarray
    a2: np.ndarray
    h1: float
    h2: float
    material: int


# ----------------------------------------------------------------------------------------------
# scene construction
# ----------------------------------------------------------------------------------------------


def _pot_meshes(pot: PotSpec, segments: int = 56) -> list[Mesh]:
    cxy = np.array([pot.centre[0], pot.centre[1], 0.0])
    top_z, bot_z = pot.rim_mm, -pot.depth_mm
    slope = (pot.radius_top_mm - pot.radius_bottom_mm) / (top_z - bot_z)
    ang = np.linspace(0, 2 * np.pi, segments + 1)
    ca, sa = np.cos(ang), np.sin(ang)

    def ring_grid(zs: np.ndarray, rs: np.ndarray) -> np.ndarray:
        return np.stack(
            [
                cxy[0] + rs[:, None] * ca[None, :],
                cxy[1] + rs[:, None] * sa[None, :],
                np.repeat(zs[:, None], len(ang), 1),
            ],
            -1,
        ).reshape(-1, 3)

    meshes = []
    zs = np.linspace(bot_z, top_z, 8)
    rs = pot.radius_bottom_mm + slope * (zs - bot_z)
    v = ring_grid(zs, rs)
    uv = np.stack([np.tile(ang, len(zs)), np.repeat(zs, len(ang))], 1)
    meshes.append(Mesh(v, grid_faces(len(zs), len(ang)), uv, MAT_POT))
    # rim top (flat ring, 3 mm wall) and inner wall down to the soil
    wall = 3.0
    r_out = pot.radius_top_mm
    r_in = r_out - wall
    v = ring_grid(np.array([top_z, top_z]), np.array([r_out, r_in]))
    meshes.append(Mesh(v, grid_faces(2, len(ang)), np.zeros((len(v), 2)), MAT_POT))
    zs = np.linspace(top_z, -1.0, 3)
    rs = r_in - slope * (top_z - zs)
    v = ring_grid(zs, rs)
    meshes.append(Mesh(v, grid_faces(len(zs), len(ang)), np.zeros((len(v), 2)), MAT_POT))
    # soil disk at z = 0
    r_soil = r_in - slope * top_z
    rr = np.linspace(0.0, r_soil, 9)
    v = ring_grid(np.zeros(len(rr)), rr)
    uv = v[:, :2] - cxy[:2]
    meshes.append(Mesh(v, grid_faces(len(rr), len(ang)), uv, MAT_SOIL))
    return meshes


def build_meshes(state: PlantState) -> list[Mesh]:
    """All triangle meshes of a scene (world frame)."""
    meshes: list[Mesh] = []
    for i, leaf in enumerate(state.leaves):
        g = leaf.geometry
        nu = int(np.clip(g.length_mm / (1.6 if g.wrinkle_mm > 0 else 2.2), 14, 56))
        v, f, uv = g.mesh(nu, 11 if g.wrinkle_mm > 0 else 9)
        meshes.append(
            Mesh(
                v,
                f,
                uv,
                MAT_LEAF,
                leaf_index=i,
                params={
                    "teeth": g.teeth,
                    "depth": g.tooth_depth,
                    "length": g.length_mm,
                    "width": g.width_mm,
                    "tint": leaf.tint,
                },
            )
        )
    if state.stem_path is not None:
        v, f = tube_mesh(
            state.stem_path, state.stem_radius if state.stem_radius is not None else 3.0, sides=10
        )
        uv = np.zeros((len(v), 2))
        uv[:, 1] = v[:, 2]
        meshes.append(Mesh(v, f, uv, MAT_STEM))
    for path, rad in state.petioles:
        v, f = tube_mesh(path, rad, sides=6)
        meshes.append(Mesh(v, f, np.zeros((len(v), 2)), MAT_PETIOLE))
    for pot in (state.pot, state.neighbour_pot):
        if pot is not None:
            meshes.extend(_pot_meshes(pot))
    meshes.extend(state.props)
    return meshes


def _background_planes(state: PlantState) -> list[_Plane]:
    if not state.background:
        return []
    depth = state.pot.depth_mm if state.pot is not None else 110.0
    ex, ey, ez = np.eye(3)
    return [
        _Plane(np.array([0.0, -80.0, -depth]), ex, ey, 750.0, 470.0, MAT_BENCH),  # bench top
        _Plane(np.array([0.0, 390.0, 300.0]), ex, ez, 2000.0, 1300.0, MAT_WALL),  # wall behind
        _Plane(np.array([0.0, 0.0, -850.0]), ex, ey, 3000.0, 3000.0, MAT_FLOOR),  # floor
    ]


# ----------------------------------------------------------------------------------------------
# rasterization
# ----------------------------------------------------------------------------------------------


def _rasterize(
    sx: np.ndarray,
    sy: np.ndarray,
    iz: np.ndarray,
    faces: np.ndarray,
    x_lo: int,
    x_hi: int,
    y_lo: int,
    y_hi: int,
    alpha: Any = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fragments of triangles over the pixel window [x_lo, x_hi] x [y_lo, y_hi] (pixel centres).

    Scan-line spans: for every (triangle, pixel row) the covered x-range is solved from the three
    barycentric half-planes, so only covered pixels are expanded.

    sx, sy : (N,) screen coordinates of the vertices; iz : (N,) 1/z. faces : (M, 3).
    alpha : optional callable(tri, b1, b2, iz) -> keep mask (per-pixel cut-out, e.g. leaf serration).
    Returns (px, py, z, tri, (b1, b2) stacked (2, n)) for covered pixels.
    """
    x0, x1, x2 = sx[faces[:, 0]], sx[faces[:, 1]], sx[faces[:, 2]]
    y0, y1, y2 = sy[faces[:, 0]], sy[faces[:, 1]], sy[faces[:, 2]]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    xmin = np.maximum(np.ceil(np.minimum(np.minimum(x0, x1), x2)), x_lo)
    xmax = np.minimum(np.floor(np.maximum(np.maximum(x0, x1), x2)), x_hi)
    ymin = np.maximum(np.ceil(np.minimum(np.minimum(y0, y1), y2)), y_lo)
    ymax = np.minimum(np.floor(np.maximum(np.maximum(y0, y1), y2)), y_hi)
    ok = (np.abs(area) > 1e-12) & (xmax >= xmin) & (ymax >= ymin) & np.isfinite(area)
    tri_ids = np.nonzero(ok)[0]
    empty = np.zeros(0, np.int64)
    if len(tri_ids) == 0:
        return empty, empty, np.zeros(0), empty, np.zeros((2, 0))
    a = area[tri_ids]
    xs0, ys0 = x0[tri_ids], y0[tri_ids]
    # barycentrics are linear in the pixel: b_k = A_k px + B_k py + C_k
    A1 = (y2[tri_ids] - ys0) / a
    B1 = -(x2[tri_ids] - xs0) / a
    C1 = -(A1 * xs0 + B1 * ys0)
    A2 = -(y1[tri_ids] - ys0) / a
    B2 = (x1[tri_ids] - xs0) / a
    C2 = -(A2 * xs0 + B2 * ys0)
    A0, B0, C0 = -A1 - A2, -B1 - B2, 1.0 - C1 - C2
    f = faces[tri_ids]
    iz0 = iz[f[:, 0]]
    d1 = iz[f[:, 1]] - iz0
    d2 = iz[f[:, 2]] - iz0
    Az = A1 * d1 + A2 * d2
    Bz = B1 * d1 + B2 * d2
    Cz = iz0 + C1 * d1 + C2 * d2
    # (triangle, row) pairs
    ny = (ymax[tri_ids] - ymin[tri_ids] + 1).astype(np.int64)
    rt = np.repeat(np.arange(len(tri_ids)), ny)
    rpy = ymin[tri_ids][rt] + (np.arange(len(rt)) - np.repeat(np.cumsum(ny) - ny, ny))
    lo = xmin[tri_ids][rt].copy()
    hi = xmax[tri_ids][rt].copy()
    eps = 1e-7
    cs = []
    for A, B, C in ((A0, B0, C0), (A1, B1, C1), (A2, B2, C2)):
        Ar = A[rt]
        c = B[rt] * rpy + C[rt]
        cs.append(c)
        with np.errstate(divide="ignore", invalid="ignore"):
            xb = (-eps - c) / Ar
        pos = Ar > 0
        neg = Ar < 0
        lo = np.where(pos, np.maximum(lo, np.ceil(xb)), lo)
        hi = np.where(neg, np.minimum(hi, np.floor(xb)), hi)
        flat_out = (Ar == 0) & (c < -eps)
        hi = np.where(flat_out, lo - 1, hi)
    cnt = np.maximum(hi - lo + 1, 0).astype(np.int64)
    keep_rows = cnt > 0
    rt, rpy, lo, cnt = rt[keep_rows], rpy[keep_rows], lo[keep_rows], cnt[keep_rows]
    c1, c2 = cs[1][keep_rows], cs[2][keep_rows]
    cz = Bz[rt] * rpy + Cz[rt]
    fr = np.repeat(np.arange(len(rt)), cnt)
    off = np.arange(len(fr)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    pxf = lo[fr] + off
    tloc = rt[fr]
    b1 = A1[tloc] * pxf + c1[fr]
    b2 = A2[tloc] * pxf + c2[fr]
    izf = Az[tloc] * pxf + cz[fr]
    px = pxf.astype(np.int64)
    py = rpy[fr].astype(np.int64)
    tri = tri_ids[tloc]
    keep = izf > 0
    if alpha is not None:
        keep &= alpha(tri, b1, b2, izf)
    return px[keep], py[keep], 1.0 / izf[keep], tri[keep], np.stack([b1[keep], b2[keep]])


def _interp_uv(
    tri: np.ndarray, b1: np.ndarray, b2: np.ndarray, izf: np.ndarray, faces: np.ndarray, uvz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Perspective-correct interpolation of per-vertex (u, v) (uvz = uv * (1/z) per vertex)."""
    f = faces[tri]
    b0 = 1.0 - b1 - b2
    u = (b0 * uvz[f[:, 0], 0] + b1 * uvz[f[:, 1], 0] + b2 * uvz[f[:, 2], 0]) / izf
    v = (b0 * uvz[f[:, 0], 1] + b1 * uvz[f[:, 1], 1] + b2 * uvz[f[:, 2], 1]) / izf
    return u, v


# ----------------------------------------------------------------------------------------------
# shading
# ----------------------------------------------------------------------------------------------


def _hash_noise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) from two coordinates (procedural texture)."""
    h = np.sin(a * 12.9898 + b * 78.233) * 43758.5453
    return h - np.floor(h)


def _value_noise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth 2D value noise in [0, 1) (bilinear between hashed lattice values)."""
    xi, yi = np.floor(x), np.floor(y)
    fx, fy = x - xi, y - yi
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    n00 = _hash_noise(xi, yi)
    n10 = _hash_noise(xi + 1, yi)
    n01 = _hash_noise(xi, yi + 1)
    n11 = _hash_noise(xi + 1, yi + 1)
    return (n00 * (1 - fx) + n10 * fx) * (1 - fy) + (n01 * (1 - fx) + n11 * fx) * fy


_BASE_COLOUR = {
    MAT_STEM: (0.30, 0.40, 0.15),
    MAT_PETIOLE: (0.27, 0.47, 0.16),
    MAT_SOIL: (0.25, 0.17, 0.10),
    MAT_POT: (0.07, 0.07, 0.08),
    MAT_BENCH: (0.55, 0.55, 0.53),
    MAT_WALL: (0.80, 0.80, 0.78),
    MAT_FLOOR: (0.35, 0.34, 0.32),
    MAT_TARGET: (0.88, 0.88, 0.86),
}


def _leaf_albedo(u: np.ndarray, v: np.ndarray, par: np.ndarray, backside: np.ndarray) -> np.ndarray:
    """(n, 3) float32 leaf colour from leaf parameters u (along), v (across) and par (n, 4):
    length, width, tint, texture offset. Midrib and secondary veins lighter; underside paler."""
    length, width, tint, toff = par[:, 0], par[:, 1], par[:, 2], par[:, 3]
    half = 0.5 * width * leaflet_halfwidth(u)
    y_mm = np.abs(v) * half
    base = np.array([0.22, 0.45, 0.13], np.float32)
    dark = np.array([0.15, 0.32, 0.10], np.float32)
    pale = np.array([0.40, 0.52, 0.15], np.float32)
    t = tint[:, None].astype(np.float32)
    col = base + np.where(t > 0, t * (dark - base), -t * (pale - base))
    rib_w = 0.5 + 0.9 * (1 - u)
    rib = np.clip(1.2 - y_mm / rib_w, 0, 1)
    spacing = np.maximum(length / 7.5, 2.0)
    q = (u * length - 0.8 * y_mm) / spacing
    d = np.abs(q - np.round(q)) * spacing
    vein = (
        np.clip(1.0 - d / 0.45, 0, 1)
        * np.clip(1 - y_mm / np.maximum(half, 1e-3), 0, 1)
        * ((u > 0.04) & (u < 0.93))
    )
    vein_col = np.array([0.42, 0.62, 0.30], np.float32)
    w1 = (0.85 * rib)[:, None]
    col = col * (1 - w1) + vein_col * w1
    w2 = (0.45 * vein)[:, None]
    col = col * (1 - w2) + vein_col * w2
    mottle = _value_noise(u * 9 + toff, v * 3) - 0.5
    col = col * (1 + 0.12 * mottle[:, None])
    col[backside] = col[backside] * 0.75 + np.array([0.12, 0.16, 0.08], np.float32)
    return col.astype(np.float32)


def _flying_neighbour(zf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the largest depth jump to a 4-neighbour and that neighbour's depth. zf (H, W) float32."""
    best_d = np.zeros_like(zf)
    best_z = zf.copy()
    for dst, src in (
        ((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
        ((slice(None), slice(1, None)), (slice(None), slice(0, -1))),
        ((slice(0, -1), slice(None)), (slice(1, None), slice(None))),
        ((slice(1, None), slice(None)), (slice(0, -1), slice(None))),
    ):
        nb = zf[src]
        d = np.abs(nb - zf[dst])
        better = d > best_d[dst]
        np.copyto(best_d[dst], d, where=better)
        np.copyto(best_z[dst], nb, where=better)
    return best_d, best_z


def _unique_pixels_per_leaf(leaf: np.ndarray, pix: np.ndarray, n_leaves: int, n_pix: int) -> np.ndarray:
    """Number of distinct pixels each leaf's fragments cover (fragments arrive grouped by leaf).

    Per leaf: write fragment numbers into a scratch canvas, count the fragments that survived (the
    last writer of each pixel), so each covered pixel is counted once.
    """
    out = np.zeros(n_leaves, dtype=np.int64)
    if len(leaf) == 0:
        return out
    canvas = np.empty(n_pix, dtype=np.int32)
    starts = np.flatnonzero(np.r_[True, leaf[1:] != leaf[:-1]])
    ends = np.r_[starts[1:], len(leaf)]
    for a, b in zip(starts, ends, strict=True):
        p = pix[a:b]
        ids = np.arange(b - a, dtype=np.int32)
        canvas[p] = ids
        out[leaf[a]] += int((canvas[p] == ids).sum())
    return out


def _projector_sees(z: np.ndarray, valid: np.ndarray, cfg: SimConfig, *, bias_mm: float = 3.0) -> np.ndarray:
    """(H*W,) bool: the structured-light projector lights the pixel's surface point.

    The projector sits ``projector_baseline_mm`` to the camera's right with parallel axes, so a point
    seen at camera pixel (u, v) with depth z appears in the projector at u' = u - fx b / z on the same
    row (epipolar lines are rows) at the same depth. A per-row z-buffer over u' (the visible surfaces as
    occluders) marks the points something else hides from the projector: they get no depth, like the
    "projector shadows" next to depth edges in a real structured-light scan.
    z : (H*W,) float32 camera depth (any value where not valid).
    """
    f32 = np.float32
    W, H = int(cfg.width), int(cfg.height)
    zq = np.where(valid, z, f32(np.inf))
    shift = f32(cfg.fx * cfg.projector_baseline_mm) / zq  # 0 where not valid
    off = int(np.ceil(cfg.fx * cfg.projector_baseline_mm / 150.0)) + 2  # shifts up to z = 150 mm
    nb = W + off + 1
    up = (np.arange(W, dtype=f32) + f32(off))[None, :] - shift.reshape(H, W)
    col = np.maximum(up, f32(0.0)).astype(np.int32)  # floor for the non-negative values
    key = (np.arange(H, dtype=np.int32)[:, None] * np.int32(nb) + col).ravel()
    zbuf = np.full(H * nb, np.inf, dtype=f32)
    np.minimum.at(zbuf, key, zq)
    zb = zbuf.reshape(H, nb)
    # morphological closing along the row: fill sampling holes of the occluders (min filter), then
    # shrink back (max filter) so a point is hidden only where the neighbouring columns agree
    r = 2
    closed = zb.copy()
    for k in range(1, r + 1):
        np.minimum(closed[:, k:], zb[:, :-k], out=closed[:, k:])
        np.minimum(closed[:, :-k], zb[:, k:], out=closed[:, :-k])
    opened = closed.copy()
    for k in range(1, r + 2):
        np.maximum(opened[:, k:], closed[:, :-k], out=opened[:, k:])
        np.maximum(opened[:, :-k], closed[:, k:], out=opened[:, :-k])
    occ = opened.ravel()[key]
    return ~valid | (z <= occ + f32(bias_mm) + f32(0.01) * z)


def _shadow_factor(
    light: np.ndarray,
    V: np.ndarray,
    faces: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    rx: np.ndarray,
    ry: np.ndarray,
    valid: np.ndarray,
    *,
    texel_mm: float = 0.7,
    bias_mm: float = 2.5,
) -> np.ndarray:
    """(P,) float32 in [0, 1]: 1 where the pixel's surface point sees the (directional) light.

    Orthographic shadow map along -light from all triangle meshes, 2 x 2 percentage-closer filtering.
    z : (P,) camera depth; rx (1, W), ry (H, 1) : camera ray slopes; pixel point = t + z R (rx, ry, 1).
    """
    f32 = np.float32
    lz = -light / np.linalg.norm(light)
    lx = np.cross(lz, [0.0, 0.0, 1.0] if abs(lz[2]) < 0.9 else [1.0, 0.0, 0.0])
    lx /= np.linalg.norm(lx)
    ly = np.cross(lz, lx)
    a, b, d = V @ lx, V @ ly, V @ lz
    lim = 450.0
    a0, b0 = max(a.min(), -lim), max(b.min(), -lim)
    na = int(np.ceil((min(a.max(), lim) - a0) / texel_mm)) + 2
    nb = int(np.ceil((min(b.max(), lim) - b0) / texel_mm)) + 2
    dmax = d.max() + 10.0
    depth_lin = dmax - d + 10.0  # > 0, larger = closer to the light
    px, py, zl, _, _ = _rasterize(
        (a - a0) / texel_mm, (b - b0) / texel_mm, depth_lin, faces, 0, na - 1, 0, nb - 1
    )
    smap2 = np.zeros((nb + 2, na + 2), dtype=f32)  # zero border: outside the map = lit
    flat = smap2.ravel()
    np.maximum.at(flat, (py + 1) * (na + 2) + (px + 1), (1.0 / zl).astype(f32))
    # pixels whose 2x2 footprint holds no caster at all are lit: test only the others
    occupied = smap2 > 0
    near = occupied.copy()
    near[1:, :] |= occupied[:-1, :]
    near[:, 1:] |= near[:, :-1].copy()

    def coord(axis: np.ndarray, origin: float) -> np.ndarray:
        al = R.T @ axis  # axis . (R r) = (R^T axis) . r
        per_ray = (f32(al[0]) * rx + f32(al[1]) * ry + f32(al[2])).ravel()
        return (f32(axis @ t - origin) + z * per_ray) / f32(texel_mm) + f32(1.0)

    fa, fb = coord(lx, a0), coord(ly, b0)
    ia = np.clip(np.floor(fa), 0, na).astype(np.int32)
    ib = np.clip(np.floor(fb), 0, nb).astype(np.int32)
    cand = valid & near[np.minimum(ib + 1, nb + 1), np.minimum(ia + 1, na + 1)]
    lit_all = np.ones(len(valid), dtype=f32)
    c = np.flatnonzero(cand)
    if len(c):
        fa, fb, ia, ib = fa[c], fb[c], ia[c], ib[c]
        wa = np.clip(fa - ia, 0, 1)
        wb = np.clip(fb - ib, 0, 1)
        alz = R.T @ lz
        per_ray = (f32(alz[0]) * rx + f32(alz[1]) * ry + f32(alz[2])).ravel()[c]
        dp = f32(lz @ t) + z[c] * per_ray
        mine = f32(dmax + 10.0 + bias_mm) - dp  # the pixel's own depth_lin, biased towards the light
        base = ib * (na + 2) + ia
        lit = np.zeros(len(c), dtype=f32)
        for off, w in (
            (0, (1 - wa) * (1 - wb)),
            (1, wa * (1 - wb)),
            (na + 2, (1 - wa) * wb),
            (na + 3, wa * wb),
        ):
            occ = flat[base + off]
            lit += w * ((occ <= mine) | (occ == 0))  # no surface closer to the light than the point
        lit_all[c] = lit
    return lit_all


# ----------------------------------------------------------------------------------------------
# render stages (each consumes its random streams in a fixed order: the bytes of a scan depend on it)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Scene:
    """All meshes of one plant state concatenated, plus the analytic background planes.

    V : (NV, 3) float world mm. UV : (NV, 2) float leaf (u, v) coordinates. F : (NF, 3) int64 vertex
    indices. tri_obj : (NF,) int64 mesh index of each face. obj_mat, obj_leaf : (NM,) int64 material
    code and leaf index (-1 when not a leaf) of each mesh. lpar : (n_leaves, 7) float per-leaf
    parameters (teeth, tooth depth, length mm, width mm, tint, texture offset, tooth seed).
    """

    V: np.ndarray
    UV: np.ndarray
    F: np.ndarray
    tri_obj: np.ndarray
    obj_mat: np.ndarray
    obj_leaf: np.ndarray
    lpar: np.ndarray
    planes: list[_Plane]
    n_leaves: int


@dataclass(frozen=True)
class _Projection:
    """The scene's vertices in screen space and the faces wholly in front of the camera.

    sx, sy : (NV,) float pixel coordinates; iz : (NV,) float 1/z in 1/mm (-1 behind the camera).
    F_used : (NT, 3) int64 faces kept; uvz : (NV, 2) float UV * iz (perspective-correct
    interpolation). tri_o, tri_leaf : (NT,) int64 mesh index and leaf index (-1: not a leaf) per kept
    face.
    """

    sx: np.ndarray
    sy: np.ndarray
    iz: np.ndarray
    F_used: np.ndarray
    uvz: np.ndarray
    tri_o: np.ndarray
    tri_leaf: np.ndarray


@dataclass(frozen=True)
class _Fragments:
    """Triangle fragments on the padded canvas (image plus half its size on every side).

    px, py : (K,) int pixel coordinates; zf : (K,) float camera z mm; trl : (K,) int kept-face index;
    bb : (2, K) float barycentric coordinates; inimg : (K,) bool inside the W x H image.
    unocc : (n_leaves,) int pixels each leaf would cover unoccluded (padded canvas); outside :
    (n_leaves,) bool the leaf reaches beyond the image.
    """

    px: np.ndarray
    py: np.ndarray
    zf: np.ndarray
    trl: np.ndarray
    bb: np.ndarray
    inimg: np.ndarray
    unocc: np.ndarray
    outside: np.ndarray


@dataclass(frozen=True)
class _Rays:
    """Per-pixel rays: camera direction r = (rx, ry, 1), world direction dw = R r (not normalized).

    rx : (1, W) float32, ry : (H, 1) float32; dw : three (P,) float32 arrays (world x, y, z per unit
    camera z); inv_len : (P,) float32 1 / |r|. P = W * H, row-major.
    """

    rx: np.ndarray
    ry: np.ndarray
    dw: list[np.ndarray]
    inv_len: np.ndarray


@dataclass(frozen=True)
class _Surfaces:
    """What each pixel sees after the z-buffer (all (P,) unless noted, row-major).

    sid : int64 surface id (kept-face index, n_tri + plane index, -1 empty); bbuf : (2, P) float32
    barycentrics of the winning fragment; valid : bool; mat : int64 material code; leafpix : int64 leaf
    index (-1: none); z : float32 camera z mm (1.0 where empty); nx, ny, nz : float32 world normal
    (leaves oriented to the adaxial side); cos_inc : float32 |cos| of the incidence angle; seen_back :
    bool the ray sees the surface's back; pwx, pwy, pwz : float32 world point mm; li_idx : (L,) int
    indices of leaf pixels.
    """

    sid: np.ndarray
    bbuf: np.ndarray
    valid: np.ndarray
    mat: np.ndarray
    leafpix: np.ndarray
    z: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    cos_inc: np.ndarray
    seen_back: np.ndarray
    pwx: np.ndarray
    pwy: np.ndarray
    pwz: np.ndarray
    li_idx: np.ndarray


@dataclass(frozen=True)
class _Labels:
    """Shuffled instance labels.

    labels : (H, W) uint16 (0 background); label_of : (n_leaves + 1,) int64 label per leaf index;
    vis_count : (n_leaves,) int visible pixels per leaf; visible : (V,) int leaf indices with a label.
    """

    labels: np.ndarray
    label_of: np.ndarray
    vis_count: np.ndarray
    visible: np.ndarray


def _build_scene(plant_state: PlantState) -> _Scene:
    """Concatenate the plant, pot and bench meshes of ``plant_state`` and list its background planes."""
    meshes = build_meshes(plant_state)
    planes = _background_planes(plant_state)
    if meshes:
        offs = np.cumsum([0] + [len(m.vertices) for m in meshes])
        V = np.concatenate([m.vertices for m in meshes])
        UV = np.concatenate([m.uv for m in meshes])
        F = np.concatenate([m.faces + o for m, o in zip(meshes, offs[:-1], strict=True)])
        tri_obj = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
    else:
        V, UV, F, tri_obj = (
            np.zeros((0, 3)),
            np.zeros((0, 2)),
            np.zeros((0, 3), np.int64),
            np.zeros(0, np.int64),
        )
    obj_mat = np.array([m.material for m in meshes], dtype=np.int64)
    obj_leaf = np.array([m.leaf_index for m in meshes], dtype=np.int64)
    lpar = np.array(
        [
            [
                lf.geometry.teeth,
                lf.geometry.tooth_depth,
                lf.geometry.length_mm,
                lf.geometry.width_mm,
                lf.tint,
                17.0 * i,
                lf.geometry.tooth_seed,
            ]
            for i, lf in enumerate(plant_state.leaves)
        ]
    ).reshape(-1, 7)
    return _Scene(V, UV, F, tri_obj, obj_mat, obj_leaf, lpar, planes, len(plant_state.leaves))


def _project(scene: _Scene, cfg: SimConfig, R: np.ndarray, t: np.ndarray) -> _Projection:
    """Project the scene's vertices through the pinhole camera (pose R : (3, 3), t : (3,) mm)."""
    Vc = (scene.V - t) @ R  # world -> camera
    zc = Vc[:, 2]
    front = zc > 1.0
    zsafe = np.where(front, zc, 1.0)
    sx = cfg.fx * Vc[:, 0] / zsafe + cfg.cx
    sy = cfg.fy * Vc[:, 1] / zsafe + cfg.cy
    iz = np.where(front, 1.0 / zsafe, -1.0)
    faces_ok = front[scene.F].all(axis=1)
    F_used = scene.F[faces_ok]
    tri_used = np.nonzero(faces_ok)[0]
    uvz = scene.UV * iz[:, None]
    tri_o = scene.tri_obj[tri_used] if len(tri_used) else np.zeros(0, np.int64)
    tri_leaf = scene.obj_leaf[tri_o] if len(tri_o) else np.zeros(0, np.int64)
    return _Projection(sx, sy, iz, F_used, uvz, tri_o, tri_leaf)


def _rasterize_scene(scene: _Scene, proj: _Projection, W: int, H: int) -> _Fragments:
    """Rasterize the kept faces on a padded canvas; leaf fragments outside the serrated outline are cut.

    The padding (half the image on every side) measures each leaf's unoccluded coverage and whether it
    extends beyond the W x H image.
    """
    tri_leaf, lpar, F_used, uvz = proj.tri_leaf, scene.lpar, proj.F_used, proj.uvz
    n_leaves = scene.n_leaves

    def alpha(tri_local: np.ndarray, b1: np.ndarray, b2: np.ndarray, izf: np.ndarray) -> np.ndarray:
        li = tri_leaf[tri_local]
        keep = np.ones(len(tri_local), dtype=bool)
        m = li >= 0
        if m.any():
            u, v = _interp_uv(tri_local[m], b1[m], b2[m], izf[m], F_used, uvz)
            keep[m] = np.abs(v) <= serration(u, lpar[li[m], 0], lpar[li[m], 1], lpar[li[m], 6])
        return keep

    padx, pady = W // 2, H // 2
    px, py, zf, trl, bb = _rasterize(
        proj.sx, proj.sy, proj.iz, F_used, -padx, W - 1 + padx, -pady, H - 1 + pady, alpha
    )
    inimg = (px >= 0) & (px < W) & (py >= 0) & (py < H)

    # unoccluded coverage per leaf (padded canvas) and "extends beyond the image"
    fl = tri_leaf[trl]
    lm = fl >= 0
    PW, PH = W + 2 * padx, H + 2 * pady
    unocc = _unique_pixels_per_leaf(fl[lm], (py[lm] + pady) * PW + (px[lm] + padx), n_leaves, PW * PH)
    outside = np.bincount(fl[lm & ~inimg], minlength=n_leaves) > 0
    return _Fragments(px, py, zf, trl, bb, inimg, unocc, outside)


def _pixel_rays(cfg: SimConfig, R: np.ndarray) -> _Rays:
    """Per-pixel ray directions for the camera rotation R : (3, 3) (camera -> world)."""
    W, H = int(cfg.width), int(cfg.height)
    f32 = np.float32
    rx = ((np.arange(W) - cfg.cx) / cfg.fx).astype(f32)[None, :]
    ry = ((np.arange(H) - cfg.cy) / cfg.fy).astype(f32)[:, None]
    dw = [(R[k, 0] * rx + R[k, 1] * ry + R[k, 2]).astype(f32).ravel() for k in range(3)]
    inv_len = (1.0 / np.sqrt(rx * rx + ry * ry + 1.0)).astype(f32).ravel()
    return _Rays(rx, ry, dw, inv_len)


def _zbuffer(
    planes: list[_Plane], proj: _Projection, frags: _Fragments, rays: _Rays, t: np.ndarray, W: int, H: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Z-buffer the analytic background planes, then the triangle fragments.

    Returns zbuf : (P,) float32 camera z mm (inf where empty), sid : (P,) int64 surface id (kept-face
    index, or n_tri + plane index; -1 empty), bbuf : (2, P) float32 barycentrics of the winning fragment.
    """
    f32 = np.float32
    P = W * H
    dw = rays.dw
    n_tri = len(proj.F_used)
    zbuf = np.full(P, np.inf, dtype=f32)
    sid = np.full(P, -1, dtype=np.int64)
    for k, pl in enumerate(planes):
        n_w = np.cross(pl.a1, pl.a2)
        # world point p = t + z dw on the plane n.(p - o) = 0
        num = f32(n_w @ (pl.origin - t))
        denom = n_w[0] * dw[0] + n_w[1] * dw[1] + n_w[2] * dw[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zp = num / denom
        cand = (zp > 1.0) & (zp < zbuf)
        idx = np.nonzero(cand)[0]
        zq = zp[idx]
        hit = np.ones(len(idx), dtype=bool)
        for a, h in ((pl.a1, pl.h1), (pl.a2, pl.h2)):
            s = zq * (a[0] * dw[0][idx] + a[1] * dw[1][idx] + a[2] * dw[2][idx]) + f32(a @ (t - pl.origin))
            hit &= np.abs(s) <= h
        idx = idx[hit]
        zbuf[idx] = zq[hit]
        sid[idx] = n_tri + k

    inimg = frags.inimg
    pix = frags.py[inimg] * W + frags.px[inimg]
    zi = frags.zf[inimg].astype(f32)
    np.minimum.at(zbuf, pix, zi)
    win = zi == zbuf[pix]
    wp = pix[win]
    sid[wp] = frags.trl[inimg][win]
    bsel = frags.bb[:, inimg][:, win].astype(f32)
    bbuf = np.zeros((2, P), dtype=f32)
    bbuf[:, wp] = bsel
    return zbuf, sid, bbuf


def _surfaces(
    plant_state: PlantState,
    scene: _Scene,
    proj: _Projection,
    rays: _Rays,
    t: np.ndarray,
    zbuf: np.ndarray,
    sid: np.ndarray,
    bbuf: np.ndarray,
) -> _Surfaces:
    """Look up each pixel's surface (normal, material, leaf), its incidence and its world point."""
    f32 = np.float32
    planes, dw, tri_leaf = scene.planes, rays.dw, proj.tri_leaf
    n_tri = len(proj.F_used)
    # surface tables: normal (oriented: leaves to the adaxial side), material, leaf index
    if n_tri:
        fv = scene.V[proj.F_used]
        fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True) + 1e-12
        if scene.n_leaves:
            frames_z = np.array([lf.geometry.frame[:, 2] for lf in plant_state.leaves])
            isl = tri_leaf >= 0
            s = (fn[isl] * frames_z[tri_leaf[isl]]).sum(1)
            fn[np.nonzero(isl)[0][s < 0]] *= -1
    else:
        fn = np.zeros((0, 3))
    pn = np.array([np.cross(p.a1, p.a2) for p in planes]).reshape(-1, 3)
    NT = np.concatenate([fn, pn, np.zeros((1, 3))]).astype(f32)  # last row: empty pixel
    MT = np.concatenate(
        [scene.obj_mat[proj.tri_o] if n_tri else np.zeros(0, np.int64), [p.material for p in planes], [0]]
    ).astype(np.int64)
    LT = np.concatenate([tri_leaf, np.full(len(planes) + 1, -1)]).astype(np.int64)
    sidx = np.where(sid >= 0, sid, len(NT) - 1)
    valid = sid >= 0
    mat = MT[sidx]
    leafpix = LT[sidx]
    z = np.where(valid, zbuf, f32(1.0))
    nx, ny, nz = NT[sidx, 0], NT[sidx, 1], NT[sidx, 2]
    ndotd = (nx * dw[0] + ny * dw[1] + nz * dw[2]) * rays.inv_len
    cos_inc = np.abs(ndotd)
    seen_back = ndotd > 0  # the ray runs along the normal: we see the surface's back
    t32 = t.astype(f32)
    pwx, pwy, pwz = (t32[k] + z * dw[k] for k in range(3))
    li_idx = np.nonzero(leafpix >= 0)[0]
    return _Surfaces(sid, bbuf, valid, mat, leafpix, z, nx, ny, nz, cos_inc, seen_back, pwx, pwy, pwz, li_idx)


def _albedo(scene: _Scene, proj: _Projection, surf: _Surfaces) -> np.ndarray:
    """Per-pixel albedo : (P, 3) float32 in [0, 1]: material colour, leaf texture, soil/stem/bench detail."""
    f32 = np.float32
    mat, li_idx, z = surf.mat, surf.li_idx, surf.z
    pwx, pwy, pwz = surf.pwx, surf.pwy, surf.pwz
    table = np.zeros((max(_BASE_COLOUR) + 1, 3), dtype=f32)
    for mcode, colr in _BASE_COLOUR.items():
        table[mcode] = colr
    alb = table[mat]
    if len(li_idx):
        tl = surf.sid[li_idx]
        u, v = _interp_uv(
            tl,
            surf.bbuf[0, li_idx].astype(float),
            surf.bbuf[1, li_idx].astype(float),
            1.0 / z[li_idx].astype(float),
            proj.F_used,
            proj.uvz,
        )
        par = scene.lpar[surf.leafpix[li_idx]][:, [2, 3, 4, 5]]
        alb[li_idx] = _leaf_albedo(u, v, par, surf.seen_back[li_idx])
    for mcode in (MAT_SOIL, MAT_STEM, MAT_BENCH):
        ix = np.nonzero(mat == mcode)[0]
        if not len(ix):
            continue
        if mcode == MAT_SOIL:
            x, y = pwx[ix], pwy[ix]
            nzv = (
                0.45 * _value_noise(x / 3.0, y / 3.0)
                + 0.35 * _value_noise(x / 0.9 + 7.1, y / 0.9)
                + 0.2 * _hash_noise(np.round(x * 4), np.round(y * 4))
            )
            alb[ix] *= (0.5 + 1.0 * nzv)[:, None]
            crumb = _hash_noise(np.round(x * 1.3) + 0.5, np.round(y * 1.3)) > 0.985
            alb[ix[crumb]] = (0.42, 0.38, 0.32)  # perlite grains
        elif mcode == MAT_STEM:
            w = np.clip(pwz[ix] / 200.0, 0, 1)[:, None]
            alb[ix] = np.array([0.34, 0.34, 0.17], f32) * (1 - w) + np.array([0.24, 0.42, 0.14], f32) * w
        else:
            y = pwy[ix]
            slat = np.mod(y + 80.0, 60.0) < 3.0
            grain = 0.96 + 0.04 * _value_noise(pwx[ix] / 60.0, y / 6.0)
            alb[ix] *= np.where(slat, 0.45, grain)[:, None]
    return alb


def _colour_image(
    cfg: SimConfig,
    scene: _Scene,
    proj: _Projection,
    rays: _Rays,
    surf: _Surfaces,
    R: np.ndarray,
    t: np.ndarray,
    rng_light: np.random.Generator,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Shade the albedo: jittered light, translucency, cast shadows, vignetting, sensor noise, gloss.

    Draws from ``rng_light`` (light direction, then brightness) and, with ``cfg.noise``, one (P,)
    standard normal from ``rng`` (before the 3D artefacts draw theirs).
    Returns image : (H, W, 3) uint8 (0 where empty), light : (3,) unit world direction, brightness factor.
    """
    f32 = np.float32
    W, H = int(cfg.width), int(cfg.height)
    P = W * H
    rx, ry, dw, inv_len = rays.rx, rays.ry, rays.dw, rays.inv_len
    nx, ny, nz, seen_back, li_idx, valid = surf.nx, surf.ny, surf.nz, surf.seen_back, surf.li_idx, surf.valid
    alb = _albedo(scene, proj, surf)
    light = np.array([0.35, -0.55, 1.0]) + rng_light.normal(0, 0.08, 3)
    light /= np.linalg.norm(light)
    bright = 1.0 + rng_light.uniform(-1, 1) * cfg.brightness_jitter
    nL = nx * f32(light[0]) + ny * f32(light[1]) + nz * f32(light[2])
    nL = np.where(seen_back, -nL, nL)  # normal facing the camera
    direct = np.maximum(nL, 0)
    if len(li_idx):
        direct[li_idx] += 0.45 * np.maximum(-nL[li_idx], 0)  # light through the leaf
    if cfg.shadows and len(proj.F_used):
        direct *= _shadow_factor(light, scene.V, proj.F_used, surf.z, R, t, rx, ry, valid)
    shade = 0.28 + 0.55 * direct + 0.35 * surf.cos_inc
    vig = (1.0 - 0.25 * ((rx / (W / cfg.fx)) ** 2 + (ry / (H / cfg.fy)) ** 2)).astype(f32).ravel()
    shade *= f32(255.0 * bright) * vig  # in 8-bit units
    if cfg.noise:
        shade *= 1.0 + rng.standard_normal(P, dtype=f32) * f32(0.02)
    col = alb * shade[:, None]
    col += f32(0.5)
    if len(li_idx):
        hx, hy, hz = (f32(light[k]) - dw[k][li_idx] * inv_len[li_idx] for k in range(3))
        hn = np.sqrt(hx * hx + hy * hy + hz * hz)
        sgn = np.where(seen_back[li_idx], -1.0, 1.0)
        nh = sgn * (nx[li_idx] * hx + ny[li_idx] * hy + nz[li_idx] * hz) / hn
        col[li_idx] += (25.5 * np.clip(nh, 0, 1) ** 24)[:, None]  # glossy highlight
    np.minimum(col, f32(255.0), out=col)  # albedo, shading and highlights are never negative
    img = col.astype(np.uint8)
    img[~valid] = 0
    return img.reshape(H, W, 3), light, bright


def _shuffled_labels(
    surf: _Surfaces, n_leaves: int, W: int, H: int, rng_label: np.random.Generator
) -> _Labels:
    """Give every visible leaf a label 1..V in a random order (one permutation from ``rng_label``)."""
    li_idx, leafpix = surf.li_idx, surf.leafpix
    vis_count = np.bincount(leafpix[li_idx], minlength=n_leaves)
    visible = np.nonzero(vis_count > 0)[0]
    perm = rng_label.permutation(len(visible)) + 1
    label_of = np.zeros(n_leaves + 1, dtype=np.int64)
    label_of[visible] = perm
    labels_flat = np.zeros(W * H, dtype=np.uint16)
    labels_flat[li_idx] = label_of[leafpix[li_idx]]
    return _Labels(labels_flat.reshape(H, W), label_of, vis_count, visible)


def _dropouts(cfg: SimConfig, surf: _Surfaces, rng: np.random.Generator) -> np.ndarray:
    """Keep mask : (P,) bool: valid pixels minus grazing/random dropouts (one (P,) uniform from ``rng``)
    and pixels the structured-light projector cannot see."""
    f32 = np.float32
    P = len(surf.z)
    cos_inc, mat = surf.cos_inc, surf.mat
    keep = surf.valid.copy()
    g0 = cfg.grazing_cos
    p_drop = np.maximum((f32(g0 + 0.15) - cos_inc) * f32(1 / 0.15), f32(cfg.dropout_rate))  # > 1: always
    p_drop[mat == MAT_POT] = np.maximum(p_drop[mat == MAT_POT], 0.03)
    keep &= rng.random(P, dtype=f32) >= p_drop
    if cfg.projector_baseline_mm > 0:
        keep &= _projector_sees(surf.z, surf.valid, cfg)
    return keep


def _range_noise(cfg: SimConfig, surf: _Surfaces, rays: _Rays, rng: np.random.Generator) -> np.ndarray:
    """Noisy camera z : (P,) float32 mm: depth-dependent range noise along the ray (one (P,) normal)."""
    f32 = np.float32
    z = surf.z
    expo = f32(np.log2(cfg.noise_sigma_600_mm / cfg.noise_sigma_300_mm))
    sig = f32(cfg.noise_sigma_300_mm) * np.exp(expo * np.log(z * f32(1 / 300.0)))  # = noise_sigma_mm(z)
    return z + rng.standard_normal(len(z), dtype=f32) * sig * rays.inv_len  # along the ray


def _flying_pixels(
    cfg: SimConfig,
    surf: _Surfaces,
    keep: np.ndarray,
    zn: np.ndarray,
    W: int,
    H: int,
    rng: np.random.Generator,
) -> None:
    """Flying pixels at depth edges, in place: a random share of edge pixels is dropped (the far side is
    empty) or moved part-way towards the neighbour's depth. Draws one uniform per edge pixel, then one
    uniform in [0.15, 0.85) per moved pixel, from ``rng``."""
    f32 = np.float32
    z, valid = surf.z, surf.valid
    zfar = np.where(valid, z, f32(1e5)).reshape(H, W)
    best_d, best_z = _flying_neighbour(zfar)
    edge = best_d.ravel() > cfg.depth_edge_mm
    ie = np.nonzero(edge & valid)[0]
    fly = ie[rng.random(len(ie)) < cfg.flying_pixel_rate]
    other = best_z.ravel()[fly]
    far = other > 5e4
    keep[fly[far]] = False
    mix = fly[~far]
    a = rng.uniform(0.15, 0.85, len(mix)).astype(f32)
    zn[mix] = zn[mix] + a * (other[~far] - z[mix])


def _sensor_points(
    cfg: SimConfig, surf: _Surfaces, rays: _Rays, t: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 3D sensor model: dropouts and projector shadows, range noise, flying pixels (with
    ``cfg.noise``; otherwise the exact surface points).

    Returns xyz : (H, W, 3) float32 world mm (NaN where missing), depth : (H, W) float32 camera z mm
    (NaN where missing), keep : (P,) bool.
    """
    f32 = np.float32
    W, H = int(cfg.width), int(cfg.height)
    P = W * H
    keep = surf.valid.copy()
    zn = surf.z.copy()
    if cfg.noise:
        keep = _dropouts(cfg, surf, rng)
        zn = _range_noise(cfg, surf, rays, rng)
        _flying_pixels(cfg, surf, keep, zn, W, H, rng)
    t32 = t.astype(f32)
    xyz_flat = np.empty((P, 3), dtype=f32)
    for k in range(3):
        xyz_flat[:, k] = t32[k] + zn * rays.dw[k]
    xyz_flat[~keep] = np.nan
    depth = np.where(keep, zn, np.nan).astype(f32).reshape(H, W)
    return xyz_flat.reshape(H, W, 3), depth, keep


def _ground_truth(
    plant_state: PlantState,
    cfg: SimConfig,
    cam: CameraModel,
    jitter: Any,
    light: np.ndarray,
    bright: float,
    surf: _Surfaces,
    frags: _Fragments,
    lab: _Labels,
    keep: np.ndarray,
) -> dict[str, Any]:
    """The scan's truth dict: per visible leaf (sorted by label) its geometry truth plus visibility
    (pixels, unoccluded pixels, valid points, truncation, visible centroid in world mm); plant, camera,
    lighting and noise settings; hidden leaves and events."""
    from .truth import leaf_truth

    W, H = int(cfg.width), int(cfg.height)
    n_leaves = len(plant_state.leaves)
    li_idx = surf.li_idx
    vis_count, label_of, unocc = lab.vis_count, lab.label_of, frags.unocc
    lp = surf.leafpix[li_idx]
    nvalid = np.bincount(lp, weights=keep[li_idx], minlength=n_leaves)
    rows, cols = li_idx // W, li_idx % W
    border = (rows == 0) | (rows == H - 1) | (cols == 0) | (cols == W - 1)
    touches = np.bincount(lp, weights=border, minlength=n_leaves) > 0
    csum = [
        np.bincount(lp, weights=c[li_idx].astype(float), minlength=n_leaves)
        for c in (surf.pwx, surf.pwy, surf.pwz)
    ]
    truth_leaves = []
    for li in lab.visible:
        lf = plant_state.leaves[li]
        d = leaf_truth(lf)
        d.update(
            {
                "label": int(label_of[li]),
                "plant_id": plant_state.plant_id,
                "visible_pixels": int(vis_count[li]),
                "unoccluded_pixels": int(unocc[li]),
                "visible_fraction": round(float(vis_count[li] / max(unocc[li], 1)), 5),
                "n_valid_points": int(nvalid[li]),
                "truncated": bool(touches[li] or frags.outside[li]),
                "visible_centroid_mm": [round(float(c[li] / vis_count[li]), 3) for c in csum],
            }
        )
        truth_leaves.append(d)
    truth_leaves.sort(key=lambda d: d["label"])
    return {
        "plant_id": plant_state.plant_id,
        "plant_code": plant_state.plant_code,
        "week": int(plant_state.week),
        "captured_at": plant_state.captured_at.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "frame": "world: z up, origin at the centre of the pot's soil surface, mm; cloud and centroids in this frame",
        "soil_plane": {"normal": [0.0, 0.0, 1.0], "offset_mm": 0.0},
        "plant": {
            "plant_id": plant_state.plant_id,
            "height_mm": round(plant_state.height_mm(), 3),
            "stem_height_mm": round(plant_state.stem_height_mm(), 3),
            "n_leaves": n_leaves,
            "n_leaves_visible": len(truth_leaves),
        },
        "camera": {**cam.to_dict(), "view": cfg.view, "distance_mm": cfg.distance_mm, "jitter": jitter},
        "lighting": {"brightness": round(float(bright), 5), "light_dir": [round(float(c), 5) for c in light]},
        "noise": {
            "enabled": bool(cfg.noise),
            "sigma_300_mm": cfg.noise_sigma_300_mm,
            "sigma_600_mm": cfg.noise_sigma_600_mm,
        },
        "leaves": truth_leaves,
        "hidden_leaf_ids": [plant_state.leaves[i].leaf_id for i in range(n_leaves) if vis_count[i] == 0],
        "label_to_leaf_id": {str(d["label"]): d["leaf_id"] for d in truth_leaves},
        "events": plant_state.events,
    }


# ----------------------------------------------------------------------------------------------
# main entry point
# ----------------------------------------------------------------------------------------------


def render_scan(plant_state: PlantState, config: SimConfig | None = None, *, seed: int) -> SimScan:
    """Render ``plant_state`` as one scan (see module docstring for frames and conventions).

    seed : drives the camera jitter, lighting, noise, dropouts, flying pixels and the label order.
    """
    cfg = config or SimConfig()
    # independent streams: switching noise off keeps the pose, lighting and label order
    rng_pose, rng_light, rng_label, rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    W, H = int(cfg.width), int(cfg.height)
    pose, jitter = jittered_pose(cfg, rng_pose)
    cam = camera_model(cfg, pose)
    R, t = pose[:3, :3], pose[:3, 3]

    scene = _build_scene(plant_state)
    proj = _project(scene, cfg, R, t)
    frags = _rasterize_scene(scene, proj, W, H)
    rays = _pixel_rays(cfg, R)
    zbuf, sid, bbuf = _zbuffer(scene.planes, proj, frags, rays, t, W, H)
    surf = _surfaces(plant_state, scene, proj, rays, t, zbuf, sid, bbuf)
    # ``rng`` order: image noise (in _colour_image), then dropouts, range noise, flying pixels
    image, light, bright = _colour_image(cfg, scene, proj, rays, surf, R, t, rng_light, rng)
    lab = _shuffled_labels(surf, scene.n_leaves, W, H, rng_label)
    xyz, depth, keep = _sensor_points(cfg, surf, rays, t, rng)
    truth = _ground_truth(plant_state, cfg, cam, jitter, light, bright, surf, frags, lab, keep)
    return SimScan(
        plant_id=plant_state.plant_id,
        week=int(plant_state.week),
        captured_at=plant_state.captured_at,
        cloud=ScanCloud(xyz=xyz, rgb=image, camera=cam),
        image=image,
        labels=lab.labels,
        camera=cam,
        truth=truth,
        depth_mm=depth,
        plant_code=plant_state.plant_code,
    )
