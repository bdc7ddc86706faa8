"""Mask R-CNN R50-FPN leaf detector (torchvision), the architecture of Xing et al.

torch/torchvision are imported only in this module (the core never imports torch). Nothing is ever
downloaded: the model is built with ``weights=None, weights_backbone=None`` and weights come from a local
leafgrow checkpoint, a ``torch.save``d dict::

    {"format": "leafgrow-maskrcnn-v1", "config": MaskRCNNConfig.to_dict(), "model": state_dict,
     "optimizer": state_dict | None, "iteration": int, "metrics": {"loss_history": [...], ...}}

* :class:`MaskRCNNDetector` (``detect(image, cloud=None) -> Detections``) loads such a checkpoint;
  missing, foreign, wrong-architecture or corrupt files raise :class:`DetectorWeightsError`.
* :func:`train` trains on a COCO export with the paper's augmentations (rot90, horizontal/vertical
  flips, brightness/contrast), with a tqdm bar, periodic checkpoints and resume.
* :func:`evaluate` gives COCO AP / AP50 / AP75 (pycocotools, segm) and recall/precision at IoU 0.5.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from service.core.detection.base import LEAF_LABEL, Detections, masks_to_boxes
from service.core.detection.postprocess import postprocess
from service.core.types import ScanCloud

CHECKPOINT_FORMAT = "leafgrow-maskrcnn-v1"
ARCHITECTURE = "torchvision.maskrcnn_resnet50_fpn"
MASKRCNN_VERSION = "1.0.0"
# a training budget (max_minutes) is planned from the speed of PROBE_ITERATIONS iterations, timed after
# the first PROBE_SKIP (which include the device's warm-up: cuDNN autotuning, allocator growth)
PROBE_SKIP = 3
PROBE_ITERATIONS = 10


class DetectorWeightsError(ValueError):
    """A weights file is missing, is not a leafgrow Mask R-CNN checkpoint, does not fit the architecture,
    or is corrupt."""


@dataclass(frozen=True)
class MaskRCNNConfig:
    """Architecture/input parameters stored in every checkpoint (defaults = torchvision/Detectron2's)."""

    min_size: int = 800
    max_size: int = 1333
    trainable_layers: int = 5  # backbone stages trained (5 = all: there is no pretrained backbone here)
    rpn_pre_nms_top_n_train: int = 2000
    rpn_pre_nms_top_n_test: int = 1000
    rpn_post_nms_top_n_train: int = 2000
    rpn_post_nms_top_n_test: int = 1000
    rpn_batch_size_per_image: int = 256
    box_batch_size_per_image: int = 512
    box_detections_per_img: int = 100
    backbone_weights: str | None = None  # optional local ImageNet ResNet-50 state dict (training only)

    @classmethod
    def small(cls) -> MaskRCNNConfig:
        """A tiny configuration for tests and CPU smoke runs (128 px inputs, few proposals)."""
        return cls(
            min_size=128,
            max_size=128,
            rpn_pre_nms_top_n_train=200,
            rpn_pre_nms_top_n_test=100,
            rpn_post_nms_top_n_train=100,
            rpn_post_nms_top_n_test=50,
            rpn_batch_size_per_image=64,
            box_batch_size_per_image=64,
            box_detections_per_img=50,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MaskRCNNConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise DetectorWeightsError(f"checkpoint config has unknown keys {sorted(unknown)}")
        return cls(**d)


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def build_model(config: MaskRCNNConfig | None = None) -> Any:
    """torchvision ``maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=2)``."""
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    c = config or MaskRCNNConfig()
    model = maskrcnn_resnet50_fpn(
        weights=None,
        weights_backbone=None,
        num_classes=2,
        min_size=c.min_size,
        max_size=c.max_size,
        rpn_pre_nms_top_n_train=c.rpn_pre_nms_top_n_train,
        rpn_pre_nms_top_n_test=c.rpn_pre_nms_top_n_test,
        rpn_post_nms_top_n_train=c.rpn_post_nms_top_n_train,
        rpn_post_nms_top_n_test=c.rpn_post_nms_top_n_test,
        rpn_batch_size_per_image=c.rpn_batch_size_per_image,
        box_batch_size_per_image=c.box_batch_size_per_image,
        box_detections_per_img=c.box_detections_per_img,
    )
    if not 0 <= c.trainable_layers <= 5:
        raise ValueError(f"trainable_layers must be in 0..5, got {c.trainable_layers}")
    trainable = ["layer4", "layer3", "layer2", "layer1", "conv1"][: c.trainable_layers]
    if c.trainable_layers == 5:
        trainable.append("bn1")
    for name, p in model.backbone.body.named_parameters():
        if all(not name.startswith(t) for t in trainable):
            p.requires_grad_(False)
    return model


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_checkpoint(path: str | Path, *, map_location: str = "cpu") -> dict[str, Any]:
    """Read and validate a leafgrow checkpoint (format and config; the state dict is checked on load)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise DetectorWeightsError(f"weights file not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for truncated/garbage files
        raise DetectorWeightsError(f"weights file {path} is corrupt or not a torch file: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise DetectorWeightsError(
            f"{path} is not a leafgrow Mask R-CNN checkpoint (format {got!r}, expected {CHECKPOINT_FORMAT!r})"
        )
    if not isinstance(ckpt.get("model"), dict) or not isinstance(ckpt.get("config"), dict):
        raise DetectorWeightsError(f"{path}: checkpoint lacks 'model' or 'config'")
    MaskRCNNConfig.from_dict(ckpt["config"])
    return ckpt


def _load_state(model: Any, state: dict[str, Any], path: Path | str) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        msg = str(e).replace("\n", " ")
        raise DetectorWeightsError(
            f"{path}: weights do not match the {ARCHITECTURE} (2 classes) architecture: {msg[:400]}"
        ) from e


def save_checkpoint(
    path: str | Path,
    model: Any,
    config: MaskRCNNConfig,
    *,
    optimizer: Any = None,
    iteration: int = 0,
    metrics: dict[str, Any] | None = None,
) -> None:
    """Write a checkpoint atomically (temporary file + rename)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "architecture": ARCHITECTURE,
        "config": config.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "iteration": int(iteration),
        "metrics": metrics or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


class MaskRCNNDetector:
    """Leaf detector from a local leafgrow Mask R-CNN checkpoint.

    detect(image (H, W, 3) uint8, cloud ignored) -> Detections with bool masks, after
    :func:`postprocess` (mask threshold, min area, mask-IoU duplicate suppression).
    """

    name = "maskrcnn"
    version = MASKRCNN_VERSION

    def __init__(
        self,
        weights_path: str | Path,
        device: str | None = None,
        score_threshold: float = 0.5,
        *,
        mask_threshold: float = 0.5,
        min_area_px: int = 50,
        nms_iou: float = 0.5,
        max_detections: int = 100,
    ) -> None:
        import torch

        self.device = torch.device(device or default_device())
        self.weights_path = Path(weights_path)
        ckpt = load_checkpoint(self.weights_path)
        self.config = MaskRCNNConfig.from_dict(ckpt["config"])
        self.model = build_model(replace(self.config, backbone_weights=None))
        _load_state(self.model, ckpt["model"], self.weights_path)
        self.model.to(self.device).eval()
        self.iteration = int(ckpt.get("iteration", 0))
        self.metrics = dict(ckpt.get("metrics") or {})
        self.weights_sha256: str | None = file_sha256(self.weights_path)
        self.score_threshold = float(score_threshold)
        self.mask_threshold = float(mask_threshold)
        self.min_area_px = int(min_area_px)
        self.nms_iou = float(nms_iou)
        self.max_detections = int(max_detections)

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "version": self.version, "weights_sha256": self.weights_sha256,
                "iteration": self.iteration, "config": self.config.to_dict()}  # fmt: skip

    def detect(self, image: np.ndarray, cloud: ScanCloud | None = None) -> Detections:
        import torch

        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        x = torch.from_numpy(np.array(image[..., :3], copy=True)).permute(2, 0, 1).float().div(255.0)
        with torch.inference_mode():
            out = self.model([x.to(self.device)])[0]
            keep = out["scores"] >= self.score_threshold
            masks = (out["masks"][keep, 0] >= self.mask_threshold).cpu().numpy()
            scores = out["scores"][keep].cpu().numpy().astype(np.float64)
            labels = out["labels"][keep].cpu().numpy().astype(np.int64)
        det = Detections(
            masks=masks.reshape(-1, h, w),
            boxes=masks_to_boxes(masks.reshape(-1, h, w)),
            scores=scores,
            labels=labels,
            detector=self.name,
            detector_version=self.version,
            weights_sha256=self.weights_sha256,
        )
        det = det[det.labels == LEAF_LABEL]
        return postprocess(
            det,
            mask_threshold=self.mask_threshold,
            min_area_px=self.min_area_px,
            nms_iou=self.nms_iou,
            max_detections=self.max_detections,
        )


# ----------------------------------------------------------------------------------------- training


class _TrainSet:
    """COCO images and masks resized once to the model's input scale and kept in memory (masks bit-packed)."""

    def __init__(self, coco_json: str | Path, images_dir: str | Path, config: MaskRCNNConfig) -> None:
        from PIL import Image

        from service.adapters.coco_dataset import read_coco

        ds = read_coco(coco_json, images_dir)
        if len(ds) == 0:
            raise ValueError(f"{coco_json}: no images to train on")
        self.items: list[tuple[np.ndarray, np.ndarray, tuple[int, int, int]]] = []
        for i in range(len(ds)):
            img = ds.load_image(i)
            masks = ds.masks(i)
            h, w = img.shape[:2]
            s = min(config.min_size / min(h, w), config.max_size / max(h, w))
            if s < 1.0:
                nh, nw = max(1, round(h * s)), max(1, round(w * s))
                img = np.asarray(Image.fromarray(img).resize((nw, nh), Image.Resampling.BILINEAR))
                if masks.shape[0]:
                    masks = np.stack(
                        [
                            np.asarray(Image.fromarray(m).resize((nw, nh), Image.Resampling.NEAREST))
                            for m in masks
                        ]
                    )
                else:
                    masks = np.zeros((0, nh, nw), bool)
            n, mh, mw = masks.shape
            self.items.append((img, np.packbits(masks.reshape(n, -1), axis=1), (n, mh, mw)))

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Augmented (image (H, W, 3) float32 in [0, 1], masks (N, H, W) bool): the paper's rot90, h/v flips,
        brightness/contrast."""
        img, packed, (n, h, w) = self.items[i]
        masks = np.unpackbits(packed, axis=1, count=h * w).reshape(n, h, w).astype(bool)
        x = img.astype(np.float32) / 255.0
        k = int(rng.integers(4))
        if k:
            x = np.rot90(x, k, axes=(0, 1))
            masks = np.rot90(masks, k, axes=(1, 2))
        if rng.random() < 0.5:
            x, masks = x[:, ::-1], masks[:, :, ::-1]
        if rng.random() < 0.5:
            x, masks = x[::-1], masks[:, ::-1]
        brightness = float(rng.uniform(0.8, 1.2))
        contrast = float(rng.uniform(0.8, 1.2))
        mean = float(x.mean())
        x = np.clip((x - mean) * contrast + mean * brightness, 0.0, 1.0)
        return np.ascontiguousarray(x), np.ascontiguousarray(masks)


def _target(masks: np.ndarray, torch: Any, device: Any) -> dict[str, Any]:
    boxes = masks_to_boxes(masks)
    ok = ((boxes[:, 2] - boxes[:, 0]) >= 1) & ((boxes[:, 3] - boxes[:, 1]) >= 1)
    masks, boxes = masks[ok], boxes[ok]
    return {
        "boxes": torch.as_tensor(boxes, dtype=torch.float32, device=device).reshape(-1, 4),
        "labels": torch.full((len(boxes),), LEAF_LABEL, dtype=torch.int64, device=device),
        "masks": torch.as_tensor(masks.astype(np.uint8), device=device),
    }


def _lr_at(it: int, base: float, total: int, warmup: int) -> float:
    f = 1.0
    if it < warmup:
        f = 0.001 + (1.0 - 0.001) * it / warmup
    for m in (0.75, 0.9):  # step decay at 75 % and 90 % of the schedule (Detectron2 style)
        if it >= int(m * total):
            f *= 0.1
    return base * f


def planned_iterations(
    done: int, seconds_left: float, seconds_per_iteration: float, most: int, budget_s: float
) -> int:
    """The schedule length that fits a training budget: the ``done`` iterations plus as many as fit in
    ``seconds_left`` at the measured speed, less a margin for the final checkpoint (5 % of the budget,
    at most 5 s), and at most ``most``."""
    margin = min(5.0, 0.05 * budget_s)
    if not (seconds_per_iteration > 0 and math.isfinite(seconds_per_iteration)):
        return most
    fit = done + int(max(seconds_left - margin, 0.0) / seconds_per_iteration)
    return max(done, min(most, fit))


def train(
    coco_json: str | Path,
    images_dir: str | Path,
    out_path: str | Path,
    *,
    iterations: int = 6000,
    batch_size: int = 2,
    lr: float = 0.01,
    config: MaskRCNNConfig | None = None,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    checkpoint_every: int = 500,
    device: str | None = None,
    warmup: int | None = None,
    clip_grad_norm: float = 10.0,
    max_minutes: float | None = None,
    amp: bool = False,
) -> list[float]:
    """Train Mask R-CNN R50-FPN on a COCO export; returns the per-iteration total loss (whole history when
    resuming).

    SGD (momentum 0.9, weight decay 1e-4), linear warm-up, steps x0.1 at 75 % and 90 % of ``iterations``.
    With ``resume`` and an existing ``out_path``, continues from its iteration with its config, model and
    optimizer state. A checkpoint is written every ``checkpoint_every`` iterations and at the end.

    max_minutes : a wall-clock budget for this call. After ``PROBE_ITERATIONS`` timed iterations (past the
        first few, which include the device's warm-up) the schedule is re-planned to the iterations that
        fit the budget (at most ``iterations``): warm-up and the x0.1 steps then fall at 75 % and 90 % of
        the planned count, so a short run still ends at the small learning rate. Should the speed drop
        later, training still stops at the budget (``stopped_at_budget``; the checkpoint's ``iteration``
        is then short of the schedule). The checkpoint's metrics record ``iterations`` (the schedule),
        ``planned_iterations`` (asked for) and ``seconds_per_iteration``; resuming re-plans the remaining
        iterations for the new call's budget.
    amp : mixed precision (``torch.autocast``): bfloat16 on the CPU and on GPUs that support it, float16
        with a gradient scaler on older GPUs. About twice as fast on recent GPUs; losses stay float32.
    """
    import time

    import torch

    out_path = Path(out_path)
    if iterations < 1:
        raise ValueError("iterations must be >= 1")
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    if max_minutes is not None and not (math.isfinite(max_minutes) and max_minutes > 0):
        raise ValueError("max_minutes must be a positive number of minutes")
    dev = torch.device(device or default_device())
    ckpt: dict[str, Any] | None = None
    if resume and out_path.exists():
        ckpt = load_checkpoint(out_path)
        config = MaskRCNNConfig.from_dict(ckpt["config"])
    config = config or MaskRCNNConfig()
    torch.manual_seed(seed)
    model = build_model(config)
    if ckpt is None and config.backbone_weights:
        state = torch.load(config.backbone_weights, map_location="cpu", weights_only=True)
        missing, _ = model.backbone.body.load_state_dict(state, strict=False)
        if len(missing) > 10:
            raise DetectorWeightsError(f"{config.backbone_weights} is not a ResNet-50 state dict")
    model.to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=1e-4)
    start = 0
    history: list[float] = []
    if ckpt is not None:
        _load_state(model, ckpt["model"], out_path)
        if ckpt.get("optimizer"):
            opt.load_state_dict(ckpt["optimizer"])
        start = int(ckpt.get("iteration", 0))
        history = [float(v) for v in (ckpt.get("metrics") or {}).get("loss_history", [])][:start]
    data = _TrainSet(coco_json, images_dir, config)
    warm = min(100, max(1, iterations // 10)) if warmup is None else max(1, warmup)
    rng = np.random.default_rng([seed, start])
    amp_dtype = None
    scaler: Any = None
    if amp:
        bf16 = dev.type != "cuda" or torch.cuda.is_bf16_supported()
        amp_dtype = torch.bfloat16 if bf16 else torch.float16
        if not bf16:
            scaler = torch.amp.GradScaler("cuda")
    model.train()
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=iterations, initial=start, desc="train maskrcnn", unit="it")
    total = iterations  # the schedule; a budget re-plans it once the speed is known
    t_begin = time.monotonic()
    deadline = None if max_minutes is None else t_begin + 60.0 * max_minutes
    probe_from = start + PROBE_SKIP
    t_probe = t_begin
    per_it = math.nan
    stopped = False  # the budget ran out before the planned schedule did

    def _save(it: int) -> None:
        save_checkpoint(
            out_path, model, config, optimizer=opt, iteration=it,
            metrics={"loss_history": history, "seed": seed, "lr": lr, "batch_size": batch_size,
                     "iterations": total, "planned_iterations": iterations, "max_minutes": max_minutes,
                     "stopped_at_budget": stopped, "amp": bool(amp), "seconds_per_iteration": per_it},
        )  # fmt: skip

    try:
        it = start
        while it < total:
            if deadline is not None:
                now = time.monotonic()
                if it == probe_from:
                    t_probe = now
                elif it == probe_from + PROBE_ITERATIONS:
                    per_it = (now - t_probe) / PROBE_ITERATIONS
                    total = planned_iterations(it, deadline - now, per_it, iterations, 60.0 * max_minutes)
                    if warmup is None:  # the default warm-up, a tenth of the schedule, follows it
                        warm = min(warm, max(1, total // 10))
                    if bar is not None:
                        bar.total = total
                        bar.refresh()
                    if it >= total:
                        break
                if now >= deadline:  # slower than planned: stop at the budget, short of the schedule
                    stopped = True
                    break
            for g in opt.param_groups:
                g["lr"] = _lr_at(it, lr, total, warm)
            idx = rng.integers(len(data), size=batch_size)
            images, targets = [], []
            for i in idx:
                x, m = data.sample(int(i), rng)
                images.append(torch.from_numpy(x).permute(2, 0, 1).to(dev))
                targets.append(_target(m, torch, dev))
            if amp_dtype is not None:
                with torch.autocast(device_type=dev.type, dtype=amp_dtype):
                    losses = model(images, targets)
            else:
                losses = model(images, targets)
            loss = sum(losses.values())
            loss_value = float(loss.detach())
            if not math.isfinite(loss_value):
                raise FloatingPointError(f"loss is {loss_value} at iteration {it}; lower --lr")
            opt.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(loss).backward()
                scaler.unscale_(opt)
            else:
                loss.backward()
            if clip_grad_norm:
                torch.nn.utils.clip_grad_norm_(params, clip_grad_norm)
            if scaler is not None:
                scaler.step(opt)
                scaler.update()
            else:
                opt.step()
            history.append(loss_value)
            it += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{history[-1]:.3f}", lr=f"{opt.param_groups[0]['lr']:.2g}")
            if checkpoint_every and it % checkpoint_every == 0 and it < total:
                _save(it)
        if deadline is not None and not math.isfinite(per_it) and it > start:
            per_it = (time.monotonic() - t_begin) / (it - start)  # stopped before the probe ended
        _save(max(it, start))
    finally:
        if bar is not None:
            bar.close()
    return history


def evaluate(
    coco_json: str | Path, images_dir: str | Path, detector: Any, *, progress: bool = False
) -> dict[str, Any]:
    """COCO AP / AP50 / AP75 (segm) and recall/precision at IoU 0.5 of any detector on a COCO set."""
    from service.adapters.coco_dataset import evaluate_coco

    return evaluate_coco(coco_json, images_dir, detector, progress=progress)
