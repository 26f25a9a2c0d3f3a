"""The training samples of :func:`.train.train_model` as network inputs and targets: decoded
once, cropped to the knee region, resized to the input size and augmented (albumentations)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..images import read_rgb
from .config import Sample, TrainConfig
from .labels import load_label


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


DECODED_CACHE_MB = 2048.0      # TrainingDataset: decoded samples kept in memory (a 1920x1080 one: 8 MB)


class TrainingDataset:
    """The training samples as (image tensor, label tensor) pairs at the input size: ROI crops (a
    ``roi_share`` of them), then augmentation when ``augment`` (image and label moved together)."""

    def __init__(self, samples: list[Sample], cfg: TrainConfig, augment: bool,
                 cache_mb: float = DECODED_CACHE_MB):
        self.samples, self.cfg = samples, cfg
        self.aug = _augmenter(cfg) if augment else None
        self.rng = np.random.default_rng(cfg.seed)     # ROI crops (one process: deterministic order)
        self.roi = cfg.roi()
        self.cache_bytes = int(cache_mb * 2**20)
        self.decoded: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.held_bytes = 0
        self.knee_boxes: dict[int, tuple[int, int, int, int] | None] = {}    # mask_box of each sample's place

    def decode(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``i``'s (H,W,3) uint8 RGB and its (H,W) uint8 label at the image's size (heatmap
        head: the bone label that places the crop, or all ones), decoded once: every epoch reads
        them again, and decoding a 1920x1080 PNG costs about as much as a training step's input
        pipeline. Kept read-only while the cache holds at most ``cache_mb`` MB; past that, decoded
        on every call."""
        import cv2

        if i in self.decoded:
            return self.decoded[i]
        s = self.samples[i]
        rgb = read_rgb(s.image)
        H, W = rgb.shape[:2]
        if self.cfg.head == "heatmap":
            label = load_label(s.roi_mask) if s.roi_mask is not None else np.ones((H, W), np.uint8)
        else:
            label = load_label(s.label)
        if label.shape != (H, W):
            label = cv2.resize(label, (W, H), interpolation=cv2.INTER_NEAREST)
        if self.held_bytes + rgb.nbytes + label.nbytes <= self.cache_bytes:
            rgb.flags.writeable = label.flags.writeable = False      # a sample is never changed in place
            self.decoded[i] = (rgb, label)
            self.held_bytes += rgb.nbytes + label.nbytes
        return rgb, label

    def _crop_box(self, i: int, place: np.ndarray) -> tuple[int, int, int, int] | None:
        """A jittered knee-ROI box (around sample ``i``'s ``place``: its nonzero pixels) for
        ``roi_share`` of the samples, else None (drawn for every sample, so the stream does not
        depend on which frames have bone). The box before the jitter is the same every epoch: found
        once a sample."""
        from .roi import jitter_box, mask_box

        u = self.rng.random()
        if self.roi is None or u >= self.cfg.roi_share:
            return None
        if i not in self.knee_boxes:
            h, w = self.cfg.input_size
            self.knee_boxes[i] = mask_box(place, w / h, self.roi)
        box = self.knee_boxes[i]
        return None if box is None else jitter_box(box, place.shape[:2], self.rng)

    def _crop(self, i: int, rgb: np.ndarray, label: np.ndarray):
        box = self._crop_box(i, label)
        if box is None:
            return rgb, label
        x0, y0, x1, y1 = box
        return rgb[y0:y1, x0:x1], label[y0:y1, x0:x1]

    def __len__(self):
        return len(self.samples)

    def _heatmap_item(self, i: int):
        """(image, (K,3) keypoint targets) of heatmap sample ``i``: its points mirrored, cropped,
        resized and augmented with the image (:func:`.heatmaps.point_targets`)."""
        import cv2

        from .heatmaps import point_targets

        s = self.samples[i]
        if s.points is None:
            raise InputError(f"heatmap sample {s.key or s.image} has no target points")
        rgb, place = self.decode(i)
        H, W = rgb.shape[:2]
        pts = [(c, float(p[0]), float(p[1])) for c, p in enumerate(s.points) if p is not None and np.all(np.isfinite(p))]
        if s.mirror:
            rgb, place = np.ascontiguousarray(rgb[:, ::-1]), np.ascontiguousarray(place[:, ::-1])
            pts = [(c, W - 1 - u, v) for c, u, v in pts]
        if self.cfg.upright:
            from .roi import apply_affine, warp_upright

            rgb, place, A = warp_upright(rgb, place)
            pts = [(c, *apply_affine(A, [(u, v)])[0]) for c, u, v in pts]
        x0, y0, x1, y1 = self._crop_box(i, place) or (0, 0, W, H)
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

        h, w = self.cfg.input_size
        if self.cfg.head == "heatmap":
            rgb, target = self._heatmap_item(i)
            return to_tensor(rgb, (h, w)), torch.from_numpy(target)
        rgb, label = self._crop(i, *self.decode(i))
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
