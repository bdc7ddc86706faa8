import numpy as np
import pytest
from PIL import Image

from service.adapters import scan_io
from service.adapters.errors import ScanFormatError
from service.adapters.fitters import get_fitters
from service.adapters.images import write_depth_png, write_label_png
from service.adapters.ply import write_ply
from service.core.measure import MeasureParams, measure_leaf
from tests.adapters._files import camera, grid_cloud, shared_or_skip, write_camera, write_grid_ply


@pytest.mark.parametrize(
    "binary,big", [(True, False), (True, True), (False, False)], ids=["le", "be", "ascii"]
)
def test_organized_ply_with_size_comments(tmp_path, binary, big):
    p = write_grid_ply(tmp_path / "s.ply", binary=binary, big_endian=big)
    s = scan_io.load_scan(p)
    assert s.xyz.shape == (5, 8, 3) and s.rgb.shape == (5, 8, 3)
    assert np.isnan(s.xyz[2, 3]).all() and np.isnan(s.xyz[4, 7]).all()  # (0,0,0) and NaN = missing
    assert s.valid.sum() == 38 and np.allclose(s.xyz[1, 2], [2.0, 2.0, 502.0])
    sm = scan_io.load_scan(p, units="m")
    assert np.allclose(sm.xyz[1, 2], [2000.0, 2000.0, 502000.0])
    info = scan_io.validate_cloud(p)
    assert (info.n_points, info.organized, info.width, info.height, info.has_color) == (40, True, 8, 5, True)


def test_grid_size_from_image_or_camera_and_size_mismatch(tmp_path):
    p = write_grid_ply(tmp_path / "s.ply", comments=False)
    img = np.full((5, 8, 3), 200, np.uint8)
    Image.fromarray(img).save(tmp_path / "i.png")
    s = scan_io.load_scan(p, image_path=tmp_path / "i.png")
    assert s.xyz.shape == (5, 8, 3) and (s.rgb == 200).all()  # rgb from the image
    cam = write_camera(tmp_path / "c.json", camera())
    assert scan_io.load_scan(p, camera_path=cam).xyz.shape == (5, 8, 3)
    assert scan_io.validate_cloud(p).organized is None
    big = write_grid_ply(tmp_path / "b.ply")
    Image.fromarray(np.zeros((6, 9, 3), np.uint8)).save(tmp_path / "wrong.png")
    with pytest.raises(ScanFormatError) as ei:
        scan_io.load_scan(big, image_path=tmp_path / "wrong.png")
    assert ei.value.field == "image" and "9x6" in str(ei.value) and "8x5" in str(ei.value)


def test_header_size_mismatch_and_truncation(tmp_path):
    xyz, _ = grid_cloud()
    p = write_ply(tmp_path / "m.ply", xyz, comments=("width 10", "height 5"))
    with pytest.raises(ScanFormatError, match="10x5 = 50 pixels"):
        scan_io.validate_cloud(p)
    q = write_grid_ply(tmp_path / "t.ply")
    (tmp_path / "cut.ply").write_bytes(q.read_bytes()[:-30])
    with pytest.raises(ScanFormatError) as ei:
        scan_io.validate_cloud(tmp_path / "cut.ply")
    assert ei.value.field == "cloud" and "declares 40 vertices" in str(ei.value)
    (tmp_path / "x.ply").write_text("hello")
    with pytest.raises(ScanFormatError, match="not a point file"):
        scan_io.load_scan(tmp_path / "x.ply")


def test_unorganized_cloud_projected_with_pose(tmp_path):
    w, h = 16, 12
    pose = np.eye(4)
    pose[:3, 3] = [5.0, -3.0, 100.0]
    cam = camera(w, h, pose)
    # points seen by the camera at known pixels: (row 4, col 10) and (row 7, col 2), two on (4, 10)
    pc = np.array([[(10 - w / 2) * 4.0, (4 - h / 2) * 4.0, 400.0], [(2 - w / 2) * 5, (7 - h / 2) * 5, 500],
                   [(10 - w / 2) * 3.0, (4 - h / 2) * 3.0, 300.0]])  # fmt: skip
    pw = (pc + pose[:3, 3]).astype(np.float32)
    p = write_ply(tmp_path / "u.ply", pw, np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3]], np.uint8),
                  extra_props={"instance": np.array([7, 8, 9], np.int32)})  # fmt: skip
    cp = write_camera(tmp_path / "c.json", cam)
    s = scan_io.load_scan(p, camera_path=cp)
    assert s.xyz.shape == (h, w, 3) and s.valid.sum() == 2
    assert np.allclose(s.xyz[4, 10], pw[2]) and s.rgb[4, 10, 0] == 3  # nearest point wins
    assert np.allclose(s.xyz[7, 2], pw[1])
    s2, lab = scan_io.load_scan_with_point_labels(p, camera_path=cp)
    assert lab[4, 10] == 9 and lab[7, 2] == 8 and (lab > 0).sum() == 2
    assert list(scan_io.ply_point_labels(p)) == [7, 8, 9]
    with pytest.raises(ScanFormatError) as ei:
        scan_io.load_scan(p)
    assert ei.value.field == "camera"


def test_organized_point_labels(tmp_path):
    lab = np.arange(40, dtype=np.int32) % 3
    p = write_grid_ply(tmp_path / "l.ply", extra_props={"label": lab})
    s, img = scan_io.load_scan_with_point_labels(p)
    assert img.shape == (5, 8) and img[1, 0] == lab[8]
    q = write_grid_ply(tmp_path / "n.ply")
    assert scan_io.ply_point_labels(q) is None
    with pytest.raises(ScanFormatError, match="no per-point label"):
        scan_io.load_scan_with_point_labels(q)


def test_depth_png_with_camera_and_image(tmp_path):
    cam = camera(8, 5)
    d = np.full((5, 8), 400.0)
    d[0, 0] = 0
    write_depth_png(tmp_path / "d.png", d)
    Image.fromarray(np.zeros((5, 8, 3), np.uint8)).save(tmp_path / "i.png")
    cp = write_camera(tmp_path / "c.json", cam)
    s = scan_io.load_scan(None, depth_path=tmp_path / "d.png", camera_path=cp, image_path=tmp_path / "i.png")
    assert np.isnan(s.xyz[0, 0]).all() and np.allclose(s.xyz[2, 4], [0, -2, 400]) and s.rgb is not None
    assert np.allclose(s.xyz[2, 6], [2 * 400 / 100, -2, 400])
    with pytest.raises(ScanFormatError) as ei:
        scan_io.load_scan(None, depth_path=tmp_path / "d.png")
    assert ei.value.field == "camera"
    write_camera(tmp_path / "c2.json", camera(9, 5))
    with pytest.raises(ScanFormatError) as ei:
        scan_io.load_scan(None, depth_path=tmp_path / "d.png", camera_path=tmp_path / "c2.json")
    assert ei.value.field == "depth" and "8x5" in str(ei.value)


def test_labels_png_and_coco(tmp_path):
    lab = np.zeros((5, 8), np.int32)
    lab[1:3, 1:4] = 5
    write_label_png(tmp_path / "m.png", lab)
    assert np.array_equal(scan_io.load_labels(tmp_path / "m.png", height=5, width=8), lab)
    assert scan_io.validate_masks(tmp_path / "m.png") == (8, 5)
    with pytest.raises(ScanFormatError) as ei:
        scan_io.load_labels(tmp_path / "m.png", height=6, width=8)
    assert ei.value.field == "masks" and "8x5" in str(ei.value) and "8x6" in str(ei.value)
    import json

    (tmp_path / "c.json").write_text(json.dumps({"images": [{"id": 1, "width": 8, "height": 5}], "annotations": [
        {"id": 4, "image_id": 1, "segmentation": [[1, 1, 5, 1, 5, 3, 1, 3]]}]}))  # fmt: skip
    got = scan_io.load_labels(coco_path=tmp_path / "c.json", height=5, width=8)
    assert got.max() == 1 and got[2, 3] == 1


def test_upload_validators_agree_with_the_pipeline_readers(tmp_path):
    """validate_image / validate_masks / validate_depth check PNGs without decoding them, but accept and
    reject exactly the files load_scan / load_labels then read (same sizes, same mode rules), and a
    truncated file is rejected at validation already."""
    lab = np.zeros((5, 8), np.int32)
    lab[1:3, 1:4] = 5
    write_label_png(tmp_path / "m16.png", lab)
    Image.fromarray(lab.astype(np.uint8)).save(tmp_path / "m8.png")
    Image.fromarray(np.zeros((5, 8, 3), np.uint8)).save(tmp_path / "rgb.png")
    write_depth_png(tmp_path / "d.png", np.full((5, 8), 400.0))
    for name in ("m16.png", "m8.png", "rgb.png"):
        assert scan_io.validate_masks(tmp_path / name) == (8, 5)
        assert scan_io.load_labels(tmp_path / name, height=5, width=8).shape == (5, 8)
    assert scan_io.validate_image(tmp_path / "rgb.png") == (8, 5)
    assert scan_io.validate_depth(tmp_path / "d.png") == (8, 5)
    with pytest.raises(ScanFormatError, match="depth: expected a 16-bit PNG"):
        scan_io.validate_depth(tmp_path / "m8.png")
    for name, validate, field in (("m16.png", scan_io.validate_masks, "masks"),
                                  ("rgb.png", scan_io.validate_image, "image"),
                                  ("d.png", scan_io.validate_depth, "depth")):  # fmt: skip
        data = (tmp_path / name).read_bytes()
        (tmp_path / f"cut-{name}").write_bytes(data[: len(data) - 20])
        with pytest.raises(ScanFormatError) as ei:
            validate(tmp_path / f"cut-{name}")
        assert ei.value.field == field and "truncated or corrupt" in str(ei.value)


def test_real_tomatopgt_leaves_measure_plausibly():
    ply = shared_or_skip("tomatopgt", "BFS_R_05082025.ply")
    txt = shared_or_skip("tomatopgt", "BFS_05082025_annotated_ext.txt")
    s_err = None
    try:
        scan_io.load_scan(ply, units="m")
    except ScanFormatError as exc:  # unorganized, no camera
        s_err = exc
    assert s_err is not None and s_err.field == "camera"
    # this sample's PLY 'class' property is all 0; the labels are in the annotated text export
    assert set(np.unique(scan_io.ply_point_labels(ply))) == {0}
    verts_mm = scan_io.load_points_text(txt, units="m")
    from service.adapters.ply import read_vertices

    ply_pts = read_vertices(ply).xyz.astype(float) * 1000
    assert np.allclose(ply_pts[:100], verts_mm[:100, :3], atol=0.02)  # same points, same order
    cls, inst = verts_mm[:, 6], verts_mm[:, 7]
    fit = get_fitters()["leafgrow"]
    params = MeasureParams(plant_height=False)
    lengths = []
    for i in (0, 1):  # class 3 = the two leaf organs
        pts = verts_mm[(cls == 3) & (inst == i), :3]
        lf = measure_leaf(pts, fitter=fit, params=params, rng=np.random.default_rng(0))
        assert lf.valid
        lengths.append(lf.length_mm)
        assert 3.0 < lf.width_mm < lf.length_mm
    assert all(8.0 < L < 20.0 for L in lengths), lengths


def test_real_soybean_leaves_measure_40_to_64_mm():
    d = shared_or_skip("single_leaves", "soybean")
    fit = get_fitters()["leafgrow"]
    params = MeasureParams(plant_height=False)
    for f in sorted(d.glob("*.txt")):
        pts = scan_io.load_points_text(f)[:, :3]
        lf = measure_leaf(pts, fitter=fit, params=params, rng=np.random.default_rng(0))
        assert lf.valid, f.name
        assert 38.0 <= max(lf.length_mm, lf.width_mm) <= 66.0, (f.name, lf.length_mm)
        assert lf.area_mm2 > lf.projected_area_mm2 * 0.999
