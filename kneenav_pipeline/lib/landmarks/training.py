"""One binary U-Net (sigmoid head) per landmark, on the segmentation code (thesis 5.1).

The hyper-parameters come from a leave-one-subject-out random search on one landmark (the thesis
searched on Whiteside's line), scored by the mean over folds of the median landmark IoU on the
validation subject; the best configuration then trains every landmark's model on all training
sessions. A landmark visible in too few training frames gets no model (recorded with the reason).
Checkpoints: ``models/landmarks/<version>/<bone>_<name>/`` (the segmentation checkpoint format)
and ``index.json`` listing them and the skipped landmarks.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..atomic import write_text_atomic
from ..errors import InputError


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
    import shutil

    from ..segmentation.train import fingerprint, save_checkpoint, train_model

    final = Path(out_dir)
    # built under a hidden name and renamed when complete: a killed run never leaves a version
    # folder that the newest-version lookup would pick up half-written
    out_dir = final.parent / f".{final.name}.partial"
    shutil.rmtree(out_dir, ignore_errors=True)
    index = {"models": {}, "skipped": {}, "config": cfg.to_dict(), **(extra or {})}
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
        folder = save_checkpoint(out_dir / model_folder_name(key), res.model, cfg,
                                 metrics={"history": res.history}, data_fingerprint=fp,
                                 extra={"landmark": key, "frames": len(train), "positive_frames": positives})
        index["models"][key] = {"folder": folder.name, "kind": (kinds or {}).get(key, landmark_kind({}, key)),
                                "frames": len(train), "positive_frames": positives,
                                "train_seconds": round(res.seconds, 1), "final_loss": res.history[-1]["loss"],
                                "data_fingerprint": fp}
    write_text_atomic(out_dir / "index.json", json.dumps(index, indent=2, default=float) + "\n")
    if final.exists():
        shutil.rmtree(final)
    out_dir.rename(final)
    return index


def load_landmark_models(folder: Path, device: str = "auto") -> tuple[dict, dict]:
    """({landmark key: (model, TrainConfig)}, index) from a version folder."""
    from ..segmentation.train import load_checkpoint

    folder = Path(folder)
    path = folder / "index.json"
    if not path.is_file():
        raise InputError(f"{folder} is not a landmark model version (no index.json)")
    index = json.loads(path.read_text())
    models = {}
    for key, entry in index["models"].items():
        model, cfg, _ = load_checkpoint(folder / entry["folder"], device)
        if cfg.head != "sigmoid":
            raise InputError(f"{folder / entry['folder']} is not a landmark (sigmoid) model")
        models[key] = (model, cfg)
    return models, index


def landmark_kind(index: dict, key: str) -> str:
    """"point" or "line": a version's recorded kind of landmark ``key`` ("bone/name"); for versions
    trained before kinds were recorded, "line" for the known lines (Whiteside's line, the AP axis)."""
    from .definitions import KNOWN_LINES

    kind = index.get("models", {}).get(key, {}).get("kind")
    return kind or ("line" if key.split("/")[-1] in KNOWN_LINES else "point")


def landmark_config(cfg):
    """A TrainConfig turned into a one-channel sigmoid landmark configuration."""
    return replace(cfg, head="sigmoid", num_classes=1)
