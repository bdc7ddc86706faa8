"""Settings of the measurement, and the core's plane fitters."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

from service.core.plane import PlaneFitter, fit_leaf_plane, fit_plane_pca


@dataclass(frozen=True)
class MeasureParams:
    """Settings of ``measure_scan`` / ``measure_leaf``, grouped by the stage that reads them.

    Flat on purpose: ``to_dict()`` is recorded with every scan by these names.
    """

    # the leaf's points (masks.extract_leaf, per scan): occlusion, soft ends
    occlusion_ring_px: int = 2
    occlusion_margin_mm: float = 10.0
    occlusion_flying_mm: float = 6.0  # own pixels this much farther than a 3x3 neighbour: no range reference
    # flag "soft_end" when at an end of the mask's long image axis (its outermost soft_end_zone) at least
    # soft_end_share of the outline ring continues the leaf's surface (range within soft_end_mm): the mask
    # stops inside a surface, not at a depth edge, so where the leaf ends is the detector's guess (0: off)
    soft_end_share: float = 0.3
    soft_end_mm: float = 5.0
    soft_end_zone: float = 0.08
    # cleaning
    erosion_px: float = 2.0  # mask border erosion before fitting (pixels, Euclidean)
    min_points: int = 50  # fewer valid points -> 'too_few_points'
    jump_factor: float = 4.0  # grid cleaning: edge cut when > jump_factor x median neighbour distance
    min_jump_mm: float = 3.0  # ... but never below this
    min_component_fraction: float = 0.2  # keep components >= this fraction of the largest
    outlier_k: int = 8  # unorganized: kNN statistical outlier removal
    outlier_std_ratio: float = 2.5
    cluster_radius_factor: float = 3.0  # unorganized: radius graph = factor x median NN distance
    # planes
    threshold_mm: float = 2.0  # plane inlier threshold
    max_fit_points: int = 5000  # the fitter sees at most this many cleaned points (a random subset)
    max_iterations: int = 1000  # MSAC of the 'leafgrow' fitter
    confidence: float = 0.999
    low_inlier_ratio: float = 0.5  # flag 'low_inliers' below this inlier ratio
    # along-ray denoising and put-back (organized)
    denoise_window: int = 13  # local linear range fit, pixels
    ring_grow_iterations: int = 3  # passes putting consistent eroded border pixels back (thin tips grow)
    ring_accept_sigma: float = 4.0  # eroded border pixels put back when within this many sigma
    # filling (organized): mask pixels whose depth is missing or was rejected (flying pixels at the
    # outline, spikes, holes) count for the areas and extents at the local fit's range, wherever that fit
    # has at least fill_min_support x window^2 kept pixels (the rest: from the leaf's overall shape)
    fill_min_support: float = 0.1
    # flag "depth_filled" when more than this share of the leaf's area pixels had no measured depth (their
    # geometry comes from the fitted surface, not from the camera)
    depth_filled_share: float = 0.5
    # footprints (organized)
    gradient_window: int = 21  # window of the slope fit used for pixel footprints (areas, pads)
    # extents and uncertainties
    # organized: each end of the length and width from its end_pixels outermost pixels (noise-averaged,
    # plus the expected sub-pixel gap to the true outline, leaf_size.end_position)
    end_pixels: int = 12
    mask_sigma_px: float = 1.5  # outline uncertainty per end, pixels (mask placement, sub-pixel tips)
    # flag "end_filled" when, at either end of the length, fewer than end_measured_min of the points in
    # the outer end_window share of the length have their own measured depth: that end is placed by the
    # fill (a leaf seen nearly edge-on, a tip in a dropout), and its length is then usually short
    end_window: float = 0.15
    end_measured_min: float = 0.2
    # the scan
    plant_height: bool = True

    def __post_init__(self) -> None:
        if self.end_pixels < 1:
            raise ValueError(f"end_pixels must be at least 1, not {self.end_pixels!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def core_fitters(params: MeasureParams | None = None) -> dict[str, PlaneFitter]:
    """The core's own fitters: 'leafgrow' (MSAC + adaptive LS) and 'pca' (least squares)."""
    p = params or MeasureParams()
    return {
        "leafgrow": partial(fit_leaf_plane, max_iterations=p.max_iterations, confidence=p.confidence),
        "pca": fit_plane_pca,
    }
