import numpy as np
import pytest
from PIL import Image

from service.adapters.errors import ScanFormatError
from service.adapters.images import (
    check_png_data,
    depth_image_size,
    image_size,
    label_image_size,
    read_depth_png,
    read_image,
    read_label_png,
    write_depth_png,
    write_label_png,
)  # fmt: skip


def test_png_jpeg_and_grey_images(tmp_path):
    rgb = (np.random.default_rng(0).random((6, 9, 3)) * 255).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    yy, xx = np.mgrid[0:6, 0:9]
    smooth = np.stack([xx * 20, yy * 30, np.full_like(xx, 90)], -1).astype(np.uint8)
    Image.fromarray(smooth).save(tmp_path / "a.jpg", quality=95)
    Image.fromarray(rgb[..., 0]).save(tmp_path / "g.png")
    assert np.array_equal(read_image(tmp_path / "a.png"), rgb)
    j = read_image(tmp_path / "a.jpg")
    assert j.shape == (6, 9, 3) and np.abs(j.astype(int) - smooth).mean() < 10
    assert read_image(tmp_path / "g.png").shape == (6, 9, 3)
    assert image_size(tmp_path / "a.jpg") == (9, 6)


def test_label_encodings(tmp_path):
    lab = np.zeros((5, 6), np.int32)
    lab[1:3, 1:3] = 1000
    lab[3:, 4:] = 2
    write_label_png(tmp_path / "m16.png", lab)
    assert np.array_equal(read_label_png(tmp_path / "m16.png"), lab)
    Image.fromarray((lab > 0).astype(np.uint8) * 3).save(tmp_path / "m8.png")
    assert set(np.unique(read_label_png(tmp_path / "m8.png"))) == {0, 3}
    col = np.zeros((5, 6, 3), np.uint8)
    col[0, 5] = (255, 0, 0)
    col[4, 0] = (0, 255, 0)
    Image.fromarray(col).save(tmp_path / "rgb.png")
    got = read_label_png(tmp_path / "rgb.png")
    assert got[0, 5] == 1 and got[4, 0] == 2 and (got == 0).sum() == 28


def test_depth_png(tmp_path):
    d = np.full((4, 5), 512.0)
    d[0, 0] = 0
    write_depth_png(tmp_path / "d.png", d)
    got = read_depth_png(tmp_path / "d.png")
    assert np.isnan(got[0, 0]) and got[1, 1] == 512.0
    Image.fromarray(np.zeros((4, 5), np.uint8)).save(tmp_path / "d8.png")
    with pytest.raises(ScanFormatError) as ei:
        read_depth_png(tmp_path / "d8.png")
    assert ei.value.field == "depth"


def test_truncated_and_garbage_images(tmp_path):
    rgb = (np.random.default_rng(1).random((64, 64, 3)) * 255).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    for name, field in (("cut.png", "image"), ("junk.png", "image")):
        with pytest.raises(ScanFormatError) as ei:
            image_size(tmp_path / name)
        assert ei.value.field == field
    with pytest.raises(ScanFormatError) as ei:
        read_label_png(tmp_path / "junk.png")
    assert ei.value.field == "masks"


# --- upload checks without decoding: header + integrity (chunk CRCs, streamed inflate) --------------------


def _chunk(tag: bytes, data: bytes) -> bytes:
    import struct
    import zlib

    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def _png(
    w: int, h: int, raw: bytes, *, depth: int = 8, ctype: int = 0, compressed: bytes | None = None
) -> bytes:
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    idat = zlib.compress(raw) if compressed is None else compressed
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def test_cheap_checks_reject_truncated_and_corrupt_pngs(tmp_path):
    rgb = (np.random.default_rng(1).random((64, 64, 3)) * 255).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    data = (tmp_path / "a.png").read_bytes()
    good_raw = b"".join(b"\x00" + bytes(range(5)) for _ in range(4))  # 4 rows of 5 grey pixels, filter 0
    cases = {
        "cut in half": (data[: len(data) // 2], "ends inside"),
        "cut before IEND": (data[:-12], "ends before the IEND chunk"),
        "bit flip in the pixel data": (data[:60] + bytes([data[60] ^ 4]) + data[61:], "truncated or corrupt"),
        "bit flip in the IEND chunk": (data[:-6] + bytes([data[-6] ^ 1]) + data[-5:], "CRC mismatch"),
        "garbage zlib with a right CRC": (
            _png(5, 4, b"", compressed=b"\x78\x9c\xff\xff\xff\xff"),
            "compressed",
        ),
        "too few rows with a right CRC": (_png(5, 4, good_raw[:12]), "inflates to 12 of the 24 bytes"),
    }
    for name, (content, words) in cases.items():
        p = tmp_path / "bad.png"
        p.write_bytes(content)
        for fn, field in ((image_size, "image"), (label_image_size, "masks"), (check_png_data, "image")):
            with pytest.raises(ScanFormatError) as ei:
                fn(p, field=field) if fn is not label_image_size else fn(p)
            assert ei.value.field == field and words in str(ei.value), (name, str(ei.value))
    (tmp_path / "ok.png").write_bytes(_png(5, 4, good_raw))
    assert image_size(tmp_path / "ok.png") == label_image_size(tmp_path / "ok.png") == (5, 4)
    assert read_label_png(tmp_path / "ok.png")[3, 4] == 4


def test_read_image_rejects_a_broken_chunk_after_the_pixels(tmp_path):
    """Regression: garbage where the chunk after IDAT should start made Pillow raise SyntaxError."""
    import struct
    import zlib

    rows = np.random.default_rng(2).integers(0, 256, size=(40, 51), dtype=np.uint8)
    rows[:, 0] = 0  # filter byte
    z = zlib.compress(rows.tobytes())
    ihdr = _chunk(b"IHDR", struct.pack(">IIBBBBB", 50, 40, 8, 0, 0, 0, 0))
    content = b"\x89PNG\r\n\x1a\n" + ihdr + _chunk(b"IDAT", z[: len(z) // 2]) + b"\x00\x00\x00\x00-\xe8\xa7:"
    (tmp_path / "b.png").write_bytes(content)
    for fn, field in ((read_image, "image"), (read_label_png, "masks"), (image_size, "image")):
        with pytest.raises(ScanFormatError) as ei:
            fn(tmp_path / "b.png")
        assert ei.value.field == field


@pytest.mark.parametrize("mode", ["1", "L", "P", "I;16", "RGB", "RGBA", "LA"])
def test_label_image_size_accepts_what_read_label_png_reads(tmp_path, mode):
    rng = np.random.default_rng(0)
    if mode == "I;16":
        im = Image.fromarray(rng.integers(0, 3000, size=(7, 9), dtype=np.uint16))
    else:
        im = Image.fromarray(rng.integers(0, 4, size=(7, 9, 3), dtype=np.uint8) * 60).convert(mode)
    im.save(tmp_path / "m.png")
    assert Image.open(tmp_path / "m.png").mode == mode
    assert label_image_size(tmp_path / "m.png") == (9, 7)
    assert read_label_png(tmp_path / "m.png").shape == (7, 9)


def test_depth_image_size_is_16_bit_only(tmp_path):
    write_depth_png(tmp_path / "d.png", np.full((4, 5), 300.0))
    assert depth_image_size(tmp_path / "d.png") == (5, 4)
    Image.fromarray(np.zeros((4, 5), np.uint8)).save(tmp_path / "d8.png")
    for fn in (depth_image_size, read_depth_png):
        with pytest.raises(ScanFormatError, match="expected a 16-bit PNG"):
            fn(tmp_path / "d8.png")


def test_jpeg_check_decodes_at_an_eighth_and_catches_truncation(tmp_path):
    yy, xx = np.mgrid[0:240, 0:320]
    Image.fromarray(np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.uint8)).save(
        tmp_path / "a.jpg"
    )
    assert image_size(tmp_path / "a.jpg") == (320, 240)
    data = (tmp_path / "a.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanFormatError, match="truncated"):
        image_size(tmp_path / "cut.jpg")


def test_label_check_does_not_allocate_the_decoded_image(tmp_path):
    """validate-time check of a 2000x1500 16-bit mask (6 MB of pixels, 12 MB as int32): Python-traced
    peak stays at the 1 MB inflate pieces, where read_label_png holds the whole image."""
    import tracemalloc

    lab = np.zeros((1500, 2000), np.uint16)
    lab[200:900, 300:1200] = 7
    lab[1000:1400, 100:1900] = 300
    write_label_png(tmp_path / "m.png", lab)
    tracemalloc.start()
    try:
        assert label_image_size(tmp_path / "m.png") == (2000, 1500)
        cheap = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        read_label_png(tmp_path / "m.png")
        full = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert cheap < 4e6 and full > 12e6, (cheap, full)
