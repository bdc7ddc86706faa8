"""Detector factory, COCO reading/evaluation (no torch), the eval-detector CLI, and the real tomato scan."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core" / "detection"))
from detection_scene import demo_scene  # noqa: E402

from service.adapters.coco_dataset import decode_segmentation, evaluate_coco, read_coco, write_coco  # noqa: E402
from service.adapters.detectors import DETECTORS, get_detector  # noqa: E402
from service.adapters.errors import ScanFormatError  # noqa: E402
from service.core.detection import ClassicalDetector, LeafDetector  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real"))
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def test_get_detector() -> None:
    det = get_detector()
    assert isinstance(det, ClassicalDetector) and isinstance(det, LeafDetector)
    assert get_detector("classical").name == "classical"
    with pytest.raises(ValueError, match="classical, maskrcnn"):
        get_detector("yolo")
    with pytest.raises(ValueError, match="needs a weights file"):
        get_detector("maskrcnn")
    with pytest.raises(ValueError, match="no weights"):
        get_detector("classical", weights="x.pt")
    assert DETECTORS == ("classical", "maskrcnn")


def test_core_and_classical_path_do_not_import_torch() -> None:
    import subprocess

    code = (
        "import sys; import service.adapters.detectors as d; d.get_detector('classical');"
        "import service.adapters.coco_dataset; import service.core.detection;"
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0


@pytest.fixture(scope="module")
def coco_set(tmp_path_factory):  # type: ignore[no-untyped-def]
    from PIL import Image

    d = tmp_path_factory.mktemp("coco")
    items = []
    for seed in range(2):
        sc = demo_scene(h=150, w=240, seed=seed)
        Image.fromarray(sc.image).save(d / f"scan{seed}.png")
        items.append((f"scan{seed}.png", sc.labels))
    write_coco(d / "ann.json", items)
    return d / "ann.json", d


def test_read_coco_round_trip(coco_set) -> None:  # type: ignore[no-untyped-def]
    ann, images = coco_set
    ds = read_coco(ann, images)
    assert len(ds) == 2 and ds.category_name == "leaf"
    sc = demo_scene(h=150, w=240, seed=0)
    lab = ds.label_image(0)
    # the same instances (labels renumbered in the file's order)
    assert len(np.unique(lab)) == len(np.unique(sc.labels))
    for v in np.unique(sc.labels)[1:]:
        vals = np.unique(lab[sc.labels == v])
        assert len(vals) == 1 and vals[0] > 0
    assert ds.load_image(1).shape == (150, 240, 3)


def test_polygons_rle_and_label_studio_paths(tmp_path) -> None:
    from PIL import Image

    (tmp_path / "img").mkdir()
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(tmp_path / "img" / "a.png")
    m = np.zeros((20, 30), np.uint8)
    m[5:10, 2:8] = 1
    counts, cur, n = [], 0, 0  # uncompressed column-major RLE, as CVAT writes
    for v in m.T.ravel():
        if v != cur:
            counts.append(n)
            cur, n = v, 0
        n += 1
    counts.append(n)
    data = {
        "images": [{"id": 7, "file_name": "../data/upload/1/a.png", "width": 30, "height": 20}],
        "categories": [{"id": 1, "name": "stem"}, {"id": 3, "name": "Leaf"}],
        "annotations": [
            {"id": 1, "image_id": 7, "category_id": 3, "segmentation": [[10, 10, 20, 10, 20, 18, 10, 18]]},
            {"id": 2, "image_id": 7, "category_id": 3, "iscrowd": 1,
             "segmentation": {"counts": counts, "size": [20, 30]}},
            {"id": 3, "image_id": 7, "category_id": 1, "segmentation": [[0, 0, 3, 0, 3, 3]]},
        ],
    }  # fmt: skip
    p = tmp_path / "ann.json"
    p.write_text(json.dumps(data))
    ds = read_coco(p, tmp_path / "img")
    assert ds.category_id == 3 and len(ds.images[0].annotations) == 2  # the stem annotation is skipped
    masks = ds.masks(0)
    assert masks[0][12, 15] and not masks[0][5, 5] and 70 <= masks[0].sum() <= 100  # 10 x 8 polygon
    np.testing.assert_array_equal(masks[1], m.astype(bool))


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "not valid JSON"),
        ('{"images": [], "annotations": []}', "categories"),
        ('{"images": [{"id": 1}], "annotations": [], "categories": [{"id": 1, "name": "leaf"}]}', "needs id"),
        ('{"images": [], "annotations": [{"image_id": 5, "segmentation": []}], "categories": [{"id": 1, "name": "leaf"}]}',
         "unknown image 5"),
        ('{"images": [], "annotations": [], "categories": [{"id": 1, "name": "a"}, {"id": 2, "name": "b"}]}',
         "no 'leaf' category"),
        ('{"images": [{"id": 1, "file_name": "nope.png", "width": 4, "height": 4}], "annotations": [],'
         ' "categories": [{"id": 1, "name": "leaf"}]}', "not found"),
    ],
)  # fmt: skip
def test_malformed_coco_files(tmp_path, content, message) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(ScanFormatError, match=message) as e:
        read_coco(p, tmp_path)
    assert e.value.field == "coco"


def test_bad_segmentations() -> None:
    with pytest.raises(ScanFormatError, match="even number"):
        decode_segmentation([[1, 2, 3, 4, 5]], 10, 10)
    with pytest.raises(ScanFormatError, match="RLE size"):
        decode_segmentation({"counts": [100], "size": [5, 5]}, 10, 10)
    with pytest.raises(ScanFormatError, match="sum to"):
        decode_segmentation({"counts": [3, 4], "size": [10, 10]}, 10, 10)
    with pytest.raises(ScanFormatError, match="polygon list or an RLE"):
        decode_segmentation("abc", 10, 10)


def test_evaluate_classical_on_coco(coco_set) -> None:  # type: ignore[no-untyped-def]
    res = evaluate_coco(*coco_set, get_detector("classical"))
    assert res["n_images"] == 2 and res["n_truth"] == 14
    assert res["recall50"] >= 0.85 and res["precision50"] >= 0.85
    assert res["AP50"] >= 80.0 and res["AP50"] >= res["AP75"] >= 0.0 and res["AP"] <= res["AP50"]


def test_eval_detector_cli(coco_set, capsys) -> None:  # type: ignore[no-untyped-def]
    from service.cli import main

    ann, images = coco_set
    assert (
        main(["eval-detector", "--coco", str(ann), "--images", str(images), "--detector", "classical"]) == 0
    )
    out = capsys.readouterr().out
    assert "AP50" in out and "recall@0.5" in out
    assert main(["eval-detector", "--coco", str(ann), "--images", str(images), "--detector", "nope"]) == 2
    assert "unknown detector" in capsys.readouterr().err
    bad = images / "bad.json"
    bad.write_text("[]")
    assert main(["eval-detector", "--coco", str(bad), "--images", str(images)]) == 2
    err = capsys.readouterr().err
    assert "coco:" in err and "Traceback" not in err


def _tomato_image(ply: Path):  # type: ignore[no-untyped-def]
    """Render the unorganized TomatoPGT cloud (metres) into a top-down organized scan with a pinhole."""
    from service.adapters.camera import organize
    from service.adapters.ply import read_vertices
    from service.core.types import CameraModel, ScanCloud

    v = read_vertices(ply)
    pts = v.xyz.astype(np.float64) * 1000.0  # mm
    rgb = v.rgb
    assert rgb is not None
    c = pts.mean(axis=0)
    # principal axes: look along the axis of least spread
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    z = vt[2]
    x = vt[0]
    y = np.cross(z, x)
    extent = float(np.percentile(np.abs((pts - c) @ np.stack([x, y]).T), 99))
    w = h = 200
    dist = 8.0 * extent
    fx = 0.9 * (w / 2) * dist / extent
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = c - dist * z
    cam = CameraModel(fx=fx, fy=fx, cx=w / 2, cy=h / 2, width=w, height=h, pose=pose)
    xyz, (col,), _ = organize(cam, pts, rgb)
    return ScanCloud(xyz=xyz, rgb=col, camera=cam), col


def test_real_tomato_scan_runs_through_the_classical_detector() -> None:
    ply = SHARED / "tomatopgt" / "BFS_R_05152025.ply"
    if not ply.is_file():
        if IN_CI:
            pytest.fail(f"shared data missing: {ply}")
        pytest.skip(f"shared data missing: {ply}")
    cloud, image = _tomato_image(ply)
    measured = np.isfinite(cloud.xyz).all(axis=2)
    assert image.shape == (200, 200, 3) and measured.sum() > 1000
    from service.core.detection.classical import ClassicalParams, vegetation_mask

    veg = vegetation_mask(image, ClassicalParams())
    assert (veg & measured).sum() > 0.3 * measured.sum()  # the plant's colours pass the vegetation test
    det = ClassicalDetector().detect(image, cloud)
    assert det.masks.shape[1:] == (200, 200) and len(det) == len(det.scores)
    for m in det.masks:  # anything detected is measured vegetation
        assert np.isfinite(cloud.xyz[m]).all() and veg[m].mean() > 0.9


def test_eval_detector_on_a_simulator_export(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    synthetic = pytest.importorskip("service.synthetic")
    from service.cli import main

    synthetic.write_season(tmp_path, 1, 1, seed=5, config=synthetic.SimConfig().at_resolution(480, 300),
                           progress=False)  # fmt: skip
    scan_dir = tmp_path / "P01" / "week_00"
    coco = scan_dir / "coco.json"
    n_ann = len(json.loads(coco.read_text())["annotations"])
    assert main(["eval-detector", "--coco", str(coco), "--images", str(scan_dir), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n_truth"] == n_ann and res["n_images"] == 1
    assert res["recall50"] >= 0.5 and res["precision50"] >= 0.8 and res["AP50"] >= 40.0


def test_classical_parameters_by_name_with_clear_errors() -> None:
    from pydantic import ValidationError

    from service.config import Settings
    from service.core.detection import ClassicalParams

    det = get_detector("classical", params={"free_tips": False, "tip_min_px": 9, "surface_trim_pct": [70, 80]})
    assert isinstance(det, ClassicalDetector)
    assert det.params.tips.free_tips is False and det.params.tips.tip_min_px == 9
    assert det.params.surface.surface_trim_pct == (70.0, 80.0)
    assert det.params.tips.stub_cut is True  # the rest stay at their defaults
    assert get_detector("classical", params={}).params == ClassicalParams()
    for bad, match in (
        ({"tip_grow": True}, "unknown classical detector parameter 'tip_grow'"),
        ({"free_tips": 1}, "'free_tips' must be true or false"),
        ({"tip_min_px": 12.5}, "'tip_min_px' must be an integer"),
        ({"normal_jump_deg": "7"}, "'normal_jump_deg' must be a number"),
        ({"normal_jump_deg": float("nan")}, "'normal_jump_deg' must be a number"),
        ({"surface_trim_pct": []}, "'surface_trim_pct' must be a list of numbers"),
    ):
        with pytest.raises(ValueError, match=match):
            get_detector("classical", params=bad)
        with pytest.raises(ValidationError, match=match):  # a typo in the setting stops the service at start
            Settings(detector_params=bad)
    with pytest.raises(ValueError, match="classical detector only"):
        get_detector("maskrcnn", weights="x.pt", params={"free_tips": False})
    with pytest.raises(ValidationError, match="detector=classical only"):
        Settings(detector="maskrcnn", detector_params={"free_tips": False})
    assert Settings(detector_params={"free_tips": False}).detector_params == {"free_tips": False}


def test_cli_measure_detects_with_detector_params(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    # `leafgrow measure` without masks: the classical detector, with the given parameter overrides
    from service.cli import main
    from tests.scanfiles import write_files

    paths = write_files(tmp_path / "s")
    args = ["measure", str(paths["cloud"]), "--image", str(paths["image"]), "--camera", str(paths["camera"]),
            "--format", "json"]  # fmt: skip
    assert main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main([*args, "--detector-params", '{"free_tips": false, "stub_cut": false}']) == 0
    tuned = json.loads(capsys.readouterr().out)
    assert len(plain["leaves"]) == len(tuned["leaves"]) == 2  # two leaves on bare soil: the same
    for a, b in zip(plain["leaves"], tuned["leaves"], strict=True):
        assert abs(a["length_mm"] - b["length_mm"]) < 0.5
