"""Shrink-alert quality on measurement series: both tiers' precision and recall over observable events, false
alerts per 1000 healthy leaf-weeks.

Sources (``--source``, default ``sim``):

* ``sim``: simulated seasons from ``service.synthetic`` (true leaf lengths and widths and the simulator's
  shrink events), measured with realistic noise: sigma = ``--sigma-base`` + ``--sigma-rel`` * length (1-2 mm),
  leaves below 30 % visible are not observed, truncated leaves are flagged ``border`` and partly hidden
  ones ``occluded`` (length and width shrink with the visible fraction), plus ``--occlusion-rate`` random
  flagged occlusions and ``--outlier-rate`` UNflagged low outliers (a failure the flags missed);
  ``--fast-seeds``: those seasons grow fast (about 10-20 % a week) with tip losses (a leaflet loses 20-30 %
  of its length and 0-5 % of its width; ``bench.alerts_pipeline.FAST``);
* ``toy``: a stand-alone generator of logistic leaves with shrink events (no simulator needed).

The rules get each leaf's series with its plant's growth (``service.core.alerts.peer_growth`` over the
plant's leaves), as the service does. Scoring, as ``bench/alerts_pipeline.py``: candidates of a leaf
within two scans of each other are one alert (the service keeps one open alert per leaf and upgrades it);
an alert is right when its first candidate falls in a shrink event's window (start .. one scan after its
end, or the first trusted scan after the start), ``confirmed`` when it was or became confirmed. Recall
counts OBSERVABLE events: the leaf at least 80 % visible and not cut by the border in the week before and
in a week of the event; the others are reported apart. ``out of the image``: the share of plant-weeks in
which some leaf seen before and after was not in the image at all (the simulator's truth).

    .venv/bin/python bench/alerts.py --seeds 1001,1002 --fast-seeds 1002 --plants 30 --weeks 12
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

from service.core.alerts import AlertRules, SeriesPoint, evaluate_leaf, peer_growth  # noqa: E402

START = datetime(2026, 3, 2, 9, 0, tzinfo=UTC)
FAST = {"growth_rate_factor": 0.2, "tip_loss_per_week": 0.3}  # as bench.alerts_pipeline.FAST


@dataclass
class TruthLeaf:
    leaf_id: str
    weeks: list[int] = field(default_factory=list)
    length_mm: list[float] = field(default_factory=list)
    width_mm: list[float] = field(default_factory=list)
    visible: list[float] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    events: list[tuple[int, int, float]] = field(default_factory=list)  # (start_week, end_week, fraction)

    @property
    def plant(self) -> str:
        return self.leaf_id.rsplit("-L", 1)[0]


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


def observe(
    leaf: TruthLeaf, rng: np.random.Generator, args: argparse.Namespace
) -> tuple[list[SeriesPoint], list[int]]:
    """Noisy, flagged observations of one truth leaf -> (points, their weeks). Scan ids are per plant and week
    (all of a plant's leaves are measured in one scan)."""
    pts: list[SeriesPoint] = []
    wks: list[int] = []
    widths = leaf.width_mm or [math.nan] * len(leaf.weeks)
    for w, L, W, vis, trunc in zip(
        leaf.weeks, leaf.length_mm, widths, leaf.visible, leaf.truncated, strict=True
    ):
        if vis < 0.3:
            continue
        sigma = args.sigma_base + args.sigma_rel * L
        v = L + rng.normal(0, sigma)
        wv = W + rng.normal(0, 0.6 * sigma) if math.isfinite(W) else math.nan
        flags: list[str] = []
        if trunc:
            flags.append("border")
            f = rng.uniform(0.6, 0.95)
            v, wv = v * f, wv * max(f, 0.8)
        if vis < 0.85:
            flags.append("occluded")
            v, wv = v * max(vis, 0.5), wv * max(vis, 0.7)
        if rng.random() < args.occlusion_rate:
            flags.append("occluded")
            f = rng.uniform(0.5, 0.9)
            v, wv = v * f, wv * max(f, 0.7)
        elif not flags and rng.random() < args.outlier_rate:
            v *= rng.uniform(0.75, 0.9)  # unflagged failure
        captured = START + timedelta(weeks=w, hours=float(rng.uniform(-3, 3)))
        pts.append(
            SeriesPoint(
                f"{leaf.plant}-w{w}",
                captured,
                float(v),
                float(sigma),
                tuple(dict.fromkeys(flags)),
                width_mm=float(wv),
                width_sigma_mm=float(0.6 * sigma),
            )
        )
        wks.append(w)
    return pts, wks


@dataclass
class Tally:
    tp: int = 0
    fp: int = 0
    tp_c: int = 0
    fp_c: int = 0
    events: int = 0  # observable
    found: int = 0
    found_c: int = 0
    events_unobs: int = 0
    found_unobs: int = 0
    healthy_leaf_weeks: int = 0
    plant_weeks: int = 0
    plant_weeks_out: int = 0

    def add(self, o: Tally) -> None:
        for k, v in asdict(o).items():
            setattr(self, k, getattr(self, k) + v)

    def line(self) -> str:
        hw = max(self.healthy_leaf_weeks, 1)
        pr = self.tp / max(self.tp + self.fp, 1)
        prc = self.tp_c / max(self.tp_c + self.fp_c, 1)
        return (
            f"confirmed+suspected: precision {pr:.3f} ({self.tp}/{self.tp + self.fp}) recall "
            f"{self.found / max(self.events, 1):.3f} ({self.found}/{self.events})  confirmed: precision {prc:.3f} "
            f"({self.tp_c}/{self.tp_c + self.fp_c}) recall {self.found_c / max(self.events, 1):.3f} "
            f"({self.found_c}/{self.events})  false alerts per 1000 healthy leaf-weeks {1000 * self.fp / hw:.2f} "
            f"(confirmed {1000 * self.fp_c / hw:.2f}; {self.fp}/{self.healthy_leaf_weeks})  unobservable events "
            f"found {self.found_unobs}/{self.events_unobs}  plant-weeks with a leaf out of the image "
            f"{self.plant_weeks_out}/{self.plant_weeks} ({self.plant_weeks_out / max(self.plant_weeks, 1):.1%})"
        )


def episodes(
    weeks_of_cands: list[tuple[int, str | None]], order: dict[int, int]
) -> list[list[tuple[int, str | None]]]:
    """(week, severity) candidates of one leaf grouped into alerts: within two observations of the previous one
    (``order``: week -> position in the leaf's series) a candidate updates that alert."""
    out: list[list[tuple[int, str | None]]] = []
    last = -10
    for w, sev in sorted(weeks_of_cands):
        k = order[w]
        if out and k - last <= 2:
            out[-1].append((w, sev))
        else:
            out.append([(w, sev)])
        last = k
    return out


def score(leaves: Sequence[TruthLeaf], rules: AlertRules, args: argparse.Namespace, seed: int) -> Tally:
    rng = np.random.default_rng(seed)
    t = Tally()
    obs = {leaf.leaf_id: observe(leaf, rng, args) for leaf in leaves}
    by_plant: dict[str, dict[str, list[SeriesPoint]]] = {}
    for leaf in leaves:
        by_plant.setdefault(leaf.plant, {})[leaf.leaf_id] = obs[leaf.leaf_id][0]
    peers = {p: peer_growth(s, rules) for p, s in by_plant.items()}
    for leaf in leaves:
        pts, wks = obs[leaf.leaf_id]
        week_of = {p.scan_id: w for p, w in zip(pts, wks, strict=True)}
        alerts = evaluate_leaf(pts, rules, newest_only=False, peers=peers[leaf.plant], leaf_id=leaf.leaf_id)
        trusted_w = [w for p, w in zip(pts, wks, strict=True) if p.valid]
        windows = [
            (s, max(e + 1, min((x for x in trusted_w if x >= s), default=e + 1))) for s, e, _f in leaf.events
        ]
        hit, hit_c = [False] * len(windows), [False] * len(windows)
        order = {w: k for k, w in enumerate(wks)}
        for ep in episodes([(week_of[a.scan_id or ""], a.severity) for a in alerts], order):
            w = ep[0][0]
            confirmed = any(sev == "confirmed" for _w, sev in ep)
            inside = [k for k, (s, e) in enumerate(windows) if s <= w <= e]
            if not inside and any(e < w <= e + 2 for _s, e in windows):
                continue  # a late repeat: merges into the event's still open alert
            t.tp += bool(inside)
            t.fp += not inside
            t.tp_c += bool(inside) and confirmed
            t.fp_c += (not inside) and confirmed
            for k in inside:
                hit[k] = True
                hit_c[k] = hit_c[k] or confirmed
        seen = {
            w: (0.0 if tr else v) for w, v, tr in zip(leaf.weeks, leaf.visible, leaf.truncated, strict=True)
        }
        for k, (s, e) in enumerate(windows):
            if seen.get(s - 1, 0.0) >= args.min_visible and any(
                seen.get(w, 0.0) >= args.min_visible for w in range(s, e + 1)
            ):
                t.events += 1
                t.found += hit[k]
                t.found_c += hit_c[k]
            else:
                t.events_unobs += 1
                t.found_unobs += hit[k]
        for w in trusted_w[1:]:
            if not any(s <= w <= e for s, e in windows):
                t.healthy_leaf_weeks += 1
    # plant-weeks where a leaf seen before and after was not in the image at all
    weeks = sorted({w for leaf in leaves for w in leaf.weeks})
    for plant in by_plant:
        mine = [leaf for leaf in leaves if leaf.plant == plant]
        for w in weeks:
            t.plant_weeks += 1
            t.plant_weeks_out += any(
                min(leaf.weeks) < w < max(leaf.weeks) and w not in leaf.weeks for leaf in mine
            )
    return t


def report(name: str, tally: Tally, extra: str = "") -> None:
    print(f"[{name}] {tally.line()} {extra}")


# ----------------------------------------------------------------------------------------------------


def toy_leaves(n_plants: int, n_weeks: int, seed: int) -> list[TruthLeaf]:
    """Logistic leaves (final 35-100 mm) appearing over the season; each leaf-week of a mature leaf
    starts a shrink (10-40 % over 1-2 weeks, the width by 0.6x as much) with probability 2 %."""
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
                leaf.width_mm.append(0.58 * K * g * (1 - 0.6 * (1 - m)))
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
    fast: bool = False,
) -> list[TruthLeaf]:
    """Truth leaf series and shrink events from ``service.synthetic.simulate_season`` (rendered at
    ``width`` px wide: only the truth and the visibility are used). ``cache``: a JSON file to reuse."""
    key = {"plants": n_plants, "weeks": n_weeks, "seed": seed, "width": width, "event_rate": event_rate}
    if fast:
        key["fast"] = True
    if cache and Path(cache).exists():
        blob = json.loads(Path(cache).read_text())
        if blob.get("key") == key:
            return [TruthLeaf(**{**d, "events": [tuple(e) for e in d["events"]]}) for d in blob["leaves"]]
    out = _sim_leaves(n_plants, n_weeks, seed, width, event_rate, fast)
    if cache:
        Path(cache).write_text(json.dumps({"key": key, "leaves": [asdict(t) for t in out]}))
    return out


def _sim_leaves(
    n_plants: int, n_weeks: int, seed: int, width: int, event_rate: float, fast: bool
) -> list[TruthLeaf]:
    from service.synthetic import SimConfig, simulate_season  # noqa: PLC0415

    cfg = SimConfig(event_rate=event_rate, **(FAST if fast else {}))
    cfg = cfg.at_resolution(width, round(width * cfg.height / cfg.width))
    leaves: dict[str, TruthLeaf] = {}
    for scan in simulate_season(n_plants, n_weeks, seed=seed, config=cfg):
        week = int(_get(scan.truth, "week"))
        for lf in _get(scan.truth, "leaves"):
            lid = str(_get(lf, "leaf_id"))
            tl = leaves.setdefault(lid, TruthLeaf(lid))
            tl.weeks.append(week)
            tl.length_mm.append(float(_get(lf, "length_mm")))
            tl.width_mm.append(float(_get(lf, "width_mm", math.nan)))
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
        for name in ("weeks", "length_mm", "width_mm", "visible", "truncated"):
            vals = getattr(tl, name)
            setattr(tl, name, [vals[i] for i in order])
    return list(leaves.values())


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", choices=["all", "sim", "toy"], default="sim")
    ap.add_argument("--plants", type=int, default=30)
    ap.add_argument("--weeks", type=int, default=12)
    ap.add_argument("--seeds", default="0", help="seasons, comma-separated")
    ap.add_argument("--fast-seeds", default="", help="of those, the fast-growing seasons with tip losses")
    ap.add_argument(
        "--event-rate", type=float, default=3.0, help="simulator shrink/wilt/prune rate multiplier"
    )
    ap.add_argument("--cache", default=None, help="folder caching the simulated truth (one JSON per season)")
    ap.add_argument("--width", type=int, default=480, help="simulator render width (truth is exact anyway)")
    ap.add_argument("--sigma-base", type=float, default=1.0, help="mm")
    ap.add_argument("--sigma-rel", type=float, default=0.01, help="fraction of the length")
    ap.add_argument("--occlusion-rate", type=float, default=0.05, help="random flagged occlusions")
    ap.add_argument("--outlier-rate", type=float, default=0.0, help="random UNflagged low outliers")
    ap.add_argument(
        "--min-visible", type=float, default=0.8, help="an observable event's leaf is this visible"
    )
    ap.add_argument("--rules", default="", help="JSON object of AlertRules overrides")
    args = ap.parse_args(argv)
    rules = AlertRules.from_dict(json.loads(args.rules)) if args.rules else AlertRules()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    fast = {int(s) for s in args.fast_seeds.split(",") if s.strip()}
    for source in ("toy", "sim") if args.source == "all" else (args.source,):
        total = Tally()
        t0 = time.perf_counter()
        for seed in seeds:
            if source == "toy":
                leaves = toy_leaves(args.plants, args.weeks, seed)
            else:
                cache = None
                if args.cache:
                    Path(args.cache).mkdir(parents=True, exist_ok=True)
                    cache = str(Path(args.cache) / f"alerts_sim_{seed}_{args.plants}_{args.weeks}.json")
                leaves = sim_leaves(
                    args.plants, args.weeks, seed, args.width, args.event_rate, cache, fast=seed in fast
                )
            t = score(leaves, rules, args, seed)
            total.add(t)
            report(f"{source} seed {seed}{' fast' if seed in fast else ''}, {len(leaves)} leaves", t)
        report(f"{source}, seeds {args.seeds}", total, f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
