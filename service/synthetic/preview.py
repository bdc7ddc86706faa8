"""Write the documentation previews: ``python -m service.synthetic.preview [--out docs/img]``.

Renders one full-size 1920 x 1200 oblique scan (plant P01, week 4, seed 7) and writes ``sim_scan.png``
(colour image) and ``sim_masks.png`` (instance-mask overlay), both downscaled to 960 px wide, plus
``sim_top.png`` (the top-down view) and ``sim_depth.png`` (depth, colour-mapped).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--week", type=int, default=4)
    args = ap.parse_args(argv)

    import numpy as np
    from PIL import Image

    from service.synthetic import SimConfig, render_scan
    from service.synthetic.export import mask_overlay
    from service.synthetic.season import make_plants, scan_seed

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def save(a: np.ndarray, name: str) -> None:
        img = Image.fromarray(a)
        img = img.resize((960, round(960 * img.height / img.width)), Image.Resampling.LANCZOS)
        img.save(out / name, format="PNG", optimize=True)

    for view in ("oblique", "top"):
        cfg = SimConfig(view=view)
        plant = make_plants(1, 6, seed=7, config=cfg)[0]
        scan = render_scan(plant.state(args.week), cfg, seed=scan_seed(7, 0, args.week))
        if view == "oblique":
            save(scan.image, "sim_scan.png")
            save(mask_overlay(scan.image, scan.labels), "sim_masks.png")
            d = scan.depth_mm
            assert d is not None
            ok = np.isfinite(d)
            lo, hi = np.nanpercentile(d, 1), np.nanpercentile(d, 99)
            t = np.clip((np.where(ok, d, hi) - lo) / (hi - lo), 0, 1)
            near, far = np.array([255.0, 215.0, 50.0]), np.array([25.0, 50.0, 150.0])
            rgb = (near + t[..., None] * (far - near)) * ok[..., None]  # missing pixels black
            save(rgb.astype(np.uint8), "sim_depth.png")
        else:
            save(scan.image, "sim_top.png")
        print(
            view, "visible leaves:", len(scan.truth["leaves"]), "height_mm:", scan.truth["plant"]["height_mm"]
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
