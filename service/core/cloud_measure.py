"""Leaf sizes from labelled, unorganized 3D points: no camera, no image (pure numpy/scipy).

Input: a cloud ``xyz`` (N, 3) in mm and a leaf label per point (N,) (<= 0: not a leaf), as photogrammetry,
laser scanners, stitched multi-view scans and voxel reconstructions give. Each label is one leaf:

1. Thinning: a leaf with more than ``max_leaf_points`` points is averaged on a voxel grid sized to keep
   about that many (the sizes need no more; dense stitched clouds cost no more than sparse ones).
2. Cleaning: kNN statistical outliers and small detached clusters go (``cleaning.clean_points``).
3. Local surface: every point is moved onto the least-squares plane of the leaf around it, fitted on
   voxel means at least ``merge_mm`` apart: noise along the normal and the second layer of a double
   surface (views stitched a few mm apart) collapse onto one mid-surface.
4. Plane: the fitter's plane gives ``inlier_ratio`` and ``rms_mm``. Method 'leafgrow' projects on the
   leaf's natural reference plane instead: through the centroid, normal to the principal direction of the
   local normals (sign-free). For a flat leaf it is the least-squares plane; a narrow leaf bent more than
   it is wide (maize) keeps its width in the plane instead of swapping it with the bend.
5. ``length_mm`` / ``width_mm``: extents of the projection along / across its main axis, plus half the
   point spacing per end (sampled points lie about that far inside the outline); cell centres of a voxel
   grid get no pad (a cell is occupied wherever the leaf enters it).
6. ``surface_length_mm``: along the midrib. Points are ordered by their geodesic distance (kNN graph)
   from the base end of the main axis; each bin's midrib node is the mean of its points in the middle of
   its across extent; a smoothing spline through the nodes, plus the stretch from each end node to the
   leaf's outermost point, is the length along the surface (an arched leaf: the arc, not the chord).
7. ``area_mm2`` (one side): the leaf unrolled along its midrib (arc position, across offset) is
   triangulated (Delaunay); the triangles, lifted to the smoothed 3D points, are summed, those with an
   edge over ``max_edge`` spacings dropped, plus a half-spacing band along the boundary (none for cell
   centres).
   ``projected_area_mm2``: the same triangles projected on the plane.

Uncertainty per end: the outline lies within one cell of the outermost point (spacing / sqrt(12)) and
the residual noise of the local surface; sigma = sqrt(2 x per-end variance). Degenerate leaves give a
``LeafMeasurement`` of NaNs flagged 'too_few_points' or 'fit_failed', never an exception.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import Delaunay, cKDTree

from service.core import cleaning, leaf_size
from service.core.plane import PlaneFit, PlaneFitter, degenerate_points, fit_leaf_plane, fit_plane_pca
from service.core.types import PIPELINE_VERSION, LeafMeasurement, ScanMeasurement

NAN = float("nan")


@dataclass(frozen=True)
class PointsParams:
    min_points: int = 30  # fewer cleaned points: 'too_few_points'
    max_leaf_points: int = 12000  # denser leaves are averaged on a voxel grid to about this many
    outlier_k: int = 8  # cleaning: kNN statistical outlier removal
    outlier_std_ratio: float = 2.5
    cluster_radius_factor: float = 3.0  # cleaning: radius graph = factor x median NN distance
    min_component_fraction: float = 0.2
    max_gap: float = 8.0  # parts farther than this many spacings from the leaf's largest part are not the leaf
    # local surface: planes over the means of a max(spacing, merge_mm) grid (double surfaces of stitched
    # views, a few mm apart, merge), within smooth_radius cells
    smooth_radius: float = 2.5
    merge_mm: float = 1.5
    smooth_max_neighbours: int = 48
    threshold_mm: float = 2.0  # plane inlier threshold
    low_inlier_ratio: float = 0.5
    graph_k: int = 8  # geodesic kNN graph
    max_edge: float = 4.0  # area: triangles with a 3D edge longer than this many spacings are gaps
    max_iterations: int = 1000
    confidence: float = 0.999

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def core_fitters(params: PointsParams | None = None) -> dict[str, PlaneFitter]:
    p = params or PointsParams()

    def leafgrow(points: np.ndarray, *, threshold_mm: float, rng: np.random.Generator) -> Any:
        return fit_leaf_plane(points, threshold_mm=threshold_mm, rng=rng, max_iterations=p.max_iterations,
                              confidence=p.confidence)  # fmt: skip

    return {"leafgrow": leafgrow, "pca": fit_plane_pca}


def _nan_leaf(label: int, n: int, flag: str, centroid: np.ndarray | None = None) -> LeafMeasurement:
    c = tuple(float(x) for x in centroid) if centroid is not None else (NAN, NAN, NAN)
    return LeafMeasurement(
        label=int(label), length_mm=NAN, width_mm=NAN, surface_length_mm=NAN, area_mm2=NAN,
        projected_area_mm2=NAN, centroid_mm=c, normal=(NAN, NAN, NAN),  # type: ignore[arg-type]
        n_points=int(n), inlier_ratio=NAN, rms_mm=NAN, length_sigma_mm=NAN, width_sigma_mm=NAN, flags=(flag,),
    )  # fmt: skip


def voxel_means(points: np.ndarray, voxel: float) -> np.ndarray:
    """Means (M, 3) of the points (N, 3) in each occupied cell of a grid of ``voxel`` mm."""
    lo = points.min(axis=0)
    key = np.floor((points - lo) / voxel).astype(np.int64)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, inv = np.unique(flat, return_inverse=True)
    cnt = np.bincount(inv)
    return np.stack([np.bincount(inv, weights=points[:, k]) for k in range(3)], axis=1) / cnt[:, None]


def thin(points: np.ndarray, max_points: int) -> np.ndarray:
    """Voxel means (M, 3) on a grid sized so that about ``max_points`` (70-115 %) remain;
    ``points`` (N, 3) unchanged when N <= max_points."""
    if points.shape[0] <= max_points:
        return points
    # a leaf is a surface: its cells scale with its two largest spreads (4 std ~ the extent, robust to a
    # few strays far off); then the size is refined to the count, either way
    e = 4.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(points.T)), 1e-12))
    voxel = float(np.sqrt(e[1] * e[2] / max_points))
    out = voxel_means(points, voxel)
    for _ in range(8):
        if 0.7 * max_points <= out.shape[0] <= 1.15 * max_points:
            break
        voxel *= float(np.sqrt(out.shape[0] / max_points))
        out = voxel_means(points, voxel)
        if out.shape[0] >= points.shape[0]:
            return points
    return out


def _near_main(p: np.ndarray, radius_factor: float, max_gap: float) -> np.ndarray:
    """The points of the largest connected part (radius graph of ``radius_factor`` x the median neighbour
    distance) and of the parts within ``max_gap`` x that distance of it: one leaf is one surface, and a
    far cluster with its label (pixels flying to the background, a stray voxel trail) is not part of it."""
    if p.shape[0] < 3:
        return p
    tree = cKDTree(p)
    d = _spacing(tree, p)
    pairs = tree.query_pairs(radius_factor * d, output_type="ndarray")
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(p.shape[0],) * 2)
    n_comp, comp = connected_components(g, directed=False)
    if n_comp == 1:
        return p
    sizes = np.bincount(comp)
    main = comp == int(np.argmax(sizes))
    keep = main.copy()
    gap, _ = cKDTree(p[main]).query(p[~main], distance_upper_bound=max_gap * d)
    near_parts = np.unique(comp[~main][np.isfinite(gap)])
    keep |= np.isin(comp, near_parts)
    return p[keep]


def _spacing(tree: cKDTree, p: np.ndarray) -> float:
    d, _ = tree.query(p, k=2)
    s = float(np.median(d[:, 1]))
    return s if np.isfinite(s) and s > 0 else 1.0


def on_lattice(points: np.ndarray, spacing: float, *, tol: float = 0.05) -> bool:
    """Whether the points are cell centres of a regular grid of ``spacing`` (a voxel reconstruction):
    along every axis at least 95 % of the coordinates sit within ``tol`` cells of one lattice."""
    if points.shape[0] < 10 or spacing <= 0:
        return False
    for k in range(3):
        f = (points[:, k] - points[0, k]) / spacing
        if np.mean(np.abs(f - np.round(f)) < tol) < 0.95:
            return False
    return True


def _planes(q: np.ndarray, radius: float, max_neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """(centres (M, 3), unit normals (M, 3), arbitrary sign): least-squares plane of each point's
    neighbours within ``radius`` (at most ``max_neighbours``, at least the 6 nearest)."""
    m = q.shape[0]
    k = int(min(max_neighbours, m))
    dist, nb = cKDTree(q).query(q, k=k, distance_upper_bound=radius)
    inside = np.isfinite(dist)
    inside[:, : min(6, k)] = True  # the nearest always count (a sparse outline point)
    nb = np.minimum(np.where(inside, nb, 0), m - 1)
    w = inside.astype(np.float64)
    cnt = w.sum(axis=1)
    pts = q[nb]  # (M, k, 3)
    c = np.einsum("nk,nkj->nj", w, pts) / cnt[:, None]
    d = (pts - c[:, None, :]) * w[..., None]
    cov = np.einsum("nki,nkj->nij", d, d) / cnt[:, None, None]
    _, vec = np.linalg.eigh(cov)
    return c, vec[:, :, 0]


def local_surface(
    p: np.ndarray, spacing: float, *, merge_mm: float, smooth_radius: float, max_neighbours: int
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(smoothed points (N, 3), unit normals (N, 3) with arbitrary sign, residual rms mm, the scale mm of
    the planes).

    The local planes are fitted on the voxel means of a grid of ``scale`` = max(spacing, merge_mm) mm
    (at most a tenth of the leaf's width), over the means within ``smooth_radius`` x scale: both layers of
    a double surface fall in one neighbourhood, so every point moved onto its nearest mean's plane lies
    on one mid-surface. Where the points' offsets from those planes are large (depth noise), the scale
    grows to three times their RMS (same cap) and the planes are fitted again."""
    e = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(p.T)), 0.0))  # the leaf's spreads, small to large
    cap = 0.4 * float(e[1])  # 4 std ~ the width: a tenth of it
    scale = max(spacing, min(merge_mm, cap))
    for _ in range(2):
        q = voxel_means(p, scale) if scale > 1.5 * spacing else p
        c, nq = _planes(q, smooth_radius * scale, max_neighbours)
        j = cKDTree(q).query(p)[1] if q is not p else np.arange(p.shape[0])
        normal = nq[j]
        off = np.einsum("nj,nj->n", p - c[j], normal)
        resid = float(np.sqrt(np.mean(off**2))) if p.shape[0] else 0.0
        # noisy points (a camera's depth noise, ~1 mm): planes over neighbourhoods of a few noise sigmas,
        # so that what is left between neighbouring points is well below their spacing (a rough lifted
        # surface would add area)
        wider = max(scale, min(3.0 * resid, cap))
        if wider <= 1.2 * scale:
            break
        scale = wider
    return p - off[:, None] * normal, normal, resid, scale


def natural_normal(normals: np.ndarray) -> np.ndarray | None:
    """Principal direction (3,) of sign-free unit normals (N, 3): the top eigenvector of sum n n^T."""
    t = normals.T @ normals
    if not np.isfinite(t).all():
        return None
    w, v = np.linalg.eigh(t)
    if w[-1] <= 0:
        return None
    return np.asarray(v[:, -1], dtype=np.float64)


def _geodesic_from(p: np.ndarray, tree: cKDTree, sources: np.ndarray, k: int) -> np.ndarray:
    """Graph distance (N,) of each point to the nearest of ``sources`` over the symmetric kNN graph; points
    in other components reach it through their nearest reachable point."""
    n = p.shape[0]
    kk = int(min(k + 1, n))
    dist, nb = tree.query(p, k=kk)
    rows = np.repeat(np.arange(n), kk - 1)
    cols = nb[:, 1:].ravel()
    wts = np.maximum(dist[:, 1:].ravel(), 1e-9)
    g = coo_matrix((wts, (rows, cols)), shape=(n, n)).tocsr()
    g = g.maximum(g.T)
    d = np.asarray(dijkstra(g, directed=False, indices=sources, min_only=True), dtype=np.float64)
    bad = ~np.isfinite(d)
    if bad.any() and (~bad).any():
        good = np.flatnonzero(~bad)
        dd, j = cKDTree(p[good]).query(p[bad])
        d[bad] = d[good[j]] + dd
    return d


def midrib(
    sm: np.ndarray, g: np.ndarray, t: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Midrib nodes (B, 3) and their geodesic positions (B,): per bin of ``g``, the mean of the points in
    the middle of the bin's extent of ``t`` (the across coordinate)."""
    span = float(g.max())
    if not np.isfinite(span) or span <= 0:
        return None
    n_bins = int(np.clip(span / max(2.5 * spacing, span / 80.0), 4, 80))
    b = np.minimum((g / span * n_bins).astype(np.int64), n_bins - 1)
    order = np.argsort(b, kind="stable")
    bs, ts = b[order], t[order]
    starts = np.searchsorted(bs, np.arange(n_bins))
    ends = np.searchsorted(bs, np.arange(n_bins), side="right")
    nodes, pos = [], []
    for i in range(n_bins):
        a, e = starts[i], ends[i]
        if e - a < 2:
            continue
        tt = ts[a:e]
        lo, hi = float(tt.min()), float(tt.max())
        half = max(0.15 * (hi - lo), 1.5 * spacing)
        sel = order[a:e][np.abs(tt - 0.5 * (lo + hi)) <= half]
        if sel.size == 0:
            continue
        nodes.append(sm[sel].mean(axis=0))
        pos.append(float(g[sel].mean()))
    if len(nodes) < 2:
        return None
    return np.asarray(nodes), np.asarray(pos)


def smooth_curve(nodes: np.ndarray, pos: np.ndarray, n_out: int = 400) -> np.ndarray:
    """Dense samples (n_out, 3) of a least-squares cubic spline through ``nodes`` (B, 3) against their
    positions (B,): a knot every ~6 nodes (a single cubic for few); a straight line for 2-3 nodes."""
    from scipy.interpolate import LSQUnivariateSpline

    grid = np.linspace(pos[0], pos[-1], n_out)
    b = nodes.shape[0]
    if b < 4:
        return np.stack([np.interp(grid, pos, nodes[:, k]) for k in range(3)], axis=1)
    n_knots = int(np.clip(b // 6, 0, 14))
    out = np.empty((n_out, 3))
    for k in range(3):
        if n_knots >= 1:
            knots = np.linspace(pos[0], pos[-1], n_knots + 2)[1:-1]
            try:
                out[:, k] = LSQUnivariateSpline(pos, nodes[:, k], knots, k=3)(grid)
                continue
            except ValueError:
                pass
        out[:, k] = np.polyval(np.polyfit(pos, nodes[:, k], min(3, b - 1)), grid)
    return out


def _unroll(sm: np.ndarray, curve: np.ndarray, across: np.ndarray) -> np.ndarray:
    """(N, 2) chart of the leaf unrolled along ``curve`` (M, 3): arc position of each point's nearest
    curve sample (+ its offset along the tangent) and its offset along ``across`` made normal to it."""
    seg = np.diff(curve, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    tan = np.gradient(curve, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    _, j = cKDTree(curve).query(sm)
    rel = sm - curve[j]
    along = np.einsum("ij,ij->i", rel, tan[j])
    b = across[None, :] - (tan[j] @ across)[:, None] * tan[j]
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return np.stack([arc[j] + along, np.einsum("ij,ij->i", rel, b)], axis=1)


def surface_area(
    chart: np.ndarray, pts: np.ndarray, normal: np.ndarray, *, spacing: float, max_edge: float, band: bool = True
) -> tuple[float, float]:
    """(one-sided area, area projected on ``normal``'s plane) mm^2: Delaunay triangles of ``chart`` (N, 2)
    lifted to ``pts`` (N, 3), those with an edge over ``max_edge`` x spacing dropped, plus a half-spacing
    band along the boundary."""
    if chart.shape[0] < 3:
        return NAN, NAN
    try:
        tri = Delaunay(chart).simplices
    except Exception:  # scipy's QhullError for degenerate input
        return NAN, NAN
    p0, p1, p2 = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    e = np.stack([np.linalg.norm(p1 - p0, axis=1), np.linalg.norm(p2 - p1, axis=1),
                  np.linalg.norm(p0 - p2, axis=1)], axis=1)  # fmt: skip
    keep = e.max(axis=1) <= max_edge * spacing
    tri = tri[keep]
    if tri.shape[0] == 0:
        return NAN, NAN
    cr = 0.5 * np.cross(pts[tri[:, 1]] - pts[tri[:, 0]], pts[tri[:, 2]] - pts[tri[:, 0]])
    surf = float(np.linalg.norm(cr, axis=1).sum())
    proj = float(np.abs(cr @ normal).sum())
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    be = edges[counts[inv.ravel()] == 1]
    perim = float(np.linalg.norm(pts[be[:, 0]] - pts[be[:, 1]], axis=1).sum())
    band_mm2 = 0.5 * spacing * perim if band else 0.0
    return surf + band_mm2, proj + band_mm2 * (proj / surf if surf > 0 else 1.0)


def measure_leaf_points(
    points: np.ndarray,
    *,
    fitter: PlaneFitter,
    params: PointsParams,
    rng: np.random.Generator,
    label: int = 0,
    natural: bool = True,
) -> LeafMeasurement:
    """Measure one leaf from its unorganized points (N, 3) mm (NaN rows ignored); see the module."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] < params.min_points:
        return _nan_leaf(label, pts.shape[0], "too_few_points")
    pts = thin(pts, params.max_leaf_points)
    keep = cleaning.clean_points(
        pts, k=params.outlier_k, std_ratio=params.outlier_std_ratio, radius_factor=params.cluster_radius_factor,
        min_fraction=params.min_component_fraction,
    )  # fmt: skip
    p = _near_main(pts[keep], params.cluster_radius_factor, params.max_gap)
    n = p.shape[0]
    if n < params.min_points:
        return _nan_leaf(label, n, "too_few_points")
    centre = p.mean(axis=0)
    if degenerate_points(p):
        return _nan_leaf(label, n, "fit_failed", centre)
    spacing = _spacing(cKDTree(p), p)
    # sample points lie inside the outline, about half a spacing in from it; cell centres of an occupancy
    # grid do not (a cell is occupied wherever the leaf enters it): no pad, no band for them
    pad = 0.0 if on_lattice(p, spacing) else spacing
    sm, normals, resid, scale = local_surface(
        p, spacing, merge_mm=params.merge_mm, smooth_radius=params.smooth_radius,
        max_neighbours=params.smooth_max_neighbours,
    )  # fmt: skip
    fit = fitter(p, threshold_mm=params.threshold_mm, rng=rng)
    if not fit or not isinstance(fit, PlaneFit) or not np.isfinite(fit.normal).all():
        return _nan_leaf(label, n, "fit_failed", centre)
    normal = np.asarray(fit.normal, dtype=np.float64)
    if natural:
        nn = natural_normal(normals)
        if nn is not None:
            normal = nn if float(nn @ normal) >= 0 else -nn
    offset = -float(normal @ centre)
    dist = p @ fit.normal + fit.offset_mm
    inlier_ratio = float(np.mean(np.abs(dist) <= params.threshold_mm))
    rms = float(np.sqrt(np.mean(dist**2)))
    flags = ["low_inliers"] if inlier_ratio < params.low_inlier_ratio else []

    # the extents from the cleaned points themselves (as a plane-fit tool measures them): the smoothing
    # moves points along their normals, and at a curled end that pulls the outline in
    uv, _, basis = leaf_size.project_on_plane(p, normal, offset)
    c2, (ax, perp) = leaf_size.main_axes(uv)
    q = uv - c2
    s, t = q @ ax, q @ perp
    length = float(s.max() - s.min()) + pad
    width = float(t.max() - t.min()) + pad
    axis3, perp3 = ax @ basis, perp @ basis

    # midrib from the base end of the main axis (the end zone: within two spacings of it)
    base = np.flatnonzero(s <= s.min() + 2.0 * spacing)
    g = _geodesic_from(sm, cKDTree(sm), base, params.graph_k)
    surf_len = NAN
    curve = None
    rib = midrib(sm, g, t, spacing)
    if rib is not None:
        curve = smooth_curve(*rib)
        arc = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())
        # the stretch from each end of the curve to the outermost point beyond it, among the points of
        # the end's last bins (elsewhere a bent leaf may reach past the end's tangent)
        ext = 0.0
        step = 2.0 * float(np.diff(rib[1]).mean()) + spacing
        for end, inward, near in (
            (curve[0], curve[min(5, len(curve) - 1)] - curve[0], g <= rib[1][0] + step),
            (curve[-1], curve[max(len(curve) - 6, 0)] - curve[-1], g >= rib[1][-1] - step),
        ):
            nrm = float(np.linalg.norm(inward))
            if nrm > 0 and near.any():
                ext += max(0.0, -float(((sm[near] - end) @ (inward / nrm)).min()))
        surf_len = arc + ext + pad
    # the area on the smoothed surface sampled at the planes' scale: finer, neighbouring points sit on
    # neighbouring planes whose small offsets would add to it
    if scale > 1.5 * spacing:
        sa = voxel_means(sm, scale)
        sa_spacing = _spacing(cKDTree(sa), sa)
    else:
        sa, sa_spacing = sm, spacing
    if curve is not None:
        chart = _unroll(sa, curve, perp3)
    else:
        uv_a, _, _ = leaf_size.project_on_plane(sa, normal, offset)
        chart = (uv_a - c2) @ np.stack([ax, perp]).T
    area, proj_area = surface_area(chart, sa, normal, spacing=sa_spacing, max_edge=params.max_edge, band=pad > 0)

    per_end = spacing**2 / 12.0 + resid**2
    sigma = float(np.sqrt(2.0 * per_end))
    return LeafMeasurement(
        label=int(label),
        length_mm=length,
        width_mm=width,
        surface_length_mm=float(max(surf_len, length)) if np.isfinite(surf_len) else NAN,
        area_mm2=area,
        projected_area_mm2=proj_area,
        centroid_mm=tuple(float(x) for x in centre),  # type: ignore[arg-type]
        normal=tuple(float(x) for x in normal),  # type: ignore[arg-type]
        n_points=n,
        inlier_ratio=inlier_ratio,
        rms_mm=rms,
        length_sigma_mm=sigma,
        width_sigma_mm=sigma,
        flags=tuple(flags),
        axis=tuple(float(x) for x in axis3 / max(float(np.linalg.norm(axis3)), 1e-12)),  # type: ignore[arg-type]
    )


def group_labels(labels: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """[(label, point indices)] for each label > 0, in increasing label order (one sort, O(N log N))."""
    lab = np.asarray(labels).ravel()
    idx = np.flatnonzero(lab > 0)
    if idx.size == 0:
        return []
    order = idx[np.argsort(lab[idx], kind="stable")]
    ls = lab[order]
    cut = np.flatnonzero(np.diff(ls)) + 1
    return [(int(ls[a]), order[a:b]) for a, b in zip(np.r_[0, cut], np.r_[cut, ls.size], strict=True)]


def measure_labelled_points(
    xyz: np.ndarray,
    labels: np.ndarray,
    *,
    method: str = "leafgrow",
    fitters: Mapping[str, PlaneFitter] | None = None,
    params: PointsParams | None = None,
    seed: int = 0,
    plant_height_mm: float = NAN,
) -> ScanMeasurement:
    """Measure every labelled leaf of an unorganized cloud.

    xyz : (N, 3) float, mm. labels : (N,) int, <= 0 = not a leaf. Each leaf gets its own generator
    ``default_rng([seed, label])``, so results do not depend on the order of the leaves.
    fitters : name -> PlaneFitter; None = the core's ('leafgrow', 'pca'); method 'paper' is the
    organized pipeline's and not offered here.
    """
    params = params or PointsParams()
    fitters = dict(fitters) if fitters is not None else core_fitters(params)
    if method not in fitters:
        raise ValueError(f"unknown method {method!r} for labelled points; available: {sorted(fitters)}")
    xyz = np.asarray(xyz)
    labels = np.asarray(labels)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or labels.shape != (xyz.shape[0],):
        raise ValueError(f"xyz must be (N, 3) and labels (N,), got {xyz.shape} and {labels.shape}")
    leaves = [
        measure_leaf_points(
            xyz[idx], fitter=fitters[method], params=params, rng=np.random.default_rng([seed, lab]), label=lab,
            natural=method == "leafgrow",
        )  # fmt: skip
        for lab, idx in group_labels(labels)
    ]
    record = {**params.to_dict(), "method": method, "seed": int(seed), "fitters": sorted(fitters),
              "input": "labelled-points"}  # fmt: skip
    return ScanMeasurement(
        leaves=tuple(leaves), plant_height_mm=float(plant_height_mm), method=method, version=PIPELINE_VERSION,
        params=record,
    )  # fmt: skip
