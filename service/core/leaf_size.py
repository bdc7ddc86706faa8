"""Leaf size from cleaned leaf points and a plane (pure numpy/scipy).

Definitions (all in mm, computed on the cleaned, along-ray denoised leaf points):

* Projection: points are projected orthogonally on the fitted plane and expressed in an orthonormal
  in-plane basis (e1, e2). ``height`` = signed distance to the plane.
* Main axis: first principal axis of the projected points (PCA in the plane). For a leaf (leaflet)
  longer than wide and roughly symmetric about its midrib this is the midrib direction.
* length = extent of the projected points along the main axis. Organized scans: each end from its
  outermost pixels (``end_position``): the mean of their predictions of the outermost pixel centre
  (exact image positions, depth noise averaged), plus the expected gap from that centre to the true
  outline (``lattice_end_gap``: ~0.3 px at a round end, 1-3 px at a pointed tip narrower than a
  pixel, where the former fixed half pixel lost the tip). Unorganized: max - min plus half the median
  point spacing per end. No percentile trimming: strays are removed beforehand (``cleaning``), so a
  thin curled tip is kept.
* width = the same extent perpendicular to the main axis, in the plane.
* surface_length = midrib arc length: the height over the plane of a strip along the midrib is binned
  along the main axis (bin medians), smoothed with a weighted least-squares cubic spline, extended
  linearly to the length's ends and integrated, L = integral of sqrt(1 + h'(s)^2) ds. The noise of a
  profile biases its arc length upwards, so on organized scans the bins are weighted by the inverse
  noise variance of their heights (the denoising fit's leverage: one-sided fits at the outline and at
  tips count little) and the knots lie at least 3 noise correlation lengths (denoising window
  footprints) apart (a single cubic on small leaves); otherwise sqrt(count) weights and a knot every
  ~8 bins. This is what a caliper reads on the leaf flattened along its midrib (assumes the midrib is
  straight in the plane and the leaf does not fold back over itself along the axis).
* area (one-sided, curvature-aware) = sum over leaf pixels of the 3D footprint |dP/du x dP/dv| of the
  denoised surface at the pixel (organized scans; pixel counting is unbiased at the outline), or the
  area of a Delaunay triangulation of the projected points lifted back to 3D (heights smoothed by
  a local linear fit over 16 neighbours) plus half a spacing along its boundary (unorganized).
* projected_area = the same footprints projected on the plane (|(dP/du x dP/dv) . n|).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal in-plane basis (e1, e2) for a unit ``normal`` (3,)."""
    n = np.asarray(normal, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return e1, e2


def project_on_plane(
    points: np.ndarray, normal: np.ndarray, offset_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uv (N, 2) in-plane coordinates, height (N,) signed distance, basis (2, 3))."""
    p = np.asarray(points, dtype=np.float64)
    e1, e2 = plane_basis(normal)
    basis = np.stack([e1, e2])
    return p @ basis.T, p @ np.asarray(normal, dtype=np.float64) + offset_mm, basis


def main_axes(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal axes of 2D points: (centre (2,), axes (2, 2) rows = [main, perpendicular])."""
    c = uv.mean(axis=0)
    q = uv - c
    cov = q.T @ q / max(1, q.shape[0] - 1)
    w, v = np.linalg.eigh(cov)
    main = v[:, 1]
    if main[np.argmax(np.abs(main))] < 0:
        main = -main
    perp = np.array([-main[1], main[0]])
    return c, np.stack([main, perp])


def extent(values: np.ndarray) -> tuple[float, float, int, int]:
    """(min, max, argmin, argmax) of 1D values."""
    i, j = int(np.argmin(values)), int(np.argmax(values))
    return float(values[i]), float(values[j]), i, j


def step_along(jac: np.ndarray, direction: np.ndarray) -> float:
    """In-plane length (mm) of one pixel step in the image direction that maps to ``direction``.

    jac : (2, 2) columns = in-plane displacement per column step and per row step.
    """
    try:
        g = np.linalg.solve(jac, direction)
    except np.linalg.LinAlgError:
        return float("nan")
    ng = float(np.linalg.norm(g))
    return 1.0 / ng if ng > 0 else float("nan")


def _sort_by_bin(key: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Order sorting by bin ``b`` (small non-negative ints) then ``key``: equals ``np.lexsort((key, b))``
    (both stable), but two stable argsorts (radix sort on the int16 bins) are about twice as fast."""
    o = np.argsort(key, kind="stable")
    return o[np.argsort(b.astype(np.int16)[o], kind="stable")]


_GAP_GRID = np.linspace(0.0, 8.0, 129)[1:]  # candidate gaps g, pixels
_GAP_SHAPES = np.array([1.0, 1.5, 2.0, 2.5, 3.0])  # gamma: straight cut, round end, pointed tips


def lattice_end_gap(p: np.ndarray) -> float:
    """Distance (pixels) from the outermost mask pixel centre of a leaf end to the true outline's end.

    p : (K,) distances (pixels, along the measured direction, ascending, p[0] = 0) of the K outermost
    mask pixel centres behind the outermost one.

    Pixel centres inside an outline sample it with unit density, so near an end the number of
    centres within x of the true end grows like Lambda(x) = c x^gamma (gamma 1: an end cut straight
    across, 1.5: a round end, 2: a straight-sided pointed tip, more: a tip with concave sides). The K
    outermost centres then lie at g + p_j with likelihood prod_j lambda(g + p_j) exp(-Lambda(g + p_K))
    (a Poisson process; c profiled out). Returns the posterior median of g (uniform priors on
    g in (0, 8] px and on gamma): about 0.3 px at round ends and 1-3 px at tips narrower than a pixel,
    where the fixed half pixel lost the tip.
    """
    p = np.asarray(p, dtype=np.float64)
    k = p.size
    if k < 3:
        return 0.5
    x = np.log(_GAP_GRID[:, None] + p[None, :])  # (G, K)
    sum_l, last_l = x.sum(axis=1), x[:, -1]
    # log L(g, gamma) = K log(K gamma) - K gamma log(g + p_K) + (gamma - 1) sum_j log(g + p_j) - K
    gam = _GAP_SHAPES[:, None]
    ll = k * np.log(k * gam) - k * gam * last_l[None, :] + (gam - 1.0) * sum_l[None, :]
    c = np.cumsum(np.exp(ll - ll.max()).sum(axis=0))
    return float(_GAP_GRID[min(int(np.searchsorted(c, 0.5 * c[-1])), _GAP_GRID.size - 1)])


def end_position(
    s: np.ndarray,
    grad: np.ndarray,
    pix: np.ndarray,
    *,
    hi: bool,
    k: int = 16,
    s_raw: np.ndarray | None = None,
) -> float:
    """Position (mm) of one end of a leaf along an in-plane coordinate, from its outermost pixels.

    s : (M,) the coordinate (mm, of the denoised points) of M candidate pixels, the outermost by ``s``;
    grad : (2,) its change (mm) per pixel step along columns and rows near this end; pix : (M, 2)
    (col, row) pixel positions; ``hi``: the end at large ``s``; s_raw : (M,) the coordinate of the
    measured (not denoised) points, NaN where none.

    The k outermost pixels in the image (``pix @ grad``: exact pixel positions, free of depth noise)
    each predict the outermost pixel centre's coordinate (their own coordinate plus their image
    distance to it); their mean averages the depth noise. Near a strongly bent or steeply viewed end
    the local plane fits of the denoising are biased; the mean difference to the raw points' prediction
    (unbiased, noisier) is added with the positive-part shrinkage max(0, 1 - se^2 / diff^2) (se: its
    standard error), so a difference the noise explains is not. The expected sub-pixel gap beyond
    the outermost centre (``lattice_end_gap``) is added last.
    """
    sign = 1.0 if hi else -1.0
    kk = min(k, s.size)
    gs = float(np.hypot(grad[0], grad[1]))
    if s.size == 0 or not np.isfinite(gs) or gs <= 0:
        return float("nan")
    sig = sign * (pix @ grad)  # increases outwards
    o = np.argpartition(-sig, kk - 1)[:kk] if s.size > kk else np.arange(s.size)
    o = o[np.argsort(-sig[o], kind="stable")]
    d_mm = sig[o[0]] - sig[o]  # >= 0, ascending
    pred = sign * s[o] + d_mm
    base = float(pred.mean())
    if s_raw is not None:
        sr = s_raw[o]
        ok = np.isfinite(sr)
        if int(ok.sum()) >= 3:
            diff = sign * (sr[ok] - s[o][ok])  # raw minus denoised prediction (the same image distance)
            dbar = float(diff.mean())
            se2 = float(diff.var(ddof=1)) / diff.size
            if dbar != 0.0:
                base += dbar * max(0.0, 1.0 - se2 / (dbar * dbar))
    return sign * (base + lattice_end_gap(d_mm / gs) * gs)


def surface_length(
    s: np.ndarray,
    t: np.ndarray,
    h: np.ndarray,
    s_lo: float,
    s_hi: float,
    *,
    spacing: float,
    var: np.ndarray | None = None,
    noise_scale_mm: float | None = None,
) -> float:
    """Midrib arc length (mm) from axis coordinate ``s``, perpendicular ``t`` and height ``h`` (N,).

    var : (N,) relative noise variance of each height (e.g. the denoising fit's leverage), or None:
        the bin medians are weighted by 1 / sqrt(mean variance) instead of sqrt(count) (a bin of
        one-sided or wedge-shaped fits at an outline or tip counts for little).
    noise_scale_mm : the correlation length of the heights' noise (the denoising window's footprint),
        or None: the spline's knots are then at least 3 noise scales apart (none on small leaves: one
        cubic), so correlated noise cannot bend the profile; None: a knot every ~8 bins.
    """
    span = s_hi - s_lo
    if not np.isfinite(span) or span <= 0 or s.size < 5:
        return float("nan")
    n_bins = int(np.clip(span / max(3.0 * spacing, span / 150.0), 6, 150))
    edges = np.linspace(float(s.min()), float(s.max()), n_bins + 1)
    b = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n_bins - 1)
    bins = np.arange(n_bins)
    # per-bin extent of t: the strip is centred between the bin's outline points (a radix sort by bin,
    # then min / max per bin)
    o = np.argsort(b.astype(np.int16), kind="stable")  # n_bins <= 150 fits int16
    ts = t[o]
    counts = np.bincount(b, minlength=n_bins)
    starts = np.cumsum(counts) - counts
    full = counts >= 1
    t_lo = np.full(n_bins, np.nan)
    t_hi = np.full(n_bins, np.nan)
    t_lo[full] = np.minimum.reduceat(ts, starts[full])
    t_hi[full] = np.maximum.reduceat(ts, starts[full])
    lone = counts == 1  # a bin needs two points
    t_lo[lone] = t_hi[lone] = np.nan
    t_mid = 0.5 * (t_lo + t_hi)
    half = np.maximum(0.15 * (t_hi - t_lo), 1.5 * spacing)
    strip = np.abs(t - t_mid[b]) <= half[b]
    i_strip = np.flatnonzero(strip)
    bb, ss_, hh = b[i_strip], s[i_strip], h[i_strip]
    vv = var[i_strip] if var is not None else None
    o2 = _sort_by_bin(hh, bb)
    bb, hh = bb[o2], hh[o2]
    ss_ = ss_[o2]
    st2 = np.searchsorted(bb, bins)
    cn2 = np.searchsorted(bb, bins, side="right") - st2
    use = cn2 >= 1
    h_med = hh[np.minimum(st2 + cn2 // 2, max(hh.size - 1, 0))] if hh.size else np.zeros(n_bins)
    s_mean = np.bincount(bb, weights=ss_, minlength=n_bins) / np.maximum(cn2, 1)
    sb, hb, wb = s_mean[use], h_med[use], cn2[use].astype(float)
    sb_a, hb_a, wb_a = np.array(sb), np.array(hb), np.sqrt(np.array(wb))
    if vv is not None:
        v_mean = np.bincount(bb, weights=vv, minlength=n_bins)[use] / cn2[use]
        wb_a = 1.0 / np.sqrt(np.maximum(v_mean, 1e-12))
    grid = np.linspace(s_lo, s_hi, 1001)
    inner = (grid >= sb_a[0]) & (grid <= sb_a[-1])
    hg = np.empty_like(grid)
    try:
        from scipy.interpolate import LSQUnivariateSpline

        # a knot every ~8 bins (at most 12), or every >= 3 noise correlation lengths: stiff enough that
        # depth noise on small leaves does not turn into wiggles that lengthen the arc, free enough for
        # S-shaped and strongly bent midribs
        n_knots = int(np.clip(len(sb_a) // 8, 1, 12))
        if noise_scale_mm is not None and noise_scale_mm > 0:
            n_knots = int(np.clip((sb_a[-1] - sb_a[0]) / (3.0 * noise_scale_mm), 1, 13)) - 1
        if n_knots < 1:
            raise ValueError("a single cubic")  # the polynomial below
        knots = np.linspace(sb_a[0], sb_a[-1], n_knots + 2)[1:-1]
        spl = LSQUnivariateSpline(sb_a, hb_a, knots, w=wb_a, k=3)
        hg[inner] = spl(grid[inner])
        ends = sb_a[[0, -1]]
        (d0, d1), (h0, h1) = spl(ends, nu=1), spl(ends)
    except ValueError:
        coef = np.polyfit(sb_a, hb_a, min(3, len(sb_a) - 1), w=wb_a)
        hg[inner] = np.polyval(coef, grid[inner])
        dcoef = np.polyder(coef)
        d0, d1 = float(np.polyval(dcoef, sb_a[0])), float(np.polyval(dcoef, sb_a[-1]))
        h0, h1 = float(np.polyval(coef, sb_a[0])), float(np.polyval(coef, sb_a[-1]))
    lo = grid < sb_a[0]
    hi = grid > sb_a[-1]
    hg[lo] = h0 + d0 * (grid[lo] - sb_a[0])
    hg[hi] = h1 + d1 * (grid[hi] - sb_a[-1])
    return float(np.sum(np.hypot(np.diff(grid), np.diff(hg))))


def grid_tangents(
    rays: np.ndarray,
    rng_fit: np.ndarray,
    d_dcol: np.ndarray,
    d_drow: np.ndarray,
    mask: np.ndarray,
    *,
    at: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface tangents per column/row step (h, w, 3) of P = c + d * ray on ``mask`` pixels.

    at : optional (h, w) bool: return only the tangents at these pixels, (K, 3) each in row-major
        order (identical to ``pu[at]`` of the full result, without the full-grid products).

    rays : (h, w, 3) unit ray directions (NaN where unknown); rng_fit : fitted range (h, w).
    Ray derivatives use central differences between valid neighbours, one-sided at the edges.
    """

    def deriv(axis: int) -> np.ndarray:
        # central difference where both neighbours' differences are valid, else the valid one-sided one;
        # computed on the (n-1) differences along ``axis`` only (first/last: the one-sided difference)
        out = np.full_like(rays, np.nan)
        r = rays if axis == 0 else rays.transpose(1, 0, 2)
        o = out if axis == 0 else out.transpose(1, 0, 2)
        if r.shape[0] >= 2:
            dl = r[1:] - r[:-1]
            fwd, bwd = dl[1:], dl[:-1]
            fin = np.isfinite(dl[..., 0])
            both = fin[1:] & fin[:-1]
            o[1:-1] = np.where(both[..., None], 0.5 * (fwd + bwd), np.where(np.isfinite(fwd), fwd, bwd))
            o[0] = dl[0]
            o[-1] = dl[-1]
        bad = ~np.isfinite(out[..., 0]) & mask
        if bad.any():
            good = np.isfinite(out[..., 0]) & mask
            n_good = int(good.sum())  # the rays vary smoothly: the mean derivative (as _deriv_at)
            fill = np.ones(n_good) @ out[good] / n_good if n_good else np.zeros(3)
            out[bad] = fill
        return out

    if at is not None and np.array_equal(at, mask):
        # only at the ``at`` pixels: the same differences and products on far fewer elements
        f = np.flatnonzero(at)
        ii, jj = np.divmod(f, at.shape[1])
        r_at = np.take(rays.reshape(-1, 3), f, axis=0)
        d_at = np.take(rng_fit, f)[:, None]
        ru_a, rv_a = _deriv_at(rays, ii, jj, 1), _deriv_at(rays, ii, jj, 0)
        pu_at = np.take(d_dcol, f)[:, None] * r_at + d_at * ru_a
        return pu_at, np.take(d_drow, f)[:, None] * r_at + d_at * rv_a
    ru, rv = deriv(1), deriv(0)
    if at is not None:
        r_at, d_at = rays[at], rng_fit[at][:, None]
        return d_dcol[at][:, None] * r_at + d_at * ru[at], d_drow[at][:, None] * r_at + d_at * rv[at]
    pu = d_dcol[..., None] * rays + rng_fit[..., None] * ru
    pv = d_drow[..., None] * rays + rng_fit[..., None] * rv
    return pu, pv


def _deriv_at(rays: np.ndarray, ii: np.ndarray, jj: np.ndarray, axis: int) -> np.ndarray:
    """``grid_tangents``' ray derivative along ``axis`` (1: columns, 0: rows) at pixels (ii, jj) (K,)
    only (the mask pixels, whose median fills the undefined ones): the same element-wise operations
    as the full-grid version, so the values are identical."""
    h, w = rays.shape[:2]
    n = rays.shape[axis]
    out = np.full((ii.size, 3), np.nan)
    if n >= 2 and ii.size:
        flat = rays.reshape(-1, 3)
        pos = ii if axis == 0 else jj
        step = w if axis == 0 else 1
        f = ii * w + jj
        first, last = pos == 0, pos == n - 1
        r_c = np.take(flat, f, axis=0)
        fwd = np.take(flat, np.where(last, f, f + step), axis=0) - r_c  # r[i + 1] - r[i] (not at the end)
        bwd = r_c - np.take(flat, np.where(first, f, f - step), axis=0)  # r[i] - r[i - 1] (not at 0)
        both = np.isfinite(fwd[:, 0]) & np.isfinite(bwd[:, 0])
        out = fwd + bwd
        out *= 0.5  # the central difference, right for most pixels; the few others fixed below
        odd = np.flatnonzero(~both | first | last)
        if odd.size:
            f_o, b_o = fwd[odd], bwd[odd]
            one_sided = np.where(np.isfinite(f_o), f_o, b_o)
            val = np.where(both[odd][:, None], out[odd], one_sided)
            val = np.where(first[odd][:, None], f_o, np.where(last[odd][:, None], b_o, val))
            out[odd] = val
    bad = ~np.isfinite(out[:, 0])
    if bad.any():
        good = ~bad
        # the rays vary smoothly over a leaf: the mean derivative of the others
        n_good = int(good.sum())
        out[bad] = np.ones(n_good) @ out[good] / n_good if n_good else np.zeros(3)  # BLAS sums
    return out


def smooth_heights(uv: np.ndarray, h: np.ndarray, *, k: int = 16) -> np.ndarray:
    """Heights (N,) smoothed by a local linear least-squares fit over the k nearest neighbours in the
    plane (removes the noise that would inflate a lifted triangulation's area)."""
    from scipy.spatial import cKDTree

    n = uv.shape[0]
    if n < 4:
        return h.copy()
    k = min(k, n)
    _, nb = cKDTree(uv).query(uv, k=k)
    x = uv[nb] - uv[:, None, :]  # (N, k, 2)
    a = np.concatenate([np.ones((n, k, 1)), x], axis=2)  # (N, k, 3)
    ata = np.einsum("nki,nkj->nij", a, a)
    atb = np.einsum("nki,nk->ni", a, h[nb])
    ata += np.eye(3) * 1e-9 * np.trace(ata, axis1=1, axis2=2)[:, None, None]
    try:
        sol = np.linalg.solve(ata, atb[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return h.copy()
    out = sol[:, 0]
    bad = ~np.isfinite(out)
    out[bad] = h[bad]
    return out


def delaunay_area(uv: np.ndarray, points: np.ndarray, *, spacing: float) -> tuple[float, float]:
    """(surface area, projected area) mm^2 of an unorganized leaf: Delaunay on the projection ``uv``
    (N, 2), triangles with an edge longer than 4 x ``spacing`` dropped, lifted to ``points`` (N, 3);
    plus a half-spacing band along the triangulation's boundary."""
    if uv.shape[0] < 3:
        return float("nan"), float("nan")
    try:
        tri = Delaunay(uv).simplices
    except Exception:  # scipy raises QhullError for degenerate input
        return float("nan"), float("nan")
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    e = np.stack(
        [np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)], 1
    )
    keep = e.max(axis=1) <= 4.0 * spacing
    tri = tri[keep]
    if tri.shape[0] == 0:
        return float("nan"), float("nan")
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    proj = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    p0, p1, p2 = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    surf = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    boundary = counts[inv.ravel()] == 1
    be = edges[boundary]
    perim = float(np.linalg.norm(uv[be[:, 0]] - uv[be[:, 1]], axis=1).sum())
    band = 0.5 * spacing * perim
    return float(surf.sum() + band), float(proj.sum() + band)
