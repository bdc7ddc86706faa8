import numpy as np

from service.core.camera_estimate import estimate_camera_center


def _organized(h=60, w=80, f=70.0):
    """A pinhole view (camera at the origin) of a tilted plane plus a box in front, in mm."""
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    x, y = (cc + 0.5 - w / 2) / f, (rr + 0.5 - h / 2) / f
    depth = 500.0 + 80.0 * x - 40.0 * y
    depth[20:35, 30:50] = 380.0  # an object in front: not coplanar
    return np.stack([x * depth, y * depth, depth], axis=-1)


def _rot(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_camera_frame_cloud_gives_the_origin():
    c = estimate_camera_center(_organized())
    assert c is not None and np.linalg.norm(c) < 0.5


def test_world_frame_cloud_gives_the_camera_position_with_noise_and_holes():
    xyz = _organized(240, 320, 280.0)
    # 2 mm of depth noise along each viewing ray, as a structured-light camera has
    rng = np.linalg.norm(xyz, axis=2, keepdims=True)
    xyz = xyz * (1.0 + np.random.default_rng(1).normal(0, 2.0, rng.shape) / rng)
    R, t = _rot(0.9, -0.2, 0.4), np.array([10.0, -300.0, 500.0])
    world = xyz @ R.T + t
    world[::7, ::5] = np.nan
    c = estimate_camera_center(world)
    assert c is not None and np.linalg.norm(c - t) < 5.0


def test_degenerate_inputs_give_none():
    assert estimate_camera_center(np.full((10, 10, 3), np.nan)) is None
    flat = _organized()
    flat[..., 2] = 500.0  # every point on one plane: the centre is not determined
    flat[..., :2] = np.stack(np.meshgrid(np.arange(80.0), np.arange(60.0)), -1)
    assert estimate_camera_center(flat) is None
