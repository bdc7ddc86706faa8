"""Leaf point cleaning and along-ray denoising (pure numpy/scipy).

Organized leaves (a pixel grid is known):

* ``clean_grid(P, keep)``: 4-neighbour graph of the valid pixels; an edge is kept when the two 3D
  points are closer than ``jump_factor`` x the median neighbour distance (depth discontinuities, flying
  pixels and outliers break edges). Connected components are computed on that graph and the main
  one(s) are kept: the largest and any other holding at least ``min_fraction`` of its size (a leaf cut
  in two by a thin stem in front stays whole; stray clusters go).
* ``local_range_fit(d, weights)``: per-pixel weighted least-squares fit of the range (distance to the
  camera along the pixel's ray) with a plane in pixel coordinates over a ``window`` x ``window``
  neighbourhood (normalized convolution of order 1). Depth noise of time-of-flight/structured-light
  cameras lies along the ray, so moving each point along its own ray to the fitted range removes most
  of it (noise / ~sqrt(window^2)) without shrinking the leaf outline; one-sided windows at the mask
  edge stay unbiased for locally linear surfaces.

Unorganized leaves: ``clean_points`` = statistical outlier removal (mean distance to the k nearest
neighbours > max(mean + std_ratio * std, 2 x median)) followed by the same main-component rule on a radius graph
(radius = ``radius_factor`` x median nearest-neighbour distance).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def _norm3(a: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of (..., 3) (einsum: faster than np.linalg.norm here)."""
    return np.sqrt(np.einsum("...k,...k->...", a, a))


def _main_components(n: int, a: np.ndarray, b: np.ndarray, min_fraction: float) -> np.ndarray:
    """(n,) bool: nodes in the largest component and in components >= min_fraction of it."""
    if n == 0:
        return np.zeros(0, dtype=bool)
    g = coo_matrix((np.ones(a.shape[0], dtype=np.int8), (a, b)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    sizes = np.bincount(comp)
    good = sizes >= max(1, min_fraction * sizes.max())
    return good[comp]


def neighbour_spacing(points_grid: np.ndarray, mask: np.ndarray) -> float:
    """Median 3D distance (mm) between 4-neighbouring pixels both in ``mask``.

    Only the pairs inside ``mask`` are differenced (flat indices, row-major as boolean indexing):
    ``points_grid`` may hold anything outside the mask.
    """
    h, w = mask.shape
    flat = points_grid.reshape(-1, 3)
    r, c = np.nonzero(mask[:, 1:] & mask[:, :-1])
    fh = r * w + c
    dh = _norm3(np.take(flat, fh + 1, axis=0) - np.take(flat, fh, axis=0))
    fv = np.flatnonzero(mask[1:] & mask[:-1])  # (h - 1, w) row-major = full-grid flat index
    dv = _norm3(np.take(flat, fv + w, axis=0) - np.take(flat, fv, axis=0))
    d = np.concatenate([dh, dv])
    return float(np.median(d)) if d.size else float("nan")


def clean_grid(
    points_grid: np.ndarray, mask: np.ndarray, *, jump_factor: float = 4.0, min_jump_mm: float = 3.0,
    min_fraction: float = 0.2,
) -> np.ndarray:  # fmt: skip
    """Keep-mask (h, w) bool of the main surface part of the leaf pixels ``mask`` (see module).

    points_grid : (h, w, 3) float, mm; NaN outside ``mask``.
    """
    h, w = mask.shape
    n = int(mask.sum())
    if n == 0:
        return mask.copy()
    mh = mask[:, 1:] & mask[:, :-1]
    mv = mask[1:] & mask[:-1]
    # neighbour distances of the pairs inside the mask only (flat indices, row-major = boolean order)
    flat = points_grid.reshape(-1, 3)
    r_h, c_h = np.nonzero(mh)
    fh = r_h * w + c_h
    d_h = _norm3(np.take(flat, fh + 1, axis=0) - np.take(flat, fh, axis=0))
    fv = np.flatnonzero(mv)
    d_v = _norm3(np.take(flat, fv + w, axis=0) - np.take(flat, fv, axis=0))
    all_d = np.concatenate([d_h, d_v])
    if all_d.size == 0:
        return mask.copy()
    jump = max(jump_factor * float(np.median(all_d)), min_jump_mm)
    eh = np.zeros_like(mh)
    eh[r_h, c_h] = d_h < jump
    ev = np.zeros_like(mv)
    ev.flat[fv] = d_v < jump
    # exact components of the pixel graph with ndimage.label on a doubled grid: nodes at even
    # positions, kept edges in between (much faster than a sparse graph)
    g = np.zeros((2 * h - 1, 2 * w - 1), dtype=bool)
    g[::2, ::2] = mask
    g[::2, 1::2] = eh
    g[1::2, ::2] = ev
    lab, n_comp = ndimage.label(g)
    node_lab = lab[::2, ::2][mask]
    sizes = np.bincount(node_lab, minlength=n_comp + 1)
    sizes[0] = 0
    good = sizes >= max(1, min_fraction * sizes.max())
    keep_nodes = good[node_lab]
    out = np.zeros_like(mask)
    out[mask] = keep_nodes
    return out


def clean_points(
    points: np.ndarray, *, k: int = 8, std_ratio: float = 2.5, radius_factor: float = 3.0,
    min_fraction: float = 0.2,
) -> np.ndarray:  # fmt: skip
    """Keep-mask (N,) bool for an unorganized leaf point set (N, 3) mm (see module)."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    if n <= k + 1:
        return np.ones(n, dtype=bool)
    tree = cKDTree(p)
    dist, _ = tree.query(p, k=k + 1)
    mean_d = dist[:, 1:].mean(axis=1)
    # an outlier must also be far in absolute terms: on regularly sampled leaves std ~ 0 and the
    # outline points (one-sided neighbourhoods) would otherwise all go
    med = float(np.median(mean_d))
    keep = mean_d <= max(mean_d.mean() + std_ratio * mean_d.std(), 2.0 * med)
    sub = np.flatnonzero(keep)
    q = p[sub]
    r = radius_factor * float(np.median(dist[sub, 1]))
    pairs = cKDTree(q).query_pairs(r, output_type="ndarray")
    main = _main_components(q.shape[0], pairs[:, 0], pairs[:, 1], min_fraction)
    out = np.zeros(n, dtype=bool)
    out[sub[main]] = True
    return out


def local_range_fit(
    d: np.ndarray, weights: np.ndarray, *, window: int = 9, where: np.ndarray | None = None,
    slopes: bool = True, out_leverage: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Per-pixel local linear fit of the range image ``d`` (h, w) mm over pixels with ``weights`` True.

    Returns (fit, d_dcol, d_drow, support): the fitted range at every pixel centre (NaN where the
    window holds fewer than 4 weighted pixels or is degenerate), its derivatives per pixel step along
    columns and rows, and the number of supporting pixels. ``where`` (h, w) bool limits the solve.
    ``slopes=False`` leaves the derivatives NaN (not computed; the fit is the same).
    ``out_leverage`` (h, w) float, if given, receives each solved pixel's leverage e0' (A'A)^-1 e0: the
    fit's noise variance at the pixel centre over the range noise variance (1 / window^2 for a full
    window, more for one-sided or wedge-shaped windows at the outline and at tips; 1 / n for the
    degenerate ones' mean; inf where not solved).
    """
    wgt = weights.astype(np.float64)
    n_w = int(np.count_nonzero(weights))
    # a reference range subtracted for conditioning (the fit does not depend on it): the mean
    ref = float(np.sum(d, where=weights)) / n_w if n_w else 0.0
    dd = np.where(weights, d - ref, 0.0)
    h, w = d.shape
    # pixel coordinates as a row (1, w) and a column (h, 1): broadcast, never materialized
    xx = np.arange(w, dtype=np.float64)[None, :]
    yy = np.arange(h, dtype=np.float64)[:, None]
    # the nine window moments (means) [w, wx, wy, wx^2, wy^2, wxy, d, xd, yd], separably: x is constant
    # along columns, so the vertical box pass runs on the five images without x (w, wy, wy^2, d, yd)
    # and the horizontal pass on those times 1, x or x^2 (14 one-dimensional passes instead of 18)
    col = np.empty((5, h, w))
    col[0] = wgt
    np.multiply(wgt, yy, out=col[1])
    np.multiply(col[1], yy, out=col[2])
    col[3] = dd
    np.multiply(dd, yy, out=col[4])
    col = ndimage.uniform_filter1d(col, window, axis=1, mode="constant", cval=0.0)
    mom = np.empty((9, h, w))
    mom[0] = col[0]
    np.multiply(col[0], xx, out=mom[1])
    mom[2] = col[1]
    np.multiply(mom[1], xx, out=mom[3])
    mom[4] = col[2]
    np.multiply(col[1], xx, out=mom[5])
    mom[6] = col[3]
    np.multiply(col[3], xx, out=mom[7])
    mom[8] = col[4]
    sums = ndimage.uniform_filter1d(mom, window, axis=2, mode="constant", cval=0.0)
    support = sums[0] * window * window
    sel = (support >= 4.0 - 1e-6) if where is None else (where & (support >= 4.0 - 1e-6))
    fit = np.full((h, w), np.nan)
    gx = np.full((h, w), np.nan)
    gy = np.full((h, w), np.nan)
    if out_leverage is not None:
        out_leverage[...] = np.inf
    if not sel.any():
        return fit, gx, gy, support
    idx_sel = np.flatnonzero(sel)
    rows, cols = np.divmod(idx_sel, w)
    x, y = cols.astype(np.float64), rows.astype(np.float64)
    # the nine sums at the selected pixels in one gather (the same values as nine boolean selections)
    sw_, sx_, sy_, sxx_, syy_, sxy_, sd_, sxd_, syd_ = np.take(sums.reshape(9, -1), idx_sel, axis=1)
    # moments centred on each pixel
    a01 = sx_ - x * sw_
    a02 = sy_ - y * sw_
    a11 = sxx_ - 2 * x * sx_ + x * x * sw_
    a22 = syy_ - 2 * y * sy_ + y * y * sw_
    a12 = sxy_ - x * sy_ - y * sx_ + x * y * sw_
    b1 = sxd_ - x * sd_
    b2 = syd_ - y * sd_
    # Cramer's rule on the symmetric 3x3 system [[sw, a01, a02], [a01, a11, a12], [a02, a12, a22]]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = sw_ * c00 + a01 * c01 + a02 * c02
    # ok = |det| > 1e-6 * max(sw, 1e-12) ** 3, with the cube as two products (``** 3`` is a slow libm pow);
    # where the two could round differently (within 1e-9 relative of the limit) pow decides, so the
    # result is exactly that of the pow form
    sw_c = np.maximum(sw_, 1e-12)
    lim = 1e-6 * (sw_c * sw_c * sw_c)
    adet = np.abs(det)
    ok = adet > lim
    near = np.abs(adet - lim) <= 1e-9 * lim
    if near.any():
        ok[near] = adet[near] > 1e-6 * sw_c[near] ** 3
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
    fit.flat[idx_sel] = (c00 * sd_ + c01 * b1 + c02 * b2) * inv + ref
    if out_leverage is not None:  # the sums are window means: (A'A)^-1 = inverse of the means / window^2
        out_leverage.flat[idx_sel] = c00 * inv / (window * window)
    if slopes:
        c11 = sw_ * a22 - a02 * a02
        c12 = a01 * a02 - sw_ * a12
        c22 = sw_ * a11 - a01 * a01
        gx.flat[idx_sel] = (c01 * sd_ + c11 * b1 + c12 * b2) * inv
        gy.flat[idx_sel] = (c02 * sd_ + c12 * b1 + c22 * b2) * inv
    # degenerate windows (a 1-pixel-wide strip, e.g. a thin leaf tip): weighted mean, zero slope
    deg = ~ok & (sw_ > 0)
    if deg.any():
        idx = idx_sel[deg]
        fit.flat[idx] = sd_[deg] / sw_[deg] + ref
        if out_leverage is not None:
            out_leverage.flat[idx] = 1.0 / (sw_[deg] * window * window)
        if slopes:
            gx.flat[idx] = 0.0
            gy.flat[idx] = 0.0
    return fit, gx, gy, support
