"""The training configuration of a segmentation (or landmark) network, and a training sample."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 4
    learning_rate: float = 1e-4
    lr_schedule: str = "constant"                # "constant" | "cosine": the rate falls from learning_rate to 0
                                                 # along a half cosine over the training's optimizer steps
    dropout: float = 0.0
    freeze_encoder: bool = False
    frozen_blocks: int = 0                       # encoder blocks conv1 ... conv<k> kept at their starting weights
                                                 # (5: the whole encoder, as freeze_encoder)
    decoder_filters: int = 16
    input_size: tuple[int, int] = (256, 320)     # (H, W) px, multiples of 32
    batch_size: int = 10
    seed: int = 0
    augment: bool = True
    num_classes: int = 3
    head: str = "softmax"                        # "softmax" (bones) | "sigmoid" (a landmark, num_classes 1)
                                                 # | "heatmap" (a bone's landmarks, one channel each)
    roi_share: float = 0.0                       # share of training crops of the knee ROI; > 0: two-pass prediction
    roi_margin: float = 0.35                     # ROI box growth each side, share of the bones' extent
    class_weights: str = "none"                  # "none" | "inverse_sqrt": CE weighted by 1/sqrt(class share)
    heatmap_sigma_px: float = 2.0                # heatmap head: target Gaussian, px of the network input
    upright: bool = False                        # heatmap head: each frame turned knee-up first (roi.upright_affine)
    presence_maps: bool = False                  # heatmap head: presence read from C maps of its own (2C outputs;
                                                 # False: from the location maps' level, the first design)
    line_channels: tuple = ()                    # heatmap head: channels whose target is a segment (two keypoints;
                                                 # heatmaps.keypoint_pairs); (): one keypoint a channel
    precision: str = "auto"                      # training arithmetic: "fp32" | "bf16" (mixed: float32 weights
                                                 # and loss, bfloat16 convolutions) | "auto" (train.training_precision)

    def __post_init__(self):
        if self.head not in ("softmax", "sigmoid", "heatmap"):
            raise InputError(f"head must be softmax, sigmoid or heatmap, got {self.head!r}")
        if self.class_weights not in ("none", "inverse_sqrt"):
            raise InputError(f"class_weights must be none or inverse_sqrt, got {self.class_weights!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise InputError(f"lr_schedule must be constant or cosine, got {self.lr_schedule!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise InputError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if not 0 <= self.frozen_blocks <= 5:
            raise InputError(f"frozen_blocks must be 0 to 5 (UNet11's encoder blocks), got {self.frozen_blocks}")
        if not 0.0 <= self.roi_share <= 1.0:
            raise InputError(f"roi_share must be in [0, 1], got {self.roi_share}")
        h, w = self.input_size
        if h % 32 or w % 32 or h <= 0 or w <= 0:
            raise InputError(f"input size {self.input_size} must be positive multiples of 32")
        object.__setattr__(self, "input_size", (int(h), int(w)))
        object.__setattr__(self, "line_channels", tuple(int(c) for c in self.line_channels))

    def roi(self):
        """The region-of-interest rule of prediction (:class:`.roi.RoiParams`), None when the model
        segments whole frames."""
        from .roi import RoiParams

        return RoiParams(margin=self.roi_margin) if self.roi_share > 0 else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        d["line_channels"] = list(self.line_channels)
        return d


@dataclass
class Sample:
    image: Path                     # RGB frame (png/jpg)
    label: Path | np.ndarray        # (H,W) uint8 mask or its PNG path (heatmap head: the landmark label, for reference)
    key: str = ""                   # "session/frame_index", for reports
    roi_mask: Path | np.ndarray | None = None   # heatmap head: the bone label that places the knee's crop
    mirror: bool = False            # flip left and right (a left knee seen as a right one)
    points: tuple | None = None     # heatmap head: per keypoint (heatmaps.keypoint_pairs) its pixel (u, v), or None
    unknown: tuple = ()             # heatmap head: keypoints not labelled either way in this frame (no pose):
                                    # no presence target (None in ``points`` alone means "not visible")
