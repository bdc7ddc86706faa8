"""ClassicalParams: nested by stage, overrides by flat or nested name, JSON round trip."""

from __future__ import annotations

import json
from dataclasses import fields, is_dataclass
from typing import Any

import pytest

from service.core.detection.classical import (
    BoundaryParams,
    ClassicalDetector,
    ClassicalParams,
    RegionParams,
    SurfaceParams,
    TipParams,
)


def test_flat_and_nested_overrides_give_the_same_parameters() -> None:
    flat = ClassicalParams.from_overrides({"normal_jump_deg": 28, "free_tips": False, "nms_iou": 0.4})
    nested = ClassicalParams.from_overrides(
        {"boundaries": {"normal_jump_deg": 28}, "tips": {"free_tips": False}, "nms_iou": 0.4}
    )
    built = ClassicalParams(
        boundaries=BoundaryParams(normal_jump_deg=28.0), tips=TipParams(free_tips=False), nms_iou=0.4
    )
    assert (
        flat
        == nested
        == built
        == ClassicalParams().with_overrides(normal_jump_deg=28, free_tips=False, nms_iou=0.4)
    )
    assert (
        flat.with_overrides(boundaries=BoundaryParams(), normal_jump_deg=28) == flat
    )  # a stage object, then names
    assert flat.boundaries.normal_jump_deg == 28.0 and isinstance(flat.boundaries.normal_jump_deg, float)
    assert flat.boundaries.depth_jump_mm == BoundaryParams().depth_jump_mm  # the rest at their defaults
    assert flat.regions == RegionParams() and flat != ClassicalParams()
    assert ClassicalParams.from_overrides({}) == ClassicalParams()
    mixed = ClassicalParams.from_overrides({"surface": {"surface_trim_pct": [70, 80]}, "far_chunk_min_px": 5})
    assert mixed.surface == SurfaceParams(surface_trim_pct=(70.0, 80.0), far_chunk_min_px=5)


def test_to_dict_is_json_and_comes_back_through_from_overrides() -> None:
    p = ClassicalParams.from_overrides({"normal_jump_deg": 28, "lone_max_contact": 0.0})
    d = json.loads(json.dumps(p.to_dict()))
    assert d["boundaries"]["normal_jump_deg"] == 28.0 and d["work_max_side"] == 640
    assert ClassicalParams.from_overrides(d) == p
    by_name = p.flat()
    assert len(by_name) == 81 and by_name["normal_jump_deg"] == 28.0 and by_name["nms_iou"] == 0.5
    assert ClassicalParams.from_overrides(by_name) == p
    info = json.loads(json.dumps(ClassicalDetector(p).info()))  # recorded with each detection
    assert info["params"] == d and info["name"] == "classical"


def test_every_parameter_is_reachable_by_its_name_alone() -> None:
    defaults = ClassicalParams()
    n = 0
    for f in fields(ClassicalParams):
        value = getattr(defaults, f.name)
        stage = (
            {g.name: getattr(value, g.name) for g in fields(value)}
            if is_dataclass(value)
            else {f.name: value}
        )
        for name, default in stage.items():
            assert ClassicalParams.from_overrides({name: default}) == defaults, name
            n += 1
    assert n == 81


def test_bad_overrides_name_the_parameter() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"tip_grow": True}, "unknown classical detector parameter 'tip_grow'"),
        (
            {"stub_cut_full": True, "shadow_cut": True},
            "unknown classical detector parameters 'stub_cut_full', 'shadow_cut'",
        ),
        ({"boundaries": {"free_tips": False}}, "unknown classical detector parameter 'boundaries.free_tips'"),
        ({"boundaries": 28}, "stage 'boundaries' takes an object"),
        ({"boundaries": TipParams()}, "stage 'boundaries' takes an object .* or a BoundaryParams"),
        ({"normal_jump_deg": 28, "boundaries": {"normal_jump_deg": 30}}, "'normal_jump_deg' given twice"),
        ({"free_tips": 1}, "'free_tips' must be true or false"),
        ({"tips": {"tip_min_px": 4.5}}, "'tip_min_px' must be an integer"),
        ({"normal_jump_deg": "28"}, "'normal_jump_deg' must be a number"),
        ({"normal_jump_deg": float("nan")}, "'normal_jump_deg' must be a number"),
        ({"surface_trim_pct": []}, "'surface_trim_pct' must be a list of numbers"),
        ({"work_max_side": 640.0}, "'work_max_side' must be an integer"),
    ]
    for bad, match in cases:
        with pytest.raises(ValueError, match=match):
            ClassicalParams.from_overrides(bad)
