"""Per-frame, per-class IoU and Dice, their summaries, and box plots (thesis figures 3.12, 3.14).

Convention for empty masks (documented because every library differs): for a class absent from
the label AND from the prediction, IoU and Dice are NaN (the frame says nothing about that class;
it is excluded from medians and counted in ``empty``); absent from the label but predicted gives 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CLASS_NAMES = {0: "background", 1: "femur", 2: "tibia"}


def iou_dice(pred: np.ndarray, label: np.ndarray, classes=(1, 2)) -> dict[int, tuple[float, float]]:
    """{class: (IoU, Dice)} for (H,W) integer masks of the same shape; NaN per the convention."""
    pred, label = np.asarray(pred), np.asarray(label)
    if pred.shape != label.shape:
        raise ValueError(f"prediction {pred.shape} and label {label.shape} differ in shape")
    out = {}
    for c in classes:
        p, g = pred == c, label == c
        tp = np.count_nonzero(p & g)
        fp = np.count_nonzero(p & ~g)
        fn = np.count_nonzero(~p & g)
        if tp + fp + fn == 0:
            out[c] = (float("nan"), float("nan"))
        else:
            out[c] = (tp / (tp + fp + fn), 2 * tp / (2 * tp + fp + fn))
    return out


def bone_scores(pred: np.ndarray, ref: np.ndarray, prefix: str = "") -> dict[str, float]:
    """``{prefix}iou_femur``, ``dice_femur``, ``iou_tibia``, ``dice_tibia`` of a 3-class mask
    against its reference (:func:`iou_dice`; the columns of every per-frame table that scores masks)."""
    s = iou_dice(pred, ref)
    return {f"{prefix}iou_femur": s[1][0], f"{prefix}dice_femur": s[1][1],
            f"{prefix}iou_tibia": s[2][0], f"{prefix}dice_tibia": s[2][1]}


def metric_rows(preds, labels, frame_ids, classes=(1, 2)) -> list[dict]:
    """Rows (frame, bone, iou, dice) for paired masks."""
    rows = []
    for fid, p, g in zip(frame_ids, preds, labels):
        for c, (iou, dice) in iou_dice(p, g, classes).items():
            rows.append({"frame_index": int(fid), "bone": CLASS_NAMES.get(c, str(c)), "iou": iou, "dice": dice})
    return rows


def summarize(rows: "pd.DataFrame", by=("bone",)) -> "pd.DataFrame":  # noqa: F821
    """Median, quartiles and counts of IoU/Dice per group; ``empty`` counts NaN frames."""
    import pandas as pd

    def agg(g):
        iou, dice = g["iou"].dropna(), g["dice"].dropna()
        return pd.Series({"frames": len(iou), "empty": int(g["iou"].isna().sum()),
                          "iou_median": iou.median() if len(iou) else np.nan,
                          "iou_q1": iou.quantile(0.25) if len(iou) else np.nan,
                          "iou_q3": iou.quantile(0.75) if len(iou) else np.nan,
                          "dice_median": dice.median() if len(dice) else np.nan})

    return rows.groupby(list(by)).apply(agg, include_groups=False).reset_index()


def boxplot_png(rows: "pd.DataFrame", path: str | Path, title: str, group: str = "session") -> Path:  # noqa: F821
    """Box plots of IoU and Dice per ``group`` and bone, like the thesis's figures 3.12 / 3.14."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import write_figure_png

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    groups = sorted(rows[group].unique()) if group in rows else ["all"]
    for ax, metric in zip(axes, ("iou", "dice")):
        data, names = [], []
        for g in groups:
            for bone in ("femur", "tibia"):
                sel = rows[(rows[group] == g) & (rows["bone"] == bone)] if group in rows else rows[rows["bone"] == bone]
                data.append(sel[metric].dropna().to_numpy())
                names.append(f"{g}\n{bone}")
        ax.boxplot([d if len(d) else [np.nan] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=8)
        ax.set_title(metric.upper())
        ax.set_ylim(0, 1)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return write_figure_png(fig, path)


def overlay(rgb: np.ndarray, pred: np.ndarray, label: np.ndarray | None = None) -> np.ndarray:
    """Prediction vs label colours (thesis figure 3.16): true positives green, false positives
    red, false negatives blue, per bone; without a label, femur yellow and tibia cyan."""
    out = rgb.astype(np.float32).copy()
    if label is None:
        tint = [((pred == 1), (255, 220, 0)), ((pred == 2), (0, 220, 255))]
    else:
        bone_p, bone_g = pred > 0, label > 0
        same = pred == label
        tint = [(bone_p & bone_g & same, (0, 200, 0)), (bone_p & ~(bone_g & same), (230, 0, 0)),
                (bone_g & ~bone_p, (0, 80, 255))]
    for m, c in tint:
        out[m] = 0.45 * out[m] + 0.55 * np.array(c, np.float32)
    return np.clip(out, 0, 255).astype(np.uint8)
