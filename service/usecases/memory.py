"""What processing a scan will need in memory, estimated from its files' headers before any work.

A scan over the worker's memory ceiling (``LEAFGROW_WORKER_MAX_MEMORY_MB``) is refused once, with the
estimate in its error, instead of growing its worker until the kernel or the address-space limit kills it.
The rates are peaks measured on the pipeline (``ru_maxrss`` growth while reading, detecting and measuring):
an image grid costs about 560 bytes a pixel (a solid 2000 x 2000 image through the classical detector:
562 B/px; 1000 x 1000: 592 B/px); an unorganized labelled cloud 100-350 bytes a point (1 M points: 97 B,
200 k points: 352 B); a worker process starts at about 250 MB. A 2500 x 2500 solid image under a 4096 MB
address-space limit: estimate 3,826 MB, peak address space 3,769 MB, peak RSS 3,498 MB.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BASE_MB = 250.0
BYTES_PER_PIXEL = 600.0
BYTES_PER_POINT = 250.0
_MB = 1024.0 * 1024.0


@dataclass(frozen=True)
class MemoryEstimate:
    """``pixels``: the largest image grid of the scan (W x H); ``points``: its cloud's points (0 without);
    ``grid``: (W, H) of that grid or None."""

    pixels: int
    points: int
    grid: tuple[int, int] | None

    @property
    def mb(self) -> float:
        pts = self.points if self.points != self.pixels else 0  # an organized cloud is the grid itself
        return BASE_MB + (self.pixels * BYTES_PER_PIXEL + pts * BYTES_PER_POINT) / _MB

    def describe(self) -> str:
        parts = []
        if self.grid is not None:
            parts.append(f"a {self.grid[0]}x{self.grid[1]} grid")
        if self.points and self.points != self.pixels:
            parts.append(f"{self.points:,} points")
        return " and ".join(parts) or "its files"


def _image_size(path: Path) -> tuple[int, int] | None:
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a decompression-bomb warning: the size is what we want
            with Image.open(path) as im:
                return int(im.size[0]), int(im.size[1])
    except Exception:  # noqa: BLE001 - not an image we can size: the readers will say what is wrong
        return None


def _cloud(path: Path, options: dict[str, Any], units: str) -> tuple[int, tuple[int, int] | None]:
    from service.adapters import scan_io
    from service.adapters.errors import ScanFormatError

    try:
        info = scan_io.validate_cloud(path)
        grid = (info.width, info.height) if info.width and info.height else None
        return int(info.n_points), grid
    except ScanFormatError:
        pass
    try:
        from service.adapters.points import validate_points

        pinfo = validate_points(path, units=None if units == "auto" else units, columns=options.get("columns"),
                                label_property=options.get("label_property"),
                                label_from=options.get("label_from"))  # fmt: skip
        return int(pinfo.n_points), None
    except Exception:  # noqa: BLE001 - the readers will say what is wrong with it
        return 0, None


def estimate(files: dict[str, Any], camera: dict[str, Any] | None, *, units: str = "mm",
             options: dict[str, Any] | None = None) -> MemoryEstimate:  # fmt: skip
    """The memory estimate of a scan from its local files by kind (``cloud``, ``image``, ``masks``,
    ``depth``, ``camera``) and its camera JSON (headers only: nothing is decoded)."""
    grids: list[tuple[int, int]] = []
    if camera and camera.get("width") and camera.get("height"):
        grids.append((int(camera["width"]), int(camera["height"])))
    points = 0
    if files.get("cloud") is not None:
        points, grid = _cloud(Path(files["cloud"]), options or {}, units)
        if grid is not None:
            grids.append(grid)
    for kind in ("image", "masks", "depth"):
        if files.get(kind) is not None:
            size = _image_size(Path(files[kind]))
            if size is not None:
                grids.append(size)
    grid = max(grids, key=lambda g: g[0] * g[1]) if grids else None
    return MemoryEstimate(pixels=grid[0] * grid[1] if grid else 0, points=points, grid=grid)


def over_ceiling(est: MemoryEstimate, ceiling_mb: int) -> str | None:
    """The error of a scan that would need more than ``ceiling_mb`` (None: it fits, or no ceiling)."""
    if ceiling_mb <= 0 or est.mb <= ceiling_mb:
        return None
    return (f"too large to process: {est.describe()} would need about {est.mb:,.0f} MB, more than this worker's "
            f"memory ceiling of {ceiling_mb:,} MB (LEAFGROW_WORKER_MAX_MEMORY_MB)")  # fmt: skip
