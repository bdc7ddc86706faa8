"""Synthetic leaves with known answers, sampled as organized range images from a pinhole camera.

Leaf model (leaf frame, mm): flat outline in (u, w): midrib u in [0, L] (base at 0, tip at L), half width
``w_half(u) = W/2 * x^a (1 - x)^b / max`` with x = u / L (a < 1: rounded base, b >= 1: pointed tip).
The flat sheet is bent along the midrib with constant curvature ``kb`` (arc, isometric along the
midrib) and cupped across with curvature ``kc``:

    S(u, w) = C(u) + y(w) B + zc(w) N(u),  C = (sin(kb u)/kb, 0, (1 - cos(kb u))/kb),
    y = sin(kc w)/kc, zc = (1 - cos(kc w))/kc,  T = C', N = (-sin kb u, 0, cos kb u), B = (0, 1, 0).

Known answers: flattened length L, width W, surface (midrib) length L, 3D area
∫∫ |1 - kb zc(w)| dw du, and the "natural-state" projected length/width: extents of the true surface
projected on its natural reference plane (through its centroid, perpendicular to its area-weighted mean
surface normal: the leaf seen face-on; equal to the least-squares plane for flat leaves, and still the
leaf's own face when a narrow leaf is bent more than it is wide) along/perpendicular to the main axis
of the projection.

Rendering: the surface is splatted into the image for an initial guess, then every pixel ray is
intersected exactly with S by Newton iterations; a pixel belongs to the mask when its ray hits the
leaf inside the outline. Noise: Gaussian along the ray with sigma = 0.8 + 1.3 (D - 300)/300 mm (Zivid-like
0.8-2.1 mm at 300-600 mm), flying pixels on a fraction of boundary pixels, outlier spikes at known
pixels. Optional occluder: a closer disc over part of the leaf (mask loses those pixels; they get another
label).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.core.types import CameraModel, ScanCloud

F_FULL = 1750.0  # Zivid-2-like focal length, 1920 x 1200
F_BINNED = 437.5  # 4x4 sub-sampled mode for large leaves (keeps them a few hundred pixels long)


@dataclass(frozen=True)
class LeafSpec:
    length: float
    width: float
    a: float = 0.6
    b: float = 1.2
    kb: float = 0.0  # midrib curvature 1/mm (signed)
    kc: float = 0.0  # cupping curvature 1/mm (signed)
    roll: float = 0.0  # radians
    pitch: float = 0.0
    yaw: float = 0.0
    distance: float = 450.0  # mm, camera to leaf centre
    kind: str = "tomato"

    def half_width(self, u: np.ndarray) -> np.ndarray:
        x = np.clip(np.asarray(u) / self.length, 0.0, 1.0)
        xs = self.a / (self.a + self.b)
        peak = xs**self.a * (1 - xs) ** self.b
        return 0.5 * self.width * x**self.a * (1 - x) ** self.b / peak


def _sc(k: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin(k s)/k, (1 - cos(k s))/k), stable at k = 0."""
    ks = k * s
    return s * np.sinc(ks / np.pi), 0.5 * k * s * s * np.sinc(ks / (2 * np.pi)) ** 2


def surface(spec: LeafSpec, u: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leaf-frame points S and tangents S_u, S_w, each (..., 3)."""
    cx, cz = _sc(spec.kb, u)
    y, zc = _sc(spec.kc, w)
    t = np.stack([np.cos(spec.kb * u), np.zeros_like(u), np.sin(spec.kb * u)], -1)
    n = np.stack([-np.sin(spec.kb * u), np.zeros_like(u), np.cos(spec.kb * u)], -1)
    b = np.array([0.0, 1.0, 0.0])
    c = np.stack([cx, np.zeros_like(u), cz], -1)
    s = c + y[..., None] * b + zc[..., None] * n
    su = (1 - spec.kb * zc)[..., None] * t
    sw = np.cos(spec.kc * w)[..., None] * b + np.sin(spec.kc * w)[..., None] * n
    return s, su, sw


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    flip = np.diag([1.0, -1.0, -1.0])  # leaf up (+z) faces the camera (camera z forward)
    return flip @ rz @ ry @ rx


def _samples(spec: LeafSpec, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    nu = max(int(np.ceil(spec.length / step)), 20)
    u = (np.arange(nu) + 0.5) * spec.length / nu
    wh = spec.half_width(u)
    nw = max(int(np.ceil(2 * wh.max() / step)), 10)
    f = (np.arange(nw) + 0.5) / nw * 2 - 1  # fraction of the half width
    uu = np.repeat(u, nw)
    ww = (wh[:, None] * f[None, :]).ravel()
    dA = (spec.length / nu) * (2 * wh / nw)
    return uu, ww, np.repeat(dA, nw)


@dataclass
class Truth:
    length_flat: float
    width_flat: float
    surface_length: float
    area: float
    length_natural: float
    width_natural: float
    projected_area_natural: float


def truth(spec: LeafSpec) -> Truth:
    uu, ww, dA = _samples(spec, step=min(spec.length, spec.width) / 200)
    _, zc = _sc(spec.kc, ww)
    area = float(np.sum(np.abs(1 - spec.kb * zc) * dA))
    s, _, _ = surface(spec, uu, ww)
    wts = np.abs(1 - spec.kb * zc) * dA
    c = (s * wts[:, None]).sum(0) / wts.sum()
    q = s - c
    _, su0, sw0 = surface(spec, uu, ww)
    nsum = (np.cross(su0, sw0) * dA[:, None]).sum(0)  # area-weighted mean surface normal
    n = nsum / np.linalg.norm(nsum)
    e1 = np.cross(n, [0, 0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = np.stack([q @ e1, q @ e2], 1)
    c2 = (uv * wts[:, None]).sum(0) / wts.sum()
    cov2 = ((uv - c2) * wts[:, None]).T @ (uv - c2)
    _, v2 = np.linalg.eigh(cov2)
    ax, px = v2[:, 1], v2[:, 0]
    # extremes lie on the outline: sample it densely
    ub = np.linspace(0, spec.length, 4001)
    wb = spec.half_width(ub)
    bu = np.concatenate([ub, ub])
    bw = np.concatenate([wb, -wb])
    sb, _, _ = surface(spec, bu, bw)
    sb = np.concatenate([sb, s])
    uvb = np.stack([(sb - c) @ e1, (sb - c) @ e2], 1)
    a_ = uvb @ ax
    p_ = uvb @ px
    _, su, sw = surface(spec, uu, ww)
    proj = float(np.sum(np.abs(np.cross(su, sw) @ n) * dA))
    return Truth(spec.length, spec.width, spec.length, area, float(np.ptp(a_)), float(np.ptp(p_)), proj)


@dataclass
class RenderedLeaf:
    xyz: np.ndarray  # (h, w, 3) float32 camera frame mm, NaN = missing
    labels: np.ndarray  # (h, w) int32: 1 = the leaf, 2 = occluder, 0 = background
    camera: CameraModel
    spec: LeafSpec
    truth: Truth
    outlier_pixels: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), int))  # (k, 2) row, col
    noise_sigma: float = 0.0
    occluded_fraction: float = 0.0
    visible_fraction: float = 1.0  # share of the leaf surface seen by the camera (before the occluder)

    def cloud(self) -> ScanCloud:
        return ScanCloud(xyz=self.xyz, rgb=None, camera=self.camera)


def render(
    spec: LeafSpec,
    *,
    rng: np.random.Generator,
    f: float | None = None,
    noise: bool = True,
    flying_fraction: float = 0.3,
    outlier_fraction: float = 0.0,
    occlude: float = 0.0,
    margin_px: int = 12,
    background_mm: float = 150.0,
) -> RenderedLeaf:
    """Render one leaf into its own image window (camera principal point chosen so it fits)."""
    f = f or (F_FULL if spec.kind == "tomato" else F_BINNED)
    R = _rot(spec.roll, spec.pitch, spec.yaw)
    tr = truth(spec)
    px_mm = spec.distance / f
    uu, ww, _ = _samples(spec, step=0.6 * px_mm)
    s, _, _ = surface(spec, uu, ww)
    centre = s.mean(0)
    t = np.array([0.0, 0.0, spec.distance]) - R @ centre
    pc = s @ R.T + t
    u_img = f * pc[:, 0] / pc[:, 2]
    v_img = f * pc[:, 1] / pc[:, 2]
    c0, r0 = np.floor(u_img.min()) - margin_px, np.floor(v_img.min()) - margin_px
    w_img = int(np.ceil(u_img.max() - c0)) + margin_px + 1
    h_img = int(np.ceil(v_img.max() - r0)) + margin_px + 1
    cam = CameraModel(fx=f, fy=f, cx=-c0, cy=-r0, width=w_img, height=h_img)
    ci = np.floor(u_img - c0 + 0.5).astype(int)
    ri = np.floor(v_img - r0 + 0.5).astype(int)
    pix = ri * w_img + ci
    order = np.lexsort((pc[:, 2], pix))
    first = np.ones(order.size, bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    sel = order[first]
    gu = np.full(h_img * w_img, np.nan)
    gw = np.full(h_img * w_img, np.nan)
    gu[pix[sel]] = uu[sel]
    gw[pix[sel]] = ww[sel]
    gu = gu.reshape(h_img, w_img)
    gw = gw.reshape(h_img, w_img)
    from scipy import ndimage

    hit = np.isfinite(gu)
    dist, (ir, ic) = ndimage.distance_transform_edt(~hit, return_indices=True)
    cand = dist <= 2.5
    rr, cc = np.nonzero(cand)
    u0, w0 = gu[ir[rr, cc], ic[rr, cc]], gw[ir[rr, cc], ic[rr, cc]]
    ray = np.stack([(cc + c0) / f, (rr + r0) / f, np.ones(rr.size)], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    sp, _, _ = surface(spec, u0, w0)
    lam = np.linalg.norm(sp @ R.T + t, axis=1)
    uk, wk = u0.copy(), w0.copy()
    for _ in range(6):
        sp, su, sw = surface(spec, uk, wk)
        F = sp @ R.T + t - lam[:, None] * ray
        J = np.stack([su @ R.T, sw @ R.T, -ray], -1)
        step = np.linalg.solve(J, -F[..., None])[..., 0]
        uk += step[:, 0]
        wk += step[:, 1]
        lam += step[:, 2]
    sp, _, _ = surface(spec, uk, wk)
    resid = np.linalg.norm(sp @ R.T + t - lam[:, None] * ray, axis=1)
    inside = (
        (resid < 1e-4) & (uk >= 0) & (uk <= spec.length) & (np.abs(wk) <= spec.half_width(uk)) & (lam > 0)
    )
    rng_img = np.full((h_img, w_img), np.nan)
    rng_img[rr[inside], cc[inside]] = lam[inside]
    leaf = np.isfinite(rng_img)
    labels = leaf.astype(np.int32)
    # share of the leaf surface the camera sees (self-occlusion): a surface sample is hidden when its
    # pixel's ray hits another part of the leaf in front of it
    lam_s = np.linalg.norm(pc, axis=1)
    # (a sample whose pixel ray misses the leaf lies in the outline's sub-pixel band, not hidden)
    hidden = rng_img.ravel()[pix] < lam_s - max(1.0, 2.0 * px_mm)
    visible_fraction = float(1.0 - np.mean(hidden))
    # background plane behind the leaf
    allr, allc = np.mgrid[0:h_img, 0:w_img]
    rays_all = np.stack([(allc + c0) / f, (allr + r0) / f, np.ones_like(allc, float)], -1)
    rays_all /= np.linalg.norm(rays_all, axis=-1, keepdims=True)
    bg_depth = spec.distance + background_mm
    bg_range = bg_depth / rays_all[..., 2]
    occluded_fraction = 0.0
    if occlude > 0:
        rows_l, cols_l = np.nonzero(leaf)
        k = rng.integers(rows_l.size)
        cr_, cc_ = rows_l[k], cols_l[k]
        area_px = leaf.sum()
        radius = np.sqrt(occlude * area_px / np.pi)
        disc = (allr - cr_) ** 2 + (allc - cc_) ** 2 <= radius**2
        occ_range = np.nanmin(rng_img) - 40.0
        occluded_fraction = float((disc & leaf).sum() / area_px)
        rng_img[disc] = occ_range / rays_all[disc][:, 2] * rays_all[disc][:, 2]
        labels[disc] = 2
        leaf &= ~disc
    full_range = np.where(np.isfinite(rng_img), rng_img, bg_range)
    sigma = 0.8 + 1.3 * (spec.distance - 300.0) / 300.0 if noise else 0.0
    noisy = full_range + (rng.normal(0, sigma, full_range.shape) if noise else 0.0)
    outliers = np.zeros((0, 2), int)
    if noise and flying_fraction > 0:
        inner = leaf & ~ndimage.binary_erosion(leaf)
        edge = inner & (rng.random(leaf.shape) < flying_fraction)
        mix = rng.uniform(0.15, 0.85, edge.sum())
        noisy[edge] = full_range[edge] + mix * (bg_range[edge] - full_range[edge])
    if outlier_fraction > 0:
        core = ndimage.binary_erosion(leaf, iterations=4)
        rows_c, cols_c = np.nonzero(core)
        k = max(1, int(outlier_fraction * rows_c.size))
        pick = rng.choice(rows_c.size, size=k, replace=False)
        sign = rng.choice([-1.0, 1.0], size=k)
        noisy[rows_c[pick], cols_c[pick]] += sign * rng.uniform(15, 60, k)
        outliers = np.stack([rows_c[pick], cols_c[pick]], 1)
    xyz = (noisy[..., None] * rays_all).astype(np.float32)
    return RenderedLeaf(xyz, labels, cam, spec, tr, outliers, sigma, occluded_fraction, visible_fraction)


def random_tomato(rng: np.random.Generator) -> LeafSpec:
    length = rng.uniform(20, 90)
    return LeafSpec(
        length=length, width=length * rng.uniform(0.4, 0.65), a=rng.uniform(0.45, 0.8), b=rng.uniform(1.0, 1.6),
        kb=np.deg2rad(rng.uniform(-40, 40)) / length, kc=rng.uniform(-1, 1) * 0.25 / (length * 0.5),
        roll=np.deg2rad(rng.uniform(-20, 20)), pitch=np.deg2rad(rng.uniform(-50, 50)),
        yaw=rng.uniform(0, 2 * np.pi), distance=rng.uniform(300, 600), kind="tomato",
    )  # fmt: skip


def random_maize(rng: np.random.Generator) -> LeafSpec:
    length = rng.uniform(200, 800)
    width = rng.uniform(40, 100)
    return LeafSpec(
        length=length, width=width, a=rng.uniform(0.15, 0.3), b=rng.uniform(0.6, 1.0),
        kb=np.deg2rad(rng.uniform(20, 90)) * rng.choice([-1, 1]) / length, kc=rng.uniform(0, 1) * 0.4 / (width * 0.5),
        roll=np.deg2rad(rng.uniform(-15, 15)), pitch=np.deg2rad(rng.uniform(-25, 25)),
        yaw=rng.uniform(0, 2 * np.pi), distance=rng.uniform(450, 600), kind="maize",
    )  # fmt: skip


def make_scan(
    n_leaves: int = 30, *, rng: np.random.Generator, width: int = 1920, height: int = 1200
) -> tuple[ScanCloud, np.ndarray]:
    """A full-size organized scan: ``n_leaves`` tomato leaflets pasted in a grid over a noisy soil plane."""
    cam = CameraModel(fx=F_FULL, fy=F_FULL, cx=width / 2, cy=height / 2, width=width, height=height)
    rr, cc = np.mgrid[0:height, 0:width]
    rays = np.stack([(cc - cam.cx) / cam.fx, (rr - cam.cy) / cam.fy, np.ones((height, width))], -1)
    xyz = (rays * (600.0 + rng.normal(0, 1.5, (height, width)))[..., None]).astype(np.float32)
    labels = np.zeros((height, width), np.int32)
    cols = int(np.ceil(np.sqrt(n_leaves * width / height)))
    rows = int(np.ceil(n_leaves / cols))
    cw, ch = width // cols, height // rows
    for i in range(n_leaves):
        spec = random_tomato(rng)
        spec = LeafSpec(
            **{
                **spec.__dict__,
                "length": min(spec.length, 0.8 * min(cw, ch) * 450 / F_FULL),
                "distance": 450.0,
            }
        )
        leaf = render(spec, rng=rng, f=F_FULL, margin_px=2)
        h, w = leaf.labels.shape
        r0 = (i // cols) * ch + max(0, (ch - h) // 2)
        c0 = (i % cols) * cw + max(0, (cw - w) // 2)
        h, w = min(h, height - r0), min(w, width - c0)
        m = leaf.labels[:h, :w] == 1
        sub = xyz[r0 : r0 + h, c0 : c0 + w]
        sub[m] = leaf.xyz[:h, :w][m]
        labels[r0 : r0 + h, c0 : c0 + w][m] = i + 1
    return ScanCloud(xyz=xyz, rgb=None, camera=cam), labels
