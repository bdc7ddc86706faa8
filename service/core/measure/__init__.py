"""Per-leaf and per-scan measurement: mask -> 3D points -> clean -> plane -> project -> sizes.

One leaf (``measure_leaf``), after Xing et al. ("Look how they have grown"):

1. Points of the mask, NaN (missing) pixels dropped; on organized scans the mask border is eroded by
   ``erosion_px`` for the plane fit and the cleaning (border pixels carry mixed depths and mask errors).
2. Cleaning (``cleaning``): depth-jump graph on the pixel grid (kNN statistics + radius graph for
   unorganized points); the main connected part is kept.
3. Plane: the method's ``PlaneFitter`` on at most ``max_fit_points`` cleaned points, its normal towards
   the camera. Method "leafgrow" on organized scans projects instead on the leaf's natural reference
   plane, perpendicular to the area-weighted mean surface normal (the fitter is then only its fallback):
   for a narrow leaf bent more than it is wide (maize) a least-squares plane turns into the bending plane
   and swaps depth into width; the mean-normal plane does not.
4. Along-ray denoising (organized): a local linear range fit in a ``denoise_window`` window moves each
   point along its camera ray. Eroded border pixels whose range agrees with the interior's wider fit are
   put back (``ring_grow_iterations`` passes, so thin tips grow back); flying pixels are not.
5. Filling (organized): the mask decides the outline. Every mask pixel whose depth is missing or was
   rejected counts for the areas and extents at the local fit's range, where that fit rests on enough kept
   pixels (``fill_min_support``); beyond its reach, where its camera ray meets the leaf's quadric surface
   (``fill.surface_range``), else a quadratic of the range in pixel coordinates (``fill.quadratic_range``).
6. Sizes (``sizes``, ``leaf_size``): length / width = extents along / across the projection's main axis
   (organized: each end from its ``end_pixels`` outermost pixels plus the expected sub-pixel gap to the
   outline; unorganized: + half a point spacing), surface length along the midrib (never below the
   length), areas from pixel footprints with slopes averaged over ``gradient_window`` pixels.

Quality: ``inlier_ratio`` = share of the cleaned points within ``threshold_mm`` of the final plane,
``rms_mm`` their RMS distance to it; flags in ``types.LEAF_FLAGS``. ``length_sigma_mm`` /
``width_sigma_mm``: 1 sigma of the extent, sqrt(2 x per-end variance), each end combining pixel
quantization (step / sqrt(12), step = one pixel's in-plane size along the axis there), outline placement
(``mask_sigma_px`` x step) and the residual depth noise moved into the plane (sigma_range x
sqrt(8 / (w (w + 1))) x sin(view angle); unorganized: the plane rms). It does not cover occlusion,
truncation or an end placed by the fill ('end_filled'). Degenerate input gives NaNs with
'too_few_points' or 'fit_failed', never an exception.

Modules: ``params`` (settings, the core's fitters), ``leaf`` (the sequence, plane fits, unorganized
branch), ``grid`` (the organized stages 1, 4, 5 and the footprints), ``fill`` (the leaf's overall shape
where the local fit does not reach), ``sizes`` (extents, ends, uncertainties), ``scan`` (``measure_scan``).
"""

from .leaf import measure_leaf
from .params import MeasureParams, core_fitters
from .scan import _resolve, measure_scan

__all__ = ["MeasureParams", "_resolve", "core_fitters", "measure_leaf", "measure_scan"]
