"""The trained models applied to frames of any size: the pipeline's own preprocessing.

Segmentation runs exactly as the ``bone_masks`` asset runs it (:func:`..segmentation.predict.
predict_probabilities` with the checkpoint's input size and region of interest: the whole frame,
then the knee's crop); landmarks as ``landmark_predictions`` runs them (each landmark's U-Net on the
whole frame, its map read by :func:`..landmarks.postprocess.fit_line` / ``fit_point``). Nothing
here depends on the frame's size or orientation: probabilities are resized back to each frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..layout import DataLayout


@dataclass
class ModelSet:
    """Loaded models: the segmentation network and its config and version; ``landmarks``
    {"bone/name": (network, config)} with ``landmark_kinds`` {"bone/name": "point" | "line"}
    (empty when no landmark model is used) and their version."""

    segmentation: object
    segmentation_cfg: object
    segmentation_version: str
    landmarks: dict = field(default_factory=dict)
    landmark_kinds: dict = field(default_factory=dict)
    landmarks_version: str | None = None
    landmark_threshold: float = 0.5
    device: str = "cpu"


@dataclass
class LandmarkGuess:
    """A landmark in one frame: ``points_px`` (2,2) line endpoints or (1,2) point (u, v), None
    when the map has no pixel above the threshold; ``confidence`` the mean probability of the
    pixels fitted (NaN on a miss)."""

    kind: str
    points_px: np.ndarray | None
    confidence: float


@dataclass
class FramePrediction:
    """``mask`` (H,W) uint8 (0 background, 1 femur, 2 tibia) at the frame's size; ``confidence``
    {"femur", "tibia"}: mean class probability over the class's pixels (NaN without any);
    ``landmarks`` {"bone/name": :class:`LandmarkGuess`}."""

    mask: np.ndarray
    confidence: dict
    landmarks: dict


def version_folder(layout: DataLayout, name: str, wanted: str | None) -> tuple[str, Path] | None:
    """(version, folder) of model ``name`` ("segmentation" | "landmarks"): ``wanted`` is a version
    under ``models/<name>/``, or a folder path; None means the newest version (None when there is
    none). InputError when the wanted version does not exist."""
    from ..discovery import latest_model_version

    if wanted is None:
        version = latest_model_version(layout, name)
        return None if version is None else (version, layout.model_dir(name, version))
    path = Path(wanted).expanduser()
    if path.is_dir():
        return path.name, path
    folder = layout.model_dir(name, wanted)
    if not folder.is_dir():
        have = sorted(p.name for p in layout.model_dir(name).glob("[!.]*")) if layout.model_dir(name).is_dir() else []
        raise InputError(f"no {name} model version {wanted!r} under {layout.model_dir(name)} "
                         f"(versions: {', '.join(have) or 'none'})")
    return wanted, folder


def load_model_set(layout: DataLayout, *, segmentation: str | None = None, landmarks: str | None = None,
                   device: str = "auto", landmark_threshold: float = 0.5) -> ModelSet:
    """The models to apply: the newest versions unless named (``landmarks="none"``: no landmarks).
    InputError when there is no segmentation model, or a named version is missing."""
    from ..landmarks.training import landmark_kind, load_landmark_models
    from ..segmentation.train import load_checkpoint, resolve_device

    dev = resolve_device(device)
    found = version_folder(layout, "segmentation", segmentation)
    if found is None:
        raise InputError(f"no trained segmentation model under {layout.model_dir('segmentation')}: "
                         f"materialize segmentation_model first (or name a checkpoint folder with --model)")
    version, folder = found
    model, cfg, _ = load_checkpoint(folder, dev)
    if cfg.head != "softmax" or cfg.num_classes != 3:
        raise InputError(f"{folder} is not a 3-class bone segmentation model (head {cfg.head}, "
                         f"{cfg.num_classes} classes)")
    out = ModelSet(model, cfg, version, landmark_threshold=landmark_threshold, device=dev)
    if landmarks != "none":
        found = version_folder(layout, "landmarks", landmarks)
        if found is not None:
            out.landmarks_version, lm_folder = found
            out.landmarks, index = load_landmark_models(lm_folder, dev)
            out.landmark_kinds = {k: landmark_kind(index, k) for k in out.landmarks}
    return out


def predict_frames(models: ModelSet, images: list[np.ndarray], batch_size: int = 8) -> list[FramePrediction]:
    """Masks, class confidences and landmarks of RGB frames (any sizes, one batch)."""
    from ..landmarks.postprocess import fit_line, fit_point, support_confidence
    from ..segmentation.predict import class_confidence, class_mask, predict_probabilities

    cfg = models.segmentation_cfg
    probs = predict_probabilities(models.segmentation, images, cfg.input_size, device=models.device,
                                  batch_size=batch_size, roi=cfg.roi())
    maps = {key: predict_probabilities(m, images, c.input_size, device=models.device, batch_size=batch_size)
            for key, (m, c) in models.landmarks.items()}
    out = []
    thr = models.landmark_threshold
    for k, p in enumerate(probs):
        mask = class_mask(p, cfg.head)
        conf = class_confidence(p, mask)
        guesses = {}
        for key, per_frame in maps.items():
            heat = per_frame[k][0]
            kind = models.landmark_kinds[key]
            if kind == "line":
                fit = fit_line(heat, thr)
                pts = None if fit is None else fit.endpoints
            else:
                c = fit_point(heat, thr)
                pts = None if c is None else c[None]
            guesses[key] = LandmarkGuess(kind, pts, support_confidence(heat, thr) if pts is not None else float("nan"))
        out.append(FramePrediction(mask, {"femur": conf[1], "tibia": conf[2]}, guesses))
    return out
