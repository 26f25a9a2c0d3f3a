"""bench landmarks' tables, on a hand-made prediction table."""

import numpy as np
import pandas as pd

from benchmarks.landmark_tables import error_model_rows, fusion_rows, learning_curve_rows, must_show_rows
from benchmarks.landmarks import upstream_partitioned


def _table():
    rows = []
    for f in range(4):
        for method, err, pred, detected, source in (("dl heatmap", 4.0 + f, 4.0, True, "dl heatmap"),
                                                    ("geometric", 2.0, 1.0, f < 3, "geometric"),
                                                    ("fused heatmap", 1.5 if f < 3 else 4.0 + f, 1.0, True,
                                                     "both" if f < 3 else "dl")):
            rows.append({"session": "t", "frame_index": f, "bone": "femur", "landmark": "knee_centre",
                         "method": method, "reference_visible": True, "detected": detected,
                         "err_px": err if detected else np.nan, "err_mm": 2 * err if detected else np.nan,
                         "predicted_err_px": pred if detected else np.nan, "source": source})
    return pd.DataFrame(rows)


def test_must_show_compares_the_routes_on_the_same_frames():
    (row,) = must_show_rows(_table())
    # dl 4, 5, 6, 7 -> 5.5; geometric 2, 2, 2, miss -> 2.0; fused 1.5, 1.5, 1.5, 7 -> 1.5
    assert row["dl heatmap px / mm"] == "5.50 / 11.00"
    assert row["geometric px / mm"] == "2.00 / 4.00"
    assert row["fused heatmap px / mm"] == "1.50 / 3.00"
    assert row["fused <= min(DL, geometric)"] == "yes" and row["frames"] == 4


def test_error_model_rows_state_the_ratio_of_error_to_prediction():
    by = {r["route"]: r for r in error_model_rows(_table())}
    assert by["geometric"]["frames"] == 3 and by["geometric"]["error / predicted, median"] == 2.0
    assert by["geometric"]["within 1 SD"] == 0.0 and by["geometric"]["within 2 SD"] == 1.0
    # dl 4/4, 5/4, 6/4, 7/4: one of four within 1 SD
    assert by["dl heatmap"]["within 1 SD"] == 0.25 and by["dl heatmap"]["error / predicted, median"] == 1.38


def test_fusion_rows_split_the_fused_frames_by_source():
    rows = fusion_rows(_table())
    got = {(r["learned method"], r["fused frames from"]): r for r in rows}
    assert got[("heatmap", "both")]["frames"] == 3 and got[("heatmap", "dl")]["frames"] == 1
    assert got[("heatmap", "both answer: geometric closer")]["share"] == 1.0


def test_learning_curve_rows_count_a_miss_as_failed():
    t = _table()
    line = t.assign(landmark="whitesides_line", angle_deg=3.0)
    t = pd.concat([t.assign(angle_deg=np.nan), line], ignore_index=True)
    missing = t.copy()
    missing.loc[(missing["method"] == "dl heatmap") & (missing["landmark"] == "knee_centre"), "detected"] = False
    rows = learning_curve_rows({"all": (["s01", "s04"], 12.04, t), "root": (["s01"], 5.0, missing)})
    assert rows[0] == {"trained on": "all", "sessions": 2, "training s": 12.0,
                       "Whiteside's line px / mm / deg": "5.50 / 11.00 / 3.0",
                       "median over landmarks, px (a miss failed)": "5.50", "landmarks scored": 2}
    # the knee centre failed in every frame: the median of (inf, 5.5) over two landmarks is inf
    assert rows[1]["median over landmarks, px (a miss failed)"] == "miss"


def test_the_training_subjects_path_ends_at_the_landmark_labels():
    assets = upstream_partitioned("landmark_labels")
    assert assets[-1] == "landmark_labels" and "recording" in assets and "inpainted_frames" in assets
    assert "landmark_predictions" not in assets and "session_report" not in assets
