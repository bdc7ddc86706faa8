import numpy as np
import pytest

from service.adapters.errors import ScanFormatError
from service.adapters.ply import check_body_size, read_header, read_vertices, write_ply
from tests.adapters._files import grid_cloud, shared_or_skip


@pytest.mark.parametrize(
    "binary,big", [(True, False), (True, True), (False, False)], ids=["le", "be", "ascii"]
)
def test_roundtrip_every_flavour(tmp_path, binary, big):
    xyz, rgb = grid_cloud()
    lab = np.arange(len(xyz), dtype=np.int32)
    p = write_ply(tmp_path / "c.ply", xyz, rgb, binary=binary, big_endian=big, comments=("width 8", "height 5"),
                  extra_props={"label": lab})  # fmt: skip
    h = read_header(p)
    assert h.fmt == ("ascii" if not binary else "binary_big_endian" if big else "binary_little_endian")
    assert h.int_comment("width") == 8 and h.int_comment("height") == 5 and h.n_vertices == 40
    v = read_vertices(p)
    assert v.xyz.dtype == np.float32 and v.xyz.shape == (40, 3)
    assert np.array_equal(np.isnan(v.xyz), np.isnan(xyz))
    assert np.allclose(v.xyz[~np.isnan(xyz)], xyz[~np.isnan(xyz)], atol=1e-4)
    assert np.array_equal(v.rgb, rgb) and np.array_equal(v.props["label"], lab)


def test_double_coordinates_and_obj_info(tmp_path):
    p = tmp_path / "d.ply"
    rec = np.zeros(3, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4")])
    rec["x"], rec["y"], rec["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    hdr = ("ply\nformat binary_little_endian 1.0\nobj_info width 3\nobj_info height 1\nelement vertex 3\n"
           "property double x\nproperty double y\nproperty double z\nproperty float intensity\nend_header\n")  # fmt: skip
    p.write_bytes(hdr.encode() + rec.tobytes())
    v = read_vertices(p)
    assert np.allclose(v.xyz[:, 2], [7, 8, 9]) and v.rgb is None and "intensity" in v.props
    assert v.header.int_comment("width") == 3


def test_truncated_binary_names_counts(tmp_path):
    xyz = np.zeros((1000, 3), np.float32) + 1
    p = write_ply(tmp_path / "t.ply", xyz)
    data = p.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(data[: len(data) - 12 * 600])
    with pytest.raises(ScanFormatError) as ei:
        read_vertices(cut)
    assert ei.value.field == "cloud"
    assert "declares 1000 vertices but file has bytes for 400" in str(ei.value)


@pytest.mark.parametrize(
    "content,msg",
    [
        (b"PK\x03\x04 zip file", "not a PLY"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n", "end_header"),
        (b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nend_header\n", "unsupported format"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n1\n", "bad property"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            "lacks",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 2 3\n4 5 6\n",
            "only 2 lines",
        ),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n", "no format"),
    ],
    ids=["magic", "no_end", "format", "property", "no_xyz", "ascii_short", "no_format"],
)
def test_malformed_headers(tmp_path, content, msg):
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(ScanFormatError) as ei:
        check_body_size(p, read_header(p))
    assert ei.value.field == "cloud" and msg in str(ei.value) and str(ei.value).startswith("cloud:")


def test_real_tomatopgt_ply_reads():
    p = shared_or_skip("tomatopgt", "BFS_R_05082025.ply")
    v = read_vertices(p)
    assert v.xyz.shape == (28961, 3) and v.rgb is not None and "class" in v.props
    assert 0.01 < float(np.ptp(v.xyz[:, 0])) < 0.1  # metres


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_zero_vertices_with_colours_reads_empty(tmp_path, fmt):
    """Regression (bench/fuzz.py): a record view over the empty buffer of 0 coloured vertices raised
    ValueError (np.ndarray with an offset into a 0-byte buffer)."""
    head = (f"ply\nformat {fmt} 1.0\nelement vertex 0\n" + "".join(f"property float {k}\n" for k in "xyz")
            + "".join(f"property uchar {k}\n" for k in ("red", "green", "blue")) + "end_header\n")  # fmt: skip
    p = tmp_path / "empty.ply"
    p.write_bytes(head.encode())
    v = read_vertices(p)
    assert v.xyz.shape == (0, 3) and v.xyz.dtype == np.float32
    assert v.rgb is not None and v.rgb.shape == (0, 3) and v.rgb.dtype == np.uint8
    p2 = write_ply(tmp_path / "w.ply", np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    assert read_vertices(p2).rgb.shape == (0, 3)
