"""``measure_scan``: every labelled leaf of an organized scan, with the plant's height; the method's
fitters (``_resolve``)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from service.core.camera_estimate import scan_camera_center
from service.core.masks import extract_leaf, leaf_regions
from service.core.plane import PlaneFitter
from service.core.types import PIPELINE_VERSION, ScanCloud, ScanMeasurement

from .leaf import measure_leaf
from .params import MeasureParams, core_fitters

NAN = float("nan")


def _resolve(
    method: str, fitters: Mapping[str, PlaneFitter]
) -> tuple[PlaneFitter, PlaneFitter | None, PlaneFitter | None]:
    if method == "paper":
        missing = [k for k in ("pyransac3d", "open3d") if k not in fitters]
        if missing:
            raise ValueError(
                f"method 'paper' needs fitters {missing} (pass service.adapters.fitters.get_fitters())"
            )
        return fitters["pyransac3d"], None, fitters["open3d"]
    if method not in fitters:
        raise ValueError(f"unknown method {method!r}; available: {sorted(fitters)} (+ 'paper' with adapters)")
    return fitters[method], None, None


def measure_scan(
    cloud: ScanCloud,
    labels: np.ndarray,
    *,
    method: str = "leafgrow",
    fitters: Mapping[str, PlaneFitter] | None = None,
    params: MeasureParams | None = None,
    seed: int = 0,
    camera_center_mm: np.ndarray | None = None,
) -> ScanMeasurement:
    """Measure every labelled leaf of an organized scan.

    labels : (H, W) int, 0 = background, one value per leaf (same size as ``cloud``).
    camera_center_mm : (3,) float, mm, the camera centre in the cloud's frame; None =
        :func:`scan_camera_center` (callers that need it too compute it once and pass it).
    fitters : name -> PlaneFitter; None = the core's ('leafgrow', 'pca'). Each leaf gets its own
        generator ``default_rng([seed, label])``, so results do not depend on leaf order.
    """
    params = params or MeasureParams()
    fitters = dict(fitters) if fitters is not None else core_fitters(params)
    main, length_f, width_f = _resolve(method, fitters)
    labels = np.asarray(labels)
    if labels.shape != (cloud.height, cloud.width):
        raise ValueError(
            f"labels are {labels.shape[1]}x{labels.shape[0]} but the cloud is {cloud.width}x{cloud.height}"
        )
    # the pose, else the origin, else the pixel grid's pinhole centre
    cam = scan_camera_center(cloud) if camera_center_mm is None else np.asarray(camera_center_mm, np.float64)
    leaves = []
    for lab, box in leaf_regions(labels):
        lp = extract_leaf(
            cloud.xyz, labels, lab, box, camera_center=cam, ring_px=params.occlusion_ring_px,
            margin_mm=params.occlusion_margin_mm, flying_mm=params.occlusion_flying_mm,
            soft_end_share=params.soft_end_share, soft_end_mm=params.soft_end_mm, soft_end_zone=params.soft_end_zone,
        )  # fmt: skip
        leaves.append(
            measure_leaf(
                lp.points,
                fitter=main,
                params=params,
                rng=np.random.default_rng([seed, lab]),
                length_fitter=length_f,
                width_fitter=width_f,
                pixels=lp.pixels,
                camera_center=cam,
                label=lab,
                flags=lp.flags,
                refine_plane=method == "leafgrow",
            )  # fmt: skip
        )
    height = NAN
    if params.plant_height:
        from service.core.height import plant_height

        # without any leaf mask (a depth-only scan) the plant is what stands above the support plane
        leaf_mask = labels > 0
        height = plant_height(
            cloud, leaf_mask if leaf_mask.any() else None, rng=np.random.default_rng([seed, 1 << 30])
        )
    record = {**params.to_dict(), "method": method, "seed": int(seed), "fitters": sorted(fitters)}
    return ScanMeasurement(
        leaves=tuple(leaves),
        plant_height_mm=float(height),
        method=method,
        version=PIPELINE_VERSION,
        params=record,
    )
