"""The scan overlay picture: a scan's colour image (or a labelled cloud's rendered view, or a plain
background) with its measured leaf masks drawn over it, in the dashboard's leaf colours. Served by
:mod:`service.api.routers.overlay`."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from scipy import ndimage

# The same palette as static/app.js (leaf number -> colour), so a leaf has one colour everywhere.
PALETTE = [
    (46, 139, 87),
    (230, 159, 0),
    (0, 114, 178),
    (204, 121, 167),
    (213, 94, 0),
    (86, 180, 233),
    (117, 112, 179),
    (166, 118, 29),
    (27, 158, 119),
    (231, 41, 138),
    (102, 166, 30),
    (90, 90, 90),
]
BACKGROUND = (236, 240, 234)
MIN_WIDTH = 720  # small scans are enlarged (nearest neighbour) so outlines and names stay readable
MAX_WIDTH = 1600


def leaf_colour(number: int | None, label: int) -> tuple[int, int, int]:
    key = number if number is not None else label
    return PALETTE[(max(key, 1) - 1) % len(PALETTE)]


def render_overlay(
    labels_path: Path, image_path: Path | None, names: dict[int, tuple[str, int | None]]
) -> bytes:
    """PNG bytes: the colour image (or a plain background) at the label image's aspect, enlarged to at least
    ``MIN_WIDTH`` px, with each mask filled at 30 % opacity, outlined, and named at its centre."""
    labels = np.asarray(Image.open(labels_path)).astype(np.int64)
    if labels.ndim == 3:
        labels = labels[..., 0]
    h, w = labels.shape
    if image_path is not None:
        with Image.open(image_path) as im:
            base = im.convert("RGB")
        if base.size != (w, h):
            # The labels follow the cloud's grid; bring them to the image's resolution.
            lab_img = Image.fromarray(labels.astype(np.int32), mode="I").resize(
                base.size, Image.Resampling.NEAREST
            )
            labels = np.asarray(lab_img).astype(np.int64)
            h, w = labels.shape
    else:
        base = Image.new("RGB", (w, h), BACKGROUND)
    scale = 1
    if w < MIN_WIDTH:
        scale = int(np.ceil(MIN_WIDTH / w))
    elif w > MAX_WIDTH:
        scale = 0  # shrink below
    if scale > 1:
        base = base.resize((w * scale, h * scale), Image.Resampling.BICUBIC)
        labels = np.kron(labels, np.ones((scale, scale), dtype=np.int64))
    elif scale == 0:
        size = (MAX_WIDTH, max(1, round(h * MAX_WIDTH / w)))
        base = base.resize(size, Image.Resampling.LANCZOS)
        lab_img = Image.fromarray(labels.astype(np.int32), mode="I").resize(size, Image.Resampling.NEAREST)
        labels = np.asarray(lab_img).astype(np.int64)
    H, W = labels.shape
    rgb = np.asarray(base, dtype=np.float64).copy()
    edge = np.zeros((H, W), bool)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    edge[1:, :] |= labels[1:, :] != labels[:-1, :]
    edge[:-1, :] |= labels[:-1, :] != labels[1:, :]
    thick = max(2, W // 220)
    for _ in range(thick - 1):  # grow the outline inwards/outwards by a pixel per step
        grown = edge.copy()
        grown[:, 1:] |= edge[:, :-1]
        grown[:, :-1] |= edge[:, 1:]
        grown[1:, :] |= edge[:-1, :]
        grown[:-1, :] |= edge[1:, :]
        edge = grown
    centres: list[tuple[int, float, float]] = []
    for idx, box in enumerate(ndimage.find_objects(labels)):  # boxes keep big scans with many leaves fast
        if box is None:
            continue
        lab = idx + 1
        m = labels[box] == lab
        sub, sub_edge = rgb[box], edge[box]
        fill = np.array(leaf_colour(names.get(lab, ("", None))[1], lab), dtype=np.float64)
        sub[m] = 0.6 * sub[m] + 0.4 * fill
        sub[m & sub_edge] = fill
        ys, xs = np.nonzero(m)
        # Name the mask at the member pixel nearest its centroid (a crescent's centroid may lie outside it).
        cy, cx = ys.mean(), xs.mean()
        k = int(np.argmin((ys - cy) ** 2 + (xs - cx) ** 2))
        centres.append((lab, float(xs[k] + box[1].start), float(ys[k] + box[0].start)))
    # Outline of the background side of a mask boundary: white, so outlines read on dark soil.
    bg_edge = edge & (labels == 0)
    rgb[bg_edge] = 0.5 * rgb[bg_edge] + 0.5 * 255.0
    out = Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(out)
    font = _font(max(16, W // 30))
    for lab, x, y in centres:
        text, number = names.get(lab, (f"#{lab}", None))
        colour = leaf_colour(number, lab)
        left, top, right, bottom = draw.textbbox((0, 0), text, font=font)
        tw, th = right - left, bottom - top
        pad = max(4, th // 3)
        x0 = min(max(x - tw / 2 - pad, 0), W - tw - 2 * pad)
        y0 = min(max(y - th / 2 - pad, 0), H - th - 2 * pad)
        draw.rounded_rectangle(
            (x0, y0, x0 + tw + 2 * pad, y0 + th + 2 * pad),
            radius=pad,
            fill=(255, 255, 255),
            outline=colour,
            width=max(2, thick),
        )
        draw.text((x0 + pad - left, y0 + pad - top), text, fill=(30, 40, 30), font=font)
    buf = io.BytesIO()
    out.save(buf, format="PNG", compress_level=3)  # speed over size: photos compress poorly anyway
    return buf.getvalue()


def _font(size: int) -> Any:
    for name in ("DejaVuSans-Bold.ttf", "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf"):
        try:
            return ImageFont.truetype(name, size)
        except OSError:
            continue
    return ImageFont.load_default(size=size)
