"""Classical leaf instance segmentation: colour + organized 3D cloud, no learned weights.

Pipeline (on a downscaled working image, masks upsampled and refined at full resolution):

1. vegetation: excess green ``2g - r - b`` on chromaticity plus an HSV hue/saturation/value gate;
2. stems and petioles: morphological opening with a disk of about the stem width (exact, via two
   Euclidean distance transforms) removes thin structures; the leaves' edges are restored by a
   conditional dilation;
3. 3D boundaries (when the organized cloud is given): neighbouring points farther apart than a depth
   jump, or whose smoothed surface normals differ by more than an angle, cut the vegetation mask;
   this separates overlapping leaves at different heights;
4. touching leaves at the same height: marker watershed on the distance transform, one marker per
   h-maximum whose dynamic is a fraction of the component's thickness;
5. instances thinner than a stem or very elongated are rejected; boundary pixels go to the nearest
   instance; everything goes through :func:`service.core.detection.postprocess.postprocess`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import ndimage as ndi
from skimage.morphology import h_maxima
from skimage.segmentation import expand_labels, watershed

from service.core.detection.base import LEAF_LABEL, Detections, masks_to_boxes
from service.core.detection.postprocess import postprocess
from service.core.types import ScanCloud

CLASSICAL_VERSION = "1.0.0"


@dataclass(frozen=True)
class ClassicalParams:
    """Parameters of :class:`ClassicalDetector` (pixels are working-image pixels unless noted)."""

    work_max_side: int = 640  # the longer image side is downscaled (by an integer factor) to at most this
    exg_min: float = 0.10  # excess green on chromaticity, in [-1, 2]
    hue_min_deg: float = 45.0
    hue_max_deg: float = 175.0
    sat_min: float = 0.15
    val_min: float = 0.12
    hole_area_px: int = 30  # holes smaller than this inside the vegetation mask are filled
    stem_width_mm: float = 8.0  # structures thinner than this are stems/petioles (with a cloud)
    stem_width_px: float = 6.0  # the same without a cloud, in working pixels
    depth_jump_mm: float = 4.0  # neighbouring 3D points farther apart than max(this, ratio * pitch) ...
    depth_jump_ratio: float = 5.0  # ... are on different surfaces
    normal_jump_deg: float = 35.0  # smoothed normals differing more than this between neighbours: a fold/edge
    normal_smooth_px: float = 1.5  # Gaussian sigma for the cloud before normals
    use_normals: bool = True
    split_ratio: float = 0.3  # a distance-transform maximum is a separate leaf if its dynamic >= ratio * peak
    split_min_px: float = 2.0  # ... and >= this many pixels
    min_area_px: int = 150  # minimum instance area at the working resolution
    max_elongation: float = 8.0  # major/minor axis ratio above which a region is a stem piece
    min_width_factor: float = 1.5  # a leaf's widest inscribed disk is >= this x the stem width
    min_core_fraction: float = 0.6  # >= this share of a leaf's pixels survive the stem-removing opening
    nms_iou: float = 0.5
    max_detections: int = 200

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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


def vegetation_mask(image: np.ndarray, params: ClassicalParams) -> np.ndarray:
    """(H, W, 3) uint8 (or float) RGB -> (H, W) bool green-vegetation pixels."""
    exg, hue, sat, val = _rgb_features(np.asarray(image, dtype=np.float32))
    return (
        (exg > params.exg_min)
        & (hue >= params.hue_min_deg)
        & (hue <= params.hue_max_deg)
        & (sat > params.sat_min)
        & (val > params.val_min)
    )


def _downscale(image: np.ndarray, f: int) -> np.ndarray:
    """Block mean by an integer factor (the image is cropped to a multiple of f)."""
    if f == 1:
        return np.asarray(image, dtype=np.float32)
    h, w = image.shape[0] // f * f, image.shape[1] // f * f
    x = np.asarray(image[:h, :w], dtype=np.float32)
    return x.reshape(h // f, f, w // f, f, -1).mean(axis=(1, 3))


def _opening(mask: np.ndarray, radius: float) -> np.ndarray:
    """Binary opening with a Euclidean disk of ``radius`` pixels (via two distance transforms)."""
    if radius <= 0:
        return mask.copy()
    eroded = ndi.distance_transform_edt(mask) > radius
    if not eroded.any():
        return eroded
    return ndi.distance_transform_edt(~eroded) <= radius


def _surface_edges(xyz: np.ndarray, mask: np.ndarray, params: ClassicalParams) -> tuple[np.ndarray, float]:
    """Pixels on a 3D boundary (depth jump or normal angle jump) inside ``mask``; also the pixel pitch (mm).

    xyz : (h, w, 3) float, mm, NaN where invalid.
    """
    valid = np.isfinite(xyz).all(axis=2)
    dxv = np.linalg.norm(xyz[:, 1:] - xyz[:, :-1], axis=2)  # (h, w-1)
    dyv = np.linalg.norm(xyz[1:] - xyz[:-1], axis=2)  # (h-1, w)
    sel_x = mask[:, 1:] & mask[:, :-1] & np.isfinite(dxv)
    sel_y = mask[1:] & mask[:-1] & np.isfinite(dyv)
    both = np.concatenate([dxv[sel_x], dyv[sel_y]])
    if both.size < 10:
        return np.zeros(mask.shape, bool), float("nan")
    pitch = float(np.median(both))
    thr = max(params.depth_jump_mm, params.depth_jump_ratio * pitch)
    jx = (np.where(np.isfinite(dxv), dxv, 0.0) > thr) & mask[:, 1:] & mask[:, :-1]
    jy = (np.where(np.isfinite(dyv), dyv, 0.0) > thr) & mask[1:] & mask[:-1]
    edges = np.zeros(mask.shape, bool)
    edges[:, 1:] |= jx
    edges[:, :-1] |= jx
    edges[1:] |= jy
    edges[:-1] |= jy
    if params.use_normals:
        # normalized-convolution smoothing of the cloud on the vegetation (NaN- and mask-aware),
        # so that a neighbouring surface does not bleed into the normals
        w = (valid & mask & ~edges).astype(np.float32)
        filled = np.where(w[..., None] > 0, xyz, 0.0).astype(np.float32)
        sig = params.normal_smooth_px
        wsum = ndi.gaussian_filter(w, sig)
        sm = np.stack([ndi.gaussian_filter(filled[..., k], sig) for k in range(3)], axis=-1)
        sm /= np.maximum(wsum, 1e-6)[..., None]
        gx = np.zeros_like(sm)
        gy = np.zeros_like(sm)
        gx[:, 1:-1] = sm[:, 2:] - sm[:, :-2]
        gy[1:-1] = sm[2:] - sm[:-2]
        n = np.cross(gx, gy)
        n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-9)
        good = (w > 0) & (wsum > 0.5)
        cos_t = np.cos(np.deg2rad(params.normal_jump_deg))
        step = 2
        cx = np.abs(np.sum(n[:, step:] * n[:, :-step], axis=2)) < cos_t
        cy = np.abs(np.sum(n[step:] * n[:-step], axis=2)) < cos_t
        cx &= good[:, step:] & good[:, :-step]
        cy &= good[step:] & good[:-step]
        edges[:, step // 2 : -step // 2 or None] |= cx  # mark the pixel between the two compared ones
        edges[step // 2 : -step // 2 or None] |= cy
    return edges & mask, pitch


def _split_touching(core: np.ndarray, params: ClassicalParams) -> np.ndarray:
    """Label image of ``core``: one label per distance-transform peak with a large enough dynamic."""
    dt = ndi.distance_transform_edt(core).astype(np.float64)
    comp, n = ndi.label(core)
    markers = np.zeros(core.shape, np.int32)
    next_id = 1
    for k, sl in enumerate(ndi.find_objects(comp), start=1):
        if sl is None:
            continue
        sub = comp[sl] == k
        d = np.where(sub, dt[sl], 0.0)
        peak = float(d.max())
        h = max(params.split_min_px, params.split_ratio * peak)
        if peak <= h:
            markers[sl][sub] = next_id
            next_id += 1
            continue
        mx = h_maxima(d, h).astype(bool) & sub
        # maxima of one ridge can be split by a pixel of rounding: join maxima closer than half the peak
        grown = (ndi.distance_transform_edt(~mx) <= max(2.0, 0.5 * peak)) & sub
        ml, nm = ndi.label(grown, structure=np.ones((3, 3)))
        ml[~mx] = 0
        if nm <= 1:
            markers[sl][sub] = next_id
            next_id += 1
            continue
        tgt = markers[sl]
        tgt[ml > 0] = ml[ml > 0] + next_id - 1
        next_id += nm
    if n == 0:
        return markers
    return watershed(-dt, markers, mask=core).astype(np.int32)


class ClassicalDetector:
    """Colour + 3D leaf instance segmenter (the default detector; no weights).

    ``detect(image (H, W, 3) uint8, cloud: ScanCloud | None) -> Detections`` with full-resolution bool
    masks. The cloud, when given, must be organized on the same pixel grid as the image.
    """

    name = "classical"
    version = CLASSICAL_VERSION
    weights_sha256: str | None = None

    def __init__(self, params: ClassicalParams | None = None) -> None:
        self.params = params or ClassicalParams()

    def info(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "weights_sha256": None,
            "params": self.params.to_dict(),
        }

    def detect(self, image: np.ndarray, cloud: ScanCloud | None = None) -> Detections:
        p = self.params
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] < 3:
            raise ValueError(f"image must be (H, W, 3), got shape {image.shape}")
        image = image[..., :3]
        H, W = image.shape[:2]
        if cloud is not None and cloud.xyz.shape[:2] != (H, W):
            raise ValueError(f"cloud grid {cloud.xyz.shape[:2]} does not match the image {(H, W)}")
        empty = Detections.empty(H, W, detector=self.name, detector_version=self.version)
        if H == 0 or W == 0:
            return empty
        f = max(1, int(np.ceil(max(H, W) / p.work_max_side)))
        small = _downscale(image, f)
        h, w = small.shape[:2]
        area_scale = 1.0  # thresholds are at the working resolution already
        veg = vegetation_mask(small, p)
        if not veg.any():
            return empty
        veg = ndi.binary_fill_holes(veg) & ~_big_holes(veg, p.hole_area_px)
        xyz = None
        pitch = float("nan")
        edges = np.zeros_like(veg)
        if cloud is not None:
            xyz = np.asarray(
                cloud.xyz[f // 2 : f // 2 + h * f : f, f // 2 : f // 2 + w * f : f], dtype=np.float32
            )
            edges, pitch = _surface_edges(xyz, veg, p)
        if np.isfinite(pitch) and pitch > 0:
            radius = 0.5 * p.stem_width_mm / pitch
        else:
            radius = 0.5 * p.stem_width_px
        opened = _opening(veg, radius)
        leafy = veg & (ndi.distance_transform_edt(~opened) <= radius + 1.0) if opened.any() else opened
        if not leafy.any():
            return empty
        core = leafy & ~ndi.binary_dilation(edges)
        lab = _split_touching(core, p)
        # give the boundary/edge pixels to the nearest instance, inside the leafy mask only
        lab = np.where(leafy, expand_labels(lab, distance=2.0 + 1.0), 0).astype(np.int32)
        # reject thin/elongated pieces and tiny ones
        keep_ids, scores = _accept_regions(lab, opened, radius, p, area_scale)
        if not keep_ids:
            return empty
        # upsample to full resolution and refine with the full-resolution vegetation mask
        veg_full = vegetation_mask(image, p)
        masks = _upsample_instances(lab, keep_ids, f, H, W, veg_full)
        det = Detections(
            masks=masks,
            boxes=masks_to_boxes(masks),
            scores=np.asarray(scores),
            labels=np.full(len(keep_ids), LEAF_LABEL),
            detector=self.name,
            detector_version=self.version,
            weights_sha256=None,
        )
        return postprocess(
            det,
            min_area_px=int(p.min_area_px * f * f * 0.5),
            nms_iou=p.nms_iou,
            max_detections=p.max_detections,
        )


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


def _accept_regions(
    lab: np.ndarray, opened: np.ndarray, stem_radius: float, p: ClassicalParams, area_scale: float
) -> tuple[list[int], list[float]]:
    """Region ids that look like leaves, with a confidence score each."""
    ids: list[int] = []
    scores: list[float] = []
    n = int(lab.max())
    if n == 0:
        return ids, scores
    objs = ndi.find_objects(lab)
    for k, sl in enumerate(objs, start=1):
        if sl is None:
            continue
        m = lab[sl] == k
        area = int(m.sum())
        if area < p.min_area_px * area_scale:
            continue
        if np.count_nonzero(m & opened[sl]) < p.min_core_fraction * area:
            continue  # mostly stem stubs around a small junction blob
        rr, cc = np.nonzero(m)
        cov = np.cov(np.stack([rr, cc]).astype(np.float64)) if area > 2 else np.eye(2)
        ev = np.sort(np.linalg.eigvalsh(cov))
        elong = float(np.sqrt(ev[1] / max(ev[0], 1e-9)))
        if elong > p.max_elongation:
            continue
        thick = float(ndi.distance_transform_edt(np.pad(m, 1))[1:-1, 1:-1].max())
        if thick < p.min_width_factor * stem_radius + 0.5:
            continue
        # confidence: how well the region fills its inertia ellipse (leaves are compact, debris is not)
        ellipse_area = 4.0 * np.pi * np.sqrt(max(ev[0], 1e-9) * ev[1])
        fill = min(1.0, area / max(ellipse_area, 1.0))
        scores.append(float(np.clip(0.4 + 0.6 * fill, 0.0, 1.0)))
        ids.append(k)
    return ids, scores


def _upsample_instances(
    lab: np.ndarray, ids: list[int], f: int, H: int, W: int, veg_full: np.ndarray
) -> np.ndarray:
    """(h, w) working labels -> (N, H, W) bool masks: nearest upsampling, cut to the full-res vegetation."""
    masks = np.zeros((len(ids), H, W), dtype=bool)
    objs = ndi.find_objects(lab)
    for i, k in enumerate(ids):
        sl = objs[k - 1]
        assert sl is not None
        # one working pixel of margin so the refined mask can grow into the full-res boundary
        r0, r1 = max(sl[0].start - 1, 0), min(sl[0].stop + 1, lab.shape[0])
        c0, c1 = max(sl[1].start - 1, 0), min(sl[1].stop + 1, lab.shape[1])
        sub = lab[r0:r1, c0:c1] == k
        if f > 1:
            sub = np.repeat(np.repeat(sub, f, axis=0), f, axis=1)
        R0, C0 = r0 * f, c0 * f
        R1, C1 = min(R0 + sub.shape[0], H), min(C0 + sub.shape[1], W)
        masks[i, R0:R1, C0:C1] = sub[: R1 - R0, : C1 - C0] & veg_full[R0:R1, C0:C1]
        # the working image may have dropped the last (< f) rows/columns: extend the edge labels
        if f > 1 and r1 == lab.shape[0] and R1 < H:
            masks[i, R1:H, C0:C1] = masks[i, R1 - 1 : R1, C0:C1] & veg_full[R1:H, C0:C1]
        if f > 1 and c1 == lab.shape[1] and C1 < W:
            masks[i, R0:H, C1:W] = masks[i, R0:H, C1 - 1 : C1] & veg_full[R0:H, C1:W]
    return masks
