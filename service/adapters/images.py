"""Image, mask and depth PNG readers (Pillow).

* ``read_image(path) -> (H, W, 3) uint8`` RGB from PNG or JPEG (grey/palette/RGBA converted).
* ``read_label_png(path) -> (H, W) int32``: instance labels, 0 = background. 16-bit (``I;16``/``I``),
  8-bit grey or palette PNGs give the pixel values directly; an RGB(A) PNG is treated as colour-coded
  instances (black = background, each other colour a label 1..K in order of first appearance in
  row-major order).
* ``read_depth_png(path) -> (H, W) float32`` depth in mm from a 16-bit PNG, NaN where 0.
* ``image_size(path) -> (w, h)`` reads only the header.
Errors raise ``ScanFormatError`` naming the field ("image", "masks" or "depth").
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from service.adapters.errors import ScanFormatError

MAX_PIXELS = 100_000_000


def _open(path: str | os.PathLike[str], field: str):  # type: ignore[no-untyped-def]
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(path)
            if im.width * im.height > MAX_PIXELS:
                raise ScanFormatError(
                    f"{field}: image of {im.width}x{im.height} pixels is too large", field=field
                )
            return im
    except ScanFormatError:
        raise
    except (OSError, ValueError, Image.DecompressionBombWarning, Image.DecompressionBombError) as exc:
        raise ScanFormatError(
            f"{field}: cannot read {os.fspath(path)} as an image ({exc})", field=field
        ) from exc


def _load(im, field: str):  # type: ignore[no-untyped-def]
    try:
        im.load()
    except (OSError, ValueError) as exc:
        raise ScanFormatError(f"{field}: image data is truncated or corrupt ({exc})", field=field) from exc
    return im


def image_size(path: str | os.PathLike[str], *, field: str = "image") -> tuple[int, int]:
    """(width, height) from the header; also decodes the data to catch truncated files."""
    with _open(path, field) as im:
        _load(im, field)
        return int(im.width), int(im.height)


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """RGB image (H, W, 3) uint8 from a PNG or JPEG."""
    with _open(path, "image") as im:
        _load(im, "image")
        if im.mode != "RGB":
            im = im.convert("RGB")
        return np.asarray(im, dtype=np.uint8).copy()


def read_label_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Instance-label image (H, W) int32 (0 = background); see module docstring for encodings."""
    with _open(path, "masks") as im:
        _load(im, "masks")
        mode = im.mode
        if mode in ("I;16", "I;16B", "I;16L", "I", "L", "P", "1"):
            arr = np.asarray(im)
            if arr.dtype.kind == "f" or (arr.dtype.kind == "i" and arr.size and int(arr.min()) < 0):
                raise ScanFormatError("masks: label image has negative or fractional values", field="masks")
            return arr.astype(np.int32)
        if mode in ("RGB", "RGBA", "LA"):
            rgb = np.asarray(im.convert("RGB")).astype(np.int64)
            code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
            flat = code.ravel()
            uniq, first_idx, inv = np.unique(flat, return_index=True, return_inverse=True)
            rank = np.empty(uniq.shape[0], dtype=np.int64)
            nonzero = uniq != 0
            order = np.argsort(first_idx[nonzero], kind="stable")
            rank[np.nonzero(nonzero)[0][order]] = np.arange(1, int(nonzero.sum()) + 1)
            rank[~nonzero] = 0
            return rank[inv].reshape(code.shape).astype(np.int32)
        raise ScanFormatError(f"masks: unsupported label image mode {mode!r}", field="masks")


def read_depth_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Depth (H, W) float32 in mm from a 16-bit PNG (0 = missing -> NaN)."""
    with _open(path, "depth") as im:
        _load(im, "depth")
        if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise ScanFormatError(f"depth: expected a 16-bit PNG (mm), got mode {im.mode!r}", field="depth")
        arr = np.asarray(im).astype(np.float32)
    arr[arr <= 0] = np.nan
    return arr


def write_label_png(path: str | os.PathLike[str], labels: np.ndarray) -> None:
    """Write (H, W) int labels < 65536 as a 16-bit PNG."""
    from PIL import Image

    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() > 65535):
        raise ValueError("labels must be in 0..65535 for a 16-bit PNG")
    Image.fromarray(labels.astype(np.uint16)).save(path)


def write_depth_png(path: str | os.PathLike[str], depth_mm: np.ndarray) -> None:
    from PIL import Image

    d = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64), nan=0.0)
    Image.fromarray(np.clip(np.rint(d), 0, 65535).astype(np.uint16)).save(path)
