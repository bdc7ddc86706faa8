"""Greenhouse simulator: tomato plants scanned weekly by a Zivid-like 3D camera, with exact truth.

    from service.synthetic import SimConfig, simulate_season, render_scan, SimScan, write_scan

    for scan in simulate_season(n_plants=4, n_weeks=6, seed=7, config=SimConfig()):
        write_scan(scan, "out/")          # or write_season("out/", 4, 6, seed=7) (+ manifest.json)

Frames and units
    Clouds, centroids, base/tip points are in the WORLD frame, mm: z up, origin at the centre of the
    pot's soil surface; the soil top is the plane z = 0 (plant height = highest plant point above it).
    ``SimScan.camera`` is a ``CameraModel`` whose ``pose`` maps camera coordinates (OpenCV: x right,
    y down, z forward) to the world: p_w = R p_c + t. The camera looks at (0, 0, target_z_mm) from
    ``distance_mm`` at ``elevation_deg`` (oblique, default 50 degrees) or straight down ("top"), with
    a small random rigid jitter per scan (robot repeatability, recorded in truth["camera"]["jitter"]).

Scene
    Plant: stem, compound leaves (petiole/rachis tubes) with 3, 5 or 7 leaflets; each LEAFLET is one
    "leaf" with a stable id ``P01-L007``. Leaflet blades are ovate with a pointed tip, irregular
    serration (cut out per pixel), light midrib and secondary veins, puckering between the veins,
    bending along and cupping across the midrib. Pot (dark) with a soil plane, a bench, a grey wall,
    a neighbouring pot. Lambertian + camera-flash shading, shadows, per-scan brightness.

Sensor model (``SimConfig.noise``)
    Range noise along the viewing ray, sigma = 0.8 mm (z/300)^1.39 (0.8 mm at 300 mm, 2.1 mm at 600 mm),
    dropouts at grazing incidence, random dropouts, projector shadows (points the structured-light
    projector, ``projector_baseline_mm`` to the camera's right, cannot light have no depth), flying
    pixels across depth edges (they keep the mask label of their pixel: the mask is the ideal
    ownership), colour noise. ``noise=False`` gives the ideal sensor (exact points on the surfaces).

Growth and events (:mod:`.growth`)
    Leaflets follow logistic growth from appearance to a final size (20-92 mm long, ~60 x 35 mm on
    average), new compound leaves appear about every 0.9 weeks, the stem elongates. Events, scaled by
    ``SimConfig.event_rate``: shrink/curl (length -10..40 % over 1-2 weeks, with curling), wilting
    (droop + curl of a whole compound leaf for 1-2 weeks, flattened size unchanged), pruning (lowest
    compound leaf removed), small week-to-week leaf movements. ``simulate_season`` guarantees one shrink
    event (plant P01, -30 % over one week at week max(2, n_weeks // 2)) when n_weeks >= 3.

Truth (``SimScan.truth``, written as truth.json)
    plant_id, plant_code, week, captured_at, frame, soil_plane, camera (to_dict + view, distance,
    jitter), lighting, noise, plant {height_mm, stem_height_mm, n_leaves, n_leaves_visible},
    label_to_leaf_id, hidden_leaf_ids, events (plant level: pruning), and per visible leaf:
    label, leaf_id, compound_id, plant_id, length_mm / width_mm / area_mm2 (flattened, true),
    projected_length_mm / projected_width_mm / projected_area_mm2 (the leaf as it stands, projected on
    its best plane: what an ideal plane-projection method measures), surface_length_mm (along the bent
    midrib), visible_pixels, unoccluded_pixels, visible_fraction, n_valid_points, truncated,
    centroid_mm (whole leaf), visible_centroid_mm, normal (adaxial), base_mm, tip_mm,
    midrib_direction, azimuth_deg, elevation_deg, bend_per_mm, cup_per_mm, events (with "active").
    Mask label values are a per-scan shuffled order, not leaf ids.

Files: see :mod:`.export`. Timing: ``python -m service.synthetic.benchmark``. Previews:
``python -m service.synthetic.preview`` (docs/img/sim_*.png).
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
