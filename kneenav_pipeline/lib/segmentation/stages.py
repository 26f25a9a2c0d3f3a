"""The segmentation stage's per-session work, Dagster-free: label propagation and bone masks.

Frames are the ``inpainted_frames`` images; labels are (H,W) uint8 masks (0 background, 1 femur,
2 tibia) written as PNG under ``out/<asset>/<session>/NNNNNN.png`` (NNNNNN = frame_index).
References for metrics: the simulator's ground-truth masks when the session has them (named by
recording frame number), else the session's manual labels.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..atomic import Generation, atomic_path
from ..errors import InputError
from ..frame_pool import chunks, map_frames
from ..layout import DataLayout
from .labels import load_label, read_manual_labels, read_mask_png
from .metrics import bone_scores
from .search import split_for_propagation
from ..images import read_rgb
from .config import Sample, TrainConfig
from .predict import predict
from .train import epochs_for_steps, train_model


LABEL_COLUMNS = {"frame_index": "int64", "color_frame_number": "int64", "label_path": "str", "source": "str",
                 "held_out": "bool", "femur_px": "int64", "tibia_px": "int64"}


def write_mask_png(path: Path, mask: np.ndarray) -> None:
    """Atomic PNG of a uint8 mask, or of a uint16 bit mask (landmark labels) kept as 16-bit."""
    import cv2

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), mask if mask.dtype == np.uint16 else mask.astype(np.uint8)):
            raise OSError(f"cannot write {path}")


def truth_masks(layout: DataLayout, session: str) -> dict[int, Path]:
    """{recording frame number: simulator ground-truth mask path}; empty for real sessions."""
    d = layout.sim_ground_truth_dir(session) / "masks"
    return {int(p.stem): p for p in d.glob("*.png")} if d.is_dir() else {}


def propagate_labels(layout: DataLayout, session: str, frames, inpainted, cfg: TrainConfig, *, k: int,
                     holdout_every: int, min_steps: int = 1, vgg11_weights: str | None = None,
                     device: str = "auto", log=print, runtime: str = "auto"):
    """The thesis's semi-supervised labels for one session (bone instance).

    Picks up to ``k`` manual frames spread over time (every ``holdout_every``-th manual frame held
    out), trains a model on them that deliberately fits this instance, predicts every frame on
    ``runtime`` (:mod:`.runtime`, as the bone masks). Manual frames keep their manual label.
    Returns (per-frame table, summary dict).

    A session without manual labels (a new recording not annotated yet) gets an empty table and a
    ``skipped`` reason: it is not used for training, and its inference does not need labels.
    """
    import pandas as pd

    from ..results import read_asset_table

    manual = read_manual_labels(layout.manual_labels_dir(session))
    if not manual:
        reason = f"session {session} has no manual labels in {layout.manual_labels_dir(session)}"
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in LABEL_COLUMNS.items()}), \
            {"manual_labels": 0, "skipped": reason}
    number_of = dict(zip(frames["frame_index"].astype(int), frames["color_frame_number"].astype(int)))
    index_of = {n: i for i, n in number_of.items()}
    labelled = {index_of[n]: v for n, v in manual.items() if n in index_of}
    if not labelled:
        raise InputError(f"session {session}: none of its {len(manual)} manual labels names a frame of the "
                         f"frames asset (labels are named by the recording's color frame number)")
    img_dir = layout.asset_dir("inpainted_frames", session)
    path_of = dict(zip(inpainted["frame_index"].astype(int), inpainted["path"]))
    train_idx, held = split_for_propagation(list(labelled), k, holdout_every)
    train = [Sample(img_dir / path_of[i], labelled[i], f"{session}/{i}") for i in train_idx]
    cfg = replace(cfg, epochs=epochs_for_steps(cfg.epochs, len(train), cfg.batch_size, min_steps=min_steps))
    log(f"{session}: {len(manual)} manual labels, {len(train)} used for training ({cfg.epochs} epochs), "
        f"{len(held)} held out")
    result = train_model(train, cfg, vgg11_weights=vgg11_weights, device=device, log=log)
    truth = truth_masks(layout, session)
    out_dir = layout.asset_dir("propagated_labels", session)
    gen = Generation.for_table(out_dir, read_asset_table(layout, "propagated_labels", session), "label_path")
    rows = []
    order = sorted(path_of)
    # boxes from the training frames' labels only: a held-out frame's box comes from a neighbour
    near_box = _nearest_label_boxes(order, {i: labelled[i] for i in train_idx}, cfg)
    for chunk in chunks(order):
        imgs = map_frames(read_rgb, [img_dir / path_of[i] for i in chunk])     # decoded side by side
        preds = predict(result.model, imgs, cfg.input_size, roi=cfg.roi(), boxes=[near_box.get(i) for i in chunk],
                        runtime=runtime)
        for i, pred in zip(chunk, preds):
            manual_mask = load_label(labelled[i]) if i in labelled else None
            final = manual_mask if manual_mask is not None else pred
            name = f"{i:06d}.png"
            write_mask_png(gen.dir / name, final)
            row = {"frame_index": i, "color_frame_number": number_of[i], "label_path": name,
                   "source": "manual" if manual_mask is not None else "propagated", "held_out": i in held,
                   "femur_px": int((final == 1).sum()), "tibia_px": int((final == 2).sum())}
            if i in held:
                row.update(bone_scores(pred, manual_mask, "agree_"))
            if number_of[i] in truth:
                row.update(bone_scores(final, read_mask_png(truth[number_of[i]]), "truth_"))
            rows.append(row)
    table = gen.commit(pd.DataFrame(rows), "label_path", legacy=tuple(f.name for f in out_dir.glob("[0-9]*.png")))
    summary = {"manual_labels": len(manual), "trained_on": len(train), "held_out": len(held),
               "train_seconds": round(result.seconds, 1), "final_loss": result.history[-1]["loss"]}
    for col in [c for c in table.columns if c.startswith(("agree_iou", "truth_iou"))]:
        sel = table[col] if col.startswith("agree_") else table.loc[table["source"] == "propagated", col]
        summary[f"{col}_median"] = float(sel.median()) if sel.notna().any() else None
    return table, summary


def _nearest_label_boxes(frames: list[int], labelled: dict, cfg: TrainConfig) -> dict[int, tuple]:
    """{frame index: the knee ROI box of the nearest labelled frame} for a model with a region of
    interest (the session's own labels a few frames away say where the bones are better than a
    coarse pass of a model fitted to a handful of frames); empty without one."""
    from .roi import mask_box

    roi = cfg.roi()
    if roi is None or not labelled:
        return {}
    h, w = cfg.input_size
    keys = np.array(sorted(labelled))
    box_of = {int(k): mask_box(load_label(labelled[int(k)]), w / h, roi) for k in keys}
    return {i: box_of[int(keys[np.argmin(np.abs(keys - i))])] for i in frames}


def session_samples(layout: DataLayout, session: str, labels_table, inpainted) -> list[Sample]:
    """Training samples of a session: its inpainted frames with their propagated labels."""
    img_dir = layout.asset_dir("inpainted_frames", session)
    lab_dir = layout.asset_dir("propagated_labels", session)
    path_of = dict(zip(inpainted["frame_index"].astype(int), inpainted["path"]))
    return [Sample(img_dir / path_of[int(r.frame_index)], lab_dir / r.label_path, f"{session}/{r.frame_index}")
            for r in labels_table.itertuples(index=False) if int(r.frame_index) in path_of]


def predict_bone_masks(layout: DataLayout, session: str, frames, inpainted, model, cfg: TrainConfig, *,
                       overlays: int = 6, log=print, runtime: str = "auto"):
    """Masks for every frame with ``model``; per-frame stats and metrics against the reference
    (simulator truth, else manual labels), overlays for ``overlays`` frames, a box plot.
    ``runtime``: the inference runtime (:mod:`.runtime`; ``auto``: ONNX Runtime on the CPU)."""
    import cv2
    import pandas as pd

    from ..results import read_asset_table
    from .metrics import boxplot_png, overlay

    number_of = dict(zip(frames["frame_index"].astype(int), frames["color_frame_number"].astype(int)))
    truth = truth_masks(layout, session)
    manual = {} if truth else read_manual_labels(layout.manual_labels_dir(session))
    img_dir = layout.asset_dir("inpainted_frames", session)
    out_dir = layout.asset_dir("bone_masks", session)
    (out_dir / "overlays").mkdir(parents=True, exist_ok=True)
    previous = read_asset_table(layout, "bone_masks", session)
    gen = Generation.for_table(out_dir, previous, "mask_path")
    path_of = dict(zip(inpainted["frame_index"].astype(int), inpainted["path"]))
    order = sorted(path_of)
    show = set(np.unique(np.round(np.linspace(0, len(order) - 1, min(overlays, len(order)))).astype(int)).tolist()) \
        if overlays and order else set()
    rows = []
    for chunk in chunks(order):
        imgs = map_frames(read_rgb, [img_dir / path_of[i] for i in chunk])     # decoded side by side
        for i, rgb, pred in zip(chunk, imgs, predict(model, imgs, cfg.input_size, roi=cfg.roi(), runtime=runtime)):
            name = f"{i:06d}.png"
            write_mask_png(gen.dir / name, pred)
            n = number_of.get(i, -1)
            ref, kind = None, None
            if n in truth:
                ref, kind = read_mask_png(truth[n]), "truth"
            elif n in manual:
                ref, kind = load_label(manual[n]), "manual"
            row = {"frame_index": i, "color_frame_number": n, "mask_path": name,
                   "femur_px": int((pred == 1).sum()),
                   "tibia_px": int((pred == 2).sum()), "reference": kind}
            if ref is not None:
                row.update(bone_scores(pred, ref, ""))
            if len(rows) in show:                # this frame's position in the session's order
                with atomic_path(out_dir / "overlays" / name) as tmp:
                    cv2.imwrite(str(tmp), np.ascontiguousarray(overlay(rgb, pred, ref)[..., ::-1]))
            rows.append(row)
        log(f"{session}: {len(rows)}/{len(order)} frames segmented")
    # masks of the layout before generations (NNNNNN.png beside overlays/) go once nothing lists them
    table = gen.commit(pd.DataFrame(rows), "mask_path", legacy=tuple(p.name for p in out_dir.glob("[0-9]*.png")))
    if "iou_femur" in table:
        long = pd.concat([pd.DataFrame({"session": session, "bone": b, "iou": table[f"iou_{b}"],
                                        "dice": table[f"dice_{b}"]}) for b in ("femur", "tibia")])
        boxplot_png(long, out_dir / "metrics.png", f"{session}: IoU and Dice per frame vs {table['reference'].dropna().iloc[0]}")
    return table
