"""Tomato plant growth over weeks, with events (shrink/curl, wilting, pruning, small movements).

A :class:`SimPlant` draws its whole "genotype" and event timeline at construction from
``numpy.random.default_rng([seed, plant_index])``; :meth:`SimPlant.state` then builds the geometry
at any week deterministically (week-to-week leaf motion uses its own per-week generator).

Time is in weeks; week 0 is the first scan. Leaf and plant sizes are in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

import numpy as np

from .geometry import LeafletGeometry, rotation_matrix
from .plant import LeafletState, PlantState, PotSpec

Z = np.array([0.0, 0.0, 1.0])


def logistic(t: float, mid: float, rate: float) -> float:
    """Logistic growth fraction in (0, 1)."""
    return float(1.0 / (1.0 + np.exp(-rate * (t - mid))))


@dataclass
class LeafletGene:
    leaf_id: str
    position: int  # 0: terminal, j >= 1: lateral pair j (from the tip)
    side: int  # 0 terminal, -1 / +1 lateral side
    final_length_mm: float
    width_ratio: float
    mid_offset_wk: float  # logistic midpoint after the compound leaf's appearance
    rate_per_wk: float
    bend: float
    cup: float
    yaw_deg: float  # lateral angle from the rachis
    pitch_deg: float
    roll_deg: float
    base_exp: float
    tip_exp: float
    teeth: float
    tooth_depth: float
    tint: float
    wrinkle_mm: float = 0.0
    tooth_seed: float = 0.0


@dataclass
class CompoundGene:
    compound_id: str
    index: int
    appear_wk: float
    azimuth_deg: float
    rachis_mm: float
    internode_mm: float  # internode below the next node
    leaflets: list[LeafletGene] = field(default_factory=list)


class SimPlant:
    """One simulated tomato plant over a season."""

    def __init__(
        self,
        plant_index: int,
        *,
        seed: int,
        n_weeks: int,
        start: datetime,
        event_rate: float = 1.0,
        force_shrink: bool = False,
        facing_azimuth_deg: float = -90.0,
        camera_config: Any = None,
        leaf_motion_deg: float = 3.0,
    ) -> None:
        self.index = plant_index
        self.seed = seed
        self.n_weeks = n_weeks
        self.start = start
        self.plant_id = f"P{plant_index + 1:02d}"
        self.code = f"GH1-B{plant_index // 8 + 1}-T{plant_index + 1:03d}"
        self.leaf_motion_deg = leaf_motion_deg
        rng = np.random.default_rng([seed, plant_index, 17])
        self.age0 = float(rng.uniform(2.9, 3.5))  # weeks since the first true leaf at week 0
        self.plastochron = float(rng.uniform(0.8, 0.95))
        self.hypocotyl_mm = float(rng.uniform(30, 42))
        self.stem_lean = rng.normal(0, 0.06, size=2)
        self.stem_wobble = rng.uniform(0, 2 * np.pi, size=2)
        self.stem_radius_mm = float(rng.uniform(3.8, 5.0))
        self.pot = PotSpec()
        az0 = float(rng.uniform(0, 360))
        n_nodes = int(np.ceil((self.age0 + n_weeks + 1) / self.plastochron)) + 1
        self.compounds: list[CompoundGene] = []
        leaf_counter = 0
        for k in range(n_nodes):
            appear = -self.age0 + k * self.plastochron
            scale = 0.68 if k < 2 else (0.85 if k < 3 else 1.0)
            n_pairs = 1 if k < 2 else (2 if k < 6 else 3)
            cg = CompoundGene(
                compound_id=f"{self.plant_id}-C{k + 1:02d}",
                index=k,
                appear_wk=appear,
                azimuth_deg=az0 + 137.5 * k + float(rng.normal(0, 8)),
                rachis_mm=float(rng.uniform(110, 150)) * scale,
                internode_mm=float(rng.uniform(26, 36)),
            )
            lt = float(np.clip(rng.normal(80, 7), 60, 92)) * scale
            for position in range(n_pairs + 1):
                sides = [0] if position == 0 else [-1, 1]
                factor = [1.0, 0.85, 0.68, 0.5][position]
                for side in sides:
                    leaf_counter += 1
                    flen = float(np.clip(lt * factor * rng.uniform(0.93, 1.07), 20, 92))
                    cg.leaflets.append(
                        LeafletGene(
                            leaf_id=f"{self.plant_id}-L{leaf_counter:03d}",
                            position=position,
                            side=side,
                            final_length_mm=flen,
                            width_ratio=float(np.clip(rng.normal(0.58, 0.04), 0.45, 0.7)),
                            mid_offset_wk=1.0 + 0.15 * position + float(rng.normal(0, 0.08)),
                            rate_per_wk=float(rng.uniform(1.7, 2.3)),
                            bend=float(rng.uniform(0.002, 0.008)),
                            cup=float(rng.uniform(0.003, 0.012)),
                            yaw_deg=float(rng.uniform(55, 75)) if side else float(rng.normal(0, 6)),
                            pitch_deg=float(rng.normal(-4, 7)),
                            roll_deg=float(rng.normal(12, 5))
                            * (side if side else float(rng.choice([-1, 1])) * 0.3),
                            base_exp=float(rng.uniform(0.45, 0.65)),
                            tip_exp=float(rng.uniform(1.05, 1.35)),
                            teeth=float(rng.uniform(7, 11)),
                            tooth_depth=float(rng.uniform(0.035, 0.07)),
                            tint=float(rng.uniform(-1, 1)),
                            wrinkle_mm=float(rng.uniform(0.15, 0.45)),
                            tooth_seed=float(rng.uniform(0, 100)),
                        )
                    )
            self.compounds.append(cg)
        self.growth_rate_factor = float(getattr(camera_config, "growth_rate_factor", 1.0))
        self.events: list[dict[str, Any]] = []
        if force_shrink and n_weeks >= 3:
            self._force_shrink(facing_azimuth_deg, camera_config)
        self._sample_events(rng, event_rate)
        tip_rate = float(getattr(camera_config, "tip_loss_per_week", 0.0))
        if tip_rate > 0:
            self._sample_tip_losses(np.random.default_rng([seed, plant_index, 23]), tip_rate)

    # ------------------------------------------------------------------ sizes and events

    def _leaflet_growth(self, cg: CompoundGene, g: LeafletGene, t: float) -> float:
        if self.growth_rate_factor != 1.0:
            return logistic(t, cg.appear_wk + g.mid_offset_wk, g.rate_per_wk * self.growth_rate_factor)
        return logistic(t, cg.appear_wk + g.mid_offset_wk, g.rate_per_wk)

    def leaflet_length(self, cg: CompoundGene, g: LeafletGene, t: float) -> float:
        """True flattened length at time t (mm), including shrink events."""
        return g.final_length_mm * self._leaflet_growth(cg, g, t) * self._shrink_factor(g.leaf_id, t)[0]

    def _shrink_factor(self, leaf_id: str, t: float) -> tuple[float, float]:
        """(length multiplier, curl progress in [0, 1]) from the shrink events of a leaflet."""
        m, curl = 1.0, 0.0
        for ev in self.events:
            if ev["type"] == "shrink" and ev["leaf_id"] == leaf_id:
                prog = float(np.clip((t - (ev["start_week"] - 1)) / ev["duration_weeks"], 0, 1))
                m *= 1.0 - ev["fraction"] * prog
                if ev.get("kind") != "tip":
                    curl = max(curl, prog)
        return m, curl

    def _tip_loss(self, leaf_id: str, t: float) -> tuple[float, float]:
        """(length multiplier, width multiplier) of the tip-loss shrink events of a leaflet (1, 1: none)."""
        lm, wm = 1.0, 1.0
        for ev in self.events:
            if ev["type"] == "shrink" and ev.get("kind") == "tip" and ev["leaf_id"] == leaf_id:
                prog = float(np.clip((t - (ev["start_week"] - 1)) / ev["duration_weeks"], 0, 1))
                lm *= 1.0 - ev["fraction"] * prog
                wm *= 1.0 - ev["width_fraction"] * prog
        return lm, wm

    def _pruned_at(self, compound_id: str) -> float:
        for ev in self.events:
            if ev["type"] == "prune" and ev["compound_id"] == compound_id:
                return float(ev["week"])
        return np.inf

    def _wilt(self, compound_id: str, t: float) -> float:
        """Wilting strength in [0, 1] of a compound leaf at time t."""
        s = 0.0
        for ev in self.events:
            if (
                ev["type"] == "wilt"
                and ev["compound_id"] == compound_id
                and ev["start_week"] <= t <= ev["end_week"]
            ):
                s = max(s, ev["strength"])
        return s

    def _force_shrink(self, facing_azimuth_deg: float, camera_config: Any = None) -> None:
        """Put one well-visible shrink event (30 % over one week) on a mature, camera-facing leaflet.

        With ``camera_config`` (a SimConfig) the candidates are checked in small noise-free renders
        from the nominal camera at the weeks before and of the drop: the chosen leaflet is at least
        ``camera_config.guarantee_shrink_min_visible`` (80 % by default) visible and not truncated in
        both when any candidate is, else the best-visible one.
        """
        s = max(2, self.n_weeks // 2)
        cands: list[tuple[float, str, str]] = []
        for cg in self.compounds:
            for g in cg.leaflets:
                if self._leaflet_growth(cg, g, s - 1.0) < 0.85 or cg.index < 1:
                    continue
                d_az = abs((cg.azimuth_deg - facing_azimuth_deg + 180) % 360 - 180)
                score = d_az + (0 if g.position == 0 else 40) + 15 * cg.index
                cands.append((score, g.leaf_id, cg.compound_id))
        cands.sort()
        best: tuple[float, str, str] | None = cands[0] if cands else None
        if cands and camera_config is not None:
            from .render import render_scan

            cfg = camera_config.at_resolution(240, 150).replace(noise=False, jitter_mm=0.0, jitter_deg=0.0)
            seen: dict[str, float] = {}
            for w in (s - 1, s):
                truth = render_scan(self.state(w), cfg, seed=0).truth
                vis = {
                    d["leaf_id"]: (0.0 if d["truncated"] else d["visible_fraction"]) for d in truth["leaves"]
                }
                for c in cands:
                    seen[c[1]] = min(seen.get(c[1], 1.0), vis.get(c[1], 0.0))
            good = [c for c in cands if seen[c[1]] >= camera_config.guarantee_shrink_min_visible]
            best = good[0] if good else max(cands, key=lambda c: seen[c[1]])
        if best is None:  # very short season: take the oldest terminal leaflet
            cg = self.compounds[min(2, len(self.compounds) - 1)]
            best = (0.0, cg.leaflets[0].leaf_id, cg.compound_id)
        self.events.append(
            {
                "type": "shrink",
                "leaf_id": best[1],
                "compound_id": best[2],
                "start_week": s,
                "duration_weeks": 1,
                "fraction": 0.3,
                "forced": True,
            }
        )
        self.protected = {best[2]}

    def _sample_events(self, rng: np.random.Generator, rate: float) -> None:
        protected: set[str] = getattr(self, "protected", set())
        self.protected = protected
        pruned: set[str] = set()
        busy: set[str] = {ev["leaf_id"] for ev in self.events if ev["type"] == "shrink"}
        for w in range(1, self.n_weeks):
            # pruning: the lowest remaining compound leaf, when the plant has enough leaves
            existing = [cg for cg in self.compounds if cg.appear_wk <= w and cg.compound_id not in pruned]
            if rate > 0 and len(existing) >= 5 and rng.random() < 0.12 * rate:
                low = existing[0]
                if low.compound_id not in protected:
                    pruned.add(low.compound_id)
                    self.events.append(
                        {
                            "type": "prune",
                            "compound_id": low.compound_id,
                            "week": w,
                            "leaf_ids": [g.leaf_id for g in low.leaflets],
                        }
                    )
            for cg in existing:
                if cg.compound_id in pruned or cg.compound_id in protected:
                    continue
                if rate > 0 and rng.random() < 0.02 * rate and w - cg.appear_wk >= 3.0:
                    d = int(rng.integers(1, 3))
                    self.events.append(
                        {
                            "type": "wilt",
                            "compound_id": cg.compound_id,
                            "leaf_ids": [g.leaf_id for g in cg.leaflets],
                            "start_week": w,
                            "end_week": w + d - 1,
                            "strength": float(rng.uniform(0.6, 1.0)),
                        }
                    )
                for g in cg.leaflets:
                    if g.leaf_id in busy or self._leaflet_growth(cg, g, w - 1.0) < 0.8:
                        continue
                    if rate > 0 and rng.random() < 0.015 * rate:
                        busy.add(g.leaf_id)
                        self.events.append(
                            {
                                "type": "shrink",
                                "leaf_id": g.leaf_id,
                                "compound_id": cg.compound_id,
                                "start_week": w,
                                "duration_weeks": int(rng.integers(1, 3)),
                                "fraction": float(rng.uniform(0.1, 0.4)),
                                "forced": False,
                            }
                        )

    def _sample_tip_losses(self, rng: np.random.Generator, per_week: float) -> None:
        """With probability ``per_week`` per week (from week 2), one leaflet of a compound leaf at least a week
        old, at least 30 % grown and with no other shrink, loses 20-30 % of its length and 0-5 % of its width
        that week (``kind`` "tip": no curling)."""
        busy = {ev["leaf_id"] for ev in self.events if ev["type"] == "shrink"}
        for w in range(2, self.n_weeks):
            if rng.random() >= per_week:
                continue
            cands = [
                (cg, g)
                for cg in self.compounds
                if w - 1 - cg.appear_wk >= 1.0 and self._pruned_at(cg.compound_id) > w
                for g in cg.leaflets
                if g.leaf_id not in busy and self._leaflet_growth(cg, g, w - 1.0) >= 0.3
            ]
            if not cands:
                continue
            cg, g = cands[int(rng.integers(len(cands)))]
            busy.add(g.leaf_id)
            self.events.append(
                {
                    "type": "shrink",
                    "kind": "tip",
                    "leaf_id": g.leaf_id,
                    "compound_id": cg.compound_id,
                    "start_week": w,
                    "duration_weeks": 1,
                    "fraction": float(rng.uniform(0.2, 0.3)),
                    "width_fraction": float(rng.uniform(0.0, 0.05)),
                    "forced": False,
                }
            )

    def events_for_leaf(self, leaf_id: str, compound_id: str, week: int) -> list[dict[str, Any]]:
        out = []
        for ev in self.events:
            if ev.get("leaf_id") == leaf_id or (ev["type"] == "wilt" and ev["compound_id"] == compound_id):
                start = ev.get("start_week", ev.get("week", 0))
                if start > week:
                    continue
                e = dict(ev)
                e.pop("leaf_ids", None)
                if ev["type"] == "shrink":
                    e["active"] = week < start + ev["duration_weeks"]
                    e["end_week"] = start + ev["duration_weeks"] - 1
                elif ev["type"] == "wilt":
                    e["active"] = week <= ev["end_week"]
                out.append(e)
        return out

    # ------------------------------------------------------------------ geometry

    def state(self, week: int) -> PlantState:
        """The plant at ``week`` (0-based), geometry in the world frame."""
        t = float(week)
        mrng = np.random.default_rng([self.seed, self.index, 1000 + week])
        motion = np.deg2rad(self.leaf_motion_deg)
        # node heights from growing internodes
        n = len(self.compounds)
        heights = np.empty(n)
        h = self.hypocotyl_mm
        for k, cg in enumerate(self.compounds):
            heights[k] = h
            if k + 1 < n:
                nxt = self.compounds[k + 1].appear_wk
                h += cg.internode_mm * logistic(t, nxt + 0.5, 2.4)
        existing = [cg for cg in self.compounds if cg.appear_wk <= t]
        newest = existing[-1].index if existing else 0
        top = heights[newest] + 14.0 * logistic(t, self.compounds[newest].appear_wk + 0.3, 3) + 6.0
        zs = np.linspace(-6.0, top, 48)
        wob = 3.0 * np.sin(zs / 60.0 + self.stem_wobble[0])
        stem = np.stack(
            [
                self.stem_lean[0] * zs + wob * np.cos(self.stem_wobble[1]),
                self.stem_lean[1] * zs + wob * np.sin(self.stem_wobble[1]),
                zs,
            ],
            1,
        )
        stem_r = (
            self.stem_radius_mm
            * (1.0 - 0.5 * np.clip(zs / max(top, 1.0), 0, 1))
            * (0.8 + 0.2 * logistic(t, 0, 0.7))
        )
        stem_r[-3:] *= np.array([0.8, 0.5, 0.15])  # closed, pointed apex

        def stem_at(z: float) -> np.ndarray:
            return np.array([np.interp(z, zs, stem[:, 0]), np.interp(z, zs, stem[:, 1]), z])

        leaves: list[LeafletState] = []
        petioles: list[tuple[np.ndarray, np.ndarray]] = []
        plant_events = [
            dict(ev, leaf_ids=list(ev["leaf_ids"]))
            for ev in self.events
            if ev["type"] == "prune" and ev["week"] <= week
        ]
        for cg in existing:
            if self._pruned_at(cg.compound_id) <= t:
                continue
            age = t - cg.appear_wk
            gr = max(0.15, logistic(age, 0.9, 1.8))
            wilt = self._wilt(cg.compound_id, t)
            rlen = cg.rachis_mm * gr
            az = np.deg2rad(cg.azimuth_deg) + mrng.normal(0, motion)
            horiz = np.array([np.cos(az), np.sin(az), 0.0])
            elev0 = np.deg2rad(68 - 28 * gr - 20 * wilt) + mrng.normal(0, motion)
            turn = np.deg2rad(30 + 30 * gr + 45 * wilt)
            ns = 24
            s = np.linspace(0, rlen, ns)
            ang = elev0 - turn * (s / max(rlen, 1e-6)) ** 1.3
            ds = np.diff(s, prepend=0.0)
            r0 = stem_at(heights[cg.index]) + horiz * 0.8 * self.stem_radius_mm
            path = r0 + np.cumsum(
                (np.cos(ang) * ds)[:, None] * horiz[None, :] + (np.sin(ang) * ds)[:, None] * Z[None, :], 0
            )
            prad = np.linspace(1.9, 0.9, ns) * (0.6 + 0.4 * gr)
            petioles.append((path, prad))
            n_pairs = max(g.position for g in cg.leaflets)
            for g in cg.leaflets:
                length = self.leaflet_length(cg, g, t)
                if length < 6.0:
                    continue
                shrink_m, curl = self._shrink_factor(g.leaf_id, t)
                grow = self._leaflet_growth(cg, g, t)
                if g.position == 0:
                    si = ns - 1
                else:
                    frac = 1.0 - g.position * 0.5 / n_pairs
                    si = int(round(frac * (ns - 1)))
                p_att = path[si]
                tang = path[min(si + 1, ns - 1)] - path[max(si - 1, 0)]
                rach_el = float(np.arctan2(tang[2], np.linalg.norm(tang[:2])))
                yaw = np.deg2rad(g.yaw_deg * (g.side if g.side else 1)) + mrng.normal(0, motion)
                d_h = rotation_matrix(Z, yaw) @ horiz
                pitch = (
                    0.45 * rach_el + np.deg2rad(g.pitch_deg) - np.deg2rad(25) * wilt + mrng.normal(0, motion)
                )
                ex = np.cos(pitch) * d_h + np.sin(pitch) * Z
                ey0 = np.cross(Z, ex)
                ey0 /= np.linalg.norm(ey0)
                ez0 = np.cross(ex, ey0)
                roll = np.deg2rad(g.roll_deg) + mrng.normal(0, motion)
                rr = rotation_matrix(ex, roll)
                frame = np.stack([ex, rr @ ey0, rr @ ez0], 1)
                width = length * g.width_ratio * (1.0 - 0.3 * (1 - shrink_m))
                tip_l, tip_w = self._tip_loss(g.leaf_id, t)
                if tip_l != 1.0 or tip_w != 1.0:  # a lost tip: the width holds (nearly)
                    width = width / (1.0 - 0.3 * (1 - shrink_m)) * (1.0 - 0.3 * (1 - shrink_m / tip_l))
                    width = width / tip_l * tip_w
                geo = LeafletGeometry(
                    length_mm=length,
                    width_mm=width,
                    bend=g.bend + 0.004 * curl + 0.022 * wilt,
                    cup=g.cup + 0.035 * curl + 0.045 * wilt + 0.06 * (1 - grow) ** 2,  # young leaflets folded
                    base=p_att + ex * 3.0,
                    frame=frame,
                    base_exp=g.base_exp,
                    tip_exp=g.tip_exp,
                    teeth=g.teeth,
                    tooth_depth=g.tooth_depth,
                    twist=float(mrng.normal(0, 0.08)),
                    wrinkle_mm=g.wrinkle_mm * (0.3 + 0.7 * grow),
                    tooth_seed=g.tooth_seed,
                )
                tint = float(
                    np.clip(g.tint * 0.6 + 0.8 * (0.5 - logistic(age, 1.0, 1.5)) + 0.6 * wilt, -1, 1)
                )
                leaves.append(
                    LeafletState(
                        leaf_id=g.leaf_id,
                        compound_id=cg.compound_id,
                        geometry=geo,
                        tint=tint,
                        events=self.events_for_leaf(g.leaf_id, cg.compound_id, week),
                    )
                )
        return PlantState(
            plant_id=self.plant_id,
            plant_code=self.code,
            week=week,
            captured_at=self.start + timedelta(weeks=week),
            leaves=leaves,
            stem_path=stem,
            stem_radius=stem_r,
            petioles=petioles,
            pot=self.pot,
            events=plant_events,
            plant_index=self.index,
        )
