"""The result table (DESIGN.md): one row per evaluated session and bone, filled by each stage.

Stages that have not run leave their fields null. ``build_result_table`` reads only what the
assets wrote (manifests and Parquet tables), so it can be rebuilt at any time (``kneenav results``).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from .atomic import write_text_atomic
from .errors import InputError
from .layout import DataLayout
from .manifest import load_manifest

BONES = ("femur", "tibia")
ROW_FIELDS = (
    "frames", "seg_iou_median", "seg_dice_median", "reg_success_rate", "reg_thesis_success_rate",
    "reg_rot_err_deg_median",
    "reg_trans_err_mm_median", "reg_thesis_trans_err_mm_median", "reg_true_rot_err_deg_median",
    "reg_true_trans_err_mm_median",
    "reg_seconds_median", "reg_clinical_rate", "floor_frames", "floor_rot_err_deg_median",
    "floor_trans_err_mm_median", "reg_true_rot_to_floor", "reg_true_trans_to_floor",
    "seg_scored_frames", "seg_predicted_frames", "reg_attempted", "reg_skip_reason",
)
CLINICAL_DEG, CLINICAL_MM = 3.0, 3.0      # the clinical requirement on a registration's true error


def _frame_count(layout: DataLayout, session: str) -> int | None:
    path = layout.table_path("frames", session)
    if not path.exists():
        return None
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).metadata.num_rows


def read_asset_table(layout: DataLayout, asset: str, session: str):
    """An asset's Parquet table for a session, or None when it has not been materialized."""
    path = layout.table_path(asset, session)
    if not path.exists():
        return None
    import pandas as pd

    return pd.read_parquet(path)


def _segmentation_scores(layout: DataLayout, session: str) -> dict[str, dict]:
    """{bone: {seg_iou_median, seg_dice_median, seg_scored_frames (frames with a reference that
    scores the bone), seg_predicted_frames (frames where the model predicts any pixel of it)}}
    from the bone_masks table, when it exists."""
    table = read_asset_table(layout, "bone_masks", session)
    if table is None:
        return {}
    out = {}
    for bone in BONES:
        row = {}
        if f"{bone}_px" in table:
            row["seg_predicted_frames"] = int((table[f"{bone}_px"] > 0).sum())
        if f"iou_{bone}" in table:
            row["seg_scored_frames"] = int(table[f"iou_{bone}"].notna().sum())
            if table[f"iou_{bone}"].notna().any():
                row["seg_iou_median"] = float(table[f"iou_{bone}"].median())
                row["seg_dice_median"] = float(table[f"dice_{bone}"].median())
        if row:
            out[bone] = row
    return out


def _registration_scores(layout: DataLayout, session: str) -> dict[str, dict]:
    """{bone: reg_* fields} from the bone_registrations table, when it exists (true errors and
    time over the successful registrations, success rate over the attempted ones;
    ``reg_clinical_rate``: attempted frames whose accepted pose is within the clinical requirement,
    < 3 deg and < 3 mm true error; ``reg_true_*_to_floor``: the median true error over the
    session's sensor-only floor)."""
    table = read_asset_table(layout, "bone_registrations", session)
    if table is None:
        return {}
    out = {}
    for bone in BONES:
        tried = table[(table["bone"] == bone) & (table["mode"] != "none")]
        if tried.empty:
            skipped = table.loc[table["bone"] == bone, "reason"] if "reason" in table else None
            out[bone] = {"reg_attempted": 0,
                         "reg_skip_reason": str(skipped.mode().iloc[0]) if skipped is not None and
                         len(skipped) and skipped.astype(bool).any() else "no cloud of this bone"}
            continue
        ok = tried[tried["success"]]
        row = {"reg_attempted": len(tried), "reg_success_rate": float(tried["success"].mean()),
               "reg_seconds_median": float(tried["seconds"].median())}
        if "thesis_success" in tried:
            row["reg_thesis_success_rate"] = float(tried["thesis_success"].mean())
        if "true_rot_err_deg" in ok and len(ok):
            row["reg_true_rot_err_deg_median"] = float(ok["true_rot_err_deg"].median())
            row["reg_true_trans_err_mm_median"] = float(ok["true_trans_err_mm"].median())
        if "true_rot_err_deg" in tried:
            clinical = tried["success"] & (tried["true_rot_err_deg"] < CLINICAL_DEG) & (tried["true_trans_err_mm"] < CLINICAL_MM)
            row["reg_clinical_rate"] = float(clinical.mean())
        out[bone] = row
    evaluation = read_asset_table(layout, "registration_evaluation", session)
    if evaluation is not None:
        for bone in BONES:
            sel = evaluation[evaluation["bone"] == bone]
            if len(sel) and bone in out:
                out[bone]["reg_rot_err_deg_median"] = float(sel["rot_err_deg"].median())
                out[bone]["reg_trans_err_mm_median"] = float(sel["trans_err_mm"].median())
                if "thesis_trans_err_mm" in sel:      # |t| of dT: the thesis's own column
                    out[bone]["reg_thesis_trans_err_mm_median"] = float(sel["thesis_trans_err_mm"].median())
    # the sensor-only floor of a simulated session (registration_evaluation writes it)
    floor_path = layout.asset_dir("registration_evaluation", session) / "floor.json"
    if floor_path.is_file():
        for bone, values in json.loads(floor_path.read_text()).items():
            if bone in BONES:            # the floor stands whether or not the pipeline registered the bone
                out.setdefault(bone, {}).update(values)
    for row in out.values():
        for err, floor, key in (("reg_true_rot_err_deg_median", "floor_rot_err_deg_median", "reg_true_rot_to_floor"),
                                ("reg_true_trans_err_mm_median", "floor_trans_err_mm_median",
                                 "reg_true_trans_to_floor")):
            if row.get(err) is not None and row.get(floor):
                row[key] = float(row[err] / row[floor])
    return out


def _landmark_scores(layout: DataLayout, session: str) -> dict[str, dict]:
    """{bone: {landmark: {dl_/geo_/fused_ err_px_median, err_mm_median, failures, frames}}} from the
    landmark_predictions table, when it exists (frames where the reference sees the landmark)."""
    table = read_asset_table(layout, "landmark_predictions", session)
    if table is None or table.empty:
        return {}
    out: dict[str, dict] = {}
    scored = table[table["reference_visible"]]
    for (bone, name), g in scored.groupby(["bone", "landmark"]):
        entry = {"frames": int(g["frame_index"].nunique())}
        for method, short in (("dl", "dl"), ("geometric", "geo"), ("fused", "fused")):
            m = g[g["method"] == method]
            if m.empty:
                continue
            ok = m[m["detected"]]
            entry[f"{short}_err_px_median"] = float(ok["err_px"].median()) if len(ok) else None
            entry[f"{short}_err_mm_median"] = float(ok["err_mm"].median()) if ok["err_mm"].notna().any() else None
            entry[f"{short}_failures"] = int((~m["detected"]).sum())
        out.setdefault(bone, {})[name] = entry
    return out


def build_result_table(layout: DataLayout) -> dict:
    """Rows for test sessions (all sessions when none has role test), per bone."""
    manifests = []
    for key in layout.session_keys():
        try:
            manifests.append(load_manifest(layout.manifest_path(key)))
        except InputError:
            continue  # a bad manifest is reported by `sessions list`; the table lists the good ones
    evaluated = [m for m in manifests if m.role == "test"] or manifests
    rows = []
    for m in evaluated:
        frames = _frame_count(layout, m.session)
        seg = _segmentation_scores(layout, m.session)
        reg = _registration_scores(layout, m.session)
        lms = _landmark_scores(layout, m.session)
        for bone in BONES:
            row = {"session": m.session, "subject": m.subject, "role": m.role, "bone": bone}
            row.update({f: None for f in ROW_FIELDS})
            row["frames"] = frames
            row.update(seg.get(bone, {}))
            row.update(reg.get(bone, {}))
            row["landmarks"] = lms.get(bone, {})
            rows.append(row)
    return {"rows": rows}


def write_result_json(table: dict, path: str | Path) -> Path:
    return write_text_atomic(path, json.dumps(table, indent=2) + "\n")


def result_table_markdown(table: dict) -> str:
    """The rows as a Markdown table: segmentation, registration (success, clinical share, true
    error and its ratio to the sensor floor) and the median landmark errors per bone."""
    import pandas as pd

    cols = {"session": "session", "bone": "bone", "frames": "frames", "seg_iou_median": "IoU",
            "seg_dice_median": "Dice", "reg_success_rate": "success test", "reg_thesis_success_rate": "thesis rule",
            "reg_clinical_rate": "accepted and < 3 deg, < 3 mm", "reg_true_rot_err_deg_median": "true rot (deg)",
            "reg_true_trans_err_mm_median": "true trans (mm)", "floor_rot_err_deg_median": "floor rot (deg)",
            "floor_trans_err_mm_median": "floor trans (mm)", "reg_true_rot_to_floor": "rot / floor",
            "reg_true_trans_to_floor": "trans / floor"}
    df = pd.DataFrame([{label: row.get(key) for key, label in cols.items()} for row in table["rows"]])
    for method in ("dl", "geo", "fused"):
        df[f"landmarks {method} px (median)"] = [
            _median([e.get(f"{method}_err_px_median") for e in row.get("landmarks", {}).values()]) for row in table["rows"]]
    df["note"] = [row_notes(row) for row in table["rows"]]
    return df.to_markdown(index=False, floatfmt=".3g")


def landmark_table_markdown(table: dict) -> str:
    """Every known landmark of each row's session and bone (the 13 of
    :mod:`.landmarks.definitions`) as a Markdown table: the frames whose reference sees it, and
    per route (DL, geometric, fused) the median error in px and mm over the frames it answers
    and its failures; ``not seen`` where no frame shows it on visible bone."""
    import pandas as pd

    from .landmarks.definitions import KNOWN

    out = []
    for row in table["rows"]:
        lms = row.get("landmarks") or {}
        for name in KNOWN[row["bone"]]:
            e = lms.get(name)
            cells = {"session": row["session"], "landmark": f"{row['bone']}/{name}",
                     "seen in frames": f"{e['frames']} of {row.get('frames')}" if e else "not seen"}
            for short, label in (("dl", "DL"), ("geo", "geometric"), ("fused", "fused")):
                px, mm = (e or {}).get(f"{short}_err_px_median"), (e or {}).get(f"{short}_err_mm_median")
                fails = (e or {}).get(f"{short}_failures")
                cells[f"{label} px / mm"] = "-" if px is None else f"{px:.2f} / {mm:.2f}" if mm is not None else f"{px:.2f} / -"
                cells[f"{label} failures"] = "-" if fails is None else fails
            out.append(cells)
    return pd.DataFrame(out).to_markdown(index=False) if out else ""


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(statistics.median(values)) if values else None


def row_notes(row: dict) -> str:
    """What a row's empty or zero cells mean, in words ("" when every stage scored the bone)."""
    notes = []
    if row.get("seg_scored_frames") == 0:
        notes.append("segmentation: no frame's reference shows this bone")
    elif row.get("seg_predicted_frames") == 0:
        notes.append("segmentation: the model predicts no pixel of this bone in any frame (IoU 0)")
    if row.get("reg_attempted") == 0:
        notes.append(f"registration: none attempted ({row.get('reg_skip_reason') or 'no cloud'})")
    if row.get("reg_attempted") and not row.get("reg_success_rate"):
        notes.append("registration: no frame passed the success test")
    if row.get("reg_attempted") is not None and not row.get("landmarks"):
        notes.append("landmarks: none scored (none visible on bone, or no model)")
    return "; ".join(notes)


def format_result_table(table: dict) -> str:
    """A fixed-width text rendering of the rows for the terminal, each bone's row followed by what
    its empty or zero cells mean."""
    cols = [("session", 10), ("bone", 6), ("role", 6), ("frames", 6), ("seg_iou_median", 6),
            ("seg_dice_median", 6), ("reg_success_rate", 8), ("reg_thesis_success_rate", 9), ("reg_true_rot_err_deg_median", 9),
            ("reg_true_trans_err_mm_median", 9),
            ("lm_dl", 9), ("lm_geo", 9), ("lm_fused", 9)]
    heads = ["session", "bone", "role", "frames", "IoU", "Dice", "reg ok", "thesis ok", "rot deg", "trans mm", "lm DL px",
             "lm geo px", "lm fused px"]
    lines = ["  ".join(h.ljust(w) for h, (_, w) in zip(heads, cols))]
    for row in table["rows"]:
        cells = []
        for key, w in cols:
            if key.startswith("lm_"):   # median over the bone's landmarks of their median errors
                v = _median([e.get(f"{key[3:]}_err_px_median") for e in row.get("landmarks", {}).values()])
            else:
                v = row.get(key)
            text = "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))
            cells.append(text.ljust(w))
        lines.append("  ".join(cells))
        note = row_notes(row)
        if note:
            lines.append(f"    ({row['bone']}: {note})")
    return "\n".join(lines)


def write_results_section(results: str | Path, name: str, md: str) -> Path:
    """Replace (or append) the ``name`` section of benchmarks/RESULTS.md, atomically; sections sit
    between ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->``."""
    results = Path(results)
    begin, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    text = results.read_text() if results.exists() else (
        "# Benchmark results\n\nEach section is regenerated by the command it names.\n\n")
    block = f"{begin}\n{md}\n{end}\n"
    if begin in text and end in text:
        text = text[: text.index(begin)] + block + text[text.index(end) + len(end) + 1:]
    else:
        text = text.rstrip("\n") + "\n\n" + block
    return write_text_atomic(results, text)
