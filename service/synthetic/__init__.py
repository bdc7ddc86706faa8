"""Greenhouse simulator: tomato plants scanned weekly by a Zivid-like 3D camera, with exact truth.

    from service.synthetic import SimConfig, simulate_season, render_scan, SimScan, write_scan

Frames: clouds are in the WORLD frame (z up, origin at the centre of the pot's soil surface, mm);
``SimScan.camera.pose`` maps camera coordinates (OpenCV) to the world.
"""

from .config import SimConfig
from .export import write_scan
from .growth import SimPlant
from .plant import PlantState, flat_target_state, single_leaf_state
from .render import SimScan, render_scan
from .season import simulate_season, write_season

__all__ = [
    "PlantState",
    "SimConfig",
    "SimPlant",
    "SimScan",
    "flat_target_state",
    "render_scan",
    "simulate_season",
    "single_leaf_state",
    "write_scan",
    "write_season",
]
