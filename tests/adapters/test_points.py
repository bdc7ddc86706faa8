"""Readers for unorganized point files (service.adapters.points): PLY, PCD (ascii / binary /
binary_compressed, ours and Open3D's), text tables; label rules, units, malformed inputs, real data."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from service.adapters.errors import ScanFormatError
from service.adapters.ply import write_ply
from service.adapters.points import (
    LabelRule,
    lzf_decompress,
    parse_columns,
    parse_label_from,
    read_points,
    sniff_points,
    validate_points,
)
from tests.adapters._files import shared_or_skip

# ------------------------------------------------------------------------------------ helpers


def lzf_compress(data: bytes) -> bytes:
    """Greedy LZF compressor (3-byte hash, offsets <= 8192, lengths <= 264): small inputs only."""
    out = bytearray()
    lit = bytearray()
    table: dict[bytes, int] = {}
    i, n = 0, len(data)

    def flush() -> None:
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < n:
        if i + 2 < n:
            key = data[i : i + 3]
            ref = table.get(key)
            table[key] = i
            if ref is not None and i - ref <= 8192:
                ln, most = 0, min(264, n - i)
                while ln < most and data[ref + ln] == data[i + ln]:
                    ln += 1  # may overlap itself (runs): compares input bytes, as the decoder copies
                if ln >= 3:
                    flush()
                    off, code = i - ref - 1, ln - 2
                    if code < 7:
                        out.append((code << 5) | (off >> 8))
                    else:
                        out += bytes([(7 << 5) | (off >> 8), code - 7])
                    out.append(off & 255)
                    i += ln
                    continue
        lit.append(data[i])
        i += 1
    flush()
    return bytes(out)


_PCD_TYPE = {"f": "F", "i": "I", "u": "U"}


def write_pcd(path: Path, fields: list[tuple[str, np.ndarray]], data: str = "binary", *, height: int = 1,
              version: bool = True, count_line: bool = True) -> Path:  # fmt: skip
    """A PCD file as PCL writes it; a field array is (N,) or (N, COUNT); "_" fields are padding."""
    n = fields[0][1].shape[0]
    arrs = [(k, np.asarray(a)) for k, a in fields]
    lines = ["# .PCD v0.7 - Point Cloud Data file format"] + (["VERSION 0.7"] if version else [])
    lines.append("FIELDS " + " ".join(k for k, _ in arrs))
    lines.append("SIZE " + " ".join(str(a.dtype.itemsize) for _, a in arrs))
    lines.append("TYPE " + " ".join(_PCD_TYPE[a.dtype.kind] for _, a in arrs))
    if count_line:
        lines.append("COUNT " + " ".join(str(1 if a.ndim == 1 else a.shape[1]) for _, a in arrs))
    lines += [f"WIDTH {n // height}", f"HEIGHT {height}", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}",
              f"DATA {data}"]  # fmt: skip
    head = ("\n".join(lines) + "\n").encode()
    if data == "ascii":
        rows = []
        for i in range(n):
            vals = []
            for _, a in arrs:
                for v in np.atleast_1d(a[i]):
                    prec = 17 if a.dtype.itemsize == 8 else 9
                    vals.append(f"{v:.{prec}g}" if a.dtype.kind == "f" else str(int(v)))
            rows.append(" ".join(vals))
        body = ("\n".join(rows) + "\n").encode()
    elif data == "binary":
        dt = np.dtype([(f"f{j}", a.dtype.newbyteorder("<"), a.shape[1:]) for j, (_, a) in enumerate(arrs)])
        rec = np.empty(n, dtype=dt)
        for j, (_, a) in enumerate(arrs):
            rec[f"f{j}"] = a
        body = rec.tobytes()
    else:
        raw = b"".join(np.ascontiguousarray(a).tobytes() for k, a in arrs if k != "_")
        comp = lzf_compress(raw)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    path.write_bytes(head + body)
    return path


def packed_rgb(rgb: np.ndarray, as_float: bool = True) -> np.ndarray:
    u = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2].astype(np.uint32)
    return u.view(np.float32) if as_float else u


def cloud(n: int = 50, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xyz (n, 3) float32 in mm (a 200 mm wide box), rgb (n, 3) uint8, labels (n,) uint32 in 0..4."""
    rng = np.random.default_rng(seed)
    xyz = (rng.random((n, 3)) * 200 + [10, -50, 400]).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    lab = rng.integers(0, 5, n).astype(np.uint32)
    return xyz, rgb, lab


def bad(field: str, *snippets: str):
    """Context manager: ScanFormatError with this field whose message holds every snippet."""

    class _Ctx:
        def __enter__(self):
            self.cm = pytest.raises(ScanFormatError)
            self.info = self.cm.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.cm.__exit__(*exc)
            err = self.info.value
            assert err.field == field, (err.field, str(err))
            assert str(err).startswith(f"{field}:"), str(err)
            for s in snippets:
                assert s in str(err), (s, str(err))
            return handled

    return _Ctx()


TOMATO = ("tomatopgt", "BFS_05082025_annotated_ext.txt")
TOMATO2 = ("tomatopgt", "BFS_05152025_annotated_ext.txt")
TOMATO_COLS = "x,y,z,r,g,b,class,instance,pr,pg,pb"

# ----------------------------------------------------------------------------------------- LZF


def test_lzf_hand_made_streams():
    # literal "abc", then a 3-byte back-reference 3 bytes back
    assert bytes(lzf_decompress(b"\x02abc\x20\x02", 6)) == b"abcabc"
    # literal "a", then a run: length code 7 + 0 extra -> 9 bytes, offset 1 (overlapping copy)
    assert bytes(lzf_decompress(b"\x00a\xe0\x00\x00", 10)) == b"a" * 10
    # literal "xy", then 7+5+2 = 14 bytes at offset 2: the pattern repeats
    assert bytes(lzf_decompress(b"\x01xy\xe0\x05\x01", 16)) == b"xy" * 8


@pytest.mark.parametrize("kind", ["random", "runs", "floats", "mixed"])
def test_lzf_roundtrip(kind):
    rng = np.random.default_rng(3)
    if kind == "random":
        raw = rng.integers(0, 256, 5000).astype(np.uint8).tobytes()
    elif kind == "runs":
        raw = b"".join(
            bytes([v]) * int(k) for v, k in zip(rng.integers(0, 4, 60), rng.integers(1, 700, 60), strict=True)
        )
    elif kind == "floats":
        raw = np.round(np.cumsum(rng.normal(0, 0.01, 3000)), 2).astype(np.float32).tobytes()
    else:
        raw = (np.repeat(np.arange(40, dtype=np.int32), 50).tobytes() + rng.bytes(3000) + b"\x00" * 9000
               + b"abcd" * 500)  # fmt: skip
    comp = lzf_compress(raw)
    if kind != "random":
        assert len(comp) < len(raw)  # the compressor really made back-references
    assert bytes(lzf_decompress(comp, len(raw))) == raw


@pytest.mark.parametrize(
    "stream,size,msg",
    [
        (b"\x05ab", 6, "ends inside"),  # literal of 6 with 2 bytes
        (b"\x00a\x20\x05", 4, "before the start"),  # reference 6 back after 1 byte
        (b"\x02abc", 5, "decodes to 3 bytes, not 5"),
        (b"\x02abc\x20\x02", 4, "more than 4"),
        (b"\x02abc\x20", 6, "ends inside"),
    ],
)
def test_lzf_corrupt(stream, size, msg):
    with pytest.raises(ValueError, match=msg):
        lzf_decompress(stream, size)


# ---------------------------------------------------------------------------------------- sniff


def test_sniff(tmp_path):
    xyz, rgb, lab = cloud()
    assert sniff_points(write_ply(tmp_path / "a.bin", xyz, rgb)) == "ply"  # the name does not matter
    assert (
        sniff_points(write_pcd(tmp_path / "a.pcd", [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]))
        == "pcd"
    )
    p = tmp_path / "v6.dat"
    p.write_bytes(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n")
    assert sniff_points(p) == "pcd"
    p = tmp_path / "t.ply"  # a text table named .ply is text
    p.write_text("# exported\nx y z\n1 2 3\n")
    assert sniff_points(p) == "text"


@pytest.mark.parametrize(
    "content,msg",
    [
        (b"", "is empty"),
        (b"\n \n", "only whitespace"),
        (b"\x89PNG\r\n\x1a\n" + bytes(100), "PNG image"),
        (b"LASF" + bytes(300), "LAS/LAZ"),
        (bytes(range(256)) * 4, "not a point file"),
        (b'{"points": [1, 2, 3]}\n', "not a point file"),
        (b"hello world\nthis is prose\n", "not a point file"),
    ],
    ids=["empty", "blank", "png", "las", "junk", "json", "prose"],
)
def test_sniff_rejects(tmp_path, content, msg):
    p = tmp_path / "upload.xyz"
    p.write_bytes(content)
    with bad("cloud", msg, "upload.xyz") as ei:
        sniff_points(p)
    assert str(tmp_path) not in str(ei.value)
    with bad("cloud", msg):
        read_points(p)


# ------------------------------------------------------------------------------------------ PCD


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_our_writer(tmp_path, data):
    xyz, rgb, lab = cloud()
    p = write_pcd(tmp_path / "c.pcd", [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2]),
                                       ("rgb", packed_rgb(rgb)), ("label", lab)], data)  # fmt: skip
    t = read_points(p)
    assert t.fmt == f"pcd-{data}" and t.n_rows == 50 and t.units == "mm" and t.units_detected
    assert t.xyz.dtype == np.float64 and t.xyz.shape == (50, 3)
    np.testing.assert_allclose(t.xyz, xyz, rtol=1e-7)
    assert np.array_equal(t.rgb, rgb)
    assert t.labels.dtype == np.int64 and np.array_equal(t.labels, lab) and t.label_source == "field 'label'"
    info = validate_points(p)
    assert (info.n_points, info.fmt, info.has_color, info.has_labels, info.label_name) == (50, f"pcd-{data}", True,
                                                                                         True, "label")  # fmt: skip
    assert info.n_labels == (len(set(lab.tolist()) - {0}) if data == "ascii" else None)
    assert info.organized_size is None


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_padding_count_uint_rgb_doubles_v06(tmp_path, data):
    """Padding "_" fields, a COUNT 3 field, uint32 rgba, double coordinates, no VERSION/COUNT lines."""
    xyz, rgb, lab = cloud(30, seed=1)
    xyz64 = xyz.astype(np.float64) + 1e-3
    rgba = packed_rgb(rgb, as_float=False) | np.uint32(0xFF000000)
    hist = np.arange(90, dtype=np.float32).reshape(30, 3)
    fields = [("x", xyz64[:, 0]), ("y", xyz64[:, 1]), ("z", xyz64[:, 2]), ("_", np.zeros((30, 4), np.uint8)),
              ("normal", hist), ("rgba", rgba), ("instance", lab.astype(np.int16))]  # fmt: skip
    p = write_pcd(tmp_path / "v.pcd", fields, data, version=False)
    t = read_points(p, units="mm")
    np.testing.assert_array_equal(t.xyz, xyz64)
    assert np.array_equal(t.rgb, rgb) and np.array_equal(t.labels, lab) and not t.units_detected
    fields = [f for f in fields if f[0] not in ("_", "normal")]
    p2 = write_pcd(tmp_path / "nocount.pcd", fields, data, count_line=False)
    assert np.array_equal(read_points(p2).labels, lab)


def test_pcd_organized_size_and_nan_points(tmp_path):
    xyz, rgb, lab = cloud(12)
    xyz[[2, 7]] = np.nan  # PCL marks missing pixels of an organized cloud with NaN
    p = write_pcd(tmp_path / "o.pcd", [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2]), ("label", lab)],
                  "binary", height=3)  # fmt: skip
    assert validate_points(p).organized_size == (4, 3)
    t = read_points(p)
    keep = np.ones(12, bool)
    keep[[2, 7]] = False
    assert t.n_rows == 12 and t.xyz.shape == (10, 3)
    np.testing.assert_allclose(t.xyz, xyz[keep])
    assert np.array_equal(t.labels, lab[keep])


@pytest.mark.parametrize("ascii_,compressed", [(True, False), (False, False), (False, True)],
                         ids=["ascii", "binary", "compressed"])  # fmt: skip
def test_open3d_written_pcd(tmp_path, ascii_, compressed):
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(7)
    n = 2000
    xyz = (rng.random((n, 3)) * 0.3).astype(np.float32)  # metres, as most Open3D users store them
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    lab = rng.integers(0, 9, n).astype(np.int32)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(xyz)
    pc.point.colors = o3d.core.Tensor(rgb.astype(np.float32) / 255)
    pc.point.label = o3d.core.Tensor(lab.reshape(-1, 1))
    p = str(tmp_path / "o3d.pcd")
    assert o3d.t.io.write_point_cloud(p, pc, write_ascii=ascii_, compressed=compressed)
    t = read_points(p)
    kind = "ascii" if ascii_ else "binary_compressed" if compressed else "binary"
    assert t.fmt == f"pcd-{kind}" and t.units == "m" and t.units_detected
    np.testing.assert_allclose(t.xyz, xyz.astype(np.float64) * 1000, rtol=1e-6, atol=1e-6)
    assert np.array_equal(t.rgb, rgb)
    assert np.array_equal(t.labels, lab) and t.label_source == "field 'label'"
    # the legacy writer: normals + colours, packed rgb as uint32
    leg = o3d.geometry.PointCloud()
    leg.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    leg.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    leg.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (n, 1)))
    p2 = str(tmp_path / "legacy.pcd")
    assert o3d.io.write_point_cloud(p2, leg, write_ascii=ascii_, compressed=compressed)
    t2 = read_points(p2, units="m")
    np.testing.assert_allclose(t2.xyz, xyz.astype(np.float64) * 1000, rtol=1e-6, atol=1e-6)
    assert np.array_equal(t2.rgb, rgb) and t2.labels is None and t2.label_source is None


HDR = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"


@pytest.mark.parametrize(
    "content,msg",
    [
        (HDR.replace("FIELDS x y z\n", "") + "DATA ascii\n1 2 3\n4 5 6\n", "no FIELDS line"),
        (HDR.replace("POINTS 2\n", "") + "DATA ascii\n1 2 3\n4 5 6\n", "no POINTS line"),
        (HDR + "1 2 3\n4 5 6\n", "no DATA line"),
        (
            HDR.replace("SIZE 4 4 4", "SIZE 4 4") + "DATA ascii\n1 2 3\n",
            "FIELDS has 3 entries but SIZE has 2",
        ),
        (HDR.replace("TYPE F F F", "TYPE F F F F") + "DATA ascii\n1 2 3\n", "but TYPE has 4"),
        (HDR.replace("COUNT 1 1 1", "COUNT 1 1") + "DATA ascii\n1 2 3\n", "but COUNT has 2"),
        (HDR + "DATA binary_lzf\n", "unsupported PCD DATA kind 'binary_lzf'"),
        (HDR.replace("TYPE F F F", "TYPE F F Q") + "DATA ascii\n1 2 3\n", "TYPE Q"),
        (HDR.replace("SIZE 4 4 4", "SIZE 4 4 3") + "DATA ascii\n1 2 3\n", "SIZE 3"),
        (
            HDR.replace("WIDTH 2", "WIDTH 3") + "DATA ascii\n1 2 3\n4 5 6\n",
            "WIDTH x HEIGHT = 3 x 1 but POINTS is 2",
        ),
        (HDR.replace("FIELDS x y z", "FIELDS x y w") + "DATA ascii\n1 2 3\n4 5 6\n", "lack z"),
        (HDR.replace("POINTS 2", "POINTS two") + "DATA ascii\n1 2 3\n", "integers"),
        (HDR + "DATA ascii\n1 2 3\n", "declares 2 points but the ascii body has 1 rows"),
        (HDR + "DATA ascii\n1 2 3\n4 5\n", "ascii body cannot be parsed"),
        (HDR + "DATA ascii\n1 2 3 9\n4 5 6 9\n", "rows have 4 values but FIELDS/COUNT declare 3"),
        (HDR + "DATA ascii\n1 2 3\n4 five 6\n", "ascii body cannot be parsed"),
        (HDR + "WEIRD 1\nDATA ascii\n1 2 3\n4 5 6\n", "unknown keyword 'WEIRD'"),
        (
            HDR.replace("POINTS 2", "POINTS 0").replace("WIDTH 2", "WIDTH 0") + "DATA ascii\n",
            "holds 0 points",
        ),
        (HDR + "DATA ascii\nnan nan nan\nnan 1 2\n", "none with finite coordinates"),
    ],
)
def test_pcd_malformed(tmp_path, content, msg):
    p = tmp_path / "bad.pcd"
    p.write_text(content)
    with bad("cloud", msg, "bad.pcd") as ei:
        read_points(p)
    assert str(tmp_path) not in str(ei.value)


@pytest.mark.parametrize("data", ["binary", "binary_compressed"])
def test_pcd_truncated_binary(tmp_path, data):
    xyz, rgb, lab = cloud(400)
    p = write_pcd(
        tmp_path / "t.pcd", [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2]), ("label", lab)], data
    )
    full = p.read_bytes()
    cut = tmp_path / "cut.pcd"
    cut.write_bytes(full[: len(full) - 1000])
    msg = "declares 400 points (6400 bytes) but the body has 5400 bytes" if data == "binary" else "truncated"
    for fn in (read_points, validate_points):
        with bad("cloud", msg, "cut.pcd"):
            fn(cut)


def test_pcd_compressed_corrupt(tmp_path):
    xyz, rgb, lab = cloud(100)
    p = write_pcd(
        tmp_path / "c.pcd", [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])], "binary_compressed"
    )
    data = bytearray(p.read_bytes())
    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    wrong = bytearray(data)
    wrong[at + 4 : at + 8] = struct.pack("<I", 1100)  # raw size that 100 points x 12 bytes cannot have
    (tmp_path / "w.pcd").write_bytes(wrong)
    with bad("cloud", "says 1100 raw bytes but 100 points of the declared fields need 1200"):
        validate_points(tmp_path / "w.pcd")
    junk = bytearray(data)
    junk[at + 8 :] = b"\x1f" * (len(junk) - at - 8)  # literal runs that run past the end
    (tmp_path / "j.pcd").write_bytes(junk)
    with bad("cloud", "compressed body is corrupt", "j.pcd"):
        read_points(tmp_path / "j.pcd")


# ------------------------------------------------------------------------------------------ PLY


@pytest.mark.parametrize(
    "binary,big", [(True, False), (True, True), (False, False)], ids=["le", "be", "ascii"]
)
def test_ply_labels(tmp_path, binary, big):
    xyz, rgb, lab = cloud(40)
    cls = np.where(lab > 2, 3, 1).astype(np.uint8)
    p = write_ply(tmp_path / "l.ply", xyz, rgb, binary=binary, big_endian=big,
                  extra_props={"leaf": lab.astype(np.int32), "class": cls})  # fmt: skip
    t = read_points(p)
    fmt = "ply-ascii" if not binary else "ply-binary_big_endian" if big else "ply-binary_little_endian"
    assert t.fmt == fmt and t.label_source == "property 'leaf'"  # leaf comes before class
    np.testing.assert_allclose(t.xyz, xyz, rtol=1e-6)
    assert np.array_equal(t.rgb, rgb) and np.array_equal(t.labels, lab)
    t = read_points(p, label_property="class")
    assert np.array_equal(t.labels, cls) and t.label_source == "property 'class'"
    t = read_points(p, label_from="class=3:leaf")
    want = np.where(cls == 3, lab, 0)  # leaf values 3, 4 are > 0: no offset
    assert np.array_equal(t.labels, want) and t.label_source == "property leaf where class == 3"
    info = validate_points(p, label_from="class=3:leaf")
    assert info.has_labels and info.label_name == "class=3:leaf" and info.n_points == 40
    assert info.n_labels == (2 if not binary else None)
    with bad(
        "label_property", "has no property 'instance'", "it has: x, y, z, red, green, blue, leaf, class"
    ):
        read_points(p, label_property="instance")
    with bad("label_from", "has no property 'kind'"):
        validate_points(p, label_from="kind=3:leaf")
    with bad("columns", "text files"):
        read_points(p, columns="x,y,z")


def test_ply_cloudcompare_scalar_label(tmp_path):
    xyz, rgb, lab = cloud(20)
    p = write_ply(tmp_path / "cc.ply", xyz, extra_props={"scalar_Label": lab.astype(np.float32)})
    t = read_points(p)
    assert t.label_source == "property 'scalar_Label'" and t.labels.dtype == np.int64
    assert np.array_equal(t.labels, lab) and t.rgb is None


def test_ply_organized_comments_and_nan_rows(tmp_path):
    xyz, rgb, lab = cloud(6)
    xyz[4] = np.nan
    p = write_ply(tmp_path / "g.ply", xyz, rgb, comments=("width 3", "height 2"))
    assert validate_points(p).organized_size == (3, 2)
    t = read_points(p, units="mm")
    assert t.n_rows == 6 and t.xyz.shape == (5, 3) and np.array_equal(t.rgb, rgb[[0, 1, 2, 3, 5]])


def test_ply_truncated_and_max_points(tmp_path):
    xyz, rgb, lab = cloud(1000)
    p = write_ply(tmp_path / "t.ply", xyz, rgb)
    data = p.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(data[: len(data) - 15 * 600])
    for fn in (read_points, validate_points):
        with bad("cloud", "cut.ply", "declares 1000 vertices but file has bytes for 400") as ei:
            fn(cut)
        assert str(tmp_path) not in str(ei.value)
    with bad("cloud", "t.ply has 1000 points, more than the limit of 999"):
        validate_points(p, max_points=999)
    assert validate_points(p, max_points=1000).n_points == 1000


def test_real_tomatopgt_ply():
    src = shared_or_skip("tomatopgt", "BFS_R_05082025.ply")
    t = read_points(src)
    assert t.fmt == "ply-binary_little_endian" and t.n_rows == 28961 and t.xyz.shape == (28961, 3)
    assert t.units == "m" and t.units_detected  # a 2-3 cm seedling
    assert t.label_source == "property 'class'" and not (t.labels > 0).any()  # this export's class is all 0
    np.testing.assert_allclose(np.ptp(t.xyz, axis=0), [13.34, 9.97, 25.51], atol=0.02)  # mm now
    assert np.array_equal(t.rgb[0], [19, 24, 21])
    with bad("label_from", "'class=3' selects no point of BFS_R_05082025.ply", "holds 0"):
        read_points(src, label_from="class=3")


# ----------------------------------------------------------------------------------------- text


def test_text_header_csv_and_aliases(tmp_path):
    p = tmp_path / "h.csv"
    p.write_text("X,Y,Z,Red,Green,Blue,Label\n1,2,3,10,20,30,0\n4,5,6,40,50,60,2\n7,8,9.5,70,80,90,2\n")
    t = read_points(p, units="mm")
    np.testing.assert_array_equal(t.xyz, [[1, 2, 3], [4, 5, 6], [7, 8, 9.5]])
    assert np.array_equal(t.rgb, [[10, 20, 30], [40, 50, 60], [70, 80, 90]])
    assert np.array_equal(t.labels, [0, 2, 2]) and t.label_source == "column 'label'" and t.fmt == "text"
    assert validate_points(p).n_labels == 1


@pytest.mark.parametrize(
    "name,content",
    [
        ("semi.csv", "x;y;z\n1,5;2;3\n4;5,25;6\n"),  # semicolons, decimal commas
        ("ws.xyz", "# scanner export\n\n  1.5\t2   3  \n# mid comment\n4 5.25 6 # trailing comment\n"),
        ("cc.txt", "//X,Y,Z\n1.5,2,3\n4,5.25,6\n"),  # CloudCompare header
        ("trail.csv", "1.5,2,3,\n4,5.25,6,\n"),  # trailing separators
        ("count.pts", "2\n1.5 2 3\n4 5.25 6\n"),  # Leica PTS point count
        ("crlf.txt", "\ufeff1.5 2 3\r\n4 5.25 6\r\n"),  # BOM and Windows line ends
    ],
)
def test_text_dialects(tmp_path, name, content):
    p = tmp_path / name
    p.write_text(content)
    t = read_points(p, units="mm")
    np.testing.assert_array_equal(t.xyz, [[1.5, 2, 3], [4, 5.25, 6]])
    assert t.rgb is None and t.labels is None and t.n_rows == 2


def test_text_default_rgb_rule(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("1 2 3 255 0 7 0.5\n4 5 6 12 13 14 0.25\n")
    t = read_points(p)
    assert np.array_equal(t.rgb, [[255, 0, 7], [12, 13, 14]]) and t.labels is None
    p.write_text("1 2 3 255 0 7.5\n4 5 6 12 13 14\n")  # not all integers: no colours
    assert read_points(p).rgb is None
    p.write_text("1 2 3 256 0 7\n4 5 6 12 13 14\n")  # out of 0..255
    assert read_points(p).rgb is None
    pts = tmp_path / "i.pts"
    pts.write_text("2\n1 2 3 -120 10 20 30\n4 5 6 900 40 50 60\n")  # x y z intensity r g b
    assert np.array_equal(read_points(pts).rgb, [[10, 20, 30], [40, 50, 60]])


def test_text_columns_spec(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("0 1 2 3 4 5 6\n10 11 12 13 14 15 16\n")
    t = read_points(p, columns="_,x,y,z,red,green,blue", units="mm")
    np.testing.assert_array_equal(t.xyz, [[1, 2, 3], [11, 12, 13]])
    assert np.array_equal(t.rgb, [[4, 5, 6], [14, 15, 16]])
    t = read_points(p, columns=["z", "y", "x", "leaf"], units="mm")  # fewer names than columns
    np.testing.assert_array_equal(t.xyz, [[2, 1, 0], [12, 11, 10]])
    assert np.array_equal(t.labels, [3, 13]) and t.label_source == "column 'leaf'"
    with bad("columns", "the spec names 8 columns but s.txt has 7"):
        read_points(p, columns="x,y,z,r,g,b,a,c")
    with bad("columns", "lacks z"):
        read_points(p, columns="x,y,_")
    with bad("columns", "named twice"):
        parse_columns("x,y,z,x")
    with bad("columns", "empty column name"):
        parse_columns("x,,y,z")
    assert parse_columns("X, Y ,Z,Red,-,nx") == ("x", "y", "z", "r", "_", "nx")


@pytest.mark.parametrize(
    "content,msg",
    [
        ("1 2 3\n4 5 6\n7 8\n", "line 3 has 2 values but line 1 has 3"),
        ("1 2 3\n4 5 6 7\n", "line 2 has 4 values but line 1 has 3"),
        ("x,y,z\n1,2,3\n4,,6\n", "line 3, column 2 is empty"),
        ("x,y,z\n1,2,3\n4,6\n", "line 3 has 2 values but line 2 has 3"),
        ("1 2 3\n4 abc 6\n", "line 2, column 2: non-numeric value 'abc'"),
        ("a b c\n1 2 3\n", "header (a, b, c) has no x, y, z column"),
        ("1 2\n3 4\n", "has 2 columns; x y z need 3"),
        ("nan nan nan\n1 nan 2\n", "has 2 points but none with finite coordinates"),
        ("x y z\n", "holds 0 points"),
    ],
)
def test_text_malformed(tmp_path, content, msg):
    p = tmp_path / "bad.txt"
    p.write_text(content)
    for fn in (read_points, validate_points):
        with bad("cloud", msg, "bad.txt") as ei:
            fn(p)
        assert str(tmp_path) not in str(ei.value)


def test_non_finite_rows_dropped_with_their_labels(tmp_path):
    p = tmp_path / "n.csv"
    p.write_text("x,y,z,r,g,b,instance\n1,2,3,1,1,1,5\nnan,2,3,2,2,2,6\n1,inf,3,3,3,3,7\n4,5,6,4,4,4,8\n")
    t = read_points(p, units="m")
    assert t.n_rows == 4 and t.units == "m" and not t.units_detected
    np.testing.assert_array_equal(t.xyz, [[1000, 2000, 3000], [4000, 5000, 6000]])
    assert np.array_equal(t.labels, [5, 8]) and np.array_equal(t.rgb, [[1, 1, 1], [4, 4, 4]])


def test_label_values_must_be_integers(tmp_path):
    p = tmp_path / "f.csv"
    p.write_text("x,y,z,label\n1,2,3,1\n4,5,6,1.5\n7,8,9,nan\n")
    with bad("label_property", "non-integer values (e.g. 1.5)"):
        read_points(p)
    p.write_text("x,y,z,label\n1,2,3,1\n4,5,6,2\n7,8,9,nan\n")
    assert np.array_equal(read_points(p).labels, [1, 2, 0])  # NaN label: not a leaf


# ------------------------------------------------------------------------------- labels, units


def test_parse_label_from():
    assert parse_label_from("class=3:instance") == LabelRule("class", (3,), "instance", "class=3:instance")
    assert parse_label_from(" class = 3, 4 : inst ") == LabelRule(
        "class", (3, 4), "inst", "class = 3, 4 : inst"
    )
    assert parse_label_from("organ=-1") == LabelRule("organ", (-1,), None, "organ=-1")
    for spec in ("class", "class=", "class=a:b", "=3:instance", "class=3:", "class=3:a:b", "class=3.5"):
        with bad("label_from", "expected CLASS_COLUMN=V"):
            parse_label_from(spec)


def test_label_from_rules(tmp_path):
    p = tmp_path / "r.txt"
    rows = [(3, 0), (3, 1), (3, 1), (9, 0), (9, 1), (1, 0), (-1, -1), (3, 0)]
    p.write_text("".join(f"{i} 0 0 {c} {k}\n" for i, (c, k) in enumerate(rows)))
    t = read_points(p, columns="x,y,z,class,instance", label_from="class=3:instance", units="mm")
    assert t.labels.tolist() == [1, 2, 2, 0, 0, 0, 0, 1]
    assert t.label_source == "column instance where class == 3"
    t = read_points(p, columns="x,y,z,class,instance", label_from="class=3,9:instance", units="mm")
    assert t.labels.tolist() == [1, 2, 2, 3, 4, 0, 0, 1]  # class 9's instances follow class 3's
    assert t.label_source == "column instance where class in (3, 9)"
    t = read_points(p, columns="x,y,z,class,instance", label_from="class=9,3", units="mm")
    assert t.labels.tolist() == [2, 2, 2, 1, 1, 0, 0, 2]  # one label per listed class value, in order
    t = read_points(p, columns="x,y,z,class,instance", label_from="class=-1:instance", units="mm")
    assert t.labels.tolist() == [0, 0, 0, 0, 0, 0, 1, 0]  # instance -1 offset by 1 - (-1)
    t = read_points(p, label_from="col4=3:col5", units="mm")  # unnamed columns are col<k>
    assert t.labels.tolist() == [1, 2, 2, 0, 0, 0, 0, 1]
    with bad("label_from", "has no column 'organ'", "it has: x, y, z, class, instance"):
        read_points(p, columns="x,y,z,class,instance", label_from="organ=3:instance")
    with bad("label_from", "has no column 'leafid'"):
        read_points(p, columns="x,y,z,class,instance", label_from="class=3:leafid")
    with bad("label_from", "selects no point", "holds -1, 1, 3, 9"):
        read_points(p, columns="x,y,z,class,instance", label_from="class=5:instance")
    with bad("label_from", "not both"):
        read_points(p, columns="x,y,z,class,instance", label_from="class=3", label_property="instance")
    with bad("label_property", "has no column 'label'", "it has: x, y, z, col4, col5"):
        validate_points(p, label_property="label")


def test_units(tmp_path):
    xyz = np.array([[0.1, 0.2, 0.3], [0.15, 0.25, 0.5]])  # 0.21 file units across
    p = tmp_path / "u.txt"
    np.savetxt(p, xyz)
    t = read_points(p)
    assert t.units == "m" and t.units_detected
    np.testing.assert_allclose(t.xyz, xyz * 1000)
    t = read_points(p, units="mm")
    assert t.units == "mm" and not t.units_detected
    np.testing.assert_allclose(t.xyz, xyz)
    np.savetxt(p, xyz * 100)  # 21 units across: millimetres
    t = read_points(p)
    assert t.units == "mm" and t.units_detected
    np.testing.assert_allclose(t.xyz, xyz * 100)
    for fn in (read_points, validate_points):
        with bad("units", "units must be 'mm' or 'm'", "'cm'") as ei:
            fn(p, units="cm")
        assert isinstance(ei.value, ValueError)


# ------------------------------------------------------------------------------------ real data


@pytest.mark.parametrize(
    "parts,leaves,n",
    [(TOMATO, {1: 11268, 2: 9945}, 28961), (TOMATO2, {1: 19791, 2: 17153}, 48447)],
    ids=["05-08", "05-15"],
)
def test_real_tomatopgt_label_from(parts, leaves, n):
    src = shared_or_skip(*parts)
    t = read_points(src, columns=TOMATO_COLS, label_from="class=3:instance")
    assert t.fmt == "text" and t.n_rows == n and t.xyz.shape == (n, 3) and t.units == "m" and t.units_detected
    u, c = np.unique(t.labels[t.labels > 0], return_counts=True)
    assert dict(zip(u.tolist(), c.tolist(), strict=True)) == leaves
    assert (t.labels == 0).sum() == n - sum(leaves.values())
    assert t.label_source == "column instance where class == 3"
    assert t.rgb is not None and t.rgb.dtype == np.uint8
    assert 10 < np.linalg.norm(np.ptp(t.xyz, axis=0)) < 50  # a seedling a few cm across, now in mm
    info = validate_points(src, columns=TOMATO_COLS, label_from="class=3:instance", max_points=n)
    assert (info.n_points, info.n_labels, info.has_color, info.label_name) == (n, 2, True, "class=3:instance")
    # the same rule on the unnamed columns
    t2 = read_points(src, label_from="col7=3:col8")
    assert np.array_equal(t2.labels, t.labels) and np.array_equal(t2.rgb, t.rgb)


def test_real_tomatopgt_wrong_spec(tmp_path):
    src = shared_or_skip(*TOMATO)
    with bad("columns", "the spec names 12 columns but BFS_05082025_annotated_ext.txt has 11") as ei:
        read_points(src, columns=TOMATO_COLS + ",extra")
    assert str(src.parent) not in str(ei.value)
    with bad("label_from", "has no column 'class', 'instance'", "col8"):
        read_points(src, label_from="class=3:instance")
    # a copy with one row cut short
    lines = src.read_text().splitlines()
    lines[100] = " ".join(lines[100].split()[:9])
    cut = tmp_path / "short.txt"
    cut.write_text("\n".join(lines) + "\n")
    with bad("cloud", "short.txt line 101 has 9 values but line 1 has 11"):
        read_points(cut)


def test_real_single_leaves():
    soy = sorted(shared_or_skip("single_leaves", "soybean").glob("*.txt"))
    beet = sorted(shared_or_skip("single_leaves", "sugarbeet").glob("*.txt"))
    assert len(soy) == 4 and len(beet) == 4
    t = read_points(soy[0])
    assert t.units == "mm" and t.units_detected and t.rgb is None and t.labels is None  # normals are not rgb
    assert t.n_rows == 3290 and 30 < np.linalg.norm(np.ptp(t.xyz, axis=0)) < 150
    t = read_points(soy[0], columns="x,y,z,nx,ny,nz,r,g,b")
    assert np.array_equal(t.rgb[0], [45, 63, 36])  # 0.176471 * 255 = 45: 0..1 colours scaled
    for f in beet:
        t = read_points(f)
        assert t.units == "mm" and t.xyz.shape[1] == 3 and t.n_rows == t.xyz.shape[0] > 1000


def test_shared_file_is_read_only_copy_safe(tmp_path):
    """A renamed copy of the real text reads the same (the name does not drive the format)."""
    src = shared_or_skip(*TOMATO)
    dst = tmp_path / "plant.dat"
    shutil.copy(src, dst)
    a = read_points(src, columns=TOMATO_COLS, label_from="class=3:instance")
    b = read_points(dst, columns=TOMATO_COLS, label_from="class=3:instance")
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.labels, b.labels)
