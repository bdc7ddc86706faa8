"""Sizes of a measured leaf surface: length and width as extents along and across the main axis of its
projection on a plane, their ends, surface length, the 'end_filled' test and the 1-sigma uncertainties.

Both branches of ``measure_leaf`` hand over a :class:`Surface` (organized: the denoised and filled area
pixels with their tangents; unorganized: the cleaned points); :func:`extents_and_sigmas` measures it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from service.core import leaf_size
from service.core.plane import PlaneFit

from .params import MeasureParams

NAN = float("nan")


@dataclass(frozen=True)
class Pixels:
    """Pixel positions of the extent's points, looked up on demand: ``at(idx)`` (K, 2) (col, row)."""

    col: np.ndarray  # (N,) int
    row: np.ndarray  # (N,) int

    def at(self, idx: np.ndarray) -> np.ndarray:
        return np.stack([self.col[idx], self.row[idx]], axis=1).astype(np.float64)


@dataclass(frozen=True)
class RawPoints:
    """The measured (not denoised) points of the extent's points, looked up on demand: ``at(idx)`` (K, 3),
    NaN where a point's own depth was not kept."""

    grid: np.ndarray  # (h * w, 3) the measured points of the crop
    flat: np.ndarray  # (N,) each extent point's flat pixel index
    kept: np.ndarray  # (N,) bool: its own depth was kept

    def at(self, idx: np.ndarray) -> np.ndarray:
        return np.where(self.kept[idx][:, None], self.grid[self.flat[idx]], np.nan)


@dataclass(frozen=True)
class Surface:
    """The points a leaf's sizes are measured on, with what the ends and the uncertainties need.

    points : (M, 3) float, mm (organized: the denoised and filled area pixels; unorganized: the cleaned
        points); centroid : (3,) mm, their mean; spacing : mm, > 0, their median neighbour distance;
    rays : (M, 3) unit camera rays through them; noise_end_mm : the depth noise left at an end, along
    the ray (organized: the robust range noise x the denoising fit's leverage; unorganized: the plane
    rms); mask_sigma_px : outline placement per end, pixel steps (0 for unorganized points).
    Organized only (None otherwise): pu, pv (M, 3) mm, the surface tangents per column / row step;
    pixels, their image positions; raw, the measured points; leverage (M,), each range's relative noise
    variance; noise_scale_mm, the denoising window's size on the leaf; footprints (M, 3) mm², pu x pv
    (each pixel's area along its normal).
    """

    points: np.ndarray
    centroid: np.ndarray
    spacing: float
    rays: np.ndarray
    noise_end_mm: float
    mask_sigma_px: float
    pu: np.ndarray | None = None
    pv: np.ndarray | None = None
    pixels: Pixels | None = None
    raw: RawPoints | None = None
    leverage: np.ndarray | None = None
    noise_scale_mm: float | None = None
    footprints: np.ndarray | None = None


def usable_spacing(spacing: float) -> float:
    """``spacing`` (mm), or 1 mm where it is not finite and positive."""
    if not np.isfinite(spacing) or spacing <= 0:
        spacing = 1.0
    return spacing


@dataclass(frozen=True)
class Extent:
    """Extents of a leaf's points on one plane, mm: ``length`` along the main axis of their projection,
    ``width`` across it; s, t, h (N,) mm, each point's coordinate along the axis, across it and normal
    to the plane; s_lo, s_hi: the length's ends on s; step_len, step_wid: the in-plane pixel steps at
    the two ends of each (two half-steps)."""

    length: float
    width: float
    s: np.ndarray
    t: np.ndarray
    h: np.ndarray
    s_lo: float
    s_hi: float
    step_len: float
    step_wid: float
    axis3: np.ndarray  # (3,) unit vector along the length, in the cloud's frame


def _median_small(v: np.ndarray) -> float:
    """np.median of a short 1D array (its value, without the generic overhead)."""
    v = np.sort(v)
    m = v.size // 2
    return float(v[m]) if v.size % 2 else float(0.5 * (v[m - 1] + v[m]))


def extent(
    pts: np.ndarray,
    plane: PlaneFit,
    *,
    spacing: float,
    pu: np.ndarray | None,
    pv: np.ndarray | None,
    pix: Pixels | None = None,
    pts_raw: RawPoints | None = None,
    end_pixels: int,
) -> Extent:
    """Length/width extents of ``pts`` (N, 3) on ``plane``. Organized scans (``pu``, ``pv`` (N, 3) tangents
    per column / row step): the pixel steps at the ends; with ``pix`` (the points' pixels) and more than
    2 x 3 x ``end_pixels`` points each end comes from ``leaf_size.end_position`` over its ``end_pixels``
    outermost pixels (``pts_raw``: the measured points), else outermost point + half a step."""
    uv, h, basis = leaf_size.project_on_plane(pts, plane.normal, plane.offset_mm)
    centre, (main, perp) = leaf_size.main_axes(uv)
    q = uv - centre
    s = q @ main
    t = q @ perp
    axis3, perp3 = main @ basis, perp @ basis
    k = min(5, s.size)
    m = max(3 * end_pixels, k)
    use_ends = pix is not None and pu is not None and pv is not None and s.size > 2 * m
    # the m outermost points at each end (sorted outwards), as candidates of both rules
    if s.size > 2 * m:
        cands = [
            np.argpartition(s, m - 1)[:m], np.argpartition(s, s.size - m)[-m:],
            np.argpartition(t, m - 1)[:m], np.argpartition(t, t.size - m)[-m:],
        ]  # fmt: skip
    else:
        o_s, o_t = np.argsort(s), np.argsort(t)
        cands = [o_s[:m], o_s[-m:], o_t[:m], o_t[-m:]]
    if pu is not None and pv is not None:
        # the k outermost at each end (their median step is order-free)
        outer = []
        for cand, coord, hi in zip(cands, (s, s, t, t), (False, True, False, True), strict=True):
            o = (
                np.argpartition(coord[cand], k - 1)[:k]
                if not hi
                else np.argpartition(coord[cand], cand.size - k)[-k:]
            )
            outer.append(cand[o])
        steps = _end_steps4(axis3, perp3, pu, pv, outer)
        pads = [0.5 * x if np.isfinite(x) else 0.5 * spacing for x in steps]
    else:
        pads = [0.5 * spacing] * 4
    s_lo, s_hi = float(s.min()) - pads[0], float(s.max()) + pads[1]
    t_lo, t_hi = float(t.min()) - pads[2], float(t.max()) + pads[3]
    if use_ends:
        assert pix is not None and pu is not None and pv is not None
        ends = []
        for cand, coord, dir3, dirp, hi in zip(
            cands, (s, s, t, t), (axis3, axis3, perp3, perp3), (main, main, perp, perp), (False, True, False, True),
            strict=True,
        ):  # fmt: skip
            # in-plane change per column / row step near this end (median over the candidates)
            grad = np.array([_median_small(pu[cand] @ dir3), _median_small(pv[cand] @ dir3)])
            raw = None if pts_raw is None else (pts_raw.at(cand) @ basis.T - centre) @ dirp
            ends.append(
                leaf_size.end_position(coord[cand], grad, pix.at(cand), hi=hi, k=end_pixels, s_raw=raw)
            )
        if np.isfinite(ends[0]) and np.isfinite(ends[1]):
            s_lo, s_hi = ends[0], ends[1]
        if np.isfinite(ends[2]) and np.isfinite(ends[3]):
            t_lo, t_hi = ends[2], ends[3]
    return Extent(
        length=s_hi - s_lo, width=t_hi - t_lo, s=s, t=t, h=h, s_lo=s_lo, s_hi=s_hi,
        step_len=pads[0] + pads[1], step_wid=pads[2] + pads[3], axis3=axis3,
    )  # fmt: skip


def end_filled(ex: Extent, measured: np.ndarray, params: MeasureParams) -> bool:
    """Whether an end of the length ``ex`` lies where the camera measured almost no depth: fewer than
    ``params.end_measured_min`` of the points within the outer ``params.end_window`` of the length at
    that end have their own depth (``measured`` (N,) bool, per point of ``ex``)."""
    reach = params.end_window * (ex.s_hi - ex.s_lo)
    for at_end in (ex.s <= ex.s_lo + reach, ex.s >= ex.s_hi - reach):
        n = int(at_end.sum())
        if n and int(measured[at_end].sum()) < params.end_measured_min * n:
            return True
    return False


def _end_steps4(
    axis3: np.ndarray, perp3: np.ndarray, pu: np.ndarray, pv: np.ndarray, idx: list[np.ndarray]
) -> list[float]:
    """``_end_steps`` of the four ends at once: the median in-plane pixel step along the axis at the pixels
    idx[0], idx[1] (the length's ends) and perpendicular at idx[2], idx[3] (the width's), with the 2 x 2
    inverses in closed form: the image direction g = J^-1 e has length |column of adj(J)| / |det J|."""
    sizes = [i.size for i in idx]
    ii = np.concatenate(idx)
    a, b = pu[ii] @ axis3, pv[ii] @ axis3  # J = [[a, b], [c, d]]: rows along / across, columns per col / row
    c, d = pu[ii] @ perp3, pv[ii] @ perp3
    det = np.abs(a * d - b * c)
    along = np.repeat([True, True, False, False], sizes)
    ng = np.where(along, np.hypot(d, c), np.hypot(b, a))  # |adj(J) e|
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.where((det > 0) & (ng > 0), det / ng, NAN)
    out = []
    for part in np.split(step, np.cumsum(sizes)[:-1]):
        fin = part[np.isfinite(part)]
        out.append(_median_small(fin) if fin.size else NAN)
    return out


@dataclass(frozen=True)
class Sizes:
    """A leaf's sizes, mm: length and width with their 1-sigma uncertainties, surface length (NaN where
    the midrib profile fails), ``axis`` (3,) the unit direction of the length, and whether an end of the
    length was placed by the fill (``end_filled``)."""

    length_mm: float
    width_mm: float
    surface_length_mm: float
    length_sigma_mm: float
    width_sigma_mm: float
    axis: tuple[float, float, float]
    end_filled: bool


def extents_and_sigmas(
    surface: Surface,
    main: PlaneFit,
    params: MeasureParams,
    *,
    length_plane: PlaneFit | None = None,
    width_plane: PlaneFit | None = None,
) -> Sizes:
    """Length (on ``length_plane``, default ``main``), width (on ``width_plane``, default ``main``) and
    surface length of ``surface``, each extent's 1 sigma from its two ends: pixel quantization step /
    sqrt(12), outline placement ``surface.mask_sigma_px`` x step and the end's depth noise moved into the
    plane, ``surface.noise_end_mm`` x sin(median view angle to ``main``)."""
    extent_on = partial(
        extent,
        surface.points,
        spacing=surface.spacing,
        pu=surface.pu,
        pv=surface.pv,
        pix=surface.pixels,
        pts_raw=surface.raw,
        end_pixels=params.end_pixels,
    )
    on_len, on_wid = length_plane or main, width_plane or main
    ex_len = extent_on(on_len)
    ex_wid = ex_len if on_wid is on_len else extent_on(on_wid)
    filled_end = surface.raw is not None and end_filled(ex_len, surface.raw.kept, params)
    surf = leaf_size.surface_length(
        ex_len.s, ex_len.t, ex_len.h, ex_len.s_lo, ex_len.s_hi, spacing=surface.spacing, var=surface.leverage,
        noise_scale_mm=surface.noise_scale_mm,
    )  # fmt: skip
    cos_v = np.clip(np.abs(surface.rays @ main.normal), 0.0, 1.0)
    sin_v = float(np.median(np.sqrt(1.0 - cos_v**2)))
    noise_in_plane = surface.noise_end_mm * sin_v
    mask_sigma = surface.mask_sigma_px

    def sigma(step_pair: float) -> float:
        step = step_pair  # two half-steps = one pixel step per end on average
        per_end = step**2 / 12.0 + (mask_sigma * step) ** 2 + noise_in_plane**2
        return float(np.sqrt(2.0 * per_end))

    axis = ex_len.axis3 / max(float(np.linalg.norm(ex_len.axis3)), 1e-12)
    return Sizes(
        length_mm=float(ex_len.length),
        width_mm=float(ex_wid.width),
        surface_length_mm=float(max(surf, ex_len.length)) if np.isfinite(surf) else NAN,
        length_sigma_mm=sigma(ex_len.step_len),
        width_sigma_mm=sigma(ex_wid.step_wid),
        axis=(float(axis[0]), float(axis[1]), float(axis[2])),
        end_filled=bool(filled_end),
    )
