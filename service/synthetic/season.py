"""A season of weekly scans of several plants."""

from __future__ import annotations

import json
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from .config import SimConfig
from .growth import SimPlant
from .render import SimScan, render_scan

DEFAULT_START = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)


def make_plants(
    n_plants: int, n_weeks: int, *, seed: int, config: SimConfig, start: datetime = DEFAULT_START
) -> list[SimPlant]:
    """The season's plants; plant 0 carries the guaranteed shrink event (when n_weeks >= 3)."""
    return [
        SimPlant(
            i,
            seed=seed,
            n_weeks=n_weeks,
            start=start,
            event_rate=config.event_rate,
            force_shrink=config.guarantee_shrink and i == 0,
            facing_azimuth_deg=config.azimuth_deg,
            camera_config=config,
            leaf_motion_deg=config.leaf_motion_deg,
        )
        for i in range(n_plants)
    ]


def scan_seed(seed: int, plant_index: int, week: int) -> int:
    """Render seed of one scan (camera jitter, noise, label order): a pure function of its inputs."""
    return (seed * 1_000_003 + plant_index * 10_007 + week * 101 + 12345) % (2**63)


def simulate_season(
    n_plants: int = 4,
    n_weeks: int = 6,
    *,
    seed: int = 7,
    config: SimConfig | None = None,
    start: datetime = DEFAULT_START,
) -> Iterator[SimScan]:
    """Yield one :class:`SimScan` per plant per week (week-major order), deterministic given ``seed``.

    Scans are captured weekly at ``start`` + week (plants of one week share the timestamp plus
    plant_index minutes, like a robot doing its round). When ``n_weeks >= 3`` and
    ``config.guarantee_shrink``, plant P01 has a 30 % one-week shrink event on a mature leaflet at week
    max(2, n_weeks // 2) (listed in each scan's truth under the leaf's ``events``).
    """
    from datetime import timedelta

    cfg = config or SimConfig()
    plants = make_plants(n_plants, n_weeks, seed=seed, config=cfg, start=start)
    for week in range(n_weeks):
        for plant in plants:
            state = plant.state(week)
            state.captured_at = state.captured_at + timedelta(minutes=plant.index)
            yield render_scan(state, cfg, seed=scan_seed(seed, plant.index, week))


def write_season(
    out_dir: str | Path,
    n_plants: int = 4,
    n_weeks: int = 6,
    *,
    seed: int = 7,
    config: SimConfig | None = None,
    progress: bool = True,
    start: datetime = DEFAULT_START,
    unorganized: bool = False,
) -> Path:
    """Write every scan of a season plus ``manifest.json``; returns the manifest path.

    unorganized : also write each scan's labelled unorganized clouds and their truth
    (:func:`service.synthetic.unorganized.write_unorganized`), listed in the scan's manifest files.
    """
    from .export import write_scan
    from .unorganized import write_unorganized

    cfg = config or SimConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plants = make_plants(n_plants, n_weeks, seed=seed, config=cfg, start=start)
    by_id = {p.plant_id: p for p in plants}
    scans = []
    it = simulate_season(n_plants, n_weeks, seed=seed, config=cfg, start=start)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_plants * n_weeks, desc="simulate", unit="scan")
    for scan in it:
        files = write_scan(scan, out)
        if unorganized:
            state = by_id[scan.plant_id].state(scan.week)
            files.update(write_unorganized(scan, out, state=state))
        scans.append(
            {
                "plant_id": scan.plant_id,
                "plant_code": scan.plant_code,
                "week": scan.week,
                "captured_at": scan.captured_at.strftime("%Y-%m-%dT%H:%M:%SZ"),
                "files": files,
            }
        )
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    manifest = {
        "seed": seed,
        "config": cfg.to_dict(),
        "n_plants": n_plants,
        "n_weeks": n_weeks,
        "frame": "world: z up, origin at the centre of the pot's soil surface, mm",
        "plants": [{"plant_id": p.plant_id, "code": p.code} for p in plants],
        "scans": scans,
    }
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return path
