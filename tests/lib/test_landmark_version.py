"""Both landmark methods trained from a materialized root and applied the one way
(`LandmarkModels.locate`): the heatmap networks (default) and the thesis's binary baseline."""

import numpy as np
import pandas as pd

from kneenav_pipeline.config import stage_params
from kneenav_pipeline.lib.images import read_rgb
from kneenav_pipeline.lib.landmarks.models import load_landmark_models
from kneenav_pipeline.lib.landmarks.version import train_landmark_version
from kneenav_pipeline.lib.layout import DataLayout
from kneenav_pipeline.lib.manifest import training_sessions
from kneenav_pipeline.lib.segmentation.labels import read_mask_png


def test_both_methods_train_and_locate(ci_cohort_materialized, tmp_path):
    layout = DataLayout(ci_cohort_materialized)
    p = stage_params("landmarks", "ci")
    sessions = training_sessions(layout, "landmark_labels")
    inpainted = pd.read_parquet(layout.table_path("inpainted_frames", "s03"))
    masks = pd.read_parquet(layout.table_path("bone_masks", "s03"))
    img_dir, mask_dir = layout.asset_dir("inpainted_frames", "s03"), layout.asset_dir("bone_masks", "s03")
    images = [read_rgb(img_dir / x) for x in inpainted["path"][:3]]
    bone = [read_mask_png(mask_dir / x) for x in masks["mask_path"][:3]]
    found = {}
    for method in ("heatmap", "binary"):
        trained = train_landmark_version(layout, sessions, p, method=method, models_dir=tmp_path / method,
                                         log=lambda m: None)
        assert trained.index.get("method", "binary") == method and trained.folder.is_dir()
        assert all(r["method"] == method for r in trained.rows)
        assert (trained.per_fold is not None) == (method == "binary")      # only the baseline searches
        models = load_landmark_models(trained.folder, "cpu", threshold=p.threshold, min_presence=p.heatmap.min_presence)
        assert models.method == method and models.keys == sorted(trained.index["models"])
        assert set(models.kinds.values()) <= {"point", "line"}
        guesses = models.locate(images, bone)
        assert len(guesses) == 3 and all(set(g) == set(models.keys) for g in guesses)
        for g in guesses:
            for key, guess in g.items():
                assert guess.kind == models.kinds[key]
                if guess.points_px is not None:
                    assert guess.points_px.shape == ((2, 2) if guess.kind == "line" else (1, 2))
                    assert 0.0 <= guess.confidence <= 1.0
                else:
                    assert np.isnan(guess.confidence) and guess.reason
        # a line shorter than min_line_px is missing, with its length in the reason; points are untouched
        strict = load_landmark_models(trained.folder, "cpu", threshold=p.threshold, min_presence=p.heatmap.min_presence,
                                      min_line_px=1e9).locate(images, bone)
        for g, s in zip(guesses, strict):
            for key, guess in g.items():
                if guess.kind == "point" or guess.points_px is None:
                    assert (s[key].points_px is None) == (guess.points_px is None)
                    if guess.points_px is not None:
                        np.testing.assert_array_equal(s[key].points_px, guess.points_px)
                else:
                    assert s[key].points_px is None and "below min_line_length_px" in s[key].reason
        # the heatmap networks' inference runtimes answer as eager does: ONNX Runtime to float32
        # rounding, bfloat16 (weights and activations rounded to 8 bits of mantissa) within half a
        # pixel; the binary networks run eager whatever the runtime (their maps are thresholded)
        for runtime, tol_px in (("onnxruntime", 0.05), ("bf16", 0.5 if method == "heatmap" else 0.0)):
            other = load_landmark_models(trained.folder, "cpu", threshold=p.threshold,
                                         min_presence=p.heatmap.min_presence, runtime=runtime).locate(images, bone)
            shifts = [np.abs(g[k].points_px - h[k].points_px).max() for g, h in zip(guesses, other) for k in g
                      if g[k].points_px is not None and h[k].points_px is not None]
            answered = [(g[k].points_px is None) == (h[k].points_px is None) for g, h in zip(guesses, other) for k in g]
            print(f"{method} {runtime}: {len(shifts)} located, max shift {max(shifts, default=0):.3f} px, "
                  f"{answered.count(False)} answered differently")
            assert shifts and max(shifts) <= tol_px and np.mean(answered) >= 0.9
        found[method] = trained
    # one network per bone against one per landmark
    assert len(found["heatmap"].index["networks"]) <= 2
    assert len({m["folder"] for m in found["binary"].index["models"].values()}) == len(found["binary"].index["models"])


def test_rater_spread_by_hand():
    """Two raters 2 mm apart along x, one trial each, and a third at the first: each pick's
    distance to the mean of the others' picks."""
    import numpy as np

    from kneenav_pipeline.lib.landmarks.evaluation import rater_spread_mm

    picks = np.array([[1, 0.0, 0, 0], [2, 2.0, 0, 0], [3, 0.0, 0, 0]])
    np.testing.assert_allclose(rater_spread_mm(picks), [1.0, 2.0, 1.0])
    assert rater_spread_mm(np.array([[1, 0.0, 0, 0], [1, 1.0, 0, 0]])).size == 0


def test_the_heatmap_step_budget_cuts_the_epochs_and_line_channels_train_and_locate(ci_cohort_materialized, tmp_path):
    """``heatmap.max_steps`` bounds the optimizer steps: 3 epochs asked, a budget of one step's
    worth of epochs (fewer steps than one epoch has) trains one epoch, and the log says so. With
    ``line_fit`` each line is one channel of two keypoints, and it locates as two ends."""
    import json

    layout = DataLayout(ci_cohort_materialized)
    p = stage_params("landmarks", "ci")
    p = p.model_copy(update={"heatmap": p.heatmap.model_copy(update={"epochs": 3, "max_steps": 1, "line_fit": True})})
    said = []
    trained = train_landmark_version(layout, training_sessions(layout, "landmark_labels"), p, method="heatmap",
                                     models_dir=tmp_path, log=said.append)
    (net,) = trained.index["networks"].values()
    checkpoint = json.loads((trained.folder / net["folder"] / "checkpoint.json").read_text())
    assert [h["epoch"] for h in checkpoint["metrics"]["history"]] == [1]
    assert any("1 epochs" in m for m in said)
    lines = [k for k, m in trained.index["models"].items() if m["kind"] == "line"]
    assert lines and all(len(trained.index["models"][k]["channels"]) == 1 for k in trained.index["models"])
    assert sorted(checkpoint["config"]["line_channels"]) == sorted(trained.index["models"][k]["channels"][0] for k in lines)
    models = load_landmark_models(trained.folder, "cpu", min_presence=1e-6, min_line_px=0.0)
    inpainted = pd.read_parquet(layout.table_path("inpainted_frames", "s03"))
    masks = pd.read_parquet(layout.table_path("bone_masks", "s03"))
    image = read_rgb(layout.asset_dir("inpainted_frames", "s03") / inpainted["path"].iloc[0])
    mask = read_mask_png(layout.asset_dir("bone_masks", "s03") / masks["mask_path"].iloc[0])
    (guess,) = models.locate([image], [mask])
    for k in lines:
        assert guess[k].points_px.shape == (2, 2) and np.isfinite(guess[k].points_px).all()


def test_landmark_labels_on_threads_are_the_serial_labels(ci_cohort_materialized, tmp_path, monkeypatch):
    """label_session runs frames side by side (lib/frame_pool): on 3 threads the same table and
    the same label PNGs, bit for bit, as on 1."""
    from kneenav_pipeline.lib.landmarks.labels import LabelParams
    from kneenav_pipeline.lib.landmarks.stages import label_session
    from tests.conftest import copy_root

    layout = DataLayout(copy_root(ci_cohort_materialized, tmp_path / "root"))
    inputs = {a: pd.read_parquet(layout.table_path(a, "s03"))
              for a in ("recording", "frames", "propagated_labels", "marker_poses", "bone_registrations")}
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("OMP_NUM_THREADS", threads)
        table, summary = label_session(layout, "s03", **inputs,
                                       params=LabelParams.from_stage(stage_params("landmarks", "ci")))
        pngs = {name: (layout.asset_dir("landmark_labels", "s03") / name).read_bytes() for name in table["mask_path"].unique()}
        out[threads] = (table.drop(columns=["mask_path"]), summary, sorted(pngs.values()))
    assert out["1"][0]["visible"].any()
    pd.testing.assert_frame_equal(out["1"][0], out["3"][0])
    assert out["1"][1] == out["3"][1] and out["1"][2] == out["3"][2]


def test_landmark_predictions_on_threads_are_the_serial_predictions(ci_cohort_materialized, monkeypatch):
    """predict_session reads its frames side by side (lib/frame_pool): on 3 threads the same table
    and the same drawn geometry as on 1."""
    from kneenav_pipeline.lib.discovery import latest_model_version
    from kneenav_pipeline.lib.landmarks.models import load_landmark_models, reading_options
    from kneenav_pipeline.lib.landmarks.stages import predict_landmarks

    layout = DataLayout(ci_cohort_materialized)
    p = stage_params("landmarks", "ci")
    models = load_landmark_models(layout.model_dir("landmarks", latest_model_version(layout, "landmarks")), "cpu",
                                  **reading_options(p))
    inputs = {a: pd.read_parquet(layout.table_path(a, "s03")) for a in
              ("recording", "frames", "inpainted_frames", "landmark_labels", "bone_registrations", "bone_masks")}
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("OMP_NUM_THREADS", threads)
        table, drawn, _ = predict_landmarks(layout, "s03", models, **inputs, fusion=p.fusion, log=lambda m: None)
        out[threads] = (table, drawn)
    assert out["1"][0]["detected"].any()
    pd.testing.assert_frame_equal(out["1"][0], out["3"][0])
    assert out["1"][1].keys() == out["3"][1].keys()
    for i, per_key in out["1"][1].items():
        for key, per_method in per_key.items():
            for method, pts in per_method.items():
                np.testing.assert_array_equal(pts, out["3"][1][i][key][method])
