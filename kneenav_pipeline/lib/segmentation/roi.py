"""The knee region of interest: where the bones are in a frame, as a crop the network sees at its
input size.

At 640x360 the femur covers ~3000 px and the exposed tibia a third of that; a full frame shrunk to
a 96x128 network input leaves the tibia a few dozen pixels. Segmenting the knee's crop instead
(found by a coarse pass of the same network on the whole frame, or from the label in training)
gives the bones ~5x the linear resolution at the same network cost.

Boxes are ``(x0, y0, x1, y1)`` integer pixel bounds in the frame's grid, ``x1``/``y1`` exclusive,
with the network input's aspect ratio; a box never leaves the frame (it is shifted inside, and
is the whole frame when it would not fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RoiParams:
    """``margin``: the box grows by this share of the bones' extent on each side (training crops
    take the label's box so grown, then scaled 0.8-2.0x by :func:`jitter_box`; on the train-role
    sessions of a demo run, 2026-12-15, 0.35 segmented better than 0.45 and 0.6 at prediction);
    ``min_height_px``: the smallest box height (px of the frame), so that a few stray pixels do not
    zoom in on noise; ``min_bone_px``: fewer bone pixels than this in the coarse pass and the whole
    frame is segmented as it is; ``passes``: crops segmented after the coarse pass, each around the
    bones the previous pass found (measured on a held-out subject, 2026-12-15: one pass is best;
    later boxes tighten around what the crop showed and lose context)."""

    margin: float = 0.35
    min_height_px: int = 48
    min_bone_px: int = 20
    passes: int = 1


def box_around(ys: np.ndarray, xs: np.ndarray, frame_hw: tuple[int, int], aspect_wh: float,
               margin: float, min_height_px: int) -> tuple[int, int, int, int]:
    """The crop box around pixels ``(ys, xs)`` (their 1st-99th percentile extent, so a stray
    pixel does not stretch it), grown by ``margin`` each side, widened to ``aspect_wh`` (W/H)."""
    H, W = frame_hw
    y_lo, y_hi = np.percentile(ys, [1, 99])
    x_lo, x_hi = np.percentile(xs, [1, 99])
    cy, cx = (y_lo + y_hi + 1) / 2, (x_lo + x_hi + 1) / 2
    h = (y_hi - y_lo + 1) * (1 + 2 * margin)
    w = (x_hi - x_lo + 1) * (1 + 2 * margin)
    h = max(h, w / aspect_wh, float(min_height_px))
    return place_box(cy, cx, h, frame_hw, aspect_wh)


def place_box(cy: float, cx: float, h: float, frame_hw: tuple[int, int], aspect_wh: float) -> tuple[int, int, int, int]:
    """A box of height ``h`` (px) and width ``h * aspect_wh`` centred at (cy, cx), shifted to lie
    inside the frame; the whole frame when it is larger than the frame."""
    H, W = frame_hw
    w = h * aspect_wh
    if h >= H or w >= W:
        return 0, 0, W, H
    hh, ww = int(round(h)), int(round(w))
    y0 = int(round(min(max(cy - hh / 2, 0), H - hh)))
    x0 = int(round(min(max(cx - ww / 2, 0), W - ww)))
    return x0, y0, x0 + ww, y0 + hh


def mask_box(mask: np.ndarray, aspect_wh: float, roi: RoiParams) -> tuple[int, int, int, int] | None:
    """The crop box around a mask's bone pixels (label > 0); None when it has fewer than
    ``roi.min_bone_px``."""
    ys, xs = np.nonzero(mask > 0)
    if len(ys) < roi.min_bone_px:
        return None
    return box_around(ys, xs, mask.shape[:2], aspect_wh, roi.margin, roi.min_height_px)


def probability_box(prob: np.ndarray, aspect_wh: float, roi: RoiParams) -> tuple[int, int, int, int] | None:
    """The crop box of a coarse pass: around the knee, the largest cluster (by summed bone
    probability) of pixels whose bone probability (1 - background, ``prob`` (C,H,W)) is at least
    half the frame's highest. The relative threshold: a network trained mostly on crops is
    under-confident on the whole frame (bones a fifth of their crop size). The cluster: a glove or a
    saw the coarse pass takes for bone must not stretch the box; pixels within 5 % of the frame's
    short side of each other are one cluster (so that femur and tibia, parted by the menisci, are
    one knee). None when no pixel reaches 0.05 or the cluster has fewer than ``roi.min_bone_px``."""
    import cv2

    bone = 1.0 - prob[0]
    top = float(bone.max())
    if top < 0.05:
        return None
    hot = (bone >= 0.5 * top).astype(np.uint8)
    k = max(3, int(round(0.05 * min(bone.shape))) | 1)
    n, comp = cv2.connectedComponents(cv2.dilate(hot, np.ones((k, k), np.uint8)), connectivity=8)
    mass = np.bincount(comp[hot > 0], weights=bone[hot > 0], minlength=n)
    mass[0] = 0.0
    ys, xs = np.nonzero((hot > 0) & (comp == int(np.argmax(mass))))
    if len(ys) < roi.min_bone_px:
        return None
    return box_around(ys, xs, bone.shape, aspect_wh, roi.margin, roi.min_height_px)


def jitter_box(box: tuple[int, int, int, int], frame_hw: tuple[int, int], rng: np.random.Generator,
               scale_range: tuple[float, float] = (0.8, 2.0), shift: float = 0.12) -> tuple[int, int, int, int]:
    """A training box as the coarse pass would give it: scaled by a factor in ``scale_range`` and
    moved by up to ``shift`` of its size (the network learns crops that miss the bones' edges)."""
    x0, y0, x1, y1 = box
    h, w = y1 - y0, x1 - x0
    s = rng.uniform(*scale_range)
    cy = (y0 + y1) / 2 + rng.uniform(-shift, shift) * h
    cx = (x0 + x1) / 2 + rng.uniform(-shift, shift) * w
    return place_box(cy, cx, h * s, frame_hw, w / h)


def upright_affine(labels: np.ndarray | None, min_px: int = 20) -> np.ndarray:
    """(2,3) float64 affine (frame px to frame px, ``cv2.warpAffine``'s convention) that turns the
    knee upright: a rotation about the bones' centroid that points the vector from the tibia's
    pixels' centroid (label 2) to the femur's (label 1) at the image's top. The identity when
    ``labels`` is None or either bone has fewer than ``min_px`` pixels.

    Why: the hand-held camera rolls, and looking up the femur from the foot end (the distal and gap
    views) turns the image over, so the medial condyle (or Whiteside's proximal end) is on either
    side of the crop; a network that sees every crop upright learns one layout."""
    eye = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    if labels is None:
        return eye
    labels = np.asarray(labels)
    fy, fx = np.nonzero(labels == 1)
    ty, tx = np.nonzero(labels == 2)
    if len(fy) < min_px or len(ty) < min_px:
        return eye
    du, dv = fx.mean() - tx.mean(), fy.mean() - ty.mean()
    if du == 0 and dv == 0:
        return eye
    # the vector's angle counter-clockwise from the image's +u axis as displayed (v points down)
    angle = np.arctan2(-dv, du)
    turn = np.pi / 2 - angle                      # counter-clockwise turn that puts it at the top
    c, s = np.cos(turn), np.sin(turn)
    by, bx = np.nonzero(labels > 0)
    cx, cy = bx.mean(), by.mean()
    # counter-clockwise as displayed is clockwise in (u, v) with v down: [[c, s], [-s, c]]
    R = np.array([[c, s], [-s, c]])
    return np.hstack([R, (np.array([cx, cy]) - R @ np.array([cx, cy]))[:, None]])


def warp_upright(image: np.ndarray, labels: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(image, labels, the (2,3) affine from frame px to view px): a frame and its 0/1/2 bone
    labels (or None) turned knee-up by :func:`upright_affine` (bilinear image, nearest labels)."""
    import cv2

    A = upright_affine(labels)
    h, w = image.shape[:2]
    image = cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_LINEAR)
    if labels is not None:
        labels = cv2.warpAffine(np.asarray(labels, np.uint8), A, (w, h), flags=cv2.INTER_NEAREST)
    return image, labels, A


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,2) points ``uv`` (px) mapped by the (2,3) affine ``A``."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    return uv @ A[:, :2].T + A[:, 2]


def compose_affine(second: np.ndarray, first: np.ndarray) -> np.ndarray:
    """The (2,3) affine applying ``first`` and then ``second``."""
    return np.hstack([second[:, :2] @ first[:, :2], (second[:, :2] @ first[:, 2] + second[:, 2])[:, None]])


def invert_affine(A: np.ndarray) -> np.ndarray:
    """The (2,3) inverse of a (2,3) affine."""
    R_inv = np.linalg.inv(A[:, :2])
    return np.hstack([R_inv, (-R_inv @ A[:, 2])[:, None]])
