"""Camera placement (robot pose with jitter) and the depth-noise model of the simulated 3D camera."""

from __future__ import annotations

import numpy as np

from service.core.types import CameraModel

from .config import SimConfig
from .geometry import euler_xyz

Z = np.array([0.0, 0.0, 1.0])


def nominal_pose(config: SimConfig) -> np.ndarray:
    """(4, 4) camera -> world pose of the un-jittered view (OpenCV camera axes: x right, y down, z forward)."""
    target = np.array([0.0, 0.0, config.target_z_mm])
    az = np.deg2rad(config.azimuth_deg)
    towards_cam = np.array([np.cos(az), np.sin(az), 0.0])
    if config.view == "top":
        centre = target + config.distance_mm * Z
        fwd = -Z
        right = -np.cross(towards_cam, Z)  # image x along the robot's right
        right /= np.linalg.norm(right)
    elif config.view == "oblique":
        el = np.deg2rad(config.elevation_deg)
        centre = target + config.distance_mm * (np.cos(el) * towards_cam + np.sin(el) * Z)
        fwd = (target - centre) / np.linalg.norm(target - centre)
        right = np.cross(fwd, Z)
        right /= np.linalg.norm(right)
    else:
        raise ValueError(f"unknown view {config.view!r} (oblique or top)")
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], 1)
    pose[:3, 3] = centre
    return pose


def jittered_pose(config: SimConfig, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, list[float]]]:
    """Nominal pose with a small random rigid motion (robot repeatability); returns (pose, jitter)."""
    pose = nominal_pose(config)
    dt = rng.uniform(-1, 1, 3) * config.jitter_mm
    da = rng.uniform(-1, 1, 3) * config.jitter_deg
    rj = euler_xyz(*np.deg2rad(da))
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3] @ rj
    out[:3, 3] = pose[:3, 3] + dt
    return out, {"translation_mm": dt.round(4).tolist(), "rotation_deg": da.round(4).tolist()}


def camera_model(config: SimConfig, pose: np.ndarray) -> CameraModel:
    return CameraModel(
        fx=float(config.fx),
        fy=float(config.fy),
        cx=float(config.cx),
        cy=float(config.cy),
        width=int(config.width),
        height=int(config.height),
        pose=pose,
    )


def noise_sigma_mm(z_mm: np.ndarray | float, config: SimConfig) -> np.ndarray:
    """1-sigma depth noise along the viewing ray at camera depth ``z_mm``.

    Power law through the two calibration points of the paper's cube test (0.8 mm RMSE at 300 mm,
    2.1 mm at 600 mm by default): sigma = s300 (z / 300) ** p, p = log2(s600 / s300) (about 1.39).
    """
    p = np.log2(config.noise_sigma_600_mm / config.noise_sigma_300_mm)
    return config.noise_sigma_300_mm * (np.asarray(z_mm, dtype=float) / 300.0) ** p
