"""Prediction with a trained segmentation (or landmark) network: probabilities resized back to
each frame, class masks, and the median scores over labelled samples.

With a region of interest (:class:`.roi.RoiParams`, from ``TrainConfig.roi()``) prediction runs
twice: the whole frame, then the crop around the bones it found, pasted back.
"""

from __future__ import annotations

import numpy as np

from ..images import read_rgb
from .labels import load_label
from .config import Sample, TrainConfig


def probabilities_at_input(model, images: list[np.ndarray], input_size: tuple[int, int], dev,
                            batch_size: int) -> list[np.ndarray]:
    """One pass of the network over whole images: (C,H,W) probabilities resized back to each
    image (bilinear); ``dev`` the torch device, ``input_size`` (H, W) of the network."""
    import cv2
    import torch

    from .model import to_tensor

    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            chunk = images[i: i + batch_size]
            x = torch.stack([to_tensor(im, input_size) for im in chunk]).to(dev)
            prob = model.probabilities(model(x)).float().cpu().numpy()
            for im, p in zip(chunk, prob):
                h, w = im.shape[:2]
                # each channel resized into its plane of one array (a stack would copy 25 MB
                # again for a 1920x1080 frame)
                full = np.empty((len(p), h, w), np.float32)
                for c, plane in zip(p, full):
                    cv2.resize(c, (w, h), dst=plane, interpolation=cv2.INTER_LINEAR)
                out.append(full)
    return out


def predict_probabilities(model, images: list[np.ndarray], input_size: tuple[int, int], *,
                          device: str | None = None, batch_size: int = 8, roi=None,
                          boxes: list | None = None, runtime: str = "eager") -> list[np.ndarray]:
    """(C,H,W) float32 probabilities for RGB frames, resized back to each frame's size (bilinear).

    With ``roi`` (:class:`.roi.RoiParams`, a softmax model) each frame is segmented whole, then
    the box around the bones found is segmented at the input size and pasted back, ``roi.passes``
    times (each box around the previous pass's bones). ``boxes`` (one per image, a
    ``(x0, y0, x1, y1)`` or None) replace the first pass's boxes where given: the region of
    interest known from elsewhere (a neighbouring frame's label). ``runtime``: :mod:`.runtime`'s
    (``auto`` for a whole session's frames: ONNX Runtime on the CPU; eager for a few frames, where
    the export's seconds would not pay)."""
    from .roi import paste_probabilities, probability_box
    from .runtime import inference_model

    dev = device or next(model.parameters()).device
    model.eval()
    model = inference_model(model, input_size, runtime)
    coarse = probabilities_at_input(model, images, input_size, dev, batch_size)
    if roi is None:
        return coarse
    h, w = input_size
    given = boxes
    for n in range(roi.passes):
        boxes = [given[k] if n == 0 and given is not None and given[k] is not None
                 else probability_box(p, w / h, roi) for k, p in enumerate(coarse)]
        todo = [k for k, b in enumerate(boxes)
                if b is not None and b != (0, 0, images[k].shape[1], images[k].shape[0])]
        crops = [images[k][boxes[k][1]:boxes[k][3], boxes[k][0]:boxes[k][2]] for k in todo]
        for k, fine in zip(todo, probabilities_at_input(model, crops, input_size, dev, batch_size)):
            coarse[k] = paste_probabilities(coarse[k], fine, boxes[k])
    return coarse


def predict(model, images: list[np.ndarray], input_size: tuple[int, int], *, device: str | None = None,
            batch_size: int = 8, roi=None, boxes: list | None = None, runtime: str = "eager") -> list[np.ndarray]:
    """(H,W) uint8 class masks for RGB frames (softmax head: argmax of the resized probabilities,
    smoother borders than resizing labels; sigmoid head: probability >= 0.5); ``roi`` as in
    :func:`predict_probabilities`."""
    probs = predict_probabilities(model, images, input_size, device=device, batch_size=batch_size, roi=roi,
                                  boxes=boxes, runtime=runtime)
    return [class_mask(p, getattr(model, "head", "softmax")) for p in probs]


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
