"""The trained models applied to frames of any size: the pipeline's own preprocessing.

Segmentation runs exactly as the ``bone_masks`` asset runs it (:func:`..segmentation.predict.
predict_boxed` with the checkpoint's input size and region of interest: the whole frame,
then the knee's crop); landmarks as ``landmark_predictions`` runs them
(:meth:`..landmarks.models.LandmarkModels.locate`, the heatmap networks on the knee crop of the
frame's own mask). Nothing here depends on the frame's size or orientation: probabilities are
resized back to each frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..layout import DataLayout


@dataclass
class ModelSet:
    """Loaded models: the segmentation network and its config and version; ``landmarks`` a
    :class:`..landmarks.models.LandmarkModels` (None when no landmark model is used) and its
    version."""

    segmentation: object
    segmentation_cfg: object
    segmentation_version: str
    landmarks: object = None
    landmarks_version: str | None = None
    device: str = "cpu"

    @property
    def landmark_keys(self) -> list[str]:
        return self.landmarks.keys if self.landmarks is not None else []


@dataclass
class FramePrediction:
    """``mask`` (H,W) uint8 (0 background, 1 femur, 2 tibia) at the frame's size; ``confidence``
    {"femur", "tibia"}: mean class probability over the class's pixels (NaN without any);
    ``landmarks`` {"bone/name": :class:`..landmarks.models.LandmarkGuess`}."""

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
                   device: str = "auto", landmark_options: dict | None = None) -> ModelSet:
    """The models to apply: the newest versions unless named (``landmarks="none"``: no landmarks);
    ``landmark_options``: how the landmark networks' maps are read, the keywords of
    :func:`..landmarks.models.load_landmark_models` (:func:`..landmarks.models.reading_options` of
    the landmark stage's parameters; None: that function's defaults), on the ``auto`` runtime
    (the segmentation network's) unless they name another.
    InputError when there is no segmentation model, or a named version is missing."""
    from ..landmarks.models import load_landmark_models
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
    out = ModelSet(model, cfg, version, device=dev)
    if landmarks != "none":
        found = version_folder(layout, "landmarks", landmarks)
        if found is not None:
            out.landmarks_version, lm_folder = found
            # the segmentation network's runtime unless the options name one
            out.landmarks = load_landmark_models(lm_folder, dev, **{"runtime": "auto", **(landmark_options or {})})
    return out


def predict_frames(models: ModelSet, images: list[np.ndarray], batch_size: int = 8,
                   side: str | None = None) -> list[FramePrediction]:
    """Masks, class confidences and landmarks of RGB frames (any sizes, one batch); ``side``: the
    knee's ("left" | "right"), for landmark networks trained on one side's view."""
    from ..segmentation.predict import predict_boxed

    cfg = models.segmentation_cfg
    probs = predict_boxed(models.segmentation, images, cfg.input_size, device=models.device,
                          batch_size=batch_size, roi=cfg.roi(), runtime="auto")
    masks = [p.class_mask(cfg.head) for p in probs]
    guesses = models.landmarks.locate(images, masks, sides=[side] * len(images), batch_size=batch_size) \
        if models.landmarks else \
        [{} for _ in images]
    out = []
    for p, mask, g in zip(probs, masks, guesses):
        conf = p.class_confidence(mask)
        out.append(FramePrediction(mask, {"femur": conf[1], "tibia": conf[2]}, g))
    return out
