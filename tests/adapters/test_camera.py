import json

import numpy as np
import pytest

from service.adapters.camera import backproject_depth, load_camera, organize, project, save_camera
from service.adapters.errors import ScanFormatError
from service.core.types import CameraModel


def _pose(deg=30.0, t=(10.0, -5.0, 20.0)):
    a = np.deg2rad(deg)
    p = np.eye(4)
    p[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    p[:3, 3] = t
    return p


def test_roundtrip_and_projection_with_pose(tmp_path):
    cam = CameraModel(fx=500, fy=510, cx=32, cy=24, width=64, height=48, pose=_pose())
    p = save_camera(tmp_path / "c.json", cam)
    got = load_camera(p)
    assert np.allclose(got.pose, cam.pose) and got.fx == 500 and got.height == 48
    pc = np.array([[1.0, -2.0, 300.0]])  # a point in camera coordinates
    pw = pc @ cam.pose[:3, :3].T + cam.pose[:3, 3]
    u, v, z = project(got, pw)
    assert np.allclose([u[0], v[0], z[0]], [500 * 1 / 300 + 32, 510 * -2 / 300 + 24, 300])


def test_depth_backprojection_and_zbuffer():
    cam = CameraModel(fx=100, fy=100, cx=2, cy=2, width=5, height=5, pose=_pose(10))
    depth = np.full((5, 5), 400.0)
    depth[0, 0] = 0
    xyz = backproject_depth(cam, depth)
    assert np.isnan(xyz[0, 0]).all()
    # re-projecting the back-projected points lands on their own pixels
    grid, (idx_val,), index = organize(cam, xyz[1:].reshape(-1, 3), np.arange(20))
    assert np.allclose(grid[1:], xyz[1:], atol=1e-3) and np.isnan(grid[0]).all()
    # two points on one pixel: the nearer one wins
    near = xyz[3, 3] * 0 + (xyz[3, 3] - cam.pose[:3, 3]) * 0.5 + cam.pose[:3, 3]
    grid2, (vals,), _ = organize(cam, np.stack([xyz[3, 3], near]), np.array([1, 2]))
    assert vals[3, 3] == 2 and np.allclose(grid2[3, 3], near, atol=1e-3)


@pytest.mark.parametrize(
    "d,msg",
    [
        ({"fx": 1, "fy": 1, "cx": 0, "width": 4, "height": 4}, "lacks cy"),
        ({"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4}, "positive"),
        ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4, "pose": [[1, 0], [0, 1]]}, "4x4"),
        (
            {"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4, "pose": (2 * np.eye(4)).tolist()},
            "rigid",
        ),
        ({"fx": "a", "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4}, "non-numeric"),
        ([1, 2, 3], "object"),
    ],
)
def test_bad_camera_files(tmp_path, d, msg):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ScanFormatError) as ei:
        load_camera(p)
    assert ei.value.field == "camera" and msg in str(ei.value)
    p.write_text("{not json")
    with pytest.raises(ScanFormatError, match="invalid JSON"):
        load_camera(p)


# regressions for the crash class bench/fuzz.py found: int(inf) / int(nan) / float(huge int) raised
# OverflowError or ValueError past the checks (a 500 at upload)
@pytest.mark.parametrize(
    "text,msg",
    [
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 1e400, "height": 12}', "width must be finite"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": -Infinity}', "height must be finite"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": NaN, "height": 12}', "width must be finite"),
        ('{"fx": Infinity, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": 12}', "fx must be finite"),
        ('{"fx": 800, "fy": 800, "cx": 1' + "0" * 400 + ', "cy": 6, "width": 16, "height": 12}', "cx is out of range"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16.5, "height": 12}', "out of range (whole pixels"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 70000, "height": 12}', "out of range"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": true, "height": 12}', "non-numeric"),
        ('{"fx": 800, "fy": 800, "cx": [8], "cy": 6, "width": 16, "height": 12}', "non-numeric"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": 12, "pose": {"a": 1}}', "4x4 matrix"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": 12, "pose": null}', "4x4 matrix"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": 12, "pose": [[1, 0, 0, 0], [0, 1, 0, 0], '
         '[0, 0, 1, 0], [0, 0, 0, "1"]]}', "4x4 matrix"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": 12, "pose": [[1, 0, 0, 1' + "0" * 400
         + '], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "out of range"),
        ('{"fx": 800, "fy": 800, "cx": 8, "cy": 6, "width": 16, "height": 12, "pose": [[1, 0, 0, 1e400], '
         '[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "finite 4x4"),
    ],
)  # fmt: skip
def test_non_finite_and_out_of_range_camera_values_are_rejected(tmp_path, text, msg):
    p = tmp_path / "c.json"
    p.write_text(text)
    with pytest.raises(ScanFormatError) as ei:
        load_camera(p)
    assert ei.value.field == "camera" and msg in str(ei.value), str(ei.value)


def test_integral_float_and_numeric_string_sizes_still_read(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"fx": "800", "fy": 800, "cx": 8, "cy": 6, "width": 16.0, "height": 12}')
    cam = load_camera(p)
    assert (cam.width, cam.height, cam.fx) == (16, 12, 800.0) and isinstance(cam.width, int)
    assert np.array_equal(cam.pose, np.eye(4))
