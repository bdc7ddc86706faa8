"""Tracker settings, one frozen dataclass per stage, nested in :class:`TrackingParams`.

Distances are mm, angles degrees. Every setting's name is unique across the stages, so
:meth:`TrackingParams.from_overrides` and :meth:`TrackingParams.with_overrides` take a setting by its
name alone (``{"droop_motion": False}``) or inside its stage (``{"droop": {"droop_motion": False}}``),
and :meth:`TrackingParams.flat` lists them all by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any


@dataclass(frozen=True)
class PoseParams:
    """Rigid pose correction between scans (:func:`~service.core.tracking.pose.estimate_rigid_transform`)."""

    estimate_transform: bool = True  # False: the scans share one frame (no pose correction)
    max_shift_mm: float = 60.0  # largest plausible centroid displacement between scans (pose + growth)
    max_rotation_deg: float = 8.0  # larger estimated rotations fall back to translation only
    inlier_mm: float = 12.0  # MSAC inlier scale
    ransac_iterations: int = 150
    refine_iterations: int = 6
    min_spread_mm: float = (
        8.0  # 2nd principal spread of the paired centroids below which rotation is not fitted
    )
    identity_margin: float = 0.1  # keep the identity unless the estimate scores > this share better
    seed: int = 0  # RANSAC seed: results are deterministic for given inputs


@dataclass(frozen=True)
class PositionParams:
    """Position term of the cost: the residual to the track's predicted position, in the plant's
    cylindrical directions around its vertical axis (radial = outward, tangential, vertical)."""

    sigma_radial_mm: float = 16.6
    sigma_tangential_mm: float = 16.3
    sigma_vertical_mm: float = 7.5  # stem elongation lifts whole upper parts between scans
    gate_sigmas: float = 5.24  # Mahalanobis gate for active tracks
    reactivate_gate_sigmas: float = 5.0  # ... and for inactive ones
    max_residual_mm: float = 116.0  # absolute cap on the position residual, x sqrt(scans since seen)
    max_gap_scans: int = 4  # scans since seen count up to this many (residual cap, size prior)
    # a cut-off/hidden detection's centroid is its visible part's: extra position sigma, x the track's length
    unreliable_sigma_per_length: float = 0.203
    # growth motion: a leaf whose length grew by dL mm is predicted dL x radial_per_mm further out from
    # the plant axis and dL x up_per_mm higher; each growth_sigma_* adds that much sigma per mm of growth
    growth_motion: bool = True
    radial_per_mm: float = 1.22
    up_per_mm: float = 0.65
    growth_sigma_radial: float = 1.2
    growth_sigma_tangential: float = 0.64
    growth_sigma_vertical: float = 0.45


@dataclass(frozen=True)
class OrientationParams:
    """Orientation terms of the cost: sign-less angles between plane normals and between long axes."""

    sigma_angle_deg: float = 18.0  # normal angle residual scale
    gate_angle_deg: float = 90.0  # max normal angle; only between finite normals
    sigma_axis_deg: float = 15.0  # long-axis angle residual scale (when both sides know their axis)
    gate_axis_deg: float = 50.4
    # a cut-off/hidden detection's axis is that of its visible part: its axis term is weighted by this
    # and never gates (nor does it replace the track's axis)
    axis_unreliable_weight: float = 0.3


@dataclass(frozen=True)
class SizeParams:
    """Size prior: the expected log(length_new / length_old) per scan falls with the leaf's length L,
    growth_max_log / (1 + exp((L - growth_mid_mm) / growth_width_mm)): young leaves grow fast, mature
    ones not at all (defaults for tomato leaflets, weekly scans)."""

    growth_max_log: float = 1.81
    growth_mid_mm: float = 21.9
    growth_width_mm: float = 11.7
    sigma_log_size: float = 0.115  # log-size residual scale of a mature leaf (noise, spread)
    sigma_log_size_young: float = 0.25  # ... added for a young, fast-growing one
    min_size_ratio: float = 0.44  # gate: size_new >= this x size_old (not for cut-off/hidden sizes)
    max_size_ratio: float = 10.8  # gate: size_new <= this x size_old


@dataclass(frozen=True)
class MatchingParams:
    """The one-to-one assignment and what a match says."""

    new_track_cost: float = 22.3  # cost of explaining a detection by a new track
    reactivation_penalty: float = 2.0  # extra cost of matching an inactive track
    # a match is "ambiguous" (Assignment.ambiguous) when, by position and orientation alone (the size
    # terms and gate left out, after the pose correction), another track fits its detection, or another
    # detection its track, better by more than this (chi-square units; None: never ambiguous)
    ambiguous_margin: float | None = 2.0
    # a track missed in this scan is carried along by this share of its matched neighbours' motion
    # consensus, so that it is where its compound leaf went when it is seen again
    gap_carry_motion: float = 0.835


@dataclass(frozen=True)
class LocalMotionParams:
    """Local motion consensus (:func:`~service.core.tracking.matching.local_motion`): leaflets of one
    compound leaf move together, so after a first assignment each track's prediction is shifted by the
    leave-one-out weighted mean residual of its matched neighbours (near in space and in size) and the
    assignment is solved again."""

    local_motion: bool = True
    local_iterations: int = 2
    local_radius_mm: float = 66.0  # Gaussian scale of the neighbour weight over track distance
    local_size_log_sigma: float = 1.21  # ... and over the log length ratio of the two tracks
    local_prior_weight: float = 0.108  # pseudo-weight of "no extra motion" (shrinks a weak consensus)
    local_max_cost: float = 25.0  # only matches at most this costly are evidence
    local_sigma_shrink: float = 0.47  # growth sigmas x (1 - this x support) where neighbours back the shift
    local_base_shrink: float = 0.035  # position sigmas of the cost x (1 - this x support); gates unchanged


@dataclass(frozen=True)
class PairParams:
    """Second-order refinement (:func:`~service.core.tracking.matching.pair_refine`): a local search
    on cost + pair_weight x sum over neighbouring matched tracks of w_jk (1 - cos a_jk) / 2, a_jk the
    angle between the two tracks' relative position and that of their detections (a left/right leaflet
    pair keeps its order while it grows), w_jk = exp(-d_jk^2 / (2 pair_radius_mm^2))."""

    pair_weight: float = 11.0  # 0: off
    pair_radius_mm: float = 34.2
    pair_min_mm: float = 4.0  # closer tracks give no direction
    pair_moves: bool = True  # besides swaps, also moves to unmatched tracks and from new tracks
    pair_unreliable_factor: float = 6.26  # pair term x this where either detection is cut-off/hidden


@dataclass(frozen=True)
class DroopParams:
    """Droop pass (:mod:`service.core.tracking.droop`): a wilting (or recovering) compound leaf swings
    its leaflets down (up) together about a horizontal axis near its attachment at the stem, turning
    their normals and long axes, so the first pass leaves them unmatched. The tracks it leaves unmatched
    or matched poorly are grouped and registered onto the left-over detections by a rotation about the
    horizontal axis across the group's outward direction plus a translation, seeded by two tentative
    pairs; a motion is kept when enough tracks land near a size-compatible detection and the motion is
    a plausible droop (its axis near the stem, at about the group's height, little sideways motion)."""

    droop_motion: bool = True
    droop_weak_cost: float = 9.0  # first-pass matches costlier than this are open to the droop pass
    droop_group_radius_mm: float = 120.0  # tracks of one group lie this close to a seed track
    droop_max_shift_mm: float = 160.0  # largest displacement of a tentative pair
    droop_max_deg: float = 80.0  # largest rotation
    droop_inlier_mm: float = 38.0  # rigid residual of an inlier (the rachis also curls)
    # normal and axis agreement of an inlier after the rotation (90: none; a wilting leaflet also pitches
    # and bends on its own, so its orientation after the group's rotation tells little)
    droop_angle_gate_deg: float = 90.0
    droop_min_inliers: int = 2
    droop_tries: int = 60  # best-scoring seed motions tried per group
    droop_max_sideways_mm: float = 30.0  # largest translation along the rotation axis
    droop_pivot_radius_mm: float = 60.0  # the rotation axis passes this close to the plant axis ...
    droop_pivot_height_mm: float = 40.0  # ... within this height of the group's mean (before and after)
    droop_seed_size_z: float = 2.0  # seed pairs have sizes within this many sigmas of the size prior
    droop_seed_min_ratio: float = 0.5  # a cut-off/hidden seed (one of two) measures >= this x the track
    droop_min_length_mm: float = 25.0  # the two seed tracks of a group are at least this long ...
    droop_min_move_mm: float = 25.0  # ... and each moves at least this far
    droop_max_groups: int = 6
    droop_pairs_per_track: int = 6  # tentative pairs per track that seed motions (its nearest detections)
    droop_penalty: float = 0.5  # extra cost of a match explained by a droop motion


@dataclass(frozen=True)
class TrackingParams:
    """Settings of :func:`~service.core.tracking.tracker.track_scan`, by stage.

    ``TrackingParams(droop=DroopParams(droop_penalty=1.0))``, or by name alone:
    ``TrackingParams.from_overrides({"droop_penalty": 1.0})``, ``params.with_overrides(droop_penalty=1.0)``.
    """

    pose: PoseParams = field(default_factory=PoseParams)
    position: PositionParams = field(default_factory=PositionParams)
    orientation: OrientationParams = field(default_factory=OrientationParams)
    size: SizeParams = field(default_factory=SizeParams)
    matching: MatchingParams = field(default_factory=MatchingParams)
    local: LocalMotionParams = field(default_factory=LocalMotionParams)
    pair: PairParams = field(default_factory=PairParams)
    droop: DroopParams = field(default_factory=DroopParams)
    inactive_after_scans: int = 2  # unseen for this many scans -> "inactive" (still a candidate)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)  # world "up" of the scan frame
    plant_axis_xy: tuple[float, float] | None = None  # stem position (frame x, y); None: estimated

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON-able values, nested by stage (``from_dict`` takes it back)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrackingParams:
        """Stored settings (``to_dict``'s nesting, or names alone); unknown names are ignored, missing
        ones take the defaults."""
        return cls().with_overrides(**_known(d))

    @classmethod
    def from_overrides(cls, overrides: Mapping[str, Any]) -> TrackingParams:
        """The defaults with ``overrides`` (e.g. parsed JSON) applied, see :meth:`with_overrides`."""
        return cls().with_overrides(**overrides)

    def with_overrides(self, **overrides: Any) -> TrackingParams:
        """A copy with ``overrides`` applied: a key is a setting's name (``droop_motion=False``) or a
        stage's (``droop={"droop_motion": False}``, a mapping of its settings' names or a stage object).
        Lists become tuples. Raises ValueError naming the unknown names."""
        unknown = [k for k in overrides if k not in _STAGE_OF and k not in _STAGES and k not in _TOP]
        for k, v in overrides.items():
            if k in _STAGES and isinstance(v, Mapping):
                unknown += [f"{k}.{n}" for n in v if _STAGE_OF.get(n) != k]
        if unknown:
            raise ValueError("unknown tracker setting(s) " + ", ".join(map(repr, unknown)))
        top: dict[str, Any] = {}
        staged: dict[str, dict[str, Any]] = {}
        for k, v in overrides.items():
            if k in _STAGES and not isinstance(v, Mapping):
                top[k] = v  # a stage object
            elif k in _STAGES:
                staged.setdefault(k, {}).update({n: _plain(x) for n, x in v.items()})
            elif k in _STAGE_OF:
                staged.setdefault(_STAGE_OF[k], {})[k] = _plain(v)
            else:
                top[k] = _plain(v)
        for stage, values in staged.items():
            top[stage] = replace(top.get(stage, getattr(self, stage)), **values)
        return replace(self, **top)

    def flat(self) -> dict[str, Any]:
        """Every setting by its name alone (the stages flattened)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _STAGES:
                out.update({g.name: getattr(v, g.name) for g in fields(v)})
            else:
                out[f.name] = v
        return out


def _plain(v: Any) -> Any:
    """JSON lists as tuples (``up``, ``plant_axis_xy``)."""
    return tuple(float(x) for x in v) if isinstance(v, list) else v


def _known(d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` without the names no stage knows (nested stage mappings filtered too)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k in _STAGES and isinstance(v, Mapping):
            out[k] = {n: x for n, x in v.items() if _STAGE_OF.get(n) == k}
        elif k in _STAGE_OF or k in _TOP:
            out[k] = v
    return out


_DEFAULTS = TrackingParams()
_STAGES = {f.name for f in fields(TrackingParams) if is_dataclass(getattr(_DEFAULTS, f.name))}
_TOP = {f.name for f in fields(TrackingParams)} - _STAGES
_STAGE_OF = {f.name: stage for stage in _STAGES for f in fields(getattr(_DEFAULTS, stage))}
assert len(_STAGE_OF) == sum(len(fields(getattr(_DEFAULTS, s))) for s in _STAGES), "a name in two stages"
assert not (_STAGE_OF.keys() & (_TOP | _STAGES)), "a stage's setting named like a stage or a top field"
