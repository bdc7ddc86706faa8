"""Image, mask and depth PNG readers (Pillow).

* ``read_image(path) -> (H, W, 3) uint8`` RGB from PNG or JPEG (grey/palette/RGBA converted).
* ``read_label_png(path) -> (H, W) int32``: instance labels, 0 = background. 16-bit (``I;16``/``I``),
  8-bit grey or palette PNGs give the pixel values directly; an RGB(A) PNG is treated as colour-coded
  instances (black = background, each other colour a label 1..K in order of first appearance in
  row-major order).
* ``read_depth_png(path) -> (H, W) float32`` depth in mm from a 16-bit PNG, NaN where 0.
* ``image_size(path) -> (w, h)``, ``label_image_size(path)``, ``depth_image_size(path)``: upload-time checks
  that read the header (size, mode) and check the data is complete (``check_png_data``: chunk CRCs and a
  streamed inflate, O(1 MB) memory) without decoding the image.
Errors raise ``ScanFormatError`` naming the field ("image", "masks" or "depth").
"""

from __future__ import annotations

import os
import struct
import warnings
import zlib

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
    except (OSError, ValueError, SyntaxError, EOFError, struct.error) as exc:  # Pillow's decoder errors
        # (SyntaxError: "broken PNG file" when a chunk header after the IDATs is garbage)
        raise ScanFormatError(f"{field}: image data is truncated or corrupt ({exc})", field=field) from exc
    return im


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_BLOCK = 1 << 20  # bytes read / decompressed per step when checking a PNG without decoding it
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # IHDR colour type -> samples per pixel
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
# label image modes read_label_png takes: pixel values as labels, or colour-coded instances
LABEL_VALUE_MODES = ("I;16", "I;16B", "I;16L", "I", "L", "P", "1")
LABEL_COLOUR_MODES = ("RGB", "RGBA", "LA")
DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")


def _png_pixel_bytes(width: int, height: int, bit_depth: int, colour_type: int, interlace: int) -> int:
    """Bytes of filtered scanlines (one filter byte per row) the IDAT stream must inflate to."""
    bits = bit_depth * _PNG_CHANNELS[colour_type]

    def rows(w: int, h: int) -> int:
        return h * (1 + (w * bits + 7) // 8) if w > 0 and h > 0 else 0

    if not interlace:
        return rows(width, height)
    return sum(rows((width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy) for x0, y0, dx, dy in _ADAM7)


def check_png_data(path: str | os.PathLike[str], *, field: str) -> None:
    """Integrity of a PNG without decoding its pixels, in O(1 MB) of memory whatever the file size.

    Walks the chunks up to IEND checking each one is complete and its CRC matches (what Pillow's
    ``verify()`` does), and inflates the IDAT stream in 1 MB pieces, discarding the output, to check it
    is valid zlib that yields at least the scanline bytes the IHDR promises. Catches truncated and
    corrupted uploads; raises ScanFormatError(field=field).
    """

    def bad(problem: str) -> ScanFormatError:
        return ScanFormatError(f"{field}: PNG data is truncated or corrupt ({problem})", field=field)

    with open(path, "rb") as fh:
        if fh.read(8) != _PNG_SIGNATURE:
            raise bad("no PNG signature")
        expected: int | None = None
        inflate = zlib.decompressobj()
        produced = 0
        while True:
            head = fh.read(8)
            if len(head) < 8:
                raise bad("the file ends before the IEND chunk")
            length, tag = struct.unpack(">I4s", head)
            if length > 0x7FFFFFFF:
                raise bad(f"chunk length {length} is out of range")
            crc = zlib.crc32(tag)
            left = length
            first = b""
            while left:
                block = fh.read(min(left, _BLOCK))
                if not block:
                    raise bad(f"the file ends inside a {tag!r} chunk")
                left -= len(block)
                crc = zlib.crc32(block, crc)
                if tag == b"IHDR" and not first:
                    first = block
                if tag == b"IDAT" and expected is not None and produced < expected:
                    try:
                        out = inflate.decompress(block, _BLOCK)
                        produced += len(out)
                        while inflate.unconsumed_tail and produced < expected:
                            produced += len(inflate.decompress(inflate.unconsumed_tail, _BLOCK))
                    except zlib.error as exc:
                        raise bad(f"compressed pixel data: {exc}") from exc
            tail = fh.read(4)
            if len(tail) < 4:
                raise bad(f"the file ends inside a {tag!r} chunk")
            if struct.unpack(">I", tail)[0] != crc & 0xFFFFFFFF:
                raise bad(f"CRC mismatch in a {tag!r} chunk")
            if tag == b"IHDR":
                if len(first) < 13:
                    raise bad("IHDR chunk is too short")
                w, h, depth, ctype, _comp, _filt, interlace = struct.unpack(">IIBBBBB", first[:13])
                if ctype not in _PNG_CHANNELS:
                    raise bad(f"unknown colour type {ctype}")
                expected = _png_pixel_bytes(w, h, depth, ctype, interlace)
            elif tag == b"IEND":
                break
        if expected is None:
            raise bad("no IHDR chunk")
        if produced < expected:
            raise bad(f"pixel data inflates to {produced} of the {expected} bytes the header declares")


def _check_data(im, path: str | os.PathLike[str], field: str) -> None:  # type: ignore[no-untyped-def]
    """Catch truncated / corrupt image data without holding the decoded image: PNG by its chunks
    (``check_png_data``), JPEG by a 1/8-scale decode (libjpeg's DCT scaling, 1/64 of the pixels); other
    formats (never uploaded, see usecases.ingest_scan.sniff) are decoded in full."""
    fmt = im.format
    if fmt == "PNG":
        check_png_data(path, field=field)
        return
    if fmt == "JPEG":
        im.draft(None, (max(1, im.width // 8), max(1, im.height // 8)))
    _load(im, field)


def image_size(path: str | os.PathLike[str], *, field: str = "image") -> tuple[int, int]:
    """(width, height) from the header, after a check that the data is complete and uncorrupted which
    does not decode the full image (see ``_check_data``). Raises ScanFormatError(field=field)."""
    with _open(path, field) as im:
        size = int(im.width), int(im.height)
        _check_data(im, path, field)
        return size


def label_image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) of a label image that ``read_label_png`` would accept, without decoding a PNG:
    header (size, mode), then the data check of ``image_size``. Raises ScanFormatError(field="masks").

    A PNG's mode fixes what read_label_png does with it (PNG samples are unsigned integers, so the
    negative/fractional value check cannot fail); any other format is read in full with read_label_png.
    """
    with _open(path, "masks") as im:
        size, fmt, mode = (int(im.width), int(im.height)), im.format, im.mode
        if fmt == "PNG":
            if mode not in LABEL_VALUE_MODES + LABEL_COLOUR_MODES:
                raise ScanFormatError(f"masks: unsupported label image mode {mode!r}", field="masks")
            check_png_data(path, field="masks")
            return size
    labels = read_label_png(path)
    return int(labels.shape[1]), int(labels.shape[0])


def depth_image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) of a depth image that ``read_depth_png`` would accept (16-bit), without decoding a
    PNG. Raises ScanFormatError(field="depth")."""
    with _open(path, "depth") as im:
        size, fmt, mode = (int(im.width), int(im.height)), im.format, im.mode
        if fmt == "PNG":
            if mode not in DEPTH_MODES:
                raise ScanFormatError(f"depth: expected a 16-bit PNG (mm), got mode {mode!r}", field="depth")
            check_png_data(path, field="depth")
            return size
    depth = read_depth_png(path)
    return int(depth.shape[1]), int(depth.shape[0])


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
        if mode in LABEL_VALUE_MODES:
            arr = np.asarray(im)
            if arr.dtype.kind == "f" or (arr.dtype.kind == "i" and arr.size and int(arr.min()) < 0):
                raise ScanFormatError("masks: label image has negative or fractional values", field="masks")
            return arr.astype(np.int32)
        if mode in LABEL_COLOUR_MODES:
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
        if im.mode not in DEPTH_MODES:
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
