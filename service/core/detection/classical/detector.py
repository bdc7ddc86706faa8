"""The classical detector: the stages in order, on a downscaled working image, then at full resolution.

The longer image side is downscaled by an integer factor to at most ``work_max_side``; the organized
cloud is sampled at the centres of the working pixels. Regions found there are upsampled to full
resolution and cut to the full-resolution vegetation. The pixel pitch (mm per working pixel) comes
from the camera when the cloud carries one (median camera-frame depth x factor / fx), else from 3D
distances between pixels 6 apart.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage as ndi
from skimage.segmentation import expand_labels

from service.core.detection.base import LEAF_LABEL, Detections
from service.core.detection.postprocess import postprocess
from service.core.types import CameraModel, ScanCloud

from .boundaries import surface_edges
from .params import ClassicalParams
from .regions import accept_regions, rejoin_fragments
from .split import split_touching
from .surface import cut_far_chunks
from .vegetation import downscale, fill_small_holes, leafy_mask, opening, stem_radius, vegetation_mask

CLASSICAL_VERSION = "1.12.0"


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
        found = _working_regions(downscale(image, f), cloud, f, p)
        if found is None:
            return empty
        lab, keep_ids, scores = found
        # upsample to full resolution and refine with the full-resolution vegetation mask
        veg_full = vegetation_mask(image, p.vegetation)
        masks = _upsample_instances(lab, keep_ids, f, H, W, veg_full)
        if cloud is not None and p.surface.far_chunk_ratio > 0:
            # a piece of another surface taken in at the boundary (where the working cloud had no
            # smoothed points) would stretch the leaf's measured size
            cut_far_chunks(masks, cloud.xyz, p.surface)
        det = Detections(
            masks=masks,
            boxes=np.zeros((len(keep_ids), 4)),  # postprocess computes the tight boxes
            scores=np.asarray(scores),
            labels=np.full(len(keep_ids), LEAF_LABEL),
            detector=self.name,
            detector_version=self.version,
            weights_sha256=None,
        )
        return postprocess(
            det,
            min_area_px=int(p.regions.min_isolated_area_px * f * f * 0.5),
            nms_iou=p.nms_iou,
            max_detections=p.max_detections,
        )


def _working_regions(
    small: np.ndarray, cloud: ScanCloud | None, f: int, p: ClassicalParams
) -> tuple[np.ndarray, list[int], list[float]] | None:
    """(labels (h, w) int32, kept ids, their scores) of the leaves on the working image ``small`` (h, w,
    3) float32, downscaled by ``f`` from the image ``cloud`` is organized on; None when there are none."""
    h, w = small.shape[:2]
    veg = vegetation_mask(small, p.vegetation)
    if not veg.any():
        return None
    veg = fill_small_holes(veg, p.vegetation.hole_area_px)
    veg_depth = ndi.distance_transform_edt(veg)  # shared by the 3D boundaries and the opening
    smooth: np.ndarray | None = None
    pitch = float("nan")
    edges = np.zeros_like(veg)
    if cloud is not None:
        xyz = np.asarray(
            cloud.xyz[f // 2 : f // 2 + h * f : f, f // 2 : f // 2 + w * f : f], dtype=np.float32
        )
        edges, smooth = surface_edges(xyz, veg, p.boundaries, depth=veg_depth)
        pitch = _lateral_pitch(xyz, veg, cloud.camera, f)
    radius = stem_radius(pitch, p.opening)
    opened = opening(veg, radius, depth=veg_depth)
    if not opened.any():
        return None
    leafy = leafy_mask(veg, opened, radius, pitch, p.opening, p.regions)
    core = leafy & ~ndi.binary_dilation(edges)
    lab = split_touching(core, p.split, smooth, small.mean(axis=2))
    # give the boundary/edge pixels to the nearest instance, inside the leafy mask only
    lab = np.where(leafy, expand_labels(lab, distance=p.split.edge_assign_px), 0).astype(np.int32)
    # reject thin/elongated pieces and tiny ones
    lab_all = lab
    lab, keep_ids, scores = accept_regions(lab, opened, veg, radius, pitch, p, smooth)
    if not keep_ids:
        return None
    if smooth is not None and p.rejoin.rejoin_max_area_px > 0:
        lab = rejoin_fragments(lab_all, lab, keep_ids, smooth, p.rejoin)
    return lab, keep_ids, scores


def _lateral_pitch(xyz: np.ndarray, mask: np.ndarray, camera: CameraModel | None, f: int) -> float:
    """Size (mm) of one working pixel on the vegetation, across the viewing ray; NaN when unknown.

    With the camera: median camera-frame depth x f / fx. Without: median 3D distance between pixels 6
    apart divided by 6 (neighbour distances are dominated by depth noise at full resolution).
    """
    pts = xyz[mask]
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] < 10:
        return float("nan")
    if camera is not None and camera.fx > 0:
        pose = np.asarray(camera.pose, dtype=np.float64)
        z = (pts.astype(np.float64) - pose[:3, 3]) @ pose[:3, 2]
        z = z[z > 0]
        if z.size >= 10:
            return float(np.median(z) * f / camera.fx)
    k = 6
    d = np.linalg.norm(xyz[:, k:] - xyz[:, :-k], axis=2)
    sel = mask[:, k:] & mask[:, :-k] & np.isfinite(d)
    if np.count_nonzero(sel) < 10:
        return float("nan")
    return float(np.median(d[sel]) / k)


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
