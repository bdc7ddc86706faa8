"""A small synthetic RGB-D scene for detector tests (independent of service.synthetic).

Top-down pinhole camera at the origin looking along +z (mm); brown soil plane at z = 1000 mm;
lanceolate leaves (pointed tips) as tilted planar patches at chosen depths, rendered with a z-buffer;
thin green stems. Returns the image, the organized cloud and the truth label image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.core.types import CameraModel, ScanCloud


@dataclass
class Leaf:
    cx: float  # centre, pixels (column)
    cy: float  # centre, pixels (row)
    length: float  # pixels
    width: float  # pixels
    angle: float  # radians, direction of the main axis in the image
    z: float  # depth of the centre, mm
    tilt: tuple[float, float] = (0.0, 0.0)  # dz per pixel along (x, y), mm
    color: tuple[int, int, int] = (60, 150, 50)


@dataclass
class Stem:
    x0: float
    y0: float
    x1: float
    y1: float
    width: float  # pixels
    z: float
    color: tuple[int, int, int] = (70, 130, 50)


@dataclass
class Scene:
    image: np.ndarray  # (H, W, 3) uint8
    cloud: ScanCloud
    labels: np.ndarray  # (H, W) int32, leaf i -> i + 1
    visible_fraction: np.ndarray  # (n_leaves,)
    full_masks: list[np.ndarray] = field(default_factory=list)


def leaf_mask(leaf: Leaf, h: int, w: int) -> np.ndarray:
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    dx, dy = cc - leaf.cx, rr - leaf.cy
    ca, sa = np.cos(leaf.angle), np.sin(leaf.angle)
    u = (dx * ca + dy * sa) / leaf.length + 0.5  # 0 .. 1 along the axis
    v = (-dx * sa + dy * ca) / (leaf.width / 2.0)  # -1 .. 1 across
    inside_u = (u > 0) & (u < 1)
    half = np.where(inside_u, np.sin(np.pi * np.clip(u, 0, 1)) ** 0.9, 0.0)  # pointed ends
    return inside_u & (np.abs(v) < half)


def stem_mask(stem: Stem, h: int, w: int) -> np.ndarray:
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    p = np.stack([cc - stem.x0, rr - stem.y0], axis=-1)
    d = np.array([stem.x1 - stem.x0, stem.y1 - stem.y0])
    t = np.clip((p @ d) / (d @ d), 0, 1)
    dist = np.linalg.norm(p - t[..., None] * d, axis=-1)
    return dist < stem.width / 2.0


def render(
    leaves: list[Leaf],
    stems: list[Stem] = (),  # type: ignore[assignment]
    *,
    h: int = 300,
    w: int = 480,
    f: float = 500.0,
    soil_z: float = 1000.0,
    seed: int = 0,
    noise_mm: float = 0.3,
) -> Scene:
    rng = np.random.default_rng(seed)
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    zbuf = np.full((h, w), soil_z) + 0.02 * (cc - w / 2)
    img = np.empty((h, w, 3), np.float64)
    soil = np.array([110.0, 85.0, 65.0])
    img[:] = soil + rng.normal(0, 8, (h, w, 1)) + rng.normal(0, 4, (h, w, 3))
    labels = np.zeros((h, w), np.int32)
    masks: list[np.ndarray] = []
    for s in stems:
        m = stem_mask(s, h, w) & (s.z < zbuf)
        zbuf[m] = s.z
        img[m] = np.array(s.color, float)
        labels[m] = 0
    for i, leaf in enumerate(leaves):
        full = leaf_mask(leaf, h, w)
        masks.append(full)
        z = leaf.z + leaf.tilt[0] * (cc - leaf.cx) + leaf.tilt[1] * (rr - leaf.cy)
        m = full & (z < zbuf)
        zbuf[m] = z[m]
        shade = 0.85 + 0.3 * ((cc - leaf.cx) / max(leaf.length, 1))[m]
        img[m] = np.array(leaf.color, float) * shade[:, None]
        labels[m] = i + 1
    img += rng.normal(0, 3, img.shape)
    z = zbuf + rng.normal(0, noise_mm, zbuf.shape)
    cx, cy = w / 2.0, h / 2.0
    xyz = np.stack([(cc - cx) * z / f, (rr - cy) * z / f, z], axis=-1).astype(np.float32)
    cam = CameraModel(fx=f, fy=f, cx=cx, cy=cy, width=w, height=h)
    image = np.clip(img, 0, 255).astype(np.uint8)
    vis = np.array(
        [np.count_nonzero(labels == i + 1) / max(np.count_nonzero(m), 1) for i, m in enumerate(masks)]
    )
    return Scene(image, ScanCloud(xyz=xyz, rgb=image, camera=cam), labels, vis, masks)


def demo_scene(*, h: int = 300, w: int = 480, seed: int = 0) -> Scene:
    """Six leaves: two isolated, an overlapping pair at different depths, a touching pair; stems; a leaf
    cut by the right image border."""
    s = w / 480.0
    leaves = [
        Leaf(90 * s, 80 * s, 110 * s, 45 * s, 0.3, 800.0),
        Leaf(250 * s, 70 * s, 100 * s, 40 * s, -0.2, 820.0, tilt=(0.3, 0.0)),
        # overlapping pair: the second lies 40 mm above the first and covers about a quarter of it
        Leaf(120 * s, 210 * s, 120 * s, 50 * s, 0.0, 850.0),
        Leaf(185 * s, 225 * s, 110 * s, 45 * s, 0.9, 810.0, color=(70, 160, 55)),
        # touching pair at the same depth
        Leaf(330 * s, 200 * s, 100 * s, 42 * s, 1.2, 830.0),
        Leaf(380 * s, 195 * s, 100 * s, 42 * s, 1.9, 832.0),
        # cut by the right border
        Leaf(465 * s, 70 * s, 100 * s, 44 * s, 0.1, 840.0),
    ]
    stems = [
        Stem(240 * s, 150 * s, 240 * s, 295 * s, 4 * s, 900.0),
        Stem(240 * s, 150 * s, 110 * s, 95 * s, 3 * s, 905.0),
        Stem(240 * s, 150 * s, 250 * s, 80 * s, 3 * s, 905.0),
        Stem(240 * s, 150 * s, 330 * s, 190 * s, 3 * s, 905.0),
    ]
    return render(leaves, stems, h=h, w=w, f=500.0 * s, seed=seed)
