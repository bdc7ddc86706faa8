"""Mask R-CNN adapter: tiny training run on CPU, checkpoint round trip, resume, weight-file errors."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core" / "detection"))
from detection_scene import demo_scene  # noqa: E402

from service.adapters.coco_dataset import write_coco  # noqa: E402
from service.adapters.maskrcnn import (  # noqa: E402
    CHECKPOINT_FORMAT,
    DetectorWeightsError,
    MaskRCNNConfig,
    MaskRCNNDetector,
    build_model,
    evaluate,
    load_checkpoint,
    planned_iterations,
    save_checkpoint,
    train,
)
from service.core.detection import Detections, LeafDetector  # noqa: E402

pytestmark = pytest.mark.torch
ITERS = 6
TINY = dataclasses.replace(
    MaskRCNNConfig.small(), min_size=64, max_size=96, trainable_layers=0
)  # fast on CPU


@pytest.fixture(scope="module")
def coco_set(tmp_path_factory):  # type: ignore[no-untyped-def]
    from PIL import Image

    d = tmp_path_factory.mktemp("coco")
    items = []
    for seed in range(2):
        sc = demo_scene(h=60, w=96, seed=seed)
        Image.fromarray(sc.image).save(d / f"scan{seed}.png")
        items.append((f"scan{seed}.png", sc.labels))
    write_coco(d / "ann.json", items)
    return d / "ann.json", d


@pytest.fixture(scope="module")
def trained(coco_set, tmp_path_factory):  # type: ignore[no-untyped-def]
    torch.set_num_threads(2)
    ann, images = coco_set
    out = tmp_path_factory.mktemp("model") / "model.pt"
    history = train(
        ann, images, out, iterations=ITERS, batch_size=1, lr=0.01, config=TINY, seed=0,
        resume=False, progress=False, checkpoint_every=4,
    )  # fmt: skip
    return out, history


def test_training_loss_falls(trained) -> None:  # type: ignore[no-untyped-def]
    out, history = trained
    assert len(history) == ITERS and all(np.isfinite(history))
    assert np.mean(history[-3:]) < 0.8 * np.mean(history[:3])
    ckpt = load_checkpoint(out)
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["iteration"] == ITERS
    assert ckpt["config"]["min_size"] == 64 and ckpt["optimizer"] is not None
    assert ckpt["metrics"]["loss_history"] == pytest.approx(history)


def test_save_load_predict_round_trip(trained, coco_set, tmp_path) -> None:  # type: ignore[no-untyped-def]
    out, _ = trained
    from PIL import Image

    image = np.asarray(Image.open(coco_set[1] / "scan0.png").convert("RGB"))
    a = MaskRCNNDetector(out, device="cpu", score_threshold=0.0)
    assert isinstance(a, LeafDetector) and a.name == "maskrcnn" and len(a.weights_sha256 or "") == 64
    da = a.detect(image)
    assert isinstance(da, Detections) and da.masks.shape[1:] == image.shape[:2] and da.masks.dtype == bool
    # re-save the loaded model and load that copy: identical predictions
    copy = tmp_path / "copy.pt"
    save_checkpoint(copy, a.model, a.config, iteration=a.iteration)
    db = MaskRCNNDetector(copy, device="cpu", score_threshold=0.0).detect(image)
    assert len(da) == len(db)
    np.testing.assert_array_equal(da.masks, db.masks)
    np.testing.assert_allclose(da.scores, db.scores)
    np.testing.assert_allclose(da.boxes, db.boxes)
    assert da.info()["weights_sha256"] == a.weights_sha256


def test_resume_continues_from_the_checkpoint(trained, coco_set, tmp_path) -> None:  # type: ignore[no-untyped-def]
    import shutil

    out, history = trained
    ann, images = coco_set
    resumed = tmp_path / "resumed.pt"
    shutil.copy(out, resumed)
    h2 = train(ann, images, resumed, iterations=ITERS + 1, batch_size=1, lr=0.01, seed=0, resume=True,
               progress=False)  # fmt: skip
    assert len(h2) == ITERS + 1 and h2[:ITERS] == pytest.approx(history)
    assert load_checkpoint(resumed)["iteration"] == ITERS + 1


def test_planned_iterations_fit_the_budget() -> None:
    # 13 done, 100 s left at 0.5 s each, less the 5 s margin: 13 + 190
    assert planned_iterations(13, 100.0, 0.5, 10_000, 420.0) == 203
    assert planned_iterations(13, 100.0, 0.5, 50, 420.0) == 50  # never more than asked for
    assert planned_iterations(13, 2.0, 0.5, 10_000, 420.0) == 13  # nothing more fits: stop now
    assert planned_iterations(13, 10.0, 0.5, 10_000, 6.0) == 13 + 19  # margin 5 % of a short budget
    assert planned_iterations(13, 10.0, float("nan"), 77, 6.0) == 77  # no speed measured: the request


def test_training_budget_replans_the_schedule(coco_set, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import time

    from service.adapters.maskrcnn import PROBE_ITERATIONS, PROBE_SKIP

    ann, images = coco_set
    clock = {"t": 1000.0, "step": 0.1}

    def fake_monotonic() -> float:  # every reading is 0.1 s after the last: one iteration = 0.1 s
        clock["t"] += clock["step"]
        return clock["t"]

    monkeypatch.setattr(time, "monotonic", fake_monotonic)
    out = tmp_path / "budget.pt"
    hist = train(ann, images, out, iterations=100_000, batch_size=1, lr=0.01, config=TINY, seed=0,
                 progress=False, checkpoint_every=0, max_minutes=0.05)  # fmt: skip
    m = load_checkpoint(out)["metrics"]
    probe_end = PROBE_SKIP + PROBE_ITERATIONS
    # 3 s budget: the probe ends 1.4 s in (the start, then one reading per iteration), 1.6 s are left,
    # less the 0.15 s margin: 14 more iterations of 0.1 s
    assert len(hist) == m["iterations"] == probe_end + 14 and m["planned_iterations"] == 100_000
    assert not m["stopped_at_budget"] and m["seconds_per_iteration"] == pytest.approx(0.1)
    assert all(np.isfinite(hist))
    # the schedule (warm-up and steps) was re-planned to those 27: the last ran at 1 % of the rate
    assert load_checkpoint(out)["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.01 * 0.01)
    # the machine slows down after the probe: training stops at the budget, short of its schedule
    clock.update(t=1000.0, step=0.1)
    readings = {"n": 0}

    def slowing() -> float:
        readings["n"] += 1
        clock["t"] += 0.1 if readings["n"] <= probe_end + 3 else 1.0
        return clock["t"]

    monkeypatch.setattr(time, "monotonic", slowing)
    hist2 = train(ann, images, tmp_path / "slow.pt", iterations=100_000, batch_size=1, lr=0.01, config=TINY,
                  seed=0, progress=False, checkpoint_every=0, max_minutes=0.05)  # fmt: skip
    m2 = load_checkpoint(tmp_path / "slow.pt")["metrics"]
    assert m2["stopped_at_budget"] and len(hist2) < m2["iterations"] == probe_end + 14


def test_mixed_precision_trains_on_the_cpu(coco_set, tmp_path) -> None:  # type: ignore[no-untyped-def]
    ann, images = coco_set
    out = tmp_path / "amp.pt"
    hist = train(ann, images, out, iterations=3, batch_size=1, lr=0.01, config=TINY, seed=0,
                 progress=False, amp=True)  # fmt: skip
    assert len(hist) == 3 and all(np.isfinite(hist))
    ckpt = load_checkpoint(out)
    assert ckpt["metrics"]["amp"] is True
    # the weights stay float32: the checkpoint loads and predicts like any other
    assert all(v.dtype == torch.float32 for v in ckpt["model"].values() if v.is_floating_point())
    det = MaskRCNNDetector(out, device="cpu", score_threshold=0.0)
    assert det.detect(np.zeros((60, 96, 3), np.uint8)).masks.shape[1:] == (60, 96)


def test_training_budget_must_be_positive(coco_set, tmp_path) -> None:  # type: ignore[no-untyped-def]
    ann, images = coco_set
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="max_minutes"):
            train(ann, images, tmp_path / "x.pt", iterations=1, config=TINY, progress=False, max_minutes=bad)


def test_evaluate_reports_coco_metrics(trained, coco_set) -> None:  # type: ignore[no-untyped-def]
    out, _ = trained
    res = evaluate(*coco_set, MaskRCNNDetector(out, device="cpu", score_threshold=0.05))
    for k in ("AP", "AP50", "AP75", "recall50", "precision50", "seconds_per_image"):
        assert k in res
    assert 0.0 <= res["AP"] <= 100.0 and res["n_truth"] == 14


def test_weight_file_errors(tmp_path, trained) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(DetectorWeightsError, match="not found"):
        MaskRCNNDetector(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a checkpoint" * 100)
    with pytest.raises(DetectorWeightsError, match="corrupt"):
        MaskRCNNDetector(garbage)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(trained[0].read_bytes()[:5000])
    with pytest.raises(DetectorWeightsError, match="corrupt"):
        MaskRCNNDetector(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, foreign)
    with pytest.raises(DetectorWeightsError, match="not a leafgrow Mask R-CNN checkpoint"):
        MaskRCNNDetector(foreign)
    wrong = tmp_path / "wrong_arch.pt"
    cfg = MaskRCNNConfig.small()
    torch.save(
        {"format": CHECKPOINT_FORMAT, "config": cfg.to_dict(), "model": {"backbone.x": torch.zeros(2)}}, wrong
    )
    with pytest.raises(DetectorWeightsError, match="do not match"):
        MaskRCNNDetector(wrong)
    bad_cfg = tmp_path / "bad_cfg.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "config": {"layers": 7}, "model": {}}, bad_cfg)
    with pytest.raises(DetectorWeightsError, match="unknown keys"):
        MaskRCNNDetector(bad_cfg)
    assert issubclass(DetectorWeightsError, ValueError)


def test_model_is_the_paper_architecture() -> None:
    model = build_model(MaskRCNNConfig.small())
    assert type(model).__name__ == "MaskRCNN"
    assert type(model.backbone.body).__name__ == "IntermediateLayerGetter"
    assert model.roi_heads.box_predictor.cls_score.out_features == 2  # background + leaf
    assert model.roi_heads.mask_predictor.mask_fcn_logits.out_channels == 2
    n_params = sum(p.numel() for p in model.parameters())
    assert 40e6 < n_params < 50e6  # R50-FPN Mask R-CNN: about 44 M parameters


def test_cli_train_and_eval(coco_set, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from service.cli import main

    ann, images = coco_set
    out = tmp_path / "cli.pt"
    rc = main(["train-detector", "--coco", str(ann), "--images", str(images), "--out", str(out), "--small",
               "--min-size", "64", "--max-size", "96", "--iterations", "1", "--batch-size", "1", "--no-progress",
               "--threads", "2", "--max-minutes", "5", "--amp"])  # fmt: skip
    assert rc == 0 and out.is_file()
    assert load_checkpoint(out)["metrics"]["amp"] is True
    assert main(["eval-detector", "--coco", str(ann), "--images", str(images), "--weights", str(out)]) == 0
    assert "AP50" in capsys.readouterr().out
    assert (
        main(
            [
                "eval-detector",
                "--coco",
                str(ann),
                "--images",
                str(images),
                "--weights",
                str(tmp_path / "x.pt"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "weights file not found" in err and "Traceback" not in err
