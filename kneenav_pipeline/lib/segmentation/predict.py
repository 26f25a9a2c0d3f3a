"""Prediction with a trained segmentation (or landmark) network: probabilities resized back to
each frame, class masks, and the median scores over labelled samples.

With a region of interest (:class:`.roi.RoiParams`, from ``TrainConfig.roi()``) prediction runs
twice: the whole frame, then the crop around the bones it found, pasted back. Every pixel outside
that crop is background, so a frame's result is kept as the crop's probabilities and its box
(:class:`FrameProbabilities`) and widened to the whole frame only where a caller asks for it
(at 1920x1080 the three full planes are 25 MB a frame, and the class mask needs only the box).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..images import read_rgb
from .labels import load_label
from .config import Sample, TrainConfig


@dataclass(frozen=True)
class FrameProbabilities:
    """A frame's class probabilities: ``prob`` (C,h,w) float32 over ``box`` (``(x0, y0, x1, y1)``
    px of the frame, :mod:`.roi`'s convention; None: the whole frame) of a frame of
    ``frame_hw`` (H, W) px; outside the box every pixel is background (probability 1 of class 0)."""

    prob: np.ndarray
    box: tuple[int, int, int, int] | None
    frame_hw: tuple[int, int]

    def _slices(self):
        if self.box is None:
            return slice(None), slice(None)
        x0, y0, x1, y1 = self.box
        return slice(y0, y1), slice(x0, x1)

    def full(self) -> np.ndarray:
        """(C,H,W) float32 probabilities of the whole frame."""
        if self.box is None:
            return self.prob
        out = np.zeros((len(self.prob), *self.frame_hw), np.float32)
        out[0] = 1.0
        out[(slice(None), *self._slices())] = self.prob
        return out

    def class_mask(self, head: str = "softmax") -> np.ndarray:
        """(H,W) uint8 class mask (:func:`class_mask` of the whole frame's probabilities)."""
        out = np.zeros(self.frame_hw, np.uint8)
        out[self._slices()] = class_mask(self.prob, head)
        return out

    def class_confidence(self, mask: np.ndarray, classes=(1, 2)) -> dict[int, float]:
        """:func:`class_confidence` of the whole frame's probabilities, for classes other than
        background (whose pixels all lie in the box)."""
        if 0 in classes:
            raise ValueError("background's confidence needs the whole frame: use class_confidence(fp.full(), mask)")
        return class_confidence(self.prob, mask[self._slices()], classes)


def resized_planes(prob: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(C,H,W) float32: each (h,w) plane of ``prob`` (C,h,w) resized to ``hw`` (H, W), bilinear,
    into its plane of one array (a stack would copy 25 MB again for a 1920x1080 frame)."""
    import cv2

    h, w = hw
    out = np.empty((len(prob), h, w), np.float32)
    for c, plane in zip(prob, out):
        cv2.resize(c, (w, h), dst=plane, interpolation=cv2.INTER_LINEAR)
    return out


def network_probabilities(model, images: list[np.ndarray], input_size: tuple[int, int], dev,
                          batch_size: int) -> list[np.ndarray]:
    """One pass of the network over whole images: (C,h,w) float32 probabilities at the network's
    ``input_size`` (h, w); ``dev`` the torch device."""
    import torch

    from .model import to_tensor

    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            x = torch.stack([to_tensor(im, input_size) for im in images[i: i + batch_size]]).to(dev)
            out.extend(model.probabilities(model(x)).float().cpu().numpy())
    return out


def probabilities_at_input(model, images: list[np.ndarray], input_size: tuple[int, int], dev,
                           batch_size: int) -> list[np.ndarray]:
    """One pass of the network over whole images: (C,H,W) probabilities resized back to each
    image (bilinear); ``dev`` the torch device, ``input_size`` (H, W) of the network."""
    return [resized_planes(p, im.shape[:2])
            for im, p in zip(images, network_probabilities(model, images, input_size, dev, batch_size))]


def predict_boxed(model, images: list[np.ndarray], input_size: tuple[int, int], *,
                  device: str | None = None, batch_size: int = 8, roi=None,
                  boxes: list | None = None, runtime: str = "eager") -> list[FrameProbabilities]:
    """Each RGB frame's probabilities (:class:`FrameProbabilities`), resized back to the frame
    (bilinear).

    With ``roi`` (:class:`.roi.RoiParams`, a softmax model) each frame is segmented whole, then
    the box around the bones found is segmented at the input size, ``roi.passes`` times (each box
    around the previous pass's bones). ``boxes`` (one per image, a ``(x0, y0, x1, y1)`` or None)
    replace the first pass's boxes where given: the region of interest known from elsewhere (a
    neighbouring frame's label); such a frame skips the whole-frame pass. ``runtime``:
    :mod:`.runtime`'s (``auto`` for a whole session's frames: ONNX Runtime on the CPU; eager for a
    few frames, where the export's seconds would not pay)."""
    from .roi import probability_box
    from .runtime import inference_model

    dev = device or next(model.parameters()).device
    model.eval()
    model = inference_model(model, input_size, runtime)
    hw = [im.shape[:2] for im in images]
    if roi is None:
        return [FrameProbabilities(p, None, s) for p, s in
                zip(probabilities_at_input(model, images, input_size, dev, batch_size), hw)]
    h, w = input_size
    given = boxes if boxes is not None else [None] * len(images)

    def frame_box(k: int) -> tuple[int, int, int, int]:
        return 0, 0, hw[k][1], hw[k][0]

    # the whole-frame pass, for the frames whose box is not given (or is the whole frame: then
    # the frame is kept as it is)
    whole = [k for k in range(len(images)) if given[k] is None or given[k] == frame_box(k)]
    low = dict(zip(whole, network_probabilities(model, [images[k] for k in whole], input_size, dev, batch_size)))
    # the box from the background plane alone (all probability_box reads)
    box = {k: given[k] if given[k] is not None else probability_box(resized_planes(low[k][:1], hw[k]), w / h, roi)
           for k in range(len(images))}
    out: list[FrameProbabilities | None] = [None] * len(images)
    for n in range(roi.passes):
        if n:
            box = {k: probability_box(out[k].full(), w / h, roi) for k in range(len(images))}
        todo = [k for k in range(len(images)) if box[k] is not None and box[k] != frame_box(k)]
        crops = [images[k][box[k][1]:box[k][3], box[k][0]:box[k][2]] for k in todo]
        for k, fine in zip(todo, network_probabilities(model, crops, input_size, dev, batch_size)):
            x0, y0, x1, y1 = box[k]
            out[k] = FrameProbabilities(resized_planes(fine, (y1 - y0, x1 - x0)), box[k], hw[k])
        for k in range(len(images)):
            if out[k] is None:      # first pass only: no bones found, or a box of the whole frame
                out[k] = FrameProbabilities(resized_planes(low[k], hw[k]), None, hw[k])
    return out


def predict_probabilities(model, images: list[np.ndarray], input_size: tuple[int, int], *,
                          device: str | None = None, batch_size: int = 8, roi=None,
                          boxes: list | None = None, runtime: str = "eager") -> list[np.ndarray]:
    """(C,H,W) float32 probabilities for RGB frames, resized back to each frame's size (bilinear);
    the arguments as in :func:`predict_boxed`."""
    return [fp.full() for fp in predict_boxed(model, images, input_size, device=device, batch_size=batch_size,
                                              roi=roi, boxes=boxes, runtime=runtime)]


def predict(model, images: list[np.ndarray], input_size: tuple[int, int], *, device: str | None = None,
            batch_size: int = 8, roi=None, boxes: list | None = None, runtime: str = "eager") -> list[np.ndarray]:
    """(H,W) uint8 class masks for RGB frames (softmax head: argmax of the resized probabilities,
    smoother borders than resizing labels; sigmoid head: probability >= 0.5); ``roi`` as in
    :func:`predict_boxed`."""
    head = getattr(model, "head", "softmax")
    return [fp.class_mask(head) for fp in predict_boxed(model, images, input_size, device=device,
                                                        batch_size=batch_size, roi=roi, boxes=boxes,
                                                        runtime=runtime)]


def class_mask(prob: np.ndarray, head: str = "softmax") -> np.ndarray:
    """(H,W) uint8 class mask of (C,H,W) probabilities: argmax (softmax head), or probability
    >= 0.5 of the one channel (sigmoid head)."""
    if head == "sigmoid":
        return (prob[0] >= 0.5).astype(np.uint8)
    if len(prob) == 3:
        # argmax by two comparisons (the first of equal maxima, as argmax does; 23 ms against
        # 64 ms at 1920x1080 here)
        out = (prob[1] > prob[0]).astype(np.uint8)
        out[prob[2] > np.maximum(prob[0], prob[1])] = 2
        return out
    return prob.argmax(0).astype(np.uint8)


def class_confidence(prob: np.ndarray, mask: np.ndarray, classes=(1, 2)) -> dict[int, float]:
    """{class: mean probability of that class over the pixels the mask gives it} (NaN where the
    mask has none): how sure the network is of what it segmented, per class."""
    out = {}
    for c in classes:
        sel = mask == c
        out[c] = float(prob[c][sel].mean()) if sel.any() else float("nan")
    return out


def evaluate(model, samples: list[Sample], cfg: TrainConfig, device=None) -> dict:
    """Median IoU / Dice per bone over ``samples`` (metrics convention of :mod:`.metrics`); for a
    sigmoid (landmark) model the same over the landmark channel, as ``landmark_*``."""
    import pandas as pd

    from .metrics import iou_dice, metric_rows

    imgs = [read_rgb(s.image) for s in samples]
    preds = predict(model, imgs, cfg.input_size, device=device, roi=cfg.roi())
    if cfg.head == "sigmoid":
        scores = np.array([iou_dice(p, load_label(s.label), classes=(1,))[1] for p, s in zip(preds, samples)])
        ok = ~np.isnan(scores[:, 0]) if len(scores) else np.zeros(0, bool)
        iou = float(np.median(scores[ok, 0])) if ok.any() else float("nan")
        return {"landmark_iou_median": iou, "landmark_dice_median": float(np.median(scores[ok, 1])) if ok.any()
                else float("nan"), "bone_iou_mean": iou}
    rows = pd.DataFrame(metric_rows(preds, [load_label(s.label) for s in samples], range(len(samples))))
    out = {}
    for bone in ("femur", "tibia"):
        sel = rows[rows["bone"] == bone]
        out[f"{bone}_iou_median"] = float(sel["iou"].median()) if sel["iou"].notna().any() else float("nan")
        out[f"{bone}_dice_median"] = float(sel["dice"].median()) if sel["dice"].notna().any() else float("nan")
    vals = [v for k, v in out.items() if k.endswith("iou_median") and not np.isnan(v)]
    out["bone_iou_mean"] = float(np.mean(vals)) if vals else float("nan")
    return out
