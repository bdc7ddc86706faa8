"""Classical leaf instance segmentation: colour + organized 3D cloud, no learned weights.

Pipeline (on a downscaled working image; masks upsampled and refined at full resolution):

1. vegetation: excess green ``2g - r - b`` on chromaticity plus an HSV hue/saturation/value gate;
2. stems and petioles: an opening with a disk of about the stem width (exact, via two Euclidean
   distance transforms) removes thin structures; the leaves' edges and short tips come back by a
   conditional dilation;
3. 3D boundaries (with the organized cloud): depth jumps and smoothed-normal jumps between neighbours
   cut the vegetation mask, which separates overlapping leaves at different heights; a pixel without a
   point is a boundary when the valid points around it lie on two surfaces (the seam a depth camera
   leaves between a stem and the leaf behind it); a jump to a flying pixel on a thin region's outline
   is none, so a young leaflet is not eaten away by its own outline;
4. touching leaves at the same height: marker watershed on the distance transform, basins joined
   unless the neck between them is narrow for the smaller one, or shallower but between two surfaces
   (different planes or brightness along the boundary: a leaflet lying across another); boundary and
   edge pixels then go to the nearest region;
5. per region: an opening scaled to its own half-width strips attached stem stubs; its thin ends come
   back up to a distance, its free pointed tip in full, and the root of its stalk is cut
   (:func:`_with_free_tips`); stem pieces are rejected by their 3D shape (narrow and elongated) or,
   without a cloud, by 2D width and elongation; branched pieces by compactness; small regions are kept
   only as young leaflets (standing alone, compact, wider than a petiole; :func:`_lone_leaflet`);
   small rejected pieces on a kept region's surface rejoin it; what sticks out of a kept region's leaf
   surface (a quadratic height field) is cut off;
6. full resolution: masks upsampled and cut to the full-resolution vegetation; connected pieces whose
   points lie far from the instance (another surface at its boundary) go;
   :func:`service.core.detection.postprocess.postprocess` last.

The pixel pitch (mm per working pixel) comes from the camera when the cloud carries one (median
camera-frame depth x factor / fx), else from 3D distances between pixels 6 apart.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
from scipy import ndimage as ndi
from skimage.morphology import h_maxima
from skimage.segmentation import expand_labels, watershed

from service.core.detection.base import LEAF_LABEL, Detections, masks_to_boxes
from service.core.detection.postprocess import postprocess
from service.core.types import CameraModel, ScanCloud

CLASSICAL_VERSION = "1.12.0"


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
    stem_width_mm: float = 4.4  # structures thinner than this (petioles ~3.8 mm) are removed (with a cloud)
    stem_width_px: float = 6.0  # the same without a cloud, in working pixels
    depth_jump_mm: float = 4.0  # neighbouring 3D points farther apart than max(this, ratio * pitch) ...
    depth_jump_ratio: float = 5.0  # ... are on different surfaces
    normal_jump_deg: float = 35.0  # smoothed normals differing more than this between neighbours: a fold/edge
    normal_smooth_px: float = 1.5  # Gaussian sigma for the cloud before normals
    use_normals: bool = True
    nan_edge_px: int = 1  # a pixel without a point is a 3D boundary when the valid points this many
    nan_edge_ratio: float = 2.0  # pixels around it differ by more than this x that x the jump threshold
    nan_edge_min_depth_px: float = 2.0  # ... and it lies this deep inside the vegetation mask
    # a depth jump to a pixel this close to the vegetation's outline (a flying pixel) is no boundary where
    # the vegetation is at most outline_jump_thin_px thick (its half-width, px: a young leaflet); 0: off
    outline_jump_px: float = 1.0
    outline_jump_thin_px: float = 3.5
    edge_min_px: int = 6  # 3D boundary pieces (8-connected) smaller than this are noise, not boundaries
    split_ratio: float = 0.3  # two basins are two leaves if their neck is < (1 - this) x the smaller's peak
    split_min_px: float = 2.0  # ... and >= this many pixels
    crease_neck_ratio: float = 0.95  # a neck < this x the smaller peak also splits two surfaces ...
    crease_min_peak_px: float = 5.5  # ... both at least this thick (working pixels) ...
    crease_angle_deg: float = 20.0  # ... whose best planes differ by this angle ...
    crease_gray_ratio: float = 0.12  # ... or whose mean brightness differs by this share ...
    crease_band_px: float = 3.0  # ... in bands this wide along their common boundary
    # two basins both this thick (working pixels) split at a neck < crease_big_neck_ratio x the smaller
    # peak when their bands' planes differ by crease_big_angle_deg (two big leaflets meeting at a clear
    # neck; the necks inside one leaf are shallower)
    crease_big_peak_px: float = 8.0
    crease_big_neck_ratio: float = 0.85
    crease_big_angle_deg: float = 10.0
    min_area_px: int = 80  # minimum instance area at the working resolution ...
    min_isolated_area_px: int = 20  # ... down to this for a region standing alone (a young leaflet) ...
    isolated_max_contact: float = 0.3  # ... with at most this share of its outer ring on other regions
    small_max_stalks: int = 1  # ... and hanging from at most this many thin attachments
    small_max_elongation: float = 2.5  # ... and not more elongated than this (2D major / minor axis)
    leaflet_max_area_px: int = 200  # regions smaller than this standing alone (contact as above) ...
    leaflet_max_elongation: float = 3.3  # ... are young leaflets when compact in 2D ...
    leaflet_min_width_mm: float = 3.8  # ... wider than a petiole (2D minor extent x pitch) ...
    leaflet_max_elongation_3d: float = 3.5  # ... not elongated in 3D (a petiole piece is) ...
    leaflet_min_fill: float = 0.75  # ... and filling their inertia ellipse (whatever their stalk count)
    # a region smaller than leaflet_max_area_px that touches other regions on at most lone_max_contact
    # of its outer ring and hangs from at most lone_max_stalks thin attachments is a young leaflet when it
    # is at most lone_max_elongation x as long as wide in 2D, at least lone_min_width_mm across and fills
    # lone_min_fill of its inertia ellipse, whatever its 3D shape (a few noisy depth rows) and its stem
    # core (a stem piece standing that alone is longer or narrower); lone_max_contact 0: off
    lone_max_contact: float = 0.1
    lone_max_stalks: int = 1
    lone_max_elongation: float = 4.0
    lone_min_width_mm: float = 2.5
    lone_min_fill: float = 0.85
    max_elongation: float = 5.0  # without a cloud: major/minor axis ratio above which a region is a stem
    stem_max_width_mm: float = 12.0  # with a cloud: a region narrower than this in 3D ...
    stem_min_elongation: float = 2.5  # ... and more elongated than this is a stem piece
    stem_band_elongation: float = (
        5.0  # a 2D band narrower than stem_max_width_mm and longer than this x its width
    )
    # ... but a region whose widest inscribed disk is this wide (mm) and that is at most this elongated in
    # 2D is a leaf, whatever its 3D shape (a young or tilted leaflet whose few depth rows look narrow and
    # long in 3D); wider than the simulator's thickest stems and petioles (8.4 mm)
    leaf_min_disk_mm: float = 9.0
    leaf_disk_max_elongation: float = 3.0
    # ... and a narrow 2D band is a lanceolate leaf tilted about its long axis (foreshortened across in
    # the image) when in 3D it is at most this elongated, at most this wide (flying pixels inflate a
    # stem's 3D width much more) and it tapers: its two end tenths hold at most this share of its widest
    # tenth's pixels (a stem piece keeps its width to its cut ends)
    band_leaf_max_elongation_3d: float = 3.5
    band_leaf_max_width_mm: float = 20.0
    band_leaf_max_taper: float = 0.5
    min_fill: float = 0.6  # area / area of the inertia ellipse: leaves are compact, stem junctions are not
    strip_ratio: float = 0.35  # per-region opening radius (x its half-width) that cuts attached stems
    edge_assign_px: float = 5.0  # boundary/edge pixels up to this far from an instance join it
    tip_max_mm: float = 8.0  # thin pieces reaching at most this far beyond the leaf body are tips (kept)
    tip_max_px: float = 8.0  # the same without a cloud, working pixels
    tip_restore_ratio: float = (
        0.5  # pixels up to (1 + this) x that radius beyond the opened leaf are kept (tips)
    )
    # a thin end beyond that distance comes back whole when it is the leaf's tip: it ends free (touches
    # no vegetation outside the region) at the end of the region's long axis away from its stalk (a long
    # pointed tip; a stem segment that ends free lies along a side or at the stalk's end) ...
    free_tips: bool = True
    tip_min_px: int = 4  # ... has at least this many pixels ...
    tip_max_share: float = 0.25  # ... and at most this share of the region's ...
    tip_end_ratio: float = 0.5  # ... its centroid beyond this share of the half-length from the centre ...
    tip_axis_ratio: float = 0.35  # ... within this share of the half-width of the long axis ...
    tip_max_reach: float = 1.0  # ... and reaches at most this share of the half-length beyond the core
    # what the restoration took in beyond the leaf's outline and touches the stalk (its root) is cut
    stub_cut: bool = True
    min_core_fraction: float = 0.6  # >= this share of a leaf's pixels survive the stem-removing opening
    surface_out_mm: float = 4.5  # with a cloud: region pixels this far off the leaf's surface are cut
    surface_out_rms: float = 4.0  # ... or this many times the fit's RMS if larger
    surface_trim_pct: tuple[float, ...] = (80.0, 80.0, 80.0)  # the fit's successive inlier percentiles
    far_chunk_ratio: float = 3.0  # with a cloud: pieces of a mask farther than this x its median ...
    far_chunk_min_mm: float = 40.0  # ... (and this) from its median point ...
    far_chunk_min_px: int = 20  # ... of at least this many full-resolution pixels are cut
    rejoin_max_area_px: int = 80  # with a cloud: a rejected piece smaller than this (working px) ...
    rejoin_min_area_px: int = 3  # ... and at least this large ...
    rejoin_max_elongation: float = 3.5  # ... not a stem segment (2D major / minor axis) ...
    rejoin_plane_mm: float = 1.5  # ... whose points lie this close (median) to the plane of the kept
    rejoin_band_px: float = 4.0  # ... region's band this wide along their common boundary joins it
    nms_iou: float = 0.5
    max_detections: int = 200

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_overrides(cls, overrides: Mapping[str, Any]) -> ClassicalParams:
        """The defaults with ``overrides`` (parameter name -> value, e.g. parsed JSON) applied.

        Raises ValueError naming the parameter for an unknown name or a value of the wrong kind: a
        flag takes true/false, a count an integer, a measure any finite number, a tuple a list of
        finite numbers.
        """
        defaults = cls()
        known = {f.name for f in fields(cls)}
        values: dict[str, Any] = {}
        for name, value in overrides.items():
            if name not in known:
                raise ValueError(f"unknown classical detector parameter {name!r}")
            default = getattr(defaults, name)
            if isinstance(default, bool):
                ok = isinstance(value, bool)
                kind = "true or false"
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool)
                kind = "an integer"
            elif isinstance(default, float):
                ok = _finite_number(value)
                value = float(value) if ok else value
                kind = "a number"
            else:  # a tuple of numbers
                ok = isinstance(value, list | tuple) and len(value) > 0 and all(map(_finite_number, value))
                value = tuple(float(v) for v in value) if ok else value
                kind = "a list of numbers"
            if not ok:
                raise ValueError(f"classical detector parameter {name!r} must be {kind}, got {value!r}")
            values[name] = value
        return replace(defaults, **values)


def _finite_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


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
    x = np.asarray(image[:h, :w], dtype=np.uint16 if image.dtype == np.uint8 else np.float32)
    s = x.reshape(h // f, f, w // f, f, -1).sum(axis=3, dtype=np.uint32 if x.dtype == np.uint16 else None)
    return s.sum(axis=1).astype(np.float32) / float(f * f)


def _opening(mask: np.ndarray, radius: float, depth: np.ndarray | None = None) -> np.ndarray:
    """Binary opening with a Euclidean disk of ``radius`` pixels (via two distance transforms; ``depth``:
    the mask's own, ``ndi.distance_transform_edt(mask)``, when the caller has it)."""
    if radius <= 0:
        return mask.copy()
    eroded = (ndi.distance_transform_edt(mask) if depth is None else depth) > radius
    if not eroded.any():
        return eroded
    return ndi.distance_transform_edt(~eroded) <= radius


def _smooth_cloud(xyz: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Normalized-convolution Gaussian smoothing of an organized cloud over ``weight`` > 0 pixels (NaN-
    and mask-aware, so neighbouring surfaces and flying pixels outside the weight do not bleed in).
    Pixels with too little support are NaN."""
    w = weight.astype(np.float32)
    filled = np.where(w[..., None] > 0, np.nan_to_num(xyz), 0.0).astype(np.float32)
    wsum = ndi.gaussian_filter(w, sigma)
    sm = np.stack([ndi.gaussian_filter(filled[..., k], sigma) for k in range(3)], axis=-1)
    sm /= np.maximum(wsum, 1e-6)[..., None]
    sm[~((w > 0) & (wsum > 0.3))] = np.nan
    return sm


def _surface_edges(
    xyz: np.ndarray, mask: np.ndarray, params: ClassicalParams, depth: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Pixels on a 3D boundary (depth jump or normal angle jump) inside ``mask``, and the cloud smoothed
    within each surface (NaN off the mask; None when there are too few points).

    xyz : (h, w, 3) float, mm, NaN where invalid; depth : ``ndi.distance_transform_edt(mask)`` when the
    caller has it (computed here otherwise).
    """
    valid = np.isfinite(xyz).all(axis=2)
    dxv = np.linalg.norm(xyz[:, 1:] - xyz[:, :-1], axis=2)  # (h, w-1)
    dyv = np.linalg.norm(xyz[1:] - xyz[:-1], axis=2)  # (h-1, w)
    sel_x = mask[:, 1:] & mask[:, :-1] & np.isfinite(dxv)
    sel_y = mask[1:] & mask[:-1] & np.isfinite(dyv)
    both = np.concatenate([dxv[sel_x], dyv[sel_y]])
    if both.size < 10:
        return np.zeros(mask.shape, bool), None
    if depth is None:
        depth = ndi.distance_transform_edt(mask)
    pitch = float(np.median(both))
    thr = max(params.depth_jump_mm, params.depth_jump_ratio * pitch)
    jx = (np.where(np.isfinite(dxv), dxv, 0.0) > thr) & mask[:, 1:] & mask[:, :-1]
    jy = (np.where(np.isfinite(dyv), dyv, 0.0) > thr) & mask[1:] & mask[:-1]
    edges = _pair_marks(mask.shape, jx, jy)
    uncut = np.zeros(mask.shape, bool)
    if params.outline_jump_px > 0:
        # where the vegetation is thin (a young leaflet a few pixels across), a jump to a pixel on the
        # mask's outline is most often a flying pixel (its depth mixed with the background's) and cuts
        # nothing off; the cut and its dilation would eat the leaflet away (a wide leaf gets its cut
        # border back from its neighbours). Such pixels stay out of the smoothing but are no boundary
        inner = (depth > params.outline_jump_px) | (
            ndi.maximum_filter(depth, size=9) > params.outline_jump_thin_px
        )
        cut = _pair_marks(mask.shape, jx & inner[:, 1:] & inner[:, :-1], jy & inner[1:] & inner[:-1])
        uncut = edges & ~cut
    if params.nan_edge_px > 0:
        # pixels without a point between two surfaces (a stem in front of a leaf, seen through a seam
        # of missing points) join them without a jump: they are a boundary when the valid points
        # around them lie farther apart than the jump threshold scaled to the window
        inval = mask & ~valid
        if inval.any():
            size = 2 * params.nan_edge_px + 1
            has_pt = valid & mask
            spread = np.zeros(mask.shape, np.float32)
            for c in range(3):
                v = xyz[..., c]
                hi = ndi.maximum_filter(np.where(has_pt, v, -np.inf), size=size)
                lo = ndi.minimum_filter(np.where(has_pt, v, np.inf), size=size)
                spread = np.maximum(spread, np.where(np.isfinite(hi) & np.isfinite(lo), hi - lo, 0.0))
            seam = inval & (spread > params.nan_edge_ratio * params.nan_edge_px * thr)
            if params.nan_edge_min_depth_px > 0:
                # only inside vegetation wide at this resolution (a leaf behind a stem), not where
                # stems and petioles a few pixels wide meet: a junction cut off its stalks by such
                # seams would pass for a young leaflet
                seam &= depth >= params.nan_edge_min_depth_px
            edges |= seam
    sm = _smooth_cloud(xyz, valid & mask & ~edges, params.normal_smooth_px)
    if params.use_normals:
        gx = np.full_like(sm, np.nan)
        gy = np.full_like(sm, np.nan)
        gx[:, 1:-1] = sm[:, 2:] - sm[:, :-2]
        gy[1:-1] = sm[2:] - sm[:-2]
        n = np.cross(gx, gy)
        n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-9)
        good: np.ndarray = np.asarray(np.isfinite(n).all(axis=2))
        n = np.nan_to_num(n)
        cos_t = np.cos(np.deg2rad(params.normal_jump_deg))
        step = 2
        cx = np.abs(np.sum(n[:, step:] * n[:, :-step], axis=2)) < cos_t
        cy = np.abs(np.sum(n[step:] * n[:-step], axis=2)) < cos_t
        cx &= good[:, step:] & good[:, :-step]
        cy &= good[step:] & good[:-step]
        edges[:, step // 2 : -step // 2 or None] |= cx  # mark the pixel between the two compared ones
        edges[step // 2 : -step // 2 or None] |= cy
    edges &= mask & ~uncut
    if params.edge_min_px > 1 and edges.any():
        # isolated speckles (a noisy or flying pixel jumps against all its neighbours) are not
        # boundaries: they would punch holes into leaves and split them in the watershed
        el, ne = ndi.label(edges, structure=np.ones((3, 3)))
        big = np.bincount(el.ravel()) >= params.edge_min_px
        big[0] = False
        edges = big[el]
    return edges, sm


def _pair_marks(shape: tuple[int, ...], jx: np.ndarray, jy: np.ndarray) -> np.ndarray:
    """Both pixels of each marked horizontal (``jx``, (h, w-1)) and vertical (``jy``, (h-1, w)) pair."""
    out = np.zeros(shape[:2], bool)
    out[:, 1:] |= jx
    out[:, :-1] |= jx
    out[1:] |= jy
    out[:-1] |= jy
    return out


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


def _split_touching(
    core: np.ndarray,
    params: ClassicalParams,
    xyz: np.ndarray | None = None,
    gray: np.ndarray | None = None,
) -> np.ndarray:
    """Label image of ``core``: touching leaves split at the necks of the distance transform.

    A watershed of the distance transform from its maxima (dynamic >= 1 px) over-segments; neighbouring
    basins are then joined, highest saddle first, unless the neck between them is narrow for the smaller
    of the two: saddle < (1 - ``split_ratio``) x its peak and peak - saddle >= ``split_min_px``. The test
    is relative to each leaf's own width, so a small leaflet touching a big leaf is split off too.
    A shallower neck (saddle < ``crease_neck_ratio`` x the smaller peak, both at least
    ``crease_min_peak_px`` thick) also splits when the two sides are two surfaces: their best planes
    (smoothed cloud ``xyz`` (h, w, 3) mm, NaN where unknown) differ by ``crease_angle_deg`` or more, or
    their mean brightness (``gray`` (h, w)) by ``crease_gray_ratio`` of the brighter one: a leaflet lying
    across another at a different angle, which a single leaf's midrib fold (10-15 degrees) is not.
    Two basins both at least ``crease_big_peak_px`` thick also split at a neck below
    ``crease_big_neck_ratio`` x the smaller peak when their bands' planes differ by
    ``crease_big_angle_deg``: two big leaflets meeting at a clear neck.
    """
    dt = ndi.distance_transform_edt(core).astype(np.float64)
    if not core.any():
        return np.zeros(core.shape, np.int32)
    mx = h_maxima(dt, 1.0).astype(bool) & core
    markers, nm = ndi.label(mx, structure=np.ones((3, 3)))
    # components without a marker (plateaus thinner than the dynamic) get one at their maximum
    comp, nc = ndi.label(core)
    has = np.zeros(nc + 1, bool)
    has[comp[mx]] = True
    if not has[1:].all():
        for k in np.nonzero(~has[1:])[0] + 1:
            nm += 1
            markers[comp == k] = nm
    ws = watershed(-dt, markers, mask=core).astype(np.int32)
    if nm < 2:
        return ws
    peak = np.zeros(nm + 1)
    np.maximum.at(peak, ws.ravel(), dt.ravel())
    # saddle between two basins: the highest min(dt) over their 4-neighbour pixel pairs
    a = np.concatenate([ws[:, 1:].ravel(), ws[1:].ravel()])
    b = np.concatenate([ws[:, :-1].ravel(), ws[:-1].ravel()])
    d = np.minimum(
        np.concatenate([dt[:, 1:].ravel(), dt[1:].ravel()]),
        np.concatenate([dt[:, :-1].ravel(), dt[:-1].ravel()]),
    )
    sel = (a != b) & (a > 0) & (b > 0)
    lo, hi, d = np.minimum(a[sel], b[sel]), np.maximum(a[sel], b[sel]), d[sel]
    if not sel.any():
        return ws  # no two basins touch
    key = lo.astype(np.int64) * (nm + 1) + hi
    order = np.lexsort((-d, key))
    key, d = key[order], d[order]
    first = np.r_[True, key[1:] != key[:-1]]
    key, saddle = key[first], d[first]
    parent = np.arange(nm + 1)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    gpeak = peak.copy()
    keep_ratio = 1.0 - params.split_ratio
    use_crease = params.crease_neck_ratio > keep_ratio and (xyz is not None or gray is not None)
    basin_sl = ndi.find_objects(ws) if use_crease else []
    cos_crease = np.cos(np.deg2rad(params.crease_angle_deg))
    cos_big = np.cos(np.deg2rad(params.crease_big_angle_deg))

    def surfaces(i: int, k: int) -> tuple[float, float]:
        """(|cosine| of the angle between the best planes; brightness difference as a share of the
        brighter) of the bands (``crease_band_px`` wide) of basins i and k along their common boundary; NaN
        where unknown. Local, so a leaf that bends or shades gradually along its length is not split."""
        cos_ik, gray_diff = float("nan"), float("nan")
        si, sk = basin_sl[i - 1], basin_sl[k - 1]
        if si is None or sk is None:
            return cos_ik, gray_diff
        b = params.crease_band_px
        sl = (
            slice(max(min(si[0].start, sk[0].start) - 1, 0), max(si[0].stop, sk[0].stop) + 1),
            slice(max(min(si[1].start, sk[1].start) - 1, 0), max(si[1].stop, sk[1].stop) + 1),
        )
        sub = ws[sl]
        mi, mk = sub == i, sub == k
        bi = mi & (ndi.distance_transform_edt(~mk) <= b)
        bk = mk & (ndi.distance_transform_edt(~mi) <= b)
        if xyz is not None:
            pi, pk = xyz[sl][bi], xyz[sl][bk]
            pi, pk = pi[np.isfinite(pi).all(axis=1)], pk[np.isfinite(pk).all(axis=1)]
            if len(pi) >= 10 and len(pk) >= 10:
                ni, nk = _pca_normal(pi)[1], _pca_normal(pk)[1]
                cos_ik = abs(float(ni @ nk))
        if gray is not None and bi.any() and bk.any():
            gi, gk = float(gray[sl][bi].mean()), float(gray[sl][bk].mean())
            gray_diff = abs(gi - gk) / max(gi, gk, 1e-6)
        return cos_ik, gray_diff

    for j in np.argsort(-saddle, kind="stable"):
        ra, rb = root(int(key[j] // (nm + 1))), root(int(key[j] % (nm + 1)))
        if ra == rb:
            continue
        small = min(gpeak[ra], gpeak[rb])
        sd = float(saddle[j])
        if sd < keep_ratio * small and small - sd >= params.split_min_px:
            continue  # a real neck: two leaves
        if use_crease and small >= params.crease_min_peak_px and sd < params.crease_neck_ratio * small:
            cos_ik, gray_diff = surfaces(int(key[j] // (nm + 1)), int(key[j] % (nm + 1)))
            if cos_ik <= cos_crease or gray_diff >= params.crease_gray_ratio:
                continue  # a shallow neck between two differently oriented or lit surfaces: two leaves
            if (
                small >= params.crease_big_peak_px
                and sd < params.crease_big_neck_ratio * small
                and cos_ik <= cos_big
            ):
                continue  # two big leaves meeting at a clear neck, at a smaller angle
        parent[rb] = ra
        gpeak[ra] = max(gpeak[ra], gpeak[rb])
    roots = np.array([root(i) for i in range(nm + 1)])
    return roots[ws].astype(np.int32)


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
        veg = vegetation_mask(small, p)
        if not veg.any():
            return empty
        veg = ndi.binary_fill_holes(veg) & ~_big_holes(veg, p.hole_area_px)
        veg_depth = ndi.distance_transform_edt(veg)  # shared by the 3D boundaries and the opening
        xyz = None
        smooth: np.ndarray | None = None
        pitch = float("nan")
        edges = np.zeros_like(veg)
        if cloud is not None:
            xyz = np.asarray(
                cloud.xyz[f // 2 : f // 2 + h * f : f, f // 2 : f // 2 + w * f : f], dtype=np.float32
            )
            edges, smooth = _surface_edges(xyz, veg, p, depth=veg_depth)
            pitch = _lateral_pitch(xyz, veg, cloud.camera, f)
        if np.isfinite(pitch) and pitch > 0:
            radius = 0.5 * p.stem_width_mm / pitch
        else:
            radius = 0.5 * p.stem_width_px
        opened = _opening(veg, radius, depth=veg_depth)
        if not opened.any():
            return empty
        dist_open = ndi.distance_transform_edt(~opened)
        leafy = veg & (dist_open <= radius + 1.0)
        # thin pieces cut by the opening that end within a short distance are leaf tips, not stems
        thin_lab, n_thin = ndi.label(veg & ~leafy, structure=np.ones((3, 3)))
        if n_thin:
            tip_px = p.tip_max_mm / pitch if np.isfinite(pitch) and pitch > 0 else p.tip_max_px
            reach = np.asarray(ndi.maximum(dist_open, thin_lab, index=np.arange(1, n_thin + 1)))
            short = np.concatenate([[False], reach <= tip_px + radius + 1.0])
            touches = np.zeros(n_thin + 1, bool)
            touches[np.unique(thin_lab[ndi.binary_dilation(leafy) & (thin_lab > 0)])] = True
            leafy |= (short & touches)[thin_lab]
            # free-standing thin pieces of a leaflet's size: young leaflets narrower than the disk
            sizes = np.bincount(thin_lab.ravel(), minlength=n_thin + 1)
            lone = ~touches & (sizes >= p.min_isolated_area_px) & (sizes < p.min_area_px)
            lone[0] = False
            leafy |= lone[thin_lab]
        core = leafy & ~ndi.binary_dilation(edges)
        lab = _split_touching(core, p, smooth, small.mean(axis=2))
        # give the boundary/edge pixels to the nearest instance, inside the leafy mask only
        lab = np.where(leafy, expand_labels(lab, distance=p.edge_assign_px), 0).astype(np.int32)
        # reject thin/elongated pieces and tiny ones
        lab_all = lab
        lab, keep_ids, scores = _accept_regions(lab, opened, veg, radius, pitch, p, smooth)
        if not keep_ids:
            return empty
        if smooth is not None and p.rejoin_max_area_px > 0:
            lab = _rejoin_fragments(lab_all, lab, keep_ids, smooth, p)
        # upsample to full resolution and refine with the full-resolution vegetation mask
        veg_full = vegetation_mask(image, p)
        masks = _upsample_instances(lab, keep_ids, f, H, W, veg_full)
        if cloud is not None and p.far_chunk_ratio > 0:
            # a piece of another surface taken in at the boundary (where the working cloud had no
            # smoothed points) would stretch the leaf's measured size
            for i, (x0, y0, x1, y1) in enumerate(masks_to_boxes(masks).astype(int)):
                crop, crop_xyz = masks[i, y0:y1, x0:x1], cloud.xyz[y0:y1, x0:x1]
                masks[i, y0:y1, x0:x1] = _without_far_chunks(crop, crop_xyz, p)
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
            min_area_px=int(p.min_isolated_area_px * f * f * 0.5),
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


def _axes_2d(m: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(ascending eigenvalues (2,) of the pixel covariance, px^2; major / minor axis ratio; the major
    axis, a unit (row, col) vector) of the mask ``m`` (2D PCA); the identity (ratio 1, axis along the
    rows) for 2 pixels or fewer."""
    rr, cc = np.nonzero(m)
    cov = np.cov(np.stack([rr, cc]).astype(np.float64)) if rr.size > 2 else np.eye(2)
    ev, vec = np.linalg.eigh(cov)  # ascending
    return ev, float(np.sqrt(ev[1] / max(ev[0], 1e-9))), vec[:, 1]


def _axis_frame(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(centre, long axis, the axis across it (unit (row, col) vectors), half-length, half-width along
    them) of the pixel coordinates ``xy`` (n, 2), n >= 2."""
    centre = xy.mean(axis=0)
    axis = np.linalg.eigh(np.cov((xy - centre).T))[1][:, 1]
    across = np.array([-axis[1], axis[0]])
    half = 0.5 * float(np.ptp((xy - centre) @ axis))
    half_w = 0.5 * float(np.ptp((xy - centre) @ across))
    return centre, axis, across, half, half_w


def _end_taper(m: np.ndarray, axis: np.ndarray) -> float:
    """Pixels in the two end tenths of the mask ``m`` along its 2D principal ``axis`` (``_axes_2d``),
    averaged, over those of its fullest tenth: ~0.2-0.45 for a leaf that narrows to its ends, ~0.55-0.8
    for a stem piece."""
    rr, cc = np.nonzero(m)
    xy = np.stack([rr, cc], axis=1).astype(np.float64)
    t = (xy - xy.mean(axis=0)) @ axis
    span = float(t.max() - t.min()) + 1.0
    counts = np.bincount(np.clip(((t - t.min()) / span * 10).astype(int), 0, 9), minlength=10)
    return float(counts[[0, 9]].mean() / max(int(counts.max()), 1))


def _pca_normal(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (3,), unit normal (3,)) of the least-squares plane of ``points`` (K, 3), K >= 3."""
    c = points.mean(axis=0)
    return c, np.linalg.eigh(np.cov((points - c).T))[1][:, 0]


def _shape_3d(points: np.ndarray) -> tuple[float, float]:
    """(width_mm, elongation) of a 3D point set from a robust PCA: width = 4 sqrt(lambda2) (the extent of
    an elliptic patch), elongation = sqrt(lambda1 / lambda2). NaN, NaN for fewer than 10 points."""
    pts = points[np.isfinite(points).all(axis=1)].astype(np.float64)
    if pts.shape[0] < 10:
        return float("nan"), float("nan")
    med = np.median(pts, axis=0)
    d = np.linalg.norm(pts - med, axis=1)
    pts = pts[d <= np.percentile(d, 95)]  # drop flying pixels / stray points
    ev = np.sort(np.linalg.eigvalsh(np.cov(pts.T)))[::-1]
    return float(4.0 * np.sqrt(max(ev[1], 0.0))), float(np.sqrt(ev[0] / max(ev[1], 1e-9)))


def _accept_regions(
    lab: np.ndarray,
    opened: np.ndarray,
    veg: np.ndarray,
    stem_radius: float,
    pitch: float,
    p: ClassicalParams,
    xyz: np.ndarray | None,
) -> tuple[np.ndarray, list[int], list[float]]:
    """Strip attached stems from each region, reject stem pieces; returns (new labels, kept ids, scores).

    Per region: an opening with a disk of ``strip_ratio`` x its own half-width cuts attached stem and
    petiole stubs (the largest piece is kept, its edges restored); then the region is rejected when it
    is tiny, mostly stubs, or stem-like: in 3D narrower than ``stem_max_width_mm`` and elongated more
    than ``stem_min_elongation`` (with a cloud), or in 2D thinner than the stem / elongated more than
    ``max_elongation`` (without). A region smaller than ``min_area_px`` (down to
    ``min_isolated_area_px``) is kept only as a young leaflet: standing alone (at most
    ``isolated_max_contact`` of its outer ring on other regions), hanging from at most
    ``small_max_stalks`` thin attachments, compact in 2D (its 3D shape would be depth noise).
    """
    out = np.zeros_like(lab)
    ids: list[int] = []
    scores: list[float] = []
    if int(lab.max()) == 0:
        return out, ids, scores
    # specks of a few pixels (the watershed's leftovers at edges) do not stop a leaf's tip from ending free
    speck = np.bincount(lab.ravel()) < p.min_isolated_area_px
    speck[0] = False
    for k, sl0 in enumerate(ndi.find_objects(lab), start=1):
        if sl0 is None:
            continue
        pad = 2
        sl = (
            slice(max(sl0[0].start - pad, 0), min(sl0[0].stop + pad, lab.shape[0])),
            slice(max(sl0[1].start - pad, 0), min(sl0[1].stop + pad, lab.shape[1])),
        )
        m = lab[sl] == k
        area = int(m.sum())
        if area < p.min_isolated_area_px:
            continue
        small = area < p.min_area_px
        contact = 0.0
        stalks = 0
        if area < p.leaflet_max_area_px:
            ring = ndi.binary_dilation(m, iterations=2) & ~m
            others = np.count_nonzero((lab[sl] != 0) & (lab[sl] != k) & ring)
            contact = others / max(int(ring.sum()), 1)
            stalks = int(ndi.label(ring & veg[sl], structure=np.ones((3, 3)))[1])
        lone = (
            p.lone_max_contact > 0
            and area < p.leaflet_max_area_px
            and contact <= p.lone_max_contact
            and stalks <= p.lone_max_stalks
            and np.isfinite(pitch)
            and _lone_leaflet(m, pitch, p)
        )
        # a compact leaflet standing alone is judged by its own shape below, not by the stalk count
        maybe_leaflet = (
            area < p.leaflet_max_area_px and contact <= p.isolated_max_contact and np.isfinite(pitch)
        )
        if small and not maybe_leaflet and not lone:
            # a small region is a young leaflet only when it stands alone (background or petioles
            # around it); one that touches other regions is a fragment of a leaf
            if contact > p.isolated_max_contact:
                continue
            # ... hanging from at most one stalk: a piece of the stem network (a junction, a stem
            # segment between two gaps) has vegetation leaving it in several places
            if stalks > p.small_max_stalks:
                continue
        dt = ndi.distance_transform_edt(m)
        thick = float(dt.max())
        r = p.strip_ratio * thick
        if r >= 1.0:
            core = dt > r
            cl, n = ndi.label(core)
            if n > 1:
                sizes = np.bincount(cl.ravel())
                sizes[0] = 0
                core = cl == int(np.argmax(sizes))
            near = ndi.distance_transform_edt(~core)
            stalk = veg[sl] & (lab[sl] == 0)
            other = veg[sl] & (lab[sl] != k) & ~speck[lab[sl]]
            m = _with_free_tips(m, near, r, stalk, other, p)
            area = int(m.sum())
            if area < p.min_isolated_area_px:
                continue
        if not small and not lone and np.count_nonzero(m & opened[sl]) < p.min_core_fraction * area:
            continue  # mostly stem stubs around a small junction blob
        ev, elong2d, major = _axes_2d(m)
        width3d, elong3d = (float("nan"), float("nan"))
        if xyz is not None and (not small or maybe_leaflet):
            width3d, elong3d = _shape_3d(xyz[sl][m])
        fill = _ellipse_fill(area, ev)
        leaflet = (
            maybe_leaflet
            and elong2d <= p.leaflet_max_elongation
            and 4.0 * np.sqrt(max(ev[0], 0.0)) * pitch >= p.leaflet_min_width_mm
            and elong3d <= p.leaflet_max_elongation_3d  # NaN (too few 3D points): not a leaflet
            and fill >= p.leaflet_min_fill
        )
        if leaflet or lone:
            pass  # a young leaflet: compact, wider than a petiole, alone, not a long 3D cylinder
        elif small and maybe_leaflet and stalks > p.small_max_stalks:
            continue
        elif small:
            # a few points across, the 3D shape is depth noise: the 2D shape decides
            if elong2d > p.small_max_elongation:
                continue
        elif np.isfinite(width3d):
            disk_leaf = 2.0 * thick * pitch >= p.leaf_min_disk_mm and elong2d <= p.leaf_disk_max_elongation
            if width3d < p.stem_max_width_mm and elong3d > p.stem_min_elongation and not disk_leaf:
                continue
            # flying pixels at the stem's sides inflate its 3D width: a long, narrow 2D band is a stem
            if (
                elong2d > p.stem_band_elongation
                and 4.0 * np.sqrt(max(ev[0], 0.0)) * pitch < p.stem_max_width_mm
                and not (
                    elong3d <= p.band_leaf_max_elongation_3d
                    and width3d <= p.band_leaf_max_width_mm
                    and _end_taper(m, major) <= p.band_leaf_max_taper
                )
            ):
                continue
        else:
            if elong2d > p.max_elongation or thick < stem_radius + 0.5:
                continue
        # confidence: how well the region fills its inertia ellipse (leaves are compact, debris is not)
        if fill < p.min_fill:
            continue  # branched or ragged: stem junctions, debris
        if xyz is not None and not small and p.surface_out_mm > 0:
            m = _off_surface_trimmed(m, xyz[sl], p)
        scores.append(float(np.clip(0.4 + 0.6 * fill, 0.0, 1.0)))
        ids.append(k)
        out[sl][m] = k
    return out, ids, scores


def _lone_leaflet(m: np.ndarray, pitch: float, p: ClassicalParams) -> bool:
    """The 2D shape test of a region that stands alone (``ClassicalParams.lone_*``): not too elongated,
    wide enough, filling its inertia ellipse. m : (h, w) bool region; pitch : mm per pixel."""
    ev, elong2d, _major = _axes_2d(m)
    return bool(
        elong2d <= p.lone_max_elongation
        and 4.0 * np.sqrt(max(ev[0], 0.0)) * pitch >= p.lone_min_width_mm
        and _ellipse_fill(int(m.sum()), ev) >= p.lone_min_fill
    )


def _ellipse_fill(area: int, ev: np.ndarray) -> float:
    """How much of its inertia ellipse (eigenvalues ``ev`` of the pixel covariance, ``_axes_2d``) a region
    of ``area`` pixels fills, at most 1: compact leaves fill it, branched or ragged pieces do not."""
    return min(1.0, area / max(4.0 * np.pi * np.sqrt(max(ev[0], 1e-9) * ev[1]), 1.0))


def _with_free_tips(
    m: np.ndarray, near: np.ndarray, r: float, stalk: np.ndarray, other: np.ndarray, p: ClassicalParams
) -> np.ndarray:
    """The region ``m`` after the opening that strips its attached stems: its core's pixels restored up to
    ``r`` x (1 + ``tip_restore_ratio``) + 1.5 px, then its leaf tip restored in full and the root of its
    stalk cut (``ClassicalParams.free_tips``, ``stub_cut``).

    near : distance (px) to the region's core (its pixels deeper than ``r``); stalk : vegetation no region
    holds (stems and petioles); other : vegetation outside the region. All (h, w), cropped 2 px around
    the region.

    The stalk's side: the end of the region's long axis where it touches the stalk (none found: either
    end). A piece beyond the restored distance is the tip, and comes back, when it ends free (touches no
    ``other`` vegetation), has ``tip_min_px`` to ``tip_max_share`` x the region's pixels, reaches at most
    ``tip_max_reach`` x the half-length beyond the core, and its centroid lies at the other end of the
    long axis (beyond ``tip_end_ratio`` of the half-length from the centre, within ``tip_axis_ratio`` of
    the half-width of the axis): a long pointed tip, which the distance limit cut. A stem segment that
    ends free lies along a side, at the stalk's end, or is longer. With ``stub_cut``, what
    the restoration added beyond the body (the core restored by ``r`` + 1.5 px) and touches the stalk
    goes: the root of the stalk, which would lengthen the leaf by several mm.
    """
    ring = np.ones((3, 3), bool)
    restored = m & (near <= r * (1.0 + p.tip_restore_ratio) + 1.5)
    body = m & (near <= r + 1.5)
    rr, cc = np.nonzero(body)
    if rr.size < 10:
        return restored
    centre, axis, across, half, half_w = _axis_frame(np.stack([rr, cc], axis=1).astype(np.float64))
    touch = ndi.binary_dilation(stalk, ring)
    base = np.argwhere(restored & touch)
    base_side = float(np.sign(np.mean((base - centre) @ axis))) if len(base) else 0.0
    out = restored.copy()
    if p.stub_cut:
        sl, ns = ndi.label(restored & ~body, structure=ring)
        if ns:
            hit = np.zeros(ns + 1, bool)
            hit[np.unique(sl[touch & (sl > 0)])] = True
            hit[0] = False
            out &= ~hit[sl]
    if not p.free_tips:
        return out
    ends = ndi.binary_dilation(other & ~m, ring)
    # the region lies 2 px inside its crop, so only a piece cut by the image border reaches the frame:
    # it may run on out of view
    ends[[0, -1], :] = True
    ends[:, [0, -1]] = True
    area = int(m.sum())
    pl, n = ndi.label(m & ~restored, structure=ring)
    for k in range(1, n + 1):
        piece = pl == k
        size = int(piece.sum())
        if size < p.tip_min_px or size > p.tip_max_share * area or (ends & piece).any():
            continue
        if float(near[piece].max()) > p.tip_max_reach * half:
            continue  # longer than a tip: a stem segment along the axis
        pc = np.argwhere(piece).mean(axis=0) - centre
        t, u = float(pc @ axis), float(pc @ across)
        if abs(t) < p.tip_end_ratio * half or abs(u) > p.tip_axis_ratio * half_w:
            continue
        if base_side != 0.0 and np.sign(t) == base_side:
            continue
        out |= piece
    return out


def _rejoin_fragments(
    lab_all: np.ndarray, lab: np.ndarray, ids: list[int], xyz: np.ndarray, p: ClassicalParams
) -> np.ndarray:
    """Give small rejected pieces of a leaf back to the kept region they continue.

    The split into regions cuts a leaf at false boundaries too (a shadow, a fold, noise next to a stem
    lying on it); the small pieces cut off that way are rejected as fragments and the leaf comes out
    short. A rejected region of ``lab_all`` (all regions before acceptance) with ``rejoin_min_area_px``
    to ``rejoin_max_area_px`` pixels, not elongated (2D axis ratio <= ``rejoin_max_elongation``: not a
    stem segment), joins the kept region of ``lab`` it touches most when its points (smoothed cloud
    ``xyz``) lie within ``rejoin_plane_mm`` (median) of the plane of that region's band (``rejoin_band_px``
    wide) along their common boundary: the same surface, no step to another leaf.
    lab_all, lab : (h, w) int32 labels (the same ids); xyz : (h, w, 3) mm, NaN off the surfaces.
    """
    kept = np.zeros(int(lab_all.max()) + 1, bool)
    kept[np.asarray(ids, dtype=np.int64)] = True
    rejected = np.where(kept[lab_all], 0, lab_all)
    if not rejected.any():
        return lab
    out = lab.copy()
    objs = ndi.find_objects(rejected)
    pad = int(np.ceil(p.rejoin_band_px)) + 2
    for k, sl0 in enumerate(objs, start=1):
        if sl0 is None:
            continue
        sl = (
            slice(max(sl0[0].start - pad, 0), sl0[0].stop + pad),
            slice(max(sl0[1].start - pad, 0), sl0[1].stop + pad),
        )
        m = rejected[sl] == k
        area = int(m.sum())
        if area < p.rejoin_min_area_px or area >= p.rejoin_max_area_px:
            continue
        if _axes_2d(m)[1] > p.rejoin_max_elongation:
            continue
        ring = ndi.binary_dilation(m, structure=np.ones((3, 3))) & ~m
        nb = lab[sl][ring]
        nb = nb[nb > 0]
        if nb.size == 0:
            continue
        j = int(np.bincount(nb).argmax())
        band = (lab[sl] == j) & (ndi.distance_transform_edt(~m) <= p.rejoin_band_px)
        q = xyz[sl][band]
        q = q[np.isfinite(q).all(axis=1)].astype(np.float64)
        r = xyz[sl][m]
        r = r[np.isfinite(r).all(axis=1)].astype(np.float64)
        if len(q) < 10 or len(r) < 3:
            continue
        c, nrm = _pca_normal(q)
        if float(np.median(np.abs((r - c) @ nrm))) > p.rejoin_plane_mm:
            continue
        out[sl][m] = j
    return out


def _far_pixels(m: np.ndarray, xyz: np.ndarray, p: ClassicalParams) -> np.ndarray | None:
    """(h, w) bool: the pixels of ``m`` whose 3D points lie farther than max(``far_chunk_min_mm``,
    ``far_chunk_ratio`` x the median distance) from the mask's median point; None with fewer than 30
    points."""
    ok = m & np.isfinite(xyz).all(axis=2)
    if np.count_nonzero(ok) < 30:
        return None
    pts = xyz[ok].astype(np.float64)
    d = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
    thr = max(p.far_chunk_min_mm, p.far_chunk_ratio * float(np.median(d)))
    far = np.zeros_like(m)
    far[ok] = d > thr
    return far


def _without_far_chunks(m: np.ndarray, xyz: np.ndarray, p: ClassicalParams) -> np.ndarray:
    """The mask ``m`` without connected pieces of pixels whose 3D points lie far from the instance.

    Far: more than max(``far_chunk_min_mm``, ``far_chunk_ratio`` x the median distance) from the median
    point (``_far_pixels``). Only pieces of >= ``far_chunk_min_px`` such pixels go (another surface seen
    at the boundary); scattered flying pixels stay for the measurement's own cleaning. m : (h, w) bool;
    xyz : (h, w, 3) mm.
    """
    far = _far_pixels(m, xyz, p)
    if far is None or np.count_nonzero(far) < p.far_chunk_min_px:
        return m
    fl, n = ndi.label(far, structure=np.ones((3, 3)))
    big = np.bincount(fl.ravel()) >= p.far_chunk_min_px
    big[0] = False
    return m & ~big[fl]


def _off_surface_pixels(m: np.ndarray, xyz: np.ndarray, p: ClassicalParams) -> np.ndarray | None:
    """(h, w) bool: the pixels of ``m`` whose points stick out of its leaf surface, or None (fewer than 30
    points, or no plane). A quadratic height field over the region's best plane (trimmed PCA) is fitted
    to its points within 4 x ``surface_out_mm`` of that plane (refitted on the ``surface_trim_pct``
    nearest), and a pixel is off when its point lies farther than max(``surface_out_mm``,
    ``surface_out_rms`` x the fit's RMS) from it. m : (h, w) bool; xyz : (h, w, 3) mm (NaN: not off)."""
    pts = xyz[m].astype(np.float64)
    ok = np.isfinite(pts).all(axis=1)
    if np.count_nonzero(ok) < 30:
        return None
    q = pts[ok]
    # the plane first (trimmed PCA): a quadratic could bend towards a chunk of another surface
    sub = q
    c, evec = q.mean(axis=0), np.eye(3)
    for _ in range(3):
        c = sub.mean(axis=0)
        evec = np.linalg.eigh(np.cov((sub - c).T))[1]
        r = np.abs((sub - c) @ evec[:, 0])
        sub = sub[r <= np.percentile(r, 80)]
        if sub.shape[0] < 30:
            return None
    loc = (q - c) @ evec[:, ::-1]  # a, b in the plane, h along the normal
    a, b, h = loc[:, 0], loc[:, 1], loc[:, 2]
    design = np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=1)
    use = np.abs(h) <= 4.0 * p.surface_out_mm  # bent leaves deviate from their plane by a few mm
    if np.count_nonzero(use) < 30:
        return None
    res = h
    for pct in p.surface_trim_pct:
        coef = np.linalg.lstsq(design[use], h[use], rcond=None)[0]
        res = np.abs(h - design @ coef)
        use = res <= np.percentile(res, pct)
    rms = float(np.sqrt(np.mean(res[use] ** 2)))
    off_pt = np.zeros(pts.shape[0], bool)
    off_pt[np.nonzero(ok)[0]] = res > max(p.surface_out_mm, p.surface_out_rms * rms)
    off = np.zeros_like(m)
    off[m] = off_pt
    return off


def _off_surface_trimmed(m: np.ndarray, xyz: np.ndarray, p: ClassicalParams) -> np.ndarray:
    """The region ``m`` without what sticks out of its leaf surface (an attached stem or petiole piece).

    The pixels :func:`_off_surface_pixels` finds are dropped and the largest 8-connected piece is kept,
    unless that would drop half the region (then ``m`` as is). m : (h, w) bool; xyz : (h, w, 3) mm
    (NaN where unknown; such pixels stay).
    """
    off = _off_surface_pixels(m, xyz, p)
    if off is None or not off.any():
        return m
    keep = m & ~off
    lab, n = ndi.label(keep, structure=np.ones((3, 3)))
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        keep = lab == int(np.argmax(sizes))
    if keep.sum() < 0.5 * m.sum():
        return m
    return keep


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
