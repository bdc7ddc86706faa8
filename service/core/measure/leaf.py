"""``measure_leaf``: one leaf's points -> cleaned points -> planes -> (organized: denoised, filled,
footprints; unorganized: the cleaned points) -> sizes. The organized stages are in :mod:`.grid`, the
sizes in :mod:`.sizes`; this module has the sequence, the plane fits and the unorganized branch."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from service.core import cleaning, leaf_size
from service.core.plane import PlaneFit, PlaneFitter, degenerate_points
from service.core.types import LeafMeasurement

from .grid import denoise_along_rays, fill_missing, footprint_areas, footprints, natural_plane, points_of_mask
from .params import MeasureParams
from .sizes import Surface, extents_and_sigmas, usable_spacing

NAN = float("nan")


def nan_leaf(label: int, n: int, flags: Sequence[str], centroid: np.ndarray | None = None) -> LeafMeasurement:
    """The failure value: a LeafMeasurement of NaNs with ``flags`` (``n`` points, ``centroid`` (3,) mm
    where known)."""
    c = tuple(float(x) for x in centroid) if centroid is not None else (NAN, NAN, NAN)
    return LeafMeasurement(
        label=int(label), length_mm=NAN, width_mm=NAN, surface_length_mm=NAN, area_mm2=NAN,
        projected_area_mm2=NAN, centroid_mm=c, normal=(NAN, NAN, NAN),  # type: ignore[arg-type]
        n_points=int(n), inlier_ratio=NAN, rms_mm=NAN, length_sigma_mm=NAN, width_sigma_mm=NAN,
        flags=tuple(dict.fromkeys(flags)),
    )  # fmt: skip


class PlaneFits:
    """Planes fitted to a leaf's cleaned ``points`` (N, 3) mm, at most ``params.max_fit_points`` of them
    (a random subset from ``rng``, drawn on the first fit: the natural plane needs none), each normal
    oriented towards the camera ``cam`` (3,) mm (as seen from ``centre`` (3,) mm)."""

    def __init__(
        self,
        points: np.ndarray,
        centre: np.ndarray,
        cam: np.ndarray,
        params: MeasureParams,
        rng: np.random.Generator,
    ) -> None:
        self._points, self._centre, self._cam, self._params, self._rng = points, centre, cam, params, rng
        self._subset: np.ndarray | None = None

    def fit(self, fitter: PlaneFitter) -> PlaneFit | None:
        """``fitter``'s plane, oriented; None where it fails or gives a non-finite normal."""
        p = self._params
        if self._subset is None:
            n = self._points.shape[0]
            big = n > p.max_fit_points
            self._subset = (
                self._points[self._rng.choice(n, size=p.max_fit_points, replace=False)]
                if big
                else self._points
            )
        res = fitter(self._subset, threshold_mm=p.threshold_mm, rng=self._rng)
        if not res or not isinstance(res, PlaneFit) or not np.isfinite(res.normal).all():
            return None
        if res.normal @ (self._cam - self._centre) < 0:
            return PlaneFit(
                -res.normal, -res.offset_mm, res.inliers, res.rms_mm, res.n_iterations, res.method
            )
        return res


@dataclass(frozen=True)
class Planes:
    """A leaf's fitted planes: ``main`` for the width, area and normal (None: not fitted, the natural
    reference plane comes first), ``length`` / ``width`` for the length and the width where other
    fitters give them (method "paper"), else None."""

    main: PlaneFit | None
    length: PlaneFit | None
    width: PlaneFit | None


def fit_planes(
    fits: PlaneFits,
    fitter: PlaneFitter,
    length_fitter: PlaneFitter | None,
    width_fitter: PlaneFitter | None,
    *,
    skip_main: bool,
) -> Planes | None:
    """The main plane (unless ``skip_main``), then the length's and the width's where their fitters are
    given; None when any of them fails."""
    planes: dict[str, PlaneFit] = {}
    for key, f in (("main", fitter), ("length", length_fitter), ("width", width_fitter)):
        if f is None or (key == "main" and skip_main):
            continue
        fit_k = fits.fit(f)
        if fit_k is None:
            return None
        planes[key] = fit_k
    return Planes(planes.get("main"), planes.get("length"), planes.get("width"))


def clean_points(points: np.ndarray, params: MeasureParams) -> np.ndarray:
    """Unorganized cleaning of finite ``points`` (N, 3) mm: kNN statistical outliers out, the main part of
    the radius graph kept (``cleaning.clean_points``); returns the kept points (M, 3) mm."""
    keep = cleaning.clean_points(
        points, k=params.outlier_k, std_ratio=params.outlier_std_ratio,
        radius_factor=params.cluster_radius_factor, min_fraction=params.min_component_fraction,
    )  # fmt: skip
    return points[keep]


def unorganized_surface(points: np.ndarray, cam: np.ndarray, main: PlaneFit) -> tuple[Surface, float, float]:
    """The unorganized branch: the cleaned ``points`` (N, 3) mm as they are, their median nearest-neighbour
    spacing, rays from the camera ``cam`` (3,) mm and ``main``'s rms as the end noise; with (area,
    projected area) mm² of their Delaunay triangulation on ``main``, the heights smoothed first (the noise
    normal to the plane removed)."""
    centroid = points.mean(axis=0)
    d1, _ = cKDTree(points).query(points, k=2)
    spacing = usable_spacing(float(np.median(d1[:, 1])))
    rays = points - cam
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    uv, h_pl, _ = leaf_size.project_on_plane(points, main.normal, main.offset_mm)
    hs = leaf_size.smooth_heights(uv, h_pl)
    lifted = points + (hs - h_pl)[:, None] * main.normal
    area, proj_area = leaf_size.delaunay_area(uv, lifted, spacing=spacing)
    surface = Surface(
        points=points,
        centroid=centroid,
        spacing=spacing,
        rays=rays,
        noise_end_mm=main.rms_mm,
        mask_sigma_px=0.0,
    )
    return surface, area, proj_area


def measure_leaf(
    points: np.ndarray,
    *,
    fitter: PlaneFitter,
    params: MeasureParams,
    rng: np.random.Generator,
    length_fitter: PlaneFitter | None = None,
    width_fitter: PlaneFitter | None = None,
    pixels: np.ndarray | None = None,
    camera_center: np.ndarray | None = None,
    label: int = 0,
    flags: Sequence[str] = (),
    refine_plane: bool = False,
) -> LeafMeasurement:
    """Measure one leaf.

    points : (N, 3) float, mm, may contain NaN rows (missing pixels).
    pixels : (N, 2) int (row, col) image coordinates of the points, for organized scans (enables border
        erosion, grid cleaning, along-ray denoising and pixel-footprint areas); None for unorganized.
    camera_center : (3,) mm, the camera centre in the cloud's frame (default: the origin).
    fitter gives the plane for width/area/normal; ``length_fitter`` / ``width_fitter`` optionally give
    other planes for the length and the width (method "paper").
    refine_plane : organized scans only: replace the main plane's normal by the leaf's area-weighted mean
        surface normal (the natural reference plane, method leafgrow; see the package docstring).
    """
    flags = list(flags)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cam = np.zeros(3) if camera_center is None else np.asarray(camera_center, dtype=np.float64)
    finite = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])
    n_valid = int(finite.sum())
    min_pts = max(3, int(params.min_points))
    if n_valid < min_pts:
        return nan_leaf(label, n_valid, [*flags, "too_few_points"])
    leaf = None
    if pixels is not None and len(pixels) == len(pts):
        leaf = points_of_mask(pts, finite, pixels, params, min_points=min_pts)
        core_pts = leaf.points[leaf.keep]
    else:
        core_pts = clean_points(pts[finite], params)
    n_core = int(core_pts.shape[0])
    if n_core < min_pts:
        return nan_leaf(label, n_core, [*flags, "too_few_points"])
    centre = np.ones(n_core) @ core_pts / n_core  # BLAS sums (faster than mean(axis=0))
    # the natural plane (organized, one plane) does not depend on the fitted one: the fitter runs only as
    # its fallback (mean normal undefined); the points must still span a plane, as the fitter requires
    skip_main = leaf is not None and refine_plane and length_fitter is None and width_fitter is None
    if skip_main and degenerate_points(core_pts):
        return nan_leaf(label, n_core, [*flags, "fit_failed"], centroid=centre)
    fits = PlaneFits(core_pts, centre, cam, params, rng)
    planes = fit_planes(fits, fitter, length_fitter, width_fitter, skip_main=skip_main)
    if planes is None:
        return nan_leaf(label, n_core, [*flags, "fit_failed"], centroid=centre)
    if leaf is not None:
        ranges = denoise_along_rays(leaf, cam, params)
        filled = fill_missing(leaf, ranges, params)
        if filled.depth_filled:
            flags.append("depth_filled")
        surface = footprints(leaf, ranges, filled, cam, params)
        main = natural_plane(surface, cam, planes.main) if refine_plane else planes.main
        if main is None:
            main = fits.fit(fitter)
            if main is None:
                return nan_leaf(label, n_core, [*flags, "fit_failed"], centroid=centre)
        area, proj_area = footprint_areas(surface, main.normal)
    else:
        main = planes.main
        assert main is not None  # fitted above: the natural plane is for organized scans only
        surface, area, proj_area = unorganized_surface(core_pts, cam, main)
    dist = core_pts @ main.normal + main.offset_mm
    inlier_ratio = float(np.mean(np.abs(dist) <= params.threshold_mm))
    if inlier_ratio < params.low_inlier_ratio:
        flags.append("low_inliers")
    sizes = extents_and_sigmas(surface, main, params, length_plane=planes.length, width_plane=planes.width)
    if sizes.end_filled:
        flags.append("end_filled")
    return LeafMeasurement(
        label=int(label),
        length_mm=sizes.length_mm,
        width_mm=sizes.width_mm,
        surface_length_mm=sizes.surface_length_mm,
        area_mm2=float(area),
        projected_area_mm2=float(proj_area),
        centroid_mm=tuple(float(x) for x in surface.centroid),  # type: ignore[arg-type]
        normal=tuple(float(x) for x in main.normal),  # type: ignore[arg-type]
        n_points=n_core,
        inlier_ratio=inlier_ratio,
        rms_mm=float(np.sqrt(np.mean(dist**2))),
        length_sigma_mm=sizes.length_sigma_mm,
        width_sigma_mm=sizes.width_sigma_mm,
        flags=tuple(dict.fromkeys(flags)),
        axis=sizes.axis,
    )
