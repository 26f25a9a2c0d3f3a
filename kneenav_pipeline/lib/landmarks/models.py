"""A landmark model version, loaded: the networks of either method and the one way to apply them.

Two methods (``index.json`` field ``method``):

- ``binary`` (the thesis's, the baseline): one sigmoid U-Net per landmark on the whole frame, its
  map thresholded (``threshold``) and read by :func:`.postprocess.fit_line` / ``fit_point``;
  confidence: the mean probability of the fitted pixels.
- ``heatmap``: one network for the knee with a channel per point landmark of either bone and two
  per line (its ends), on the knee's crop, read by :mod:`.heatmap` (soft-argmax; a line is the segment between
  its ends); confidence: the presence probability (a line's: the lower of its ends'); below
  ``min_presence`` the landmark is reported missing; predicted error ``sd_px``: the softmax's
  spread (a line's: the larger of its ends').

Either method reports a line missing when its two ends lie closer than ``min_line_px`` (px of the
frame; the landmark stage's ``min_line_length_px``, by default its label band's width): such a
segment has no direction, and its angle is noise (on a demo frame the heatmap's two A-P axis ends
lay 0.3 px apart and the line's direction moved 21 -> 83 deg between two runs of the same network).

:meth:`LandmarkModels.locate` is what the ``landmark_predictions`` asset and ``kneenav predict``
both call.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .postprocess import MIN_LINE_PX


@dataclass
class LandmarkGuess:
    """A landmark in one frame: ``points_px`` (2,2) line endpoints or (1,2) point (u, v), None when
    the method finds nothing; ``confidence`` in [0, 1] (NaN on a miss); ``sd_px`` the method's
    predicted error, px of the frame (NaN: the method has no error model, the binary one);
    ``reason`` why a miss is one ("" when found)."""

    kind: str
    points_px: np.ndarray | None
    confidence: float
    sd_px: float = float("nan")
    reason: str = ""


def missed(kind: str, reason: str) -> LandmarkGuess:
    """A landmark the method finds nothing of, and why."""
    return LandmarkGuess(kind, None, float("nan"), reason=reason)


def short_line_reason(points_px: np.ndarray, min_line_px: float) -> str:
    """Why a predicted line (2,2 ends, px) is no line: its ends closer than ``min_line_px``
    (its direction is noise); "" when it is long enough (and for a point, (1,2))."""
    if len(points_px) < 2:
        return ""
    length = float(np.linalg.norm(points_px[1] - points_px[0]))
    return f"line {length:.1f} px long, below min_line_length_px {min_line_px:g}" if length < min_line_px else ""


@dataclass
class LandmarkModels:
    """``method``; ``networks``: binary {key: (model, cfg)}, heatmap {network name ("knee"): (model,
    cfg, {key: channels})};
    ``kinds`` {key: "point" | "line"}; ``threshold`` (binary maps) or ``min_presence`` (heatmaps);
    ``min_line_px``: shorter lines are missing (module docstring)."""

    method: str
    networks: dict
    kinds: dict
    threshold: float = 0.5
    min_presence: float = 0.25
    index: dict = field(default_factory=dict)
    test_time_crops: int = 1
    reading: str = "mean"
    min_line_px: float = MIN_LINE_PX

    @property
    def keys(self) -> list[str]:
        return sorted(self.kinds)

    def __len__(self) -> int:
        return len(self.kinds)

    def locate(self, images: list[np.ndarray], bone_masks: list | None = None, *, sides: list | None = None,
               batch_size: int = 8) -> list[dict[str, LandmarkGuess]]:
        """{key: :class:`LandmarkGuess`} per RGB frame; ``bone_masks`` (H,W) 0/1/2 per frame (or
        None) place the heatmap networks' knee crop (the binary networks see the whole frame);
        ``sides`` ("left" | "right" | None per frame): networks trained on one side's view
        (``canonical_side`` in the index) see the other side's frames mirrored, and their answers
        are mirrored back; None: the frame is taken as it is."""
        out = [dict() for _ in images]
        if self.method == "heatmap":
            from ..segmentation.roi import apply_affine
            from .heatmap import bone_box, locate_points, network_views

            masks = list(bone_masks) if bone_masks is not None else [None] * len(images)
            canonical = self.index.get("canonical_side")
            flip = [bool(canonical and side and side != canonical) for side in (sides or [None] * len(images))]
            images = [np.ascontiguousarray(im[:, ::-1]) if f else im for im, f in zip(images, flip)]
            masks = [np.ascontiguousarray(m[:, ::-1]) if f and m is not None else m for m, f in zip(masks, flip)]
            size = self.index.get("frame_size")
            for model, cfg, channels in self.networks.values():
                seen, seen_masks, back, px_per = network_views(images, masks, upright=cfg.upright,
                                                               frame_size=tuple(size) if size else None)
                boxes = [bone_box(m, cfg.input_size, cfg.roi()) for m in seen_masks]
                for k, (ends, presence, spread) in enumerate(locate_points(model, cfg, seen, boxes,
                                                                          batch_size=batch_size,
                                                                          crops=self.test_time_crops,
                                                                          reading=self.reading)):
                    for key, chans in channels.items():
                        conf = float(presence[chans].min())
                        if conf < self.min_presence:
                            out[k][key] = missed(self.kinds[key], f"presence {conf:.3f} below min_presence "
                                                                  f"{self.min_presence:g}")
                            continue
                        # a point: its channel's point; a line: its channel's fit, or (the first
                        # design) the points of its two end channels
                        uv = ends[chans[0]][:1] if self.kinds[key] == "point" else (
                            ends[chans[0]] if len(chans) == 1 else ends[chans, 0])
                        pts = apply_affine(back[k], uv)
                        if flip[k]:
                            pts[:, 0] = images[k].shape[1] - 1 - pts[:, 0]
                        if why := short_line_reason(pts, self.min_line_px):
                            out[k][key] = missed(self.kinds[key], why)
                            continue
                        out[k][key] = LandmarkGuess(self.kinds[key], pts, conf, float(spread[chans].max()) * px_per[k])
            return out
        from ..segmentation.predict import predict_probabilities
        from .postprocess import fit_line, fit_point, support_confidence

        for key, (model, cfg) in self.networks.items():
            for k, p in enumerate(predict_probabilities(model, images, cfg.input_size, batch_size=batch_size)):
                heat = p[0]
                if self.kinds[key] == "line":
                    fit = fit_line(heat, self.threshold)
                    pts = None if fit is None else fit.endpoints
                else:
                    c = fit_point(heat, self.threshold)
                    pts = None if c is None else c[None]
                if pts is None:
                    out[k][key] = missed(self.kinds[key], f"too few pixels above threshold {self.threshold:g}")
                elif why := short_line_reason(pts, self.min_line_px):
                    out[k][key] = missed(self.kinds[key], why)
                else:
                    out[k][key] = LandmarkGuess(self.kinds[key], pts, support_confidence(heat, self.threshold))
        return out


def reading_options(p) -> dict:
    """The keywords of :func:`load_landmark_models` that the landmark stage's parameters set
    (``p``: :class:`...params.LandmarkParams`): how its maps are read, for the
    ``landmark_predictions`` asset, ``kneenav predict`` and the benches alike."""
    return {"threshold": p.threshold, "min_presence": p.heatmap.min_presence,
            "test_time_crops": p.heatmap.test_time_crops, "reading": p.heatmap.reading,
            "runtime": p.inference_runtime, "min_line_px": p.min_line_length_px}


def load_landmark_models(folder: Path, device: str = "auto", *, threshold: float = 0.5,
                         min_presence: float = 0.25, test_time_crops: int = 1,
                         reading: str = "mean", runtime: str = "eager",
                         min_line_px: float = MIN_LINE_PX) -> LandmarkModels:
    """The models of a version folder (``index.json`` and a checkpoint per network); heatmap
    networks read ``test_time_crops`` crops of a frame by ``reading`` (:func:`.heatmap.locate_points`).
    ``runtime``: the heatmap networks' inference runtime (:func:`..segmentation.runtime.inference_model`;
    ``auto``: bfloat16 on a CPU with native bfloat16, else ONNX Runtime; eager on a GPU). The binary
    networks run eager: their maps are thresholded, and bfloat16's rounding moves pixels near the
    threshold across it (a line fit moved by up to 5.8 px on the CI cohort, the heatmaps' soft-argmax
    by 0.11). ``min_line_px``: a predicted line shorter than this (px of the frame) is missing."""
    from ..segmentation.runtime import inference_model
    from ..segmentation.train import load_checkpoint
    from .training import landmark_kind

    folder = Path(folder)
    path = folder / "index.json"
    if not path.is_file():
        raise InputError(f"{folder} is not a landmark model version (no index.json)")
    index = json.loads(path.read_text())
    method = index.get("method", "binary")
    kinds = {key: landmark_kind(index, key) for key in index["models"]}
    networks: dict = {}
    if method == "heatmap":
        for name, entry in index["networks"].items():
            model, cfg, _ = load_checkpoint(folder / entry["folder"], device)
            channels = {k: list(c) for k, c in entry["channels"].items()}
            if cfg.head != "heatmap" or cfg.num_classes != sum(len(c) for c in channels.values()):
                raise InputError(f"{folder / entry['folder']} is not the {name!r} heatmap network of its index")
            networks[name] = (inference_model(model, cfg.input_size, runtime), cfg, channels)
    else:
        for key, entry in index["models"].items():
            model, cfg, _ = load_checkpoint(folder / entry["folder"], device)
            if cfg.head != "sigmoid":
                raise InputError(f"{folder / entry['folder']} is not a landmark (sigmoid) model")
            networks[key] = (model, cfg)
    return LandmarkModels(method, networks, kinds, threshold, min_presence, index, test_time_crops, reading,
                          min_line_px)
