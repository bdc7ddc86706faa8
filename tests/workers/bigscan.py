"""A scan that passes upload validation but needs more memory than a small worker ceiling: a solid
``n`` x ``n`` colour image with a camera of that size and a 1000-point cloud (the shape of the image bomb,
under the upload pixel limit)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from service.synthetic.unorganized import write_labelled_ply


def big_scan_files(out: Path, n: int) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (n, n), (40, 120, 40)).save(out / "image.png", optimize=True)
    cam = {"fx": float(n), "fy": float(n), "cx": n / 2, "cy": n / 2, "width": n, "height": n}
    (out / "camera.json").write_text(json.dumps(cam))
    xyz = np.random.default_rng(0).normal(0, 50, (1000, 3)).astype(np.float32) + np.float32([0, 0, 400])
    write_labelled_ply(out / "cloud.ply", xyz, np.ones(1000, np.int32), None)
    return {"cloud": out / "cloud.ply", "image": out / "image.png", "camera": out / "camera.json"}
