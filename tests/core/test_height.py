import numpy as np

from service.core.height import plant_height
from service.core.types import ScanCloud


def _scene(plant_top=120.0):
    h, w = 120, 160
    rr, cc = np.mgrid[0:h, 0:w]
    # camera looks down; soil plane at z = 800 mm, tilted a bit
    z = 800.0 + 0.05 * cc
    xyz = np.stack([(cc - w / 2) * 2.0, (rr - h / 2) * 2.0, z], -1)
    plant = (np.abs(rr - 60) < 15) & (np.abs(cc - 80) < 15)
    # a cone of plant points rising plant_top mm above the soil (along the soil normal ~ -z)
    rad = np.hypot(rr - 60, cc - 80)
    xyz[plant, 2] -= plant_top * (1 - rad[plant] / 22)
    rgb = np.full((h, w, 3), (120, 90, 70), np.uint8)
    rgb[plant] = (40, 160, 40)
    return xyz.astype(np.float32), rgb, plant


def test_height_from_mask_and_from_colour():
    xyz, rgb, plant = _scene(120.0)
    n_soil = np.array([-0.05, 0.0, 1.0]) / np.linalg.norm([-0.05, 0.0, 1.0])
    top = xyz[60, 80].astype(float)
    soil_here = np.array([top[0], top[1], 800.0 + 0.05 * 80])
    expected = abs((soil_here - top) @ n_soil)
    cloud = ScanCloud(xyz=xyz, rgb=rgb)
    h_mask = plant_height(cloud, plant, rng=np.random.default_rng(0))
    h_col = plant_height(cloud, None, rng=np.random.default_rng(0))
    assert abs(h_mask - expected) < 1.0
    assert abs(h_col - expected) < 1.0


def test_no_ground_gives_nan():
    xyz, rgb, plant = _scene()
    xyz = xyz.copy()
    xyz[~plant] = np.nan
    assert np.isnan(plant_height(ScanCloud(xyz=xyz, rgb=rgb), plant, rng=np.random.default_rng(0)))


def test_median_sign_by_counting_matches_numpy():
    from service.core.height import _median_is_negative

    rng = np.random.default_rng(8)
    cases = [
        np.array([-1.0]),
        np.array([0.0]),
        np.array([-3.0, 1.0]),
        np.array([-1.0, 3.0]),
        np.array([-2.0, 2.0]),
    ]
    for _ in range(300):
        n = int(rng.integers(1, 12))
        cases.append(rng.integers(-3, 4, n).astype(float) + rng.choice([0.0, 0.5], n))
    for d in cases:
        assert _median_is_negative(d) == bool(np.median(d) < 0), d
