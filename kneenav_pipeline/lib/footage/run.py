"""``kneenav predict``'s work: footage in, a folder of results out, atomically.

The results are built in a hidden folder beside ``out_dir`` and renamed onto it when complete, so
an interrupted or failed run never leaves half a result and never destroys the previous one. A
folder that holds something other than an earlier prediction is refused. Frames stream through in
batches (memory bounded by one batch whatever the footage's length); unreadable frames of an image
folder are skipped with their reason.

``predict.json`` records the input, the model versions and folders, the device, the frame counts
and skips, the speed (frames per second of the whole loop: reading, inference, writing) and, with
labels, the median scores.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

RUN_FILE = "predict.json"


@dataclass
class PredictRun:
    """What a run wrote: ``table`` (one row per frame), ``skipped`` [(name, reason)], ``seconds``
    (the loop's wall time), ``scores`` (per-bone medians against the labels, or None)."""

    out_dir: Path
    table: object
    skipped: list = field(default_factory=list)
    seconds: float = 0.0
    scores: object = None

    @property
    def frames_per_s(self) -> float:
        return len(self.table) / self.seconds if self.seconds > 0 else float("nan")


def check_out_dir(out_dir: Path) -> None:
    """InputError when ``out_dir`` exists and holds something other than an earlier prediction."""
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / RUN_FILE).is_file())):
        raise InputError(f"--out {out_dir} exists and is not a kneenav predict output; give a new or empty folder")


def _label_scores(mask: np.ndarray, labels_dir: Path, name: str) -> tuple[dict, np.ndarray | None]:
    """(``labelled`` and the bone scores against ``labels_dir/NAME.png`` (:func:`..segmentation.
    metrics.bone_scores`) or the reason the label could not be used, the label or None)."""
    from ..segmentation.labels import read_mask_png
    from ..segmentation.metrics import bone_scores

    path = labels_dir / f"{name}.png"
    if not path.is_file():
        return {"labelled": False, "label_problem": "no label"}, None
    try:
        label = read_mask_png(path)
    except InputError as e:
        return {"labelled": False, "label_problem": str(e)}, None
    if label.shape != mask.shape:
        return {"labelled": False, "label_problem": f"label {label.shape[1]}x{label.shape[0]} is not the frame's "
                                                    f"{mask.shape[1]}x{mask.shape[0]}"}, None
    return {"labelled": True, "label_problem": "", **bone_scores(mask, label)}, label


def predict_footage(footage, models, out_dir: str | Path, *, labels_dir: str | Path | None = None,
                    batch_size: int = 8, video: bool = True, progress=None, command: str = "",
                    side: str | None = None) -> PredictRun:
    """Apply ``models`` (:class:`.inference.ModelSet`) to every frame of ``footage``
    (:class:`.reader.Footage`); write the results (see :mod:`.outputs`) to ``out_dir``. ``side``:
    the knee's side, when known (landmark networks trained on one side's view mirror the other's)."""
    import pandas as pd

    from ..atomic import built_dir, write_parquet_atomic, write_text_atomic
    from .inference import predict_frames
    from .outputs import OverlayVideo, frame_row, overlay_image, write_rgb_png
    from ..segmentation.stages import write_mask_png

    out_dir = Path(out_dir).expanduser().absolute()
    check_out_dir(out_dir)
    labels_dir = Path(labels_dir).expanduser() if labels_dir else None
    if labels_dir is not None and not labels_dir.is_dir():
        raise InputError(f"--labels {labels_dir} is not a folder")
    rows, skipped = [], []
    t0 = time.perf_counter()
    with built_dir(out_dir) as work:
        (work / "masks").mkdir()
        (work / "overlays").mkdir()
        writer = OverlayVideo(work / "overlay.mp4", footage.frame_rate) if video else None
        batch = []

        def flush():
            for frame, pred in zip(batch, predict_frames(models, [f.rgb for f in batch], batch_size, side)):
                row = frame_row(frame, pred)
                label = None
                if labels_dir is not None:
                    scored, label = _label_scores(pred.mask, labels_dir, frame.name)
                    row.update(scored)
                write_mask_png(work / row["mask_path"], pred.mask)
                shown = overlay_image(frame.rgb, pred, label)
                write_rgb_png(work / row["overlay_path"], shown)
                if writer is not None:
                    writer.add(shown)
                rows.append(row)
            if progress:
                progress(len(batch))
            batch.clear()

        try:
            for frame in footage.frames():
                if frame.rgb is None:
                    skipped.append((frame.name, frame.problem))
                    continue
                batch.append(frame)
                if len(batch) == batch_size:
                    flush()
            if batch:
                flush()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        if writer is not None:
            writer.close()
        seconds = time.perf_counter() - t0
        if not rows:
            raise InputError(f"{footage.path}: no frame could be read"
                             + (f" ({skipped[0][0]}: {skipped[0][1]})" if skipped else ""))
        table = pd.DataFrame(rows)
        write_parquet_atomic(table, work / "predictions.parquet")
        run = PredictRun(out_dir, table, skipped, seconds, _summarize_scores(table, work) if labels_dir else None)
        record = _run_record(footage, models, run, labels_dir, video, command, side)
        write_text_atomic(work / RUN_FILE, json.dumps(record, indent=2, default=_json_default) + "\n")
    return run


def _summarize_scores(table, work: Path):
    """Per-bone IoU/Dice medians over the labelled frames (:func:`..segmentation.metrics.summarize`)
    and their box plot ``scores.png``; None without a usable label."""
    import pandas as pd

    from ..segmentation.metrics import boxplot_png, summarize

    sel = table[table["labelled"]] if "labelled" in table else table.iloc[:0]
    if sel.empty or "iou_femur" not in sel:
        return None
    long = pd.concat([pd.DataFrame({"frame_index": sel["frame_index"], "bone": b, "iou": sel[f"iou_{b}"],
                                    "dice": sel[f"dice_{b}"]}) for b in ("femur", "tibia")])
    boxplot_png(long, work / "scores.png", f"IoU and Dice per frame against the labels ({len(sel)} frames)")
    return summarize(long)


def _run_record(footage, models, run: PredictRun, labels_dir, video: bool, command: str, side: str | None) -> dict:
    rec = {"command": command, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "input": {"path": str(Path(footage.path).absolute()), "kind": footage.kind, "fps": footage.fps,
                     "every": footage.every},
           "models": {"segmentation": models.segmentation_version, "landmarks": models.landmarks_version,
                      "landmark_keys": models.landmark_keys, "device": models.device},
           "side": side, "frames": len(run.table), "skipped": [{"name": n, "reason": r} for n, r in run.skipped],
           "seconds": round(run.seconds, 3), "frames_per_s": round(run.frames_per_s, 3),
           "outputs": {"masks": "masks/", "overlays": "overlays/", "table": "predictions.parquet",
                       "video": "overlay.mp4" if video else None}}
    if labels_dir is not None:
        rec["labels"] = str(Path(labels_dir).absolute())
        rec["labelled_frames"] = int(run.table["labelled"].sum()) if "labelled" in run.table else 0
        rec["scores"] = None if run.scores is None else run.scores.to_dict(orient="records")
    return rec


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)
