"""TernausNet UNet11 (Iglovikov & Shvets 2018) in plain torch, as the thesis uses it.

VGG11 ``features`` encoder (optionally frozen, optionally initialised from a torchvision-format
ImageNet state dict file), decoder blocks conv3x3-ReLU + ConvTranspose2d(3, s=2) + ReLU, skips
concatenated after the decoder output. Concatenation widths use VGG11's real channel counts
(512/512/256/128/64), so 16 and 32 decoder filters both work (the original wrote them as multiples
of ``num_filters``, which only matches at 32). Dropout (the thesis's addition) sits at the
bottleneck. Input sides must be multiples of 32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

# torchvision's vgg11 "features": conv indices 0, 3, 6, 8, 11, 13, 16, 18; pools at 2, 5, 10, 15, 20
_VGG11_CFG = [64, "M", 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"]
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def vgg11_features() -> nn.Sequential:
    """VGG11 convolutional part with torchvision's layer order (so its state-dict keys load)."""
    layers: list[nn.Module] = []
    c_in = 3
    for v in _VGG11_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, v, 3, padding=1), nn.ReLU(inplace=True)]
            c_in = v
    return nn.Sequential(*layers)


class _Decoder(nn.Module):
    def __init__(self, c_in: int, c_mid: int, c_out: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv2d(c_in, c_mid, 3, padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(c_mid, c_out, 3, stride=2, padding=1, output_padding=1), nn.ReLU(inplace=True))

    def forward(self, x):
        return self.block(x)


class UNet11(nn.Module):
    """TernausNet UNet11. ``forward`` returns logits (N, num_classes, H, W).

    ``head``: "softmax" (mutually exclusive classes: background/femur/tibia), "sigmoid" (one
    independent channel: a landmark's mask) or "heatmap" (one independent channel per landmark
    of a bone, read by its soft-argmax: :mod:`.heatmaps`); it only changes :meth:`probabilities`.
    """

    def __init__(self, num_classes: int = 3, num_filters: int = 32, dropout: float = 0.0,
                 freeze_encoder: bool = False, head: str = "softmax"):
        super().__init__()
        if head not in ("softmax", "sigmoid", "heatmap"):
            raise ValueError(f"head must be softmax, sigmoid or heatmap, got {head!r}")
        self.num_classes, self.num_filters, self.head = num_classes, num_filters, head
        self.encoder = vgg11_features()
        f = num_filters
        e = self.encoder
        self.conv1, self.conv2 = nn.Sequential(e[0], e[1]), nn.Sequential(e[3], e[4])
        self.conv3 = nn.Sequential(e[6], e[7], e[8], e[9])
        self.conv4 = nn.Sequential(e[11], e[12], e[13], e[14])
        self.conv5 = nn.Sequential(e[16], e[17], e[18], e[19])
        self.pool = nn.MaxPool2d(2, 2)
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()
        self.center = _Decoder(512, f * 16, f * 8)
        self.dec5 = _Decoder(f * 8 + 512, f * 16, f * 8)
        self.dec4 = _Decoder(f * 8 + 512, f * 16, f * 4)
        self.dec3 = _Decoder(f * 4 + 256, f * 8, f * 2)
        self.dec2 = _Decoder(f * 2 + 128, f * 4, f)
        self.dec1 = nn.Sequential(nn.Conv2d(f + 64, f, 3, padding=1), nn.ReLU(inplace=True))
        self.final = nn.Conv2d(f, num_classes, 1)
        self._init_weights()
        self.set_encoder_frozen(freeze_encoder)

    def _init_weights(self) -> None:
        # He initialisation (torchvision's VGG init): without batch norm, PyTorch's default init
        # leaves a randomly initialised VGG stuck predicting background for many epochs
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def set_encoder_frozen(self, frozen: bool) -> None:
        self.encoder_frozen = bool(frozen)
        for p in self.encoder.parameters():
            p.requires_grad = not frozen

    def freeze_blocks(self, k: int) -> None:
        """Keep encoder blocks conv1 ... conv``k`` at their weights (no gradient): with the input
        not needing one either, autograd then skips their backward pass entirely."""
        for block in (self.conv1, self.conv2, self.conv3, self.conv4, self.conv5)[:k]:
            for p in block.parameters():
                p.requires_grad = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % 32 or x.shape[-2] % 32:
            raise ValueError(f"UNet11 input sides must be multiples of 32, got {tuple(x.shape[-2:])}")
        c1 = self.conv1(x)
        c2 = self.conv2(self.pool(c1))
        c3 = self.conv3(self.pool(c2))
        c4 = self.conv4(self.pool(c3))
        c5 = self.conv5(self.pool(c4))
        center = self.center(self.dropout(self.pool(c5)))
        d5 = self.dec5(torch.cat([center, c5], 1))
        d4 = self.dec4(torch.cat([d5, c4], 1))
        d3 = self.dec3(torch.cat([d4, c3], 1))
        d2 = self.dec2(torch.cat([d3, c2], 1))
        d1 = self.dec1(torch.cat([d2, c1], 1))
        return self.final(d1)

    def probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        """Class softmax, per-pixel sigmoid, or (heatmap) each channel's softmax over its pixels."""
        if self.head == "heatmap":
            n, c, h, w = logits.shape
            return torch.softmax(logits.flatten(2), -1).view(n, c, h, w)
        return torch.softmax(logits, 1) if self.head == "softmax" else torch.sigmoid(logits)


def load_vgg11_weights(model: UNet11, path: str | Path) -> int:
    """Load ImageNet VGG11 weights from a torchvision-format state dict file into the encoder.

    Takes a ``vgg11`` state dict (keys ``features.<i>.weight/bias``; classifier keys are ignored)
    saved with ``torch.save``. Returns the number of tensors loaded (16). Raises ValueError with
    one line on a file that is not such a state dict.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"VGG11 weights file {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"VGG11 weights file {path} cannot be read by torch.load: {str(e).splitlines()[0]}") from None
    if not isinstance(state, dict):
        raise ValueError(f"VGG11 weights file {path} does not hold a state dict")
    features = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
    expected = model.encoder.state_dict()
    if set(features) != set(expected):
        missing = sorted(set(expected) - set(features))[:3]
        raise ValueError(f"VGG11 weights file {path} is not a torchvision vgg11 state dict "
                         f"(missing {missing or 'nothing'}, {len(features)} feature tensors)")
    for k, v in features.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise ValueError(f"VGG11 weights file {path}: {k} has shape {tuple(v.shape)}, expected "
                             f"{tuple(expected[k].shape)}")
    model.encoder.load_state_dict(features)
    return len(features)


def load_unet_weights(model: UNet11, path: str | Path) -> int:
    """Start ``model`` from another UNet11's weights (a ``model.pt`` state dict, e.g. the bone
    segmentation checkpoint: its encoder and decoder already know the knee): every tensor of the
    same name and shape is copied, the output layer (another number of channels) is not. Returns
    the number copied; ValueError with one line when the file holds none."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"weights file {path} cannot be read by torch.load: {str(e).splitlines()[0]}") from None
    own = model.state_dict()
    same = {k: v for k, v in state.items() if k in own and not k.startswith("final.") and v.shape == own[k].shape} \
        if isinstance(state, dict) else {}
    if not same:
        raise ValueError(f"weights file {path} holds no tensor of this UNet11 (another architecture or filters)")
    model.load_state_dict(same, strict=False)
    return len(same)


def to_tensor(rgb: np.ndarray, size: tuple[int, int]):
    """(H,W,3) uint8 -> (3,h,w) float tensor resized to ``size`` and ImageNet-normalised."""
    import cv2
    import torch

    h, w = size
    x = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    x = (x - np.array(IMAGENET_MEAN, np.float32)) / np.array(IMAGENET_STD, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))
