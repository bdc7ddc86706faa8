"""Touching leaves at the same height, split at the necks of the distance transform.

A marker watershed of the distance transform over-segments; neighbouring basins are joined, highest
saddle first, unless the neck between them is narrow for the smaller one, or shallower but between two
surfaces (their bands along the boundary lie on different planes or differ in brightness: a leaflet
lying across another at a different angle).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi
from skimage.morphology import h_maxima
from skimage.segmentation import watershed

from .params import SplitParams
from .shape import pca_normal


def split_touching(
    core: np.ndarray,
    params: SplitParams,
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
    ws, nm = _basins(core, dt)
    if nm < 2:
        return ws
    peak = np.zeros(nm + 1)
    np.maximum.at(peak, ws.ravel(), dt.ravel())
    saddles = _saddles(ws, dt, nm)
    if saddles is None:
        return ws  # no two basins touch
    key, saddle = saddles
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
    for j in np.argsort(-saddle, kind="stable"):
        i, k = int(key[j] // (nm + 1)), int(key[j] % (nm + 1))
        ra, rb = root(i), root(k)
        if ra == rb:
            continue
        small = min(gpeak[ra], gpeak[rb])
        sd = float(saddle[j])
        if sd < keep_ratio * small and small - sd >= params.split_min_px:
            continue  # a real neck: two leaves
        if (
            use_crease
            and small >= params.crease_min_peak_px
            and sd < params.crease_neck_ratio * small
            and _two_surfaces(ws, basin_sl, i, k, small, sd, params, xyz, gray)
        ):
            continue
        parent[rb] = ra
        gpeak[ra] = max(gpeak[ra], gpeak[rb])
    roots = np.array([root(i) for i in range(nm + 1)])
    return roots[ws].astype(np.int32)


def _basins(core: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, int]:
    """(labels (h, w) int32, count) of the watershed of ``-dt`` (the distance transform of ``core``) from
    its maxima of dynamic >= 1 px, one marker more at the maximum of each component without one (a
    plateau thinner than the dynamic)."""
    mx = h_maxima(dt, 1.0).astype(bool) & core
    markers, nm = ndi.label(mx, structure=np.ones((3, 3)))
    comp, nc = ndi.label(core)
    has = np.zeros(nc + 1, bool)
    has[comp[mx]] = True
    if not has[1:].all():
        for k in np.nonzero(~has[1:])[0] + 1:
            nm += 1
            markers[comp == k] = nm
    return watershed(-dt, markers, mask=core).astype(np.int32), int(nm)


def _saddles(ws: np.ndarray, dt: np.ndarray, nm: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(pair keys lo x (nm + 1) + hi, saddles) of the touching basins of ``ws``: the saddle of two basins
    is the highest min(``dt``) over their 4-neighbour pixel pairs. None when no two basins touch."""
    a = np.concatenate([ws[:, 1:].ravel(), ws[1:].ravel()])
    b = np.concatenate([ws[:, :-1].ravel(), ws[:-1].ravel()])
    d = np.minimum(
        np.concatenate([dt[:, 1:].ravel(), dt[1:].ravel()]),
        np.concatenate([dt[:, :-1].ravel(), dt[:-1].ravel()]),
    )
    sel = (a != b) & (a > 0) & (b > 0)
    lo, hi, d = np.minimum(a[sel], b[sel]), np.maximum(a[sel], b[sel]), d[sel]
    if not sel.any():
        return None
    key = lo.astype(np.int64) * (nm + 1) + hi
    order = np.lexsort((-d, key))
    key, d = key[order], d[order]
    first = np.r_[True, key[1:] != key[:-1]]
    return key[first], d[first]


def _two_surfaces(
    ws: np.ndarray,
    basin_sl: list[tuple[slice, slice] | None],
    i: int,
    k: int,
    small: float,
    sd: float,
    params: SplitParams,
    xyz: np.ndarray | None,
    gray: np.ndarray | None,
) -> bool:
    """Whether basins ``i`` and ``k`` of ``ws``, meeting at a shallow neck (saddle ``sd``, the smaller
    peak ``small``), are two surfaces: their bands' planes differ by ``crease_angle_deg``, or their
    brightness by ``crease_gray_ratio``, or (both at least ``crease_big_peak_px`` thick, at a neck below
    ``crease_big_neck_ratio`` x the smaller peak) their planes by ``crease_big_angle_deg``."""
    cos_ik, gray_diff = _band_surfaces(ws, basin_sl, i, k, params.crease_band_px, xyz, gray)
    if cos_ik <= np.cos(np.deg2rad(params.crease_angle_deg)) or gray_diff >= params.crease_gray_ratio:
        return True  # a shallow neck between two differently oriented or lit surfaces: two leaves
    # two big leaves meeting at a clear neck, at a smaller angle
    return bool(
        small >= params.crease_big_peak_px
        and sd < params.crease_big_neck_ratio * small
        and cos_ik <= np.cos(np.deg2rad(params.crease_big_angle_deg))
    )


def _band_surfaces(
    ws: np.ndarray,
    basin_sl: list[tuple[slice, slice] | None],
    i: int,
    k: int,
    band_px: float,
    xyz: np.ndarray | None,
    gray: np.ndarray | None,
) -> tuple[float, float]:
    """(|cosine| of the angle between the best planes; brightness difference as a share of the
    brighter) of the bands (``band_px`` wide) of basins ``i`` and ``k`` of ``ws`` along their common
    boundary; NaN where unknown. Local, so a leaf that bends or shades gradually along its length is
    not split. basin_sl : ``ndi.find_objects(ws)``."""
    cos_ik, gray_diff = float("nan"), float("nan")
    si, sk = basin_sl[i - 1], basin_sl[k - 1]
    if si is None or sk is None:
        return cos_ik, gray_diff
    sl = (
        slice(max(min(si[0].start, sk[0].start) - 1, 0), max(si[0].stop, sk[0].stop) + 1),
        slice(max(min(si[1].start, sk[1].start) - 1, 0), max(si[1].stop, sk[1].stop) + 1),
    )
    sub = ws[sl]
    mi, mk = sub == i, sub == k
    bi = mi & (ndi.distance_transform_edt(~mk) <= band_px)
    bk = mk & (ndi.distance_transform_edt(~mi) <= band_px)
    if xyz is not None:
        pi, pk = xyz[sl][bi], xyz[sl][bk]
        pi, pk = pi[np.isfinite(pi).all(axis=1)], pk[np.isfinite(pk).all(axis=1)]
        if len(pi) >= 10 and len(pk) >= 10:
            ni, nk = pca_normal(pi)[1], pca_normal(pk)[1]
            cos_ik = abs(float(ni @ nk))
    if gray is not None and bi.any() and bk.any():
        gi, gk = float(gray[sl][bi].mean()), float(gray[sl][bk].mean())
        gray_diff = abs(gi - gk) / max(gi, gk, 1e-6)
    return cos_ik, gray_diff
