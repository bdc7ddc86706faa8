"""The measurement-series alert benchmark's scoring on hand-made leaves with known answers."""

from __future__ import annotations

import argparse

from bench.alerts import TruthLeaf, episodes, main, score
from service.core.alerts import AlertRules


def _args(**kw: float) -> argparse.Namespace:
    base = {
        "sigma_base": 0.3,
        "sigma_rel": 0.0,
        "occlusion_rate": 0.0,
        "outlier_rate": 0.0,
        "min_visible": 0.8,
    }
    return argparse.Namespace(**{**base, **kw})


def _leaf(name: str, lengths: list[float], visible: list[float] | None = None, events=()) -> TruthLeaf:
    n = len(lengths)
    return TruthLeaf(
        name,
        weeks=list(range(n)),
        length_mm=lengths,
        width_mm=[0.55 * x for x in lengths],
        visible=visible or [1.0] * n,
        truncated=[False] * n,
        events=list(events),
    )


def test_an_observable_shrink_a_hidden_one_and_healthy_leaves_are_scored_as_such() -> None:
    leaves = [
        _leaf("P0-L1", [40, 50, 55, 40, 41], events=[(3, 3, 0.3)]),  # shrinks, well seen: found, confirmed
        # shrinks while more than a fifth hidden the week before: counted apart (found or not)
        _leaf("P0-L2", [40, 50, 55, 40, 41], visible=[1, 1, 0.7, 1, 1], events=[(3, 3, 0.3)]),
        *[_leaf(f"P0-L{k}", [30.0 + k, 35.0 + k, 38.0 + k, 39.0 + k, 39.5 + k]) for k in range(3, 9)],
    ]
    t = score(leaves, AlertRules(), _args(), seed=0)
    assert (t.events, t.found, t.found_c) == (1, 1, 1) and t.events_unobs == 1
    assert t.fp == 0 and t.tp == 1 + t.found_unobs
    assert (
        t.healthy_leaf_weeks == 6 * 4 + 2 + 1
    )  # trusted weeks after the first, outside the windows (L2 hidden in week 2)
    assert "precision 1.000" in t.line() and "recall 1.000 (1/1)" in t.line()
    # a noisy healthy leaf's dip is one false alert; its repeat the scan after is the same alert
    dip = [*leaves, _leaf("P0-L9", [40, 50, 55, 40, 41])]
    t2 = score(dip, AlertRules(), _args(), seed=0)
    assert t2.fp == 1 and t2.tp == t.tp
    assert episodes([(3, "suspected"), (4, "confirmed"), (9, "suspected")], {3: 3, 4: 4, 9: 9}) == [
        [(3, "suspected"), (4, "confirmed")],
        [(9, "suspected")],
    ]


def test_the_bench_runs_on_toy_leaves(capsys) -> None:
    assert main(["--source", "toy", "--seeds", "3", "--plants", "2", "--weeks", "8"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert (
        out[-1].startswith("[toy, seeds 3] confirmed+suspected: precision ")
        and "unobservable events" in out[-1]
    )
