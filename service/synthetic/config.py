"""Simulator configuration."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal


@dataclass(frozen=True)
class SimConfig:
    """Camera, artefact and event parameters of the simulator.

    The default camera is Zivid-like: 1920 x 1200 px, fx = fy = 1700 px, looking at the plant from
    ``elevation_deg`` = 50 degrees above the horizontal ("oblique", the paper's best angle) or straight
    down ("top"), ``distance_mm`` from the aim point (0, 0, ``target_z_mm``) above the soil centre.
    """

    width: int = 1920
    height: int = 1200
    fx: float = 1700.0
    fy: float = 1700.0
    view: Literal["oblique", "top"] = "oblique"
    elevation_deg: float = 50.0  # oblique view: angle of the optical axis below the horizontal
    azimuth_deg: float = -90.0  # where the camera stands, seen from the plant (-90: on the -y side)
    distance_mm: float = 450.0  # camera centre to the aim point
    target_z_mm: float = 170.0  # aim point height above the soil (frames a 6-week plant with its pot)
    jitter_mm: float = 10.0  # robot pose repeatability: uniform +- per axis
    jitter_deg: float = 2.0  # uniform +- per rotation axis
    noise: bool = True  # False: no depth noise, dropouts, flying pixels or colour noise
    noise_sigma_300_mm: float = 0.8  # depth noise (1 sigma, along the ray) at 300 mm
    noise_sigma_600_mm: float = 2.1  # ... and at 600 mm (power law in between)
    projector_baseline_mm: float = 50.0  # structured-light projector offset (+x of the camera); 0: off
    grazing_cos: float = 0.22  # |cos(incidence)| below which points drop out (ramp over +0.15)
    dropout_rate: float = 0.002  # random isolated missing pixels
    flying_pixel_rate: float = 0.5  # fraction of depth-edge pixels turned into flying pixels
    depth_edge_mm: float = 8.0  # depth jump that makes a depth edge
    shadows: bool = True  # cast shadows of the plant and pots from the main (greenhouse) light
    brightness_jitter: float = 0.15  # per-scan brightness factor 1 +- this
    event_rate: float = 1.0  # multiplier of the default shrink / wilt / prune rates (0: none)
    guarantee_shrink: bool = True  # simulate_season forces one shrink event when n_weeks >= 3
    # ... on a leaflet at least this visible in the weeks before and of the drop (when one is): 0.99 = one
    # nothing hides (the demo's choice: its shrink is there to be alerted)
    guarantee_shrink_min_visible: float = 0.8
    leaf_motion_deg: float = 3.0  # week-to-week random leaf orientation changes
    # leaflets grow on a logistic this many times as fast (0.2: slower and longer, the plant grows about
    # 10-20 % a week all season, its leaflets appear at about 40 % of their final size); 1: the default plant
    growth_rate_factor: float = 1.0
    # per plant and week (from week 2), the chance that one leaflet loses 20-30 % of its length and 0-5 % of
    # its width within that week (a broken or eaten tip: no curling); drawn on its own stream, so the other
    # events do not change; 0: none
    tip_loss_per_week: float = 0.0

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    def at_resolution(self, width: int, height: int) -> SimConfig:
        """Same field of view at another resolution (fx, fy scaled with the width/height)."""
        return dataclasses.replace(
            self,
            width=width,
            height=height,
            fx=self.fx * width / self.width,
            fy=self.fy * height / self.height,
        )

    def replace(self, **kw: Any) -> SimConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
