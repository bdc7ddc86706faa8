"""Line of sight from the camera to where a leaf was: hidden, surface or clear."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.camera_estimate import scan_camera_center
from service.core.types import CameraModel, ScanCloud
from service.core.visibility import line_of_sight

W, H, F = 320, 240, 300.0


def scene(disk: bool = True, background: bool = True, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A pinhole view from the origin along +z: a background plane at z = 600 mm and, optionally, a
    disk of radius 40 mm at z = 400 mm on the axis. Returned in a frame shifted by ``shift``."""
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(jj - W / 2) / F, (ii - H / 2) / F, np.ones((H, W))], axis=-1)
    z = np.full((H, W), 600.0 if background else np.nan)
    if disk:
        r400 = np.hypot(rays[..., 0], rays[..., 1]) * 400.0
        z = np.where(r400 <= 40.0, 400.0, z)
    return (rays * z[..., None] + np.asarray(shift)).astype(np.float32)


def test_hidden_surface_clear_unknown() -> None:
    xyz = scene()
    places = np.array([[0, 0, 400], [5, -5, 500], [0, 0, 300], [150, 0, 400], [np.nan, 0, 0]], float)
    assert line_of_sight(places, xyz, np.zeros(3)) == ["surface", "hidden", "clear", "clear", "unknown"]
    gone = scene(disk=False)
    assert line_of_sight(places[:1], gone, np.zeros(3)) == ["clear"]  # the camera sees the background
    assert line_of_sight(places[:1], scene(disk=False, background=False), np.zeros(3)) == ["clear"]


def test_a_few_flying_pixels_do_not_hide_a_place() -> None:
    xyz = scene(disk=False)
    xyz[120, 160] = (0.0, 0.0, 250.0)  # two stray points in front of the place
    xyz[120, 164] = (0.3, 0.0, 260.0)
    assert line_of_sight(np.array([[0.0, 0.0, 400.0]]), xyz, np.zeros(3), stride=1) == ["clear"]


@pytest.mark.parametrize("shift", [(0.0, 0.0, 0.0), (250.0, -120.0, 900.0)])
def test_in_a_world_frame_with_the_camera_from_the_grid_or_the_pose(shift) -> None:
    xyz = scene(shift=shift)
    centre = scan_camera_center(ScanCloud(xyz=xyz))
    assert centre == pytest.approx(shift, abs=2.0)
    place = np.array([[0.0, 0.0, 500.0]]) + shift
    assert line_of_sight(place, xyz, centre) == ["hidden"]
    pose = np.eye(4)
    pose[:3, 3] = shift
    cam = CameraModel(fx=F, fy=F, cx=W / 2, cy=H / 2, width=W, height=H, pose=pose)
    assert scan_camera_center(ScanCloud(xyz=xyz, camera=cam)) == pytest.approx(shift)
