"""Parameters of the classical detector, one frozen dataclass per stage, nested in :class:`ClassicalParams`.

Pixels are working-image pixels (the downscaled image) unless noted. Every parameter name is unique
across the stages, so :meth:`ClassicalParams.from_overrides` and :meth:`ClassicalParams.with_overrides`
take a parameter by its name alone (``{"normal_jump_deg": 28}``) or inside its stage
(``{"boundaries": {"normal_jump_deg": 28}}``), and :meth:`ClassicalParams.flat` lists them all by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any

import numpy as np


@dataclass(frozen=True)
class VegetationParams:
    """Green-vegetation pixels (:func:`~service.core.detection.classical.vegetation.vegetation_mask`)."""

    exg_min: float = 0.10  # excess green on chromaticity, in [-1, 2]
    hue_min_deg: float = 45.0
    hue_max_deg: float = 175.0
    sat_min: float = 0.15
    val_min: float = 0.12
    hole_area_px: int = 30  # holes smaller than this inside the vegetation mask are filled


@dataclass(frozen=True)
class OpeningParams:
    """The opening that removes stems and petioles from the vegetation mask, and the tips it keeps."""

    stem_width_mm: float = 4.4  # structures thinner than this (petioles ~3.8 mm) are removed (with a cloud)
    stem_width_px: float = 6.0  # the same without a cloud, in working pixels
    tip_max_mm: float = 8.0  # thin pieces reaching at most this far beyond the leaf body are tips (kept)
    tip_max_px: float = 8.0  # the same without a cloud, working pixels


@dataclass(frozen=True)
class BoundaryParams:
    """3D boundaries between surfaces (:func:`~service.core.detection.classical.boundaries.surface_edges`)."""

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


@dataclass(frozen=True)
class SplitParams:
    """Touching leaves split at the necks of the distance transform
    (:func:`~service.core.detection.classical.split.split_touching`)."""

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
    edge_assign_px: float = 5.0  # boundary/edge pixels up to this far from an instance join it


@dataclass(frozen=True)
class RegionParams:
    """Which regions are kept: size, young leaflets, compactness
    (:func:`~service.core.detection.classical.regions.accept_regions`)."""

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
    min_fill: float = 0.6  # area / area of the inertia ellipse: leaves are compact, stem junctions are not
    strip_ratio: float = 0.35  # per-region opening radius (x its half-width) that cuts attached stems
    min_core_fraction: float = 0.6  # >= this share of a leaf's pixels survive the stem-removing opening


@dataclass(frozen=True)
class StemPieceParams:
    """Stem pieces told from leaves by their shape (in 3D with a cloud, else in 2D)."""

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


@dataclass(frozen=True)
class TipParams:
    """A region's thin ends after the opening that strips its stems
    (:func:`~service.core.detection.classical.regions.with_free_tips`)."""

    tip_restore_ratio: float = 0.5  # pixels up to (1 + this) x the opening's radius beyond the core are kept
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


@dataclass(frozen=True)
class SurfaceParams:
    """3D cuts of a region or mask (:mod:`~service.core.detection.classical.surface`; with a cloud)."""

    surface_out_mm: float = 4.5  # region pixels this far off the leaf's surface are cut (0: off) ...
    surface_out_rms: float = 4.0  # ... or this many times the fit's RMS if larger
    surface_trim_pct: tuple[float, ...] = (80.0, 80.0, 80.0)  # the fit's successive inlier percentiles
    far_chunk_ratio: float = 3.0  # pieces of a full-resolution mask farther than this x its median ...
    far_chunk_min_mm: float = 40.0  # ... (and this) from its median point ...
    far_chunk_min_px: int = 20  # ... of at least this many full-resolution pixels are cut (ratio 0: off)


@dataclass(frozen=True)
class RejoinParams:
    """Small rejected pieces given back to the region they continue
    (:func:`~service.core.detection.classical.regions.rejoin_fragments`; with a cloud)."""

    rejoin_max_area_px: int = 80  # a rejected piece smaller than this (working px; 0: off) ...
    rejoin_min_area_px: int = 3  # ... and at least this large ...
    rejoin_max_elongation: float = 3.5  # ... not a stem segment (2D major / minor axis) ...
    rejoin_plane_mm: float = 1.5  # ... whose points lie this close (median) to the plane of the kept
    rejoin_band_px: float = 4.0  # ... region's band this wide along their common boundary joins it


@dataclass(frozen=True)
class ClassicalParams:
    """Parameters of :class:`~service.core.detection.classical.detector.ClassicalDetector`, by stage.

    ``ClassicalParams(boundaries=BoundaryParams(normal_jump_deg=28))``, or by name alone:
    ``ClassicalParams.from_overrides({"normal_jump_deg": 28})``, ``p.with_overrides(normal_jump_deg=28)``.
    """

    work_max_side: int = 640  # the longer image side is downscaled (by an integer factor) to at most this
    vegetation: VegetationParams = field(default_factory=VegetationParams)
    opening: OpeningParams = field(default_factory=OpeningParams)
    boundaries: BoundaryParams = field(default_factory=BoundaryParams)
    split: SplitParams = field(default_factory=SplitParams)
    regions: RegionParams = field(default_factory=RegionParams)
    stem_pieces: StemPieceParams = field(default_factory=StemPieceParams)
    tips: TipParams = field(default_factory=TipParams)
    surface: SurfaceParams = field(default_factory=SurfaceParams)
    rejoin: RejoinParams = field(default_factory=RejoinParams)
    nms_iou: float = 0.5  # detections overlapping a better one by more than this mask IoU go
    max_detections: int = 200

    def to_dict(self) -> dict[str, Any]:
        """The parameters as plain JSON-able values, nested by stage (``from_overrides`` takes it back)."""
        return asdict(self)

    @classmethod
    def from_overrides(cls, overrides: Mapping[str, Any]) -> ClassicalParams:
        """The defaults with ``overrides`` (e.g. parsed JSON) applied, see :meth:`with_overrides`."""
        return cls().with_overrides(**overrides)

    def with_overrides(self, **overrides: Any) -> ClassicalParams:
        """A copy with ``overrides`` applied.

        A key is a parameter's name (``normal_jump_deg=28``) or a stage's (``boundaries={"normal_jump_deg":
        28}``, a mapping of its parameters' names, or a stage object). Raises ValueError naming the
        unknown names, and naming the parameter for one given twice or a value of the wrong kind: a flag
        takes true/false, a count an integer, a measure any finite number, a tuple a list of finite
        numbers.
        """
        unknown = [k for k in overrides if k not in _STAGE_OF and k not in _STAGES and k not in _TOP]
        for k, v in overrides.items():
            if k in _STAGES and isinstance(v, Mapping):
                unknown += [f"{k}.{n}" for n in v if _STAGE_OF.get(n) != k]
        if unknown:
            s = "s" if len(unknown) > 1 else ""
            raise ValueError(f"unknown classical detector parameter{s} " + ", ".join(map(repr, unknown)))
        top: dict[str, Any] = {}
        staged: dict[str, dict[str, Any]] = {}

        def put(stage: str, name: str, value: Any) -> None:
            values = staged.setdefault(stage, {})
            if name in values:
                raise ValueError(f"classical detector parameter {name!r} given twice")
            values[name] = _checked(name, getattr(getattr(self, stage), name), value)

        for k, v in overrides.items():
            if k in _STAGES and isinstance(v, Mapping):
                for n, x in v.items():
                    put(k, n, x)
            elif k in _STAGES:
                if type(v) is not type(getattr(self, k)):
                    raise ValueError(
                        f"classical detector stage {k!r} takes an object of parameter names and values "
                        f"or a {type(getattr(self, k)).__name__}, got {v!r}"
                    )
                top[k] = v
            elif k in _STAGE_OF:
                put(_STAGE_OF[k], k, v)
            else:
                top[k] = _checked(k, getattr(self, k), v)
        for stage, values in staged.items():
            top[stage] = replace(top.get(stage, getattr(self, stage)), **values)
        return replace(self, **top)

    def flat(self) -> dict[str, Any]:
        """Every parameter by its name alone (the stages flattened)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _STAGES:
                out.update({g.name: getattr(v, g.name) for g in fields(v)})
            else:
                out[f.name] = v
        return out


def _checked(name: str, default: Any, value: Any) -> Any:
    """``value`` as the kind of ``default`` (float for a number, tuple of floats for a list), or
    ValueError naming the parameter."""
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
    return value


def _finite_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


_DEFAULTS = ClassicalParams()
_STAGES = {f.name for f in fields(ClassicalParams) if is_dataclass(getattr(_DEFAULTS, f.name))}
_TOP = {f.name for f in fields(ClassicalParams)} - _STAGES
_STAGE_OF = {f.name: stage for stage in _STAGES for f in fields(getattr(_DEFAULTS, stage))}
assert len(_STAGE_OF) == sum(len(fields(getattr(_DEFAULTS, s))) for s in _STAGES), "a name in two stages"
assert not (_STAGE_OF.keys() & (_TOP | _STAGES)), "a stage's parameter named like a stage or a top field"
