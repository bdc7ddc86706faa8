"""Small scan files of every supported flavour, written into a tmp dir by the adapter tests."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from service.adapters.camera import save_camera
from service.adapters.ply import write_ply
from service.core.types import CameraModel

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real"))
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def shared_or_skip(*parts: str) -> Path:
    import pytest

    p = SHARED.joinpath(*parts)
    if not p.exists():
        if IN_CI:
            raise FileNotFoundError(f"shared data missing in CI: {p}")
        pytest.skip(f"shared real data not available: {p}")
    return p


def grid_cloud(w: int = 8, h: int = 5, z: float = 500.0) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (h*w, 3) float32 with pixel (2,3) missing as (0,0,0) and (4,7) as NaN, rgb (h*w, 3) uint8)."""
    rr, cc = np.mgrid[0:h, 0:w]
    xyz = np.stack([cc * 1.0, rr * 2.0, z + rr + cc * 0.5], -1).reshape(-1, 3).astype(np.float32)
    xyz[2 * w + 3] = 0.0
    xyz[4 * w + 7] = np.nan
    rgb = np.stack([cc * 10, rr * 20, np.full_like(cc, 7)], -1).reshape(-1, 3).astype(np.uint8)
    return xyz, rgb


def write_grid_ply(path: Path, *, binary: bool = True, big_endian: bool = False, comments: bool = True,
                   w: int = 8, h: int = 5, **kw) -> Path:  # fmt: skip
    xyz, rgb = grid_cloud(w, h)
    com = (f"width {w}", f"height {h}") if comments else ()
    return write_ply(path, xyz, rgb, binary=binary, big_endian=big_endian, comments=com, **kw)


def camera(w: int = 8, h: int = 5, pose: np.ndarray | None = None) -> CameraModel:
    return CameraModel(fx=100.0, fy=100.0, cx=w / 2, cy=h / 2, width=w, height=h,
                       pose=np.eye(4) if pose is None else pose)  # fmt: skip


def write_camera(path: Path, cam: CameraModel) -> Path:
    return save_camera(path, cam)
