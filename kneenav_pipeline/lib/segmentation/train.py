"""Training and checkpoints of the bone segmentation and landmark networks (prediction:
:mod:`.predict`).

Three heads share the code: "softmax" (bone classes; loss CE + (1 - soft Dice) over the classes,
the thesis's, optionally with class-weighted CE), "sigmoid" (one binary landmark channel; loss BCE +
(1 - soft Dice)) and "heatmap" (one channel per target point of the knee's landmarks, read by
its soft-argmax and presence: :mod:`.heatmaps`; the crops are placed by the bone label). Adam,
albumentations augmentation, deterministic for a seed (torch, numpy and albumentations seeded; one
process). Images are resized to the configured input size (H, W;
multiples of 32) and normalised with the ImageNet statistics the VGG11 encoder expects; predictions
are resized back to the frame. With ``roi_share > 0`` a share of the training images are crops of
the knee region (:mod:`.roi`) and prediction runs twice: the whole frame, then the crop around the
bones it found, pasted back.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..images import read_rgb
from .config import Sample, TrainConfig
from .labels import load_label
from .predict import evaluate


@dataclass
class TrainResult:
    model: object
    history: list[dict] = field(default_factory=list)   # per epoch: loss, val metrics, seconds
    seconds: float = 0.0


def resolve_device(device: str = "auto") -> str:
    """"auto" -> "cuda" when torch sees a GPU, else "cpu"."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("device cuda requested but torch sees no GPU")
    return device


def fingerprint(samples: list[Sample]) -> str:
    """SHA-256 over the training data: every image's and label's bytes, in order."""
    h = hashlib.sha256()
    for s in samples:
        h.update(Path(s.image).read_bytes())
        h.update(s.label.tobytes() if isinstance(s.label, np.ndarray) else Path(s.label).read_bytes())
    return h.hexdigest()


def code_version() -> str:
    """Hash of the segmentation source files: a checkpoint says which code trained it."""
    h = hashlib.sha256()
    for p in sorted(Path(__file__).parent.glob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def _augmenter(cfg: TrainConfig):
    import albumentations as A

    if not cfg.augment:
        return None
    # a mirrored knee is the other side's knee: it swaps medial and lateral, so landmark (sigmoid)
    # models train without horizontal flips; bone classes do not care
    flips = [A.HorizontalFlip(p=0.5)] if cfg.head == "softmax" else []
    # heatmap targets are points: moved with the image as keypoints (kept when they leave it;
    # heatmaps.point_targets then marks them not visible)
    points = A.KeypointParams(format="xy", label_fields=["channels"], remove_invisible=False) \
        if cfg.head == "heatmap" else None
    return A.Compose([
        *flips,
        A.Affine(translate_percent=(-0.08, 0.08), scale=(0.85, 1.15), rotate=(-15, 15), p=0.7),
        A.RandomBrightnessContrast(brightness_limit=0.2, contrast_limit=0.2, p=0.5),
    ], keypoint_params=points, seed=cfg.seed)


class TrainingDataset:
    """The training samples as (image tensor, label tensor) pairs at the input size: ROI crops (a
    ``roi_share`` of them), then augmentation when ``augment`` (image and label moved together)."""

    def __init__(self, samples: list[Sample], cfg: TrainConfig, augment: bool):
        self.samples, self.cfg = samples, cfg
        self.aug = _augmenter(cfg) if augment else None
        self.rng = np.random.default_rng(cfg.seed)     # ROI crops (one process: deterministic order)
        self.roi = cfg.roi()

    def _crop_box(self, place: np.ndarray) -> tuple[int, int, int, int] | None:
        """A jittered knee-ROI box (around ``place``'s nonzero pixels) for ``roi_share`` of the
        samples, else None (drawn for every sample, so the stream does not depend on which frames
        have bone)."""
        from .roi import jitter_box, mask_box

        u = self.rng.random()
        if self.roi is None or u >= self.cfg.roi_share:
            return None
        h, w = self.cfg.input_size
        box = mask_box(place, w / h, self.roi)
        return None if box is None else jitter_box(box, place.shape[:2], self.rng)

    def _crop(self, rgb: np.ndarray, label: np.ndarray):
        box = self._crop_box(label)
        if box is None:
            return rgb, label
        x0, y0, x1, y1 = box
        return rgb[y0:y1, x0:x1], label[y0:y1, x0:x1]

    def __len__(self):
        return len(self.samples)

    def _heatmap_item(self, s: Sample):
        """(image, (K,3) keypoint targets) of a heatmap sample: its points mirrored, cropped, resized and
        augmented with the image (:func:`.heatmaps.point_targets`)."""
        import cv2

        from .heatmaps import point_targets

        if s.points is None:
            raise InputError(f"heatmap sample {s.key or s.image} has no target points")
        rgb = read_rgb(s.image)
        H, W = rgb.shape[:2]
        place = load_label(s.roi_mask) if s.roi_mask is not None else np.ones((H, W), np.uint8)
        if place.shape != (H, W):
            place = cv2.resize(place, (W, H), interpolation=cv2.INTER_NEAREST)
        pts = [(c, float(p[0]), float(p[1])) for c, p in enumerate(s.points) if p is not None and np.all(np.isfinite(p))]
        if s.mirror:
            rgb, place = np.ascontiguousarray(rgb[:, ::-1]), np.ascontiguousarray(place[:, ::-1])
            pts = [(c, W - 1 - u, v) for c, u, v in pts]
        if self.cfg.upright:
            from .roi import apply_affine, warp_upright

            rgb, place, A = warp_upright(rgb, place)
            pts = [(c, *apply_affine(A, [(u, v)])[0]) for c, u, v in pts]
        x0, y0, x1, y1 = self._crop_box(place) or (0, 0, W, H)
        h, w = self.cfg.input_size
        sx, sy = w / (x1 - x0), h / (y1 - y0)
        rgb = cv2.resize(rgb[y0:y1, x0:x1], (w, h), interpolation=cv2.INTER_AREA)
        # pixel centres map to pixel centres: (u + 0.5) * scale - 0.5
        xy = [((u - x0 + 0.5) * sx - 0.5, (v - y0 + 0.5) * sy - 0.5) for _, u, v in pts]
        chans = [c for c, _, _ in pts]
        if self.aug is not None:
            out = self.aug(image=rgb, keypoints=np.array(xy, np.float32).reshape(-1, 2), channels=chans)
            rgb, xy, chans = out["image"], [tuple(k[:2]) for k in out["keypoints"]], [int(c) for c in out["channels"]]
        target = point_targets(zip(chans, xy), len(s.points), (h, w))
        target[list(s.unknown), 2] = -1.0           # heatmaps.heatmap_loss: no presence target
        return rgb, target

    def __getitem__(self, i):
        import cv2
        import torch

        from .model import to_tensor

        s = self.samples[i]
        h, w = self.cfg.input_size
        if self.cfg.head == "heatmap":
            rgb, target = self._heatmap_item(s)
            return to_tensor(rgb, (h, w)), torch.from_numpy(target)
        rgb, label = read_rgb(s.image), load_label(s.label)
        if label.shape != rgb.shape[:2]:
            label = cv2.resize(label, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
        rgb, label = self._crop(rgb, label)
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        if self.cfg.head == "sigmoid":
            # thin landmark bands and discs survive the downscale by area coverage, not nearest pixel
            label = (cv2.resize(label.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) >= 0.25).astype(np.uint8)
        else:
            label = cv2.resize(label, (w, h), interpolation=cv2.INTER_NEAREST)
        if self.aug is not None:
            out = self.aug(image=rgb, mask=label)
            rgb, label = out["image"], out["mask"]
        return to_tensor(rgb, (h, w)), torch.from_numpy(label.astype(np.int64))


def dice_ce_loss(logits, target, num_classes: int, class_weights: str = "none"):
    """CE + (1 - mean soft Dice over classes), the thesis's loss. ``class_weights="inverse_sqrt"``
    weights the CE by 1/sqrt of each class's pixel share in the batch (normalised to mean 1 over
    the classes present), so a class covering 1 % of the pixels counts ~10x, not 100x."""
    import torch
    import torch.nn.functional as F

    weight = None
    if class_weights == "inverse_sqrt":
        share = torch.bincount(target.flatten(), minlength=num_classes).to(logits.dtype) / target.numel()
        w = torch.where(share > 0, share.clamp(min=1e-6).rsqrt(), torch.zeros_like(share))
        weight = (w * (share > 0).sum() / w.sum()).detach()
    ce = F.cross_entropy(logits, target, weight=weight)
    prob = logits.softmax(1)
    onehot = F.one_hot(target, num_classes).permute(0, 3, 1, 2).to(prob.dtype)
    inter = (prob * onehot).sum((0, 2, 3))
    denom = prob.sum((0, 2, 3)) + onehot.sum((0, 2, 3))
    dice = (2 * inter + 1.0) / (denom + 1.0)
    return ce + (1 - dice.mean())


def bce_dice_loss(logits, target, max_pos_weight: float = 50.0):
    """BCE + (1 - soft Dice) of one sigmoid channel (landmarks); ``target`` (N,H,W) in {0,1}.

    A landmark covers well under 1 % of a frame: plain BCE drives the output to all-background
    within a few epochs, so the positives are weighted by the batch's negative/positive ratio
    (at most ``max_pos_weight``)."""
    import torch
    import torch.nn.functional as F

    y = target.to(logits.dtype).unsqueeze(1)
    pos = y.sum()
    w = torch.clamp((y.numel() - pos) / torch.clamp(pos, min=1.0), 1.0, max_pos_weight)
    bce = F.binary_cross_entropy_with_logits(logits, y, pos_weight=w.detach())
    prob = logits.sigmoid()
    dice = (2 * (prob * y).sum() + 1.0) / (prob.sum() + y.sum() + 1.0)
    return bce + (1 - dice)


def _loss(logits, target, cfg: TrainConfig):
    if cfg.head == "heatmap":
        from .heatmaps import heatmap_loss

        return heatmap_loss(logits, target, cfg.heatmap_sigma_px, presence_maps=cfg.presence_maps,
                            line_channels=cfg.line_channels)
    if cfg.head == "sigmoid":
        return bce_dice_loss(logits, target)
    return dice_ce_loss(logits, target, cfg.num_classes, cfg.class_weights)


def build_model(cfg: TrainConfig, vgg11_weights: str | None = None, init_weights: str | None = None):
    """A UNet11 for ``cfg``: its encoder from ImageNet VGG11 weights, or every layer but the
    output from another UNet11's ``model.pt`` (``init_weights``), when given."""
    from .model import UNet11, load_unet_weights, load_vgg11_weights

    outputs = cfg.num_classes * (2 if cfg.head == "heatmap" and cfg.presence_maps else 1)
    model = UNet11(num_classes=outputs, num_filters=cfg.decoder_filters, dropout=cfg.dropout,
                   freeze_encoder=cfg.freeze_encoder, head=cfg.head)
    try:
        if init_weights:
            load_unet_weights(model, init_weights)
        elif vgg11_weights:
            load_vgg11_weights(model, vgg11_weights)
    except ValueError as e:
        raise InputError(str(e)) from None
    model.freeze_blocks(cfg.frozen_blocks)
    return model


def training_precision(precision: str, device_type: str, native_bf16: bool | None = None) -> str:
    """The arithmetic a training runs in: ``precision`` unless ``auto``; ``auto`` is ``bf16`` on a
    CPU with native bfloat16 (``runtime.cpu_has_native_bf16``: AVX512-BF16 or AMX, where mixed
    precision trained UNet11 2.7x faster at 96x128 and 4.8x at 256x320 than float32, batch 8), else
    ``fp32`` (on a GPU too: bfloat16 there is not measured yet)."""
    if precision != "auto":
        return precision
    if device_type != "cpu":
        return "fp32"
    from .runtime import cpu_has_native_bf16

    return "bf16" if (cpu_has_native_bf16() if native_bf16 is None else native_bf16) else "fp32"


def epochs_for_steps(epochs: int, samples: int, batch_size: int, *, min_steps: int = 1,
                     max_steps: int | None = None) -> int:
    """``epochs``, raised to give at least ``min_steps`` optimizer steps and cut to give at most
    ``max_steps`` (None: no cap; at least one epoch), for ``samples`` training samples in batches
    of ``batch_size`` (a short last batch is a step)."""
    per_epoch = -(-samples // batch_size)
    epochs = max(epochs, -(-min_steps // per_epoch))
    return epochs if max_steps is None else max(1, min(epochs, max_steps // per_epoch))


def train_model(train: list[Sample], cfg: TrainConfig, *, val: list[Sample] | None = None,
                vgg11_weights: str | None = None, init_weights: str | None = None, device: str = "auto",
                log=print) -> TrainResult:
    """Train a UNet11 on ``train``; evaluate on ``val`` after each epoch when given.

    ``log(str)`` receives per-step progress and per-epoch metrics. In ``bf16`` precision
    (:func:`training_precision`) the forward pass runs under bfloat16 autocast on channels-last
    tensors; the weights, the optimizer and the loss stay float32.
    """
    import contextlib

    import torch

    if not train:
        raise InputError("no training samples")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    dev = resolve_device(device)
    if cfg.freeze_encoder and not vgg11_weights:
        log("warning: freeze_encoder with no vgg11_weights keeps a randomly initialised encoder frozen")
    model = build_model(cfg, vgg11_weights, init_weights).to(dev)
    precision = training_precision(cfg.precision, torch.device(dev).type)
    if precision == "bf16":
        model = model.to(memory_format=torch.channels_last)
    log(f"training in {precision}")
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.learning_rate)
    ds = TrainingDataset(train, cfg, augment=cfg.augment)
    gen = torch.Generator().manual_seed(cfg.seed)
    loader = torch.utils.data.DataLoader(ds, batch_size=min(cfg.batch_size, len(ds)), shuffle=True,
                                         generator=gen, num_workers=0, drop_last=False)
    result = TrainResult(model)
    t_start = time.perf_counter()
    for epoch in range(cfg.epochs):
        model.train()
        t0, losses = time.perf_counter(), []
        for step, (x, y) in enumerate(loader):
            x, y = x.to(dev), y.to(dev)
            opt.zero_grad(set_to_none=True)
            if precision == "bf16":
                x = x.contiguous(memory_format=torch.channels_last)
            with (torch.autocast(torch.device(dev).type, dtype=torch.bfloat16) if precision == "bf16"
                  else contextlib.nullcontext()):
                logits = model(x)
            loss = _loss(logits.float(), y, cfg)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            log(f"epoch {epoch + 1}/{cfg.epochs} step {step + 1}/{len(loader)} loss {losses[-1]:.4f}")
        entry = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "seconds": time.perf_counter() - t0}
        if val:
            entry.update(evaluate(model, val, cfg, device=dev))
        log("epoch " + " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in entry.items()))
        result.history.append(entry)
    result.seconds = time.perf_counter() - t_start
    if precision == "bf16":
        result.model = model.to(memory_format=torch.contiguous_format)
    return result


def save_checkpoint(folder: Path, model, cfg: TrainConfig, *, metrics: dict, data_fingerprint: str,
                    extra: dict | None = None) -> Path:
    """``folder/model.pt`` (state dict) + ``folder/checkpoint.json`` (config, metrics, code version,
    data fingerprint), written in a temporary folder and renamed into place (atomic)."""
    import shutil
    import tempfile

    import torch

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        torch.save(model.state_dict(), tmp / "model.pt")
        meta = {"config": cfg.to_dict(), "metrics": metrics, "code_version": code_version(),
                "data_fingerprint": data_fingerprint, "torch": torch.__version__,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **(extra or {})}
        (tmp / "checkpoint.json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def load_checkpoint(folder: Path, device: str = "auto"):
    """(model, TrainConfig, metadata) from a folder written by :func:`save_checkpoint`."""
    import torch

    folder = Path(folder)
    meta_path = folder / "checkpoint.json"
    if not meta_path.is_file() or not (folder / "model.pt").is_file():
        raise InputError(f"{folder} is not a segmentation checkpoint (model.pt + checkpoint.json)")
    meta = json.loads(meta_path.read_text())
    c = dict(meta["config"])
    c["input_size"] = tuple(c["input_size"])
    cfg = TrainConfig(**c)
    model = build_model(cfg)
    model.load_state_dict(torch.load(folder / "model.pt", map_location="cpu", weights_only=True))
    return model.to(resolve_device(device)).eval(), cfg, meta
