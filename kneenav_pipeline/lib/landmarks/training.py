"""Training the landmark networks on the segmentation code: two methods (:mod:`.models`).

``binary`` (the thesis's 5.1, the baseline): one sigmoid U-Net per landmark. The hyper-parameters come from a leave-one-subject-out random search on one landmark (the thesis
searched on Whiteside's line), scored by the mean over folds of the median landmark IoU on the
validation subject; the best configuration then trains every landmark's model on all training
sessions. A landmark visible in too few training frames gets no model (recorded with the reason).
Checkpoints: ``models/landmarks/<version>/<bone>_<name>/`` (the segmentation checkpoint format)
and ``index.json`` listing them and the skipped landmarks.

``heatmap``: one network for the knee (``heatmap`` head), a channel per point landmark of either
bone and two per line (its ends) that is visible in enough training frames, trained once on every
frame where a bone is labelled; checkpoint ``models/landmarks/<version>/knee/``; ``index.json``
maps each landmark to the network and its channels (``networks``), with ``method: heatmap``. A
landmark's ``train_seconds`` is its share of the network's training time.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..atomic import built_dir, write_text_atomic


def summarize_landmark_search(per_fold):
    """One row per trial (mean and spread over folds of the median landmark IoU), best first."""
    keys = ["trial", "epochs", "learning_rate", "dropout", "freeze_encoder", "decoder_filters", "input_h", "input_w"]
    df = per_fold.assign(score=per_fold["landmark_iou_median"].fillna(0.0))
    g = df.groupby(keys, as_index=False).agg(
        landmark_iou_mean=("score", "mean"), landmark_iou_std=("score", "std"),
        landmark_dice_mean=("landmark_dice_median", "mean"), folds=("fold", "count"),
        train_seconds=("train_seconds", "sum"))
    return g.sort_values("landmark_iou_mean", ascending=False).reset_index(drop=True)


def model_folder_name(key: str) -> str:
    return key.replace("/", "_")


def train_landmark_models(samples: dict[str, list], cfg, out_dir: Path, *, min_visible_frames: int,
                          vgg11_weights: str | None = None, device: str = "auto", log=print,
                          extra: dict | None = None, kinds: dict[str, str] | None = None) -> dict:
    """Train one model per landmark key on its samples; write the checkpoints and ``index.json``
    under ``out_dir`` (a version folder) atomically per model; returns the index. ``kinds``:
    {key: "point" | "line"}, recorded so that a prediction knows how to read each map."""
    from ..segmentation.train import fingerprint, save_checkpoint, train_model

    index = {"method": "binary", "models": {}, "skipped": {}, "config": cfg.to_dict(), **(extra or {})}
    # built under a hidden name and renamed when complete: a killed run never leaves a version
    # folder that the newest-version lookup would pick up half-written
    with built_dir(out_dir) as work:
        for key, train in samples.items():
            positives = sum(int(np.asarray(s.label).any()) for s in train)
            if positives < min_visible_frames:
                index["skipped"][key] = f"visible in {positives} training frames, fewer than {min_visible_frames}"
                log(f"{key}: no model ({index['skipped'][key]})")
                continue
            log(f"{key}: training on {len(train)} frames ({positives} with the landmark visible)")
            res = train_model(train, cfg, vgg11_weights=vgg11_weights, device=device,
                              log=lambda m: log(f"{key}: {m}") if "step" not in m else None)
            fp = fingerprint(train)
            folder = save_checkpoint(work / model_folder_name(key), res.model, cfg,
                                     metrics={"history": res.history}, data_fingerprint=fp,
                                     extra={"landmark": key, "frames": len(train), "positive_frames": positives})
            index["models"][key] = {"folder": folder.name, "kind": (kinds or {}).get(key, landmark_kind({}, key)),
                                    "frames": len(train), "positive_frames": positives,
                                    "train_seconds": round(res.seconds, 1), "final_loss": res.history[-1]["loss"],
                                    "data_fingerprint": fp}
        write_text_atomic(work / "index.json", json.dumps(index, indent=2, default=float) + "\n")
    return index


def train_heatmap_models(samples: dict[str, list], channels: dict[str, dict[str, list[int]]],
                         positives: dict[str, int], cfg, out_dir: Path, *, min_visible_frames: int,
                         kinds: dict[str, str], vgg11_weights: str | None = None, init_weights: str | None = None,
                         device: str = "auto", log=print, extra: dict | None = None,
                         max_steps: int | None = None, line_fit: bool = False) -> dict:
    """One heatmap network per entry of ``samples`` (``{"knee": [...]}``; their ``points`` per
    channel), ``channels[name]`` {key: its channels}, ``positives[key]``: training frames where the landmark
    is labelled (fewer than ``min_visible_frames``: left out, recorded); ``init_weights``: a UNet11
    ``model.pt`` to start from (the bone segmentation model); ``max_steps``: at most this many
    optimizer steps (``cfg.epochs`` cut to fit; None: all of them); ``line_fit``: a line landmark
    (two keypoints in ``channels``) is one output channel whose target is its segment
    (:mod:`..segmentation.heatmaps`, ``line_channels``), else a channel per end. Written like
    :func:`train_landmark_models` (a hidden folder renamed when complete); returns the index, whose
    ``networks[name]["channels"]`` maps each landmark to its output channels."""
    from ..segmentation.train import epochs_for_steps, fingerprint, save_checkpoint, train_model

    index = {"method": "heatmap", "models": {}, "networks": {}, "skipped": {}, "config": cfg.to_dict(),
             **(extra or {})}
    with built_dir(out_dir) as work:
        for name, train in samples.items():
            kept, old, lines, outputs = {}, [], [], 0
            for key, chans in channels[name].items():
                if positives.get(key, 0) < min_visible_frames:
                    index["skipped"][key] = (f"visible in {positives.get(key, 0)} training frames, fewer than "
                                             f"{min_visible_frames}")
                    log(f"{key}: no channel ({index['skipped'][key]})")
                    continue
                width = 1 if line_fit else len(chans)        # output channels; ``chans`` are keypoints
                if line_fit and len(chans) == 2:
                    lines.append(outputs)
                kept[key] = list(range(outputs, outputs + width))
                outputs += width
                old += chans
            if not kept or not train:
                continue
            train = [replace(x, points=tuple(x.points[c] for c in old),
                             unknown=tuple(k for k, c in enumerate(old) if c in x.unknown)) for x in train]
            # a fixed step budget: more training frames buy variety, not time
            net_cfg = replace(cfg, head="heatmap", num_classes=outputs, line_channels=tuple(lines),
                              epochs=epochs_for_steps(cfg.epochs, len(train), cfg.batch_size, max_steps=max_steps))
            log(f"{name}: training one heatmap network on {len(train)} frames for {len(kept)} landmarks "
                f"({outputs} channels, {len(lines)} of them lines, {net_cfg.epochs} epochs)")
            res = train_model(train, net_cfg, vgg11_weights=vgg11_weights, init_weights=init_weights, device=device,
                              log=lambda m: log(f"{name}: {m}") if "step" not in m else None)
            fp = fingerprint(train)
            folder = save_checkpoint(work / name, res.model, net_cfg, metrics={"history": res.history},
                                     data_fingerprint=fp, extra={"network": name, "channels": kept, "frames": len(train)})
            index["networks"][name] = {"folder": folder.name, "channels": kept, "frames": len(train),
                                       "train_seconds": round(res.seconds, 1), "final_loss": res.history[-1]["loss"],
                                       "data_fingerprint": fp}
            for key, chans in kept.items():
                index["models"][key] = {"folder": folder.name, "channels": chans,
                                        "kind": kinds.get(key, landmark_kind({}, key)), "frames": len(train),
                                        "positive_frames": positives[key],
                                        "train_seconds": round(res.seconds / len(kept), 1)}
        write_text_atomic(work / "index.json", json.dumps(index, indent=2, default=float) + "\n")
    return index


def landmark_kind(index: dict, key: str) -> str:
    """"point" or "line": a version's recorded kind of landmark ``key`` ("bone/name"); for versions
    trained before kinds were recorded, "line" for the known lines (Whiteside's line, the AP axis)."""
    from .definitions import KNOWN_LINES

    kind = index.get("models", {}).get(key, {}).get("kind")
    return kind or ("line" if key.split("/")[-1] in KNOWN_LINES else "point")


def landmark_config(cfg):
    """A TrainConfig turned into a one-channel sigmoid landmark configuration."""
    return replace(cfg, head="sigmoid", num_classes=1)
