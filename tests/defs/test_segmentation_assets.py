"""The segmentation, registration and landmark stages end to end on a tiny ci cohort, through
`kneenav materialize`."""

import json

import cv2
import numpy as np
import pandas as pd

from tests.conftest import copy_root


def test_segmentation_stage_materializes_end_to_end(ci_cohort_materialized, tmp_path):
    """Every stage on the ci cohort (tests/conftest.py materializes it once per test session)."""
    root = ci_cohort_materialized
    tables = root / "out" / "tables"
    for s in ("s01", "s02", "s03"):
        labels = pd.read_parquet(tables / "propagated_labels" / f"{s}.parquet")
        frames = pd.read_parquet(tables / "frames" / f"{s}.parquet")
        assert len(labels) == len(frames)
        assert set(labels["source"]) == {"manual", "propagated"}
        assert labels["truth_iou_femur"].notna().any()             # scored against the simulator's truth
        assert labels["held_out"].any() and labels.loc[labels["held_out"], "agree_iou_femur"].notna().all()
        for p in labels["label_path"]:
            m = cv2.imread(str(root / "out" / "propagated_labels" / s / p), cv2.IMREAD_UNCHANGED)
            assert m is not None and m.max() <= 2
    search = pd.read_parquet(tables / "segmentation_search" / "all.parquet")
    assert len(search) == 1 and search["folds"].iloc[0] == 2          # 2 training subjects: 2 folds
    per_fold = pd.read_parquet(tables / "segmentation_search" / "per_fold.parquet")
    assert set(per_fold["fold"]) == {"sub01", "sub02"}
    model = pd.read_parquet(tables / "segmentation_model" / "all.parquet")
    ckpt = root / "models" / "segmentation" / model["version"].iloc[0]
    assert (ckpt / "model.pt").exists() and (ckpt / "checkpoint.json").exists()
    masks = pd.read_parquet(tables / "bone_masks" / "s03.parquet")
    assert len(masks) == len(pd.read_parquet(tables / "frames" / "s03.parquet"))
    assert (masks["reference"] == "truth").all() and masks["model_version"].nunique() == 1
    out = root / "out" / "bone_masks" / "s03"
    assert (out / "metrics.png").exists() and len(list((out / "overlays").glob("*.png"))) == 2
    assert all((out / p).exists() for p in masks["mask_path"])
    # point clouds from the predicted masks: PLY files that Open3D reads, reasons for the others
    import open3d as o3d

    clouds = pd.read_parquet(tables / "bone_point_clouds" / "s03.parquet")
    assert len(clouds) == 2 * len(masks) and set(clouds["bone"]) == {"femur", "tibia"}
    kept = clouds[clouds["path"] != ""]
    assert len(kept) >= 5                           # femur clouds in most frames (10 of 20 seen)
    assert (clouds.loc[clouds["path"] == "", "reason"] != "").all()
    for p in kept["path"]:
        pc = o3d.io.read_point_cloud(str(root / "out" / "bone_point_clouds" / "s03" / p))
        assert len(pc.points) >= 200 and pc.has_normals()
    regs = pd.read_parquet(tables / "bone_registrations" / "s03.parquet")
    assert len(regs) == len(clouds)
    tried = regs[regs["mode"] != "none"]
    assert len(tried) == len(kept) and set(tried["mode"]) <= {"global", "tracked"}
    # the ci model (one epoch at 64x96) gives rough masks: this checks the wiring (the stage applies
    # the ci preset's configured rules); accuracy is tested in tests/lib/test_registration.py and
    # measured on the demo cohort
    from kneenav_pipeline.config import stage_params

    rp = stage_params("registration", "ci")
    assert (tried["thesis_success"] == (tried["inlier_ratio"] >= rp.thesis_min_inlier_ratio)).all()
    # the success test had the frame's depth image: free-space evidence on the refined poses
    assert (tried["tested_pixels"] > 0).any() and tried["violation_ratio"].notna().any()
    assert (~tried["success"] | (tried["violation_ratio"] <= rp.success_test.max_violation_ratio)).all()
    assert tried["true_rot_err_deg"].notna().all() and tried["T_cam_model"].notna().all()
    assert (regs.loc[~regs["success"], "reason"] != "").all()
    evaluation = pd.read_parquet(tables / "registration_evaluation" / "s03.parquet")
    assert set(evaluation.columns) >= {"frame_index", "bone", "rot_err_deg", "trans_err_mm"}
    assert (root / "out" / "registration_evaluation" / "s03" / "errors.png").exists()
    # the sensor-only floor of a simulated session reaches the result table (the ci sessions write
    # none, so a floor file is written into a copy here)
    import json

    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.results import build_result_table

    floor_file = root / "out" / "registration_evaluation" / "s03" / "floor.json"
    written = json.loads(floor_file.read_text()) if floor_file.exists() else None
    layout = DataLayout(copy_root(root, tmp_path / "floor"))
    floor = {"femur": {"floor_frames": 4, "floor_rot_err_deg_median": 1.2, "floor_trans_err_mm_median": 2.3}}
    (layout.asset_dir("registration_evaluation", "s03") / "floor.json").write_text(json.dumps(floor))
    femur = next(r for r in build_result_table(layout)["rows"] if r["bone"] == "femur")
    assert {k: femur[k] for k in floor["femur"]} == floor["femur"]
    if written:
        assert set(written) <= {"femur", "tibia"} and all(v["floor_frames"] >= 1 for v in written.values())
    # landmarks: labels for every frame and landmark, 16-bit bit masks, a model per landmark seen
    # often enough, predictions by both methods scored against the simulator
    from kneenav_pipeline.lib.landmarks.definitions import FEMUR, TIBIA

    labels = pd.read_parquet(tables / "landmark_labels" / "s01.parquet")
    n_frames = len(pd.read_parquet(tables / "frames" / "s01.parquet"))
    assert len(labels) == n_frames * (len(FEMUR) + len(TIBIA))
    assert labels["visible"].any() and labels["truth_visible"].any()
    assert set(labels["pose"]) <= {"marker", "simulator", "none"}
    vis = labels[labels["visible"]]
    assert (vis["label_px"] > 0).all() and (labels.loc[~labels["visible"], "label_px"] == 0).all()
    bits = cv2.imread(str(root / "out" / "landmark_labels" / "s01" / vis["mask_path"].iloc[0]), cv2.IMREAD_UNCHANGED)
    assert bits.dtype == "uint16" and (bits >> int(vis["bit"].iloc[0]) & 1).sum() == vis["label_px"].iloc[0]
    lm_model = pd.read_parquet(tables / "landmark_model" / "all.parquet")
    assert len(lm_model) == len(FEMUR) + len(TIBIA) and lm_model["trained"].any()
    assert (lm_model.loc[~lm_model["trained"], "reason"].str.contains("training frames")).all()
    version_dir = root / "models" / "landmarks" / lm_model["version"].iloc[0]
    index = json.loads((version_dir / "index.json").read_text())
    # the default method: one heatmap network for the knee, each landmark its channels
    assert (lm_model["method"] == "heatmap").all() and set(index["models"]) == set(lm_model.loc[lm_model["trained"], "landmark"])
    assert all(m["kind"] in ("point", "line") for m in index["models"].values())
    assert set(index["networks"]) == {"knee"}
    chans = [c for m in index["models"].values() for c in m["channels"]]
    assert sorted(chans) == list(range(len(chans)))
    for key, m in index["models"].items():
        assert len(m["channels"]) == (2 if m["kind"] == "line" else 1)
        assert m["channels"] == index["networks"]["knee"]["channels"][key]
    preds = pd.read_parquet(tables / "landmark_predictions" / "s03.parquet")
    assert set(preds["method"]) >= {"dl", "geometric", "fused"} and (preds["reference"] == "simulator").all()
    # fused (lib/landmarks/fusion.py): the one route that answers as it is; where both do, the
    # geometric or the learned one (they disagree beyond the gate) or their inverse-variance mean
    wide = preds.pivot(index=["frame_index", "bone", "landmark"], columns="method", values="pred_u0") \
        .reindex(columns=["dl", "geometric", "fused"])
    sd = preds.pivot(index=["frame_index", "bone", "landmark"], columns="method", values="predicted_err_px") \
        .reindex(columns=["dl", "geometric", "fused"])
    src = preds[preds["method"] == "fused"].set_index(["frame_index", "bone", "landmark"])["source"].reindex(wide.index)
    geo_only = wide["geometric"].notna() & wide["dl"].isna()
    dl_only = wide["geometric"].isna() & wide["dl"].notna()
    both = wide["geometric"].notna() & wide["dl"].notna()
    np.testing.assert_allclose(wide.loc[geo_only, "fused"], wide.loc[geo_only, "geometric"])
    np.testing.assert_allclose(wide.loc[dl_only, "fused"], wide.loc[dl_only, "dl"])
    assert (src[geo_only] == "geometric").all() and (src[dl_only] == "dl").all()
    assert src[both].isin(["geometric", "dl", "both"]).all()
    mean = both & (src == "both")
    lo, hi = np.minimum(wide["dl"], wide["geometric"]), np.maximum(wide["dl"], wide["geometric"])
    assert ((wide.loc[mean, "fused"] >= lo[mean] - 1e-6) & (wide.loc[mean, "fused"] <= hi[mean] + 1e-6)).all()
    # the mean's predicted error is below either route's
    assert (sd.loc[mean, "fused"] <= sd.loc[mean, ["dl", "geometric"]].min(axis=1) + 1e-9).all()
    assert (sd.loc[wide["geometric"].notna(), "geometric"] > 0).all() and (sd.loc[wide["dl"].notna(), "dl"] > 0).all()
    assert dl_only.any() or geo_only.any() or both.any()
    dl = preds[(preds["method"] == "dl") & preds["detected"]]
    assert dl["confidence"].between(0, 1).all()
    scored = preds[preds["reference_visible"] & preds["detected"]]
    assert len(scored) > 0 and scored["err_px"].notna().all()
    # a point's error is the distance from its prediction to the simulator's reference pixel
    ref = pd.read_parquet(tables / "landmark_labels" / "s03.parquet")
    pts = scored[scored["kind"] == "point"].merge(ref, on=["frame_index", "bone", "landmark"], suffixes=("", "_ref"))
    assert len(pts) > 0
    np.testing.assert_allclose(pts["err_px"], np.hypot(pts["pred_u0"] - pts["truth_u0"], pts["pred_v0"] - pts["truth_v0"]),
                               rtol=1e-6, atol=1e-6)
    assert (preds.loc[preds["reference_visible"] & ~preds["detected"], "reason"] != "").all()
    out = root / "out" / "landmark_predictions" / "s03"
    assert (out / "errors.png").exists()
    # the session report: one self-contained page (figures embedded) and the cohort index
    report = root / "out" / "session_report" / "s03" / "report.html"
    page = report.read_text()
    for section in ("<h2>Recording</h2>", "<h2>Frames</h2>", "<h2>Segmentation</h2>", "<h2>Registration</h2>",
                    "<h2>Landmarks</h2>", "<h2>Model versions</h2>"):
        assert section in page
    assert page.count("data:image/png;base64,") >= 4 and (report.parent / "contact_sheet.png").exists()
    index = (root / "out" / "session_report" / "index.html").read_text()
    assert all(f"{s}/report.html" in index for s in ("s01", "s02", "s03"))
