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
from .config import Sample, TrainConfig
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


def learning_rate_at(cfg: TrainConfig, step: int, steps: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based) of a training's ``steps``:
    ``cfg.learning_rate`` throughout (``lr_schedule`` constant), or along a half cosine,
    ``0.5 lr (1 + cos(pi step / steps))``: lr at the first step, lr / 2 halfway, near 0 at the last."""
    if cfg.lr_schedule == "constant":
        return cfg.learning_rate
    return float(0.5 * cfg.learning_rate * (1.0 + np.cos(np.pi * step / max(steps, 1))))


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
    from ..frame_pool import sync_library_threads
    from .dataset import TrainingDataset

    ds = TrainingDataset(train, cfg, augment=cfg.augment)
    gen = torch.Generator().manual_seed(cfg.seed)
    loader = torch.utils.data.DataLoader(ds, batch_size=min(cfg.batch_size, len(ds)), shuffle=True,
                                         generator=gen, num_workers=0, drop_last=False)
    result = TrainResult(model)
    steps = cfg.epochs * len(loader)
    t_start = time.perf_counter()
    for epoch in range(cfg.epochs):
        sync_library_threads()        # under the multiprocess executor: the cores the running steps leave
        model.train()
        t0, losses = time.perf_counter(), []
        for step, (x, y) in enumerate(loader):
            x, y = x.to(dev), y.to(dev)
            opt.zero_grad(set_to_none=True)
            for group in opt.param_groups:
                group["lr"] = learning_rate_at(cfg, epoch * len(loader) + step, steps)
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
