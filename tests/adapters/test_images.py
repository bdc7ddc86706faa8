import numpy as np
import pytest
from PIL import Image

from service.adapters.errors import ScanFormatError
from service.adapters.images import (
    image_size,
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
