"""Shrink-alert quality benchmark: precision, recall and false alerts per 1000 healthy leaf-weeks.

Sources (``--source``, default ``all``):

* ``sim``: simulated seasons from ``service.synthetic`` (truth leaf lengths and the simulator's shrink
  events), measured with realistic noise: sigma = ``--sigma-base`` + ``--sigma-rel`` * length (1-2 mm),
  leaves below 30 % visible are not observed, truncated leaves are flagged ``border`` and partly hidden
  ones ``occluded`` (their value shrinks with the visible fraction), plus ``--occlusion-rate`` random
  flagged occlusions and ``--outlier-rate`` UNflagged low outliers (a failure the flags missed);
* ``toy``: a stand-alone generator of logistic leaves with shrink events (no simulator needed).

Scoring: an alert at week w on a leaf is a true positive when the leaf has a shrink event with
start_week <= w <= end_week + 1; otherwise a false positive. An event is found when at least one alert
falls in that window; recall counts events that had a valid observation before and inside the window.
Also compares with a peer rule (10 % drop only, no sigma term, no model band) in the same run.

    .venv/bin/python bench/alerts.py --source all --plants 40 --weeks 12
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.core.alerts import AlertRules, SeriesPoint, evaluate_leaf  # noqa: E402

START = datetime(2026, 3, 2, 9, 0, tzinfo=UTC)


@dataclass
class TruthLeaf:
    leaf_id: str
    weeks: list[int] = field(default_factory=list)
    length_mm: list[float] = field(default_factory=list)
    visible: list[float] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    events: list[tuple[int, int, float]] = field(default_factory=list)  # (start_week, end_week, fraction)


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


def observe(
    leaf: TruthLeaf, rng: np.random.Generator, args: argparse.Namespace
) -> tuple[list[SeriesPoint], list[int]]:
    """Noisy, flagged observations of one truth leaf -> (points, their weeks)."""
    pts: list[SeriesPoint] = []
    wks: list[int] = []
    for w, L, vis, trunc in zip(leaf.weeks, leaf.length_mm, leaf.visible, leaf.truncated, strict=True):
        if vis < 0.3:
            continue
        sigma = args.sigma_base + args.sigma_rel * L
        v = L + rng.normal(0, sigma)
        flags: list[str] = []
        if trunc:
            flags.append("border")
            v *= rng.uniform(0.6, 0.95)
        if vis < 0.85:
            flags.append("occluded")
            v *= max(vis, 0.5)
        if rng.random() < args.occlusion_rate:
            flags.append("occluded")
            v *= rng.uniform(0.5, 0.9)
        elif not flags and rng.random() < args.outlier_rate:
            v *= rng.uniform(0.75, 0.9)  # unflagged failure
        captured = START + timedelta(weeks=w, hours=float(rng.uniform(-3, 3)))
        pts.append(
            SeriesPoint(f"{leaf.leaf_id}-w{w}", captured, float(v), float(sigma), tuple(dict.fromkeys(flags)))
        )
        wks.append(w)
    return pts, wks


@dataclass
class Tally:
    tp: int = 0
    fp: int = 0
    events: int = 0
    found: int = 0
    events_clear: int = 0  # detectable events (true drop >= --detectable-fraction between valid obs)
    found_clear: int = 0
    healthy_leaf_weeks: int = 0
    late_repeats: int = 0
    events_floor: int = 0  # events whose TRUE drop exceeds the rule's threshold (above the noise floor)
    found_floor: int = 0
    by_rule: dict[str, int] = field(default_factory=dict)

    @property
    def precision(self) -> float:
        return self.tp / max(self.tp + self.fp, 1)

    @property
    def recall(self) -> float:
        return self.found / max(self.events, 1)


def score(leaves: Sequence[TruthLeaf], rules: AlertRules, args: argparse.Namespace, seed: int) -> Tally:
    rng = np.random.default_rng(seed)
    t = Tally()
    for leaf in leaves:
        pts, wks = observe(leaf, rng, args)
        week_of = {p.scan_id: w for p, w in zip(pts, wks, strict=True)}
        alerts = evaluate_leaf(pts, rules, newest_only=False)
        valid_w = [w for p, w in zip(pts, wks, strict=True) if p.valid]
        # window: event start .. one scan after its end, or the first valid scan after its start
        windows = [
            (s, max(e + 1, min((x for x in valid_w if x >= s), default=e + 1)), f) for s, e, f in leaf.events
        ]
        hit = [False] * len(windows)
        for a in alerts:
            w = week_of[a.scan_id or ""]
            rule = str(a.evidence.get("rule"))
            inside_any = any(s <= w <= e for s, e, _ in windows)
            # a repeat within 2 scans after a true event's window would merge into that event's still
            # open alert (one open alert per leaf and kind): counted apart, not as a false alert
            if not inside_any and any(e < w <= e + 2 for _, e, _ in windows):
                t.late_repeats += 1
                continue
            ok = False
            for k, (s, e, _) in enumerate(windows):
                if s <= w <= e:
                    ok = hit[k] = True
            t.tp += ok
            t.fp += not ok
            t.by_rule[f"{rule}:{'tp' if ok else 'fp'}"] = (
                t.by_rule.get(f"{rule}:{'tp' if ok else 'fp'}", 0) + 1
            )
        true_len = dict(zip(leaf.weeks, leaf.length_mm, strict=True))
        for k, (s, e, _f) in enumerate(windows):
            before = [w for w in valid_w if w < s]
            inside = [w for w in valid_w if s <= w <= e]
            if not before or not inside:
                continue
            t.events += 1
            t.found += hit[k]
            # detectable: the TRUE size fell by >= min_drop_fraction between the last valid observation
            # before the event and a valid one inside it (growth can hide a shrink started while growing)
            ref = true_len[before[-1]]
            drop = ref - min(true_len[w] for w in inside)
            if drop >= args.detectable_fraction * ref:
                t.events_clear += 1
                t.found_clear += hit[k]
            sig = math.hypot(
                args.sigma_base + args.sigma_rel * ref, args.sigma_base + args.sigma_rel * (ref - drop)
            )
            if drop > max(rules.min_drop_fraction * ref, rules.sigma_factor * sig):
                t.events_floor += 1
                t.found_floor += hit[k]
        for w in valid_w[1:]:
            if not any(s <= w <= e for s, e, _ in windows):
                t.healthy_leaf_weeks += 1
    return t


def report(name: str, leaves: list[TruthLeaf], args: argparse.Namespace, extra: str = "") -> None:
    peers = [
        ("leafgrow default rules", AlertRules()),
        ("leafgrow, no model band", AlertRules(use_model_band=False)),
        ("leafgrow, consecutive only", AlertRules(lookback_scans=1)),
        ("leafgrow, lookback 2 max", AlertRules(lookback_scans=2, lookback_mode="max")),
        ("peer: 10 % drop only", AlertRules(sigma_factor=0.0, use_model_band=False, lookback_scans=1)),
    ]
    for label, rules in peers:
        t0 = time.perf_counter()
        t = score(leaves, rules, args, args.seed)
        dt = time.perf_counter() - t0
        fp_k = 1000.0 * t.fp / max(t.healthy_leaf_weeks, 1)
        print(
            f"[{name}] {label:25s} precision {t.precision:.3f} ({t.tp}/{t.tp + t.fp})  recall {t.recall:.3f} "
            f"({t.found}/{t.events}) detectable recall {t.found_clear / max(t.events_clear, 1):.3f} "
            f"({t.found_clear}/{t.events_clear}) above-noise-floor recall "
            f"{t.found_floor / max(t.events_floor, 1):.3f} ({t.found_floor}/{t.events_floor})  late repeats "
            f"{t.late_repeats}  false alerts "
            f"{fp_k:.2f} per 1000 healthy leaf-weeks ({t.fp}/{t.healthy_leaf_weeks})  {dt:.1f} s  "
            f"{dict(sorted(t.by_rule.items()))} {extra}"
        )


# ----------------------------------------------------------------------------------------------------


def toy_leaves(n_plants: int, n_weeks: int, seed: int) -> list[TruthLeaf]:
    """Logistic leaves (final 35-100 mm) appearing over the season; each leaf-week of a mature leaf
    starts a shrink (10-40 % over 1-2 weeks) with probability 2 %; visibility varies."""
    rng = np.random.default_rng(seed)
    out: list[TruthLeaf] = []
    for p in range(n_plants):
        for k in range(int(rng.integers(12, 22))):
            leaf = TruthLeaf(f"P{p}-L{k}")
            K = rng.uniform(35, 100)
            r = rng.uniform(1.5, 2.3)
            mid = rng.uniform(-3, n_weeks - 2)
            ev: tuple[int, int, float] | None = None
            for w in range(n_weeks):
                g = 1 / (1 + math.exp(-r * (w - mid)))
                if ev is None and g > 0.8 and w >= 2 and rng.random() < 0.02:
                    ev = (w, w + int(rng.integers(0, 2)), float(rng.uniform(0.1, 0.4)))
                    leaf.events.append(ev)
                m = 1.0
                if ev is not None:
                    s, e, f = ev
                    prog = min(max((w - (s - 1)) / (e - s + 1), 0.0), 1.0)
                    m = 1 - f * prog
                L = K * g * m
                if L < 8:
                    continue
                leaf.weeks.append(w)
                leaf.length_mm.append(L)
                leaf.visible.append(float(np.clip(rng.normal(0.97, 0.07), 0, 1)))
                leaf.truncated.append(bool(rng.random() < 0.03))
            if leaf.weeks:
                out.append(leaf)
    return out


def sim_leaves(
    n_plants: int,
    n_weeks: int,
    seed: int,
    width: int = 480,
    event_rate: float = 1.0,
    cache: str | None = None,
) -> list[TruthLeaf]:
    """Truth leaf series and shrink events from ``service.synthetic.simulate_season`` (rendered at
    ``width`` px wide: only the truth and the visibility are used). ``cache``: a JSON file to reuse."""
    key = {"plants": n_plants, "weeks": n_weeks, "seed": seed, "width": width, "event_rate": event_rate}
    if cache and Path(cache).exists():
        blob = json.loads(Path(cache).read_text())
        if blob.get("key") == key:
            return [TruthLeaf(**{**d, "events": [tuple(e) for e in d["events"]]}) for d in blob["leaves"]]
    out = _sim_leaves(n_plants, n_weeks, seed, width, event_rate)
    if cache:
        Path(cache).write_text(json.dumps({"key": key, "leaves": [asdict(t) for t in out]}))
    return out


def _sim_leaves(n_plants: int, n_weeks: int, seed: int, width: int, event_rate: float) -> list[TruthLeaf]:
    from service.synthetic import SimConfig, simulate_season  # noqa: PLC0415

    cfg = SimConfig(event_rate=event_rate)
    cfg = cfg.at_resolution(width, round(width * cfg.height / cfg.width))
    leaves: dict[str, TruthLeaf] = {}
    for scan in simulate_season(n_plants, n_weeks, seed=seed, config=cfg):
        week = int(_get(scan.truth, "week"))
        for lf in _get(scan.truth, "leaves"):
            lid = str(_get(lf, "leaf_id"))
            tl = leaves.setdefault(lid, TruthLeaf(lid))
            tl.weeks.append(week)
            tl.length_mm.append(float(_get(lf, "length_mm")))
            tl.visible.append(float(_get(lf, "visible_fraction", 1.0)))
            tl.truncated.append(bool(_get(lf, "truncated", False)))
            for ev in _get(lf, "events", []) or []:
                if _get(ev, "type") != "shrink":
                    continue
                s = int(_get(ev, "start_week"))
                e = int(_get(ev, "end_week", s + int(_get(ev, "duration_weeks", 1)) - 1))
                item = (s, e, float(_get(ev, "fraction", 0.0)))
                if item not in tl.events:
                    tl.events.append(item)
    for tl in leaves.values():
        order = np.argsort(tl.weeks, kind="stable")
        tl.weeks = [tl.weeks[i] for i in order]
        tl.length_mm = [tl.length_mm[i] for i in order]
        tl.visible = [tl.visible[i] for i in order]
        tl.truncated = [tl.truncated[i] for i in order]
    return list(leaves.values())


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", choices=["all", "sim", "toy"], default="all")
    ap.add_argument("--plants", type=int, default=40)
    ap.add_argument("--weeks", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--event-rate", type=float, default=3.0, help="simulator shrink/wilt/prune rate multiplier"
    )
    ap.add_argument("--cache", default=None, help="JSON file caching the simulated truth")
    ap.add_argument("--width", type=int, default=480, help="simulator render width (truth is exact anyway)")
    ap.add_argument("--sigma-base", type=float, default=1.0, help="mm")
    ap.add_argument("--sigma-rel", type=float, default=0.01, help="fraction of the length")
    ap.add_argument("--occlusion-rate", type=float, default=0.05, help="random flagged occlusions")
    ap.add_argument(
        "--detectable-fraction", type=float, default=0.10, help="true drop that defines a detectable event"
    )
    ap.add_argument("--outlier-rate", type=float, default=0.0, help="random UNflagged low outliers")
    args = ap.parse_args(argv)
    if args.source in ("all", "toy"):
        leaves = toy_leaves(args.plants, args.weeks, args.seed)
        report(f"toy, {len(leaves)} leaves", leaves, args)
    if args.source in ("all", "sim"):
        t0 = time.perf_counter()
        try:
            leaves = sim_leaves(args.plants, args.weeks, args.seed, args.width, args.event_rate, args.cache)
        except ImportError as e:
            print(f"[sim] simulator not available ({e}); skipped")
            return 0
        report(
            f"sim, {len(leaves)} leaves", leaves, args, extra=f"simulation {time.perf_counter() - t0:.0f} s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
