"""Vegetation pixels, and the vegetation without stems and petioles (the leafy mask).

Vegetation: excess green ``2g - r - b`` on chromaticity plus an HSV hue/saturation/value gate, small
holes filled. Stems and petioles: an opening with a disk of about the stem width (exact, via two
Euclidean distance transforms) removes thin structures; the leaves' edges come back by a conditional
dilation, and thin pieces that end within a short distance of the leaf body come back as its tips.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from .params import ClassicalParams, OpeningParams, RegionParams, VegetationParams


def _rgb_features(img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) float32 RGB in [0, 255] -> excess green, hue (deg), saturation, value (each (H, W))."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    s = r + g + b + 1e-6
    exg = (2.0 * g - r - b) / s
    mx = np.maximum(np.maximum(r, g), b)
    mn = np.minimum(np.minimum(r, g), b)
    d = mx - mn + 1e-6
    hue = np.where(
        mx == g,
        60.0 * (b - r) / d + 120.0,
        np.where(mx == r, (60.0 * (g - b) / d) % 360.0, 60.0 * (r - g) / d + 240.0),
    )
    sat = (mx - mn) / (mx + 1e-6)
    return exg, hue, sat, mx / 255.0


def vegetation_mask(image: np.ndarray, params: VegetationParams | ClassicalParams) -> np.ndarray:
    """(H, W, 3) uint8 (or float) RGB -> (H, W) bool green-vegetation pixels (``params``: the detector's
    parameters or their vegetation stage)."""
    if isinstance(params, ClassicalParams):
        params = params.vegetation
    exg, hue, sat, val = _rgb_features(np.asarray(image, dtype=np.float32))
    return (
        (exg > params.exg_min)
        & (hue >= params.hue_min_deg)
        & (hue <= params.hue_max_deg)
        & (sat > params.sat_min)
        & (val > params.val_min)
    )


def fill_small_holes(mask: np.ndarray, max_hole: int) -> np.ndarray:
    """The (h, w) bool ``mask`` with its holes of at most ``max_hole`` pixels filled."""
    return ndi.binary_fill_holes(mask) & ~_big_holes(mask, max_hole)


def _big_holes(mask: np.ndarray, max_hole: int) -> np.ndarray:
    """Holes (background enclosed by the mask) larger than ``max_hole`` pixels: they stay holes."""
    holes = ndi.binary_fill_holes(mask) & ~mask
    if not holes.any():
        return holes
    hl, n = ndi.label(holes)
    sizes = np.bincount(hl.ravel())
    big = sizes > max_hole
    big[0] = False
    return big[hl]


def downscale(image: np.ndarray, f: int) -> np.ndarray:
    """Block mean by an integer factor (the image is cropped to a multiple of f)."""
    if f == 1:
        return np.asarray(image, dtype=np.float32)
    h, w = image.shape[0] // f * f, image.shape[1] // f * f
    x = np.asarray(image[:h, :w], dtype=np.uint16 if image.dtype == np.uint8 else np.float32)
    s = x.reshape(h // f, f, w // f, f, -1).sum(axis=3, dtype=np.uint32 if x.dtype == np.uint16 else None)
    return s.sum(axis=1).astype(np.float32) / float(f * f)


def opening(mask: np.ndarray, radius: float, depth: np.ndarray | None = None) -> np.ndarray:
    """Binary opening with a Euclidean disk of ``radius`` pixels (via two distance transforms; ``depth``:
    the mask's own, ``ndi.distance_transform_edt(mask)``, when the caller has it)."""
    if radius <= 0:
        return mask.copy()
    eroded = (ndi.distance_transform_edt(mask) if depth is None else depth) > radius
    if not eroded.any():
        return eroded
    return ndi.distance_transform_edt(~eroded) <= radius


def stem_radius(pitch: float, p: OpeningParams) -> float:
    """Radius (working pixels) of the opening that removes stems: half the stem width, in mm over the
    pixel ``pitch`` (mm per working pixel) when it is known, else in pixels."""
    if np.isfinite(pitch) and pitch > 0:
        return 0.5 * p.stem_width_mm / pitch
    return 0.5 * p.stem_width_px


def leafy_mask(
    veg: np.ndarray, opened: np.ndarray, radius: float, pitch: float, p: OpeningParams, regions: RegionParams
) -> np.ndarray:
    """(h, w) bool: the vegetation ``veg`` the opening ``opened`` (with a disk of ``radius`` px) kept, its
    edges restored (up to ``radius`` + 1 px from it), with the thin pieces the opening cut that are leaf
    tips (they touch it and reach at most ``tip_max_mm`` beyond it; ``tip_max_px`` without a ``pitch``)
    or young leaflets narrower than the disk (standing alone, ``regions.min_isolated_area_px`` to
    ``regions.min_area_px`` pixels)."""
    dist_open = ndi.distance_transform_edt(~opened)
    leafy = veg & (dist_open <= radius + 1.0)
    thin_lab, n_thin = ndi.label(veg & ~leafy, structure=np.ones((3, 3)))
    if n_thin:
        tip_px = p.tip_max_mm / pitch if np.isfinite(pitch) and pitch > 0 else p.tip_max_px
        reach = np.asarray(ndi.maximum(dist_open, thin_lab, index=np.arange(1, n_thin + 1)))
        short = np.concatenate([[False], reach <= tip_px + radius + 1.0])
        touches = np.zeros(n_thin + 1, bool)
        touches[np.unique(thin_lab[ndi.binary_dilation(leafy) & (thin_lab > 0)])] = True
        leafy |= (short & touches)[thin_lab]
        sizes = np.bincount(thin_lab.ravel(), minlength=n_thin + 1)
        lone = ~touches & (sizes >= regions.min_isolated_area_px) & (sizes < regions.min_area_px)
        lone[0] = False
        leafy |= lone[thin_lab]
    return leafy
