"""`kneenav predict` on footage made from the ci cohort's frames: the masks are the pipeline's
(`bone_masks`), whatever the container and orientation; scores against labels are the pipeline's;
bad input is one line and exit 2 and never destroys an earlier result."""

import json
import shutil
import subprocess

import cv2
import numpy as np
import pandas as pd
import pytest

from kneenav_pipeline.cli import main
from kneenav_pipeline.lib.discovery import latest_model_version
from kneenav_pipeline.lib.footage.reader import open_footage
from kneenav_pipeline.lib.frames import ffmpeg_executable
from kneenav_pipeline.lib.layout import DataLayout

S = "s03"


@pytest.fixture(scope="module")
def pipeline(ci_cohort_materialized):
    """(root, the session's bone_masks table, {frame_index: inpainted frame path}, mask dir)."""
    layout = DataLayout(ci_cohort_materialized)
    masks = pd.read_parquet(layout.table_path("bone_masks", S))
    inpainted = pd.read_parquet(layout.table_path("inpainted_frames", S))
    img_dir = layout.asset_dir("inpainted_frames", S)
    images = {int(r.frame_index): img_dir / r.path for r in inpainted.itertuples(index=False)}
    return layout, masks, images


def _agreement(out, masks, layout, name_of=lambda i: f"{i:06d}") -> list[float]:
    d = layout.asset_dir("bone_masks", S)
    agree = []
    for r in masks.itertuples(index=False):
        ours = cv2.imread(str(out / "masks" / f"{name_of(int(r.frame_index))}.png"), cv2.IMREAD_UNCHANGED)
        theirs = cv2.imread(str(d / r.mask_path), cv2.IMREAD_UNCHANGED)
        assert ours is not None and ours.shape == theirs.shape
        agree.append(float((ours == theirs).mean()))
    return agree


def _encode(frames_dir, out, *codec, pre=()):
    subprocess.run([ffmpeg_executable(), "-hide_banner", "-loglevel", "error", "-y", *pre, "-framerate", "10",
                    "-i", str(frames_dir / "%06d.png"), *codec, str(out)], check=True)


def test_image_folder_gives_the_pipeline_masks_and_scores(pipeline, tmp_path, capsys):
    layout, masks, images = pipeline
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, p in images.items():
        shutil.copy(p, folder / f"knee_{i:04d}.png")
    # labels named like the masks: the simulator's truth of each frame
    truth = layout.sim_ground_truth_dir(S) / "masks"
    labels = tmp_path / "labels"
    labels.mkdir()
    for r in masks.itertuples(index=False):
        shutil.copy(truth / f"{int(r.color_frame_number):06d}.png", labels / f"knee_{int(r.frame_index):04d}.png")
    out = tmp_path / "pred"
    assert main(["--data", str(layout.root), "predict", str(folder), "--out", str(out), "--labels", str(labels),
                 "--batch-size", "3", "--side", "right"]) == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "| femur" in printed
    assert min(_agreement(out, masks, layout, lambda i: f"knee_{i:04d}")) >= 0.999
    table = pd.read_parquet(out / "predictions.parquet")
    assert len(table) == len(masks) and table["labelled"].all()
    # the scores are the pipeline's metrics on the same frames (same masks, same metric code)
    ours = table.assign(frame_index=table["name"].str[5:].astype(int)).set_index("frame_index").sort_index()
    theirs = masks.set_index("frame_index").sort_index()
    for col in ("iou_femur", "dice_femur", "iou_tibia", "dice_tibia"):
        np.testing.assert_allclose(ours[col].to_numpy(float), theirs[col].to_numpy(float), atol=2e-3)
    assert (ours["femur_px"] > 0).sum() == (theirs["femur_px"] > 0).sum()
    run = json.loads((out / "predict.json").read_text())
    assert run["models"]["segmentation"] == latest_model_version(layout, "segmentation")
    assert run["models"]["landmarks"] == latest_model_version(layout, "landmarks")
    assert run["frames"] == len(masks) and run["frames_per_s"] > 0 and run["side"] == "right"
    assert {s["bone"] for s in run["scores"]} == {"femur", "tibia"} and (out / "scores.png").is_file()
    # confidences are probabilities of what was segmented; landmark columns for every model
    seg = table[table["femur_px"] > 0]
    # the mean probability of the class each pixel was given: above 1/3 for 3 classes by construction
    assert ((seg["femur_confidence"] > 1 / 3) & (seg["femur_confidence"] <= 1.0)).all()
    assert table.loc[table["femur_px"] == 0, "femur_confidence"].isna().all()
    for key in run["models"]["landmark_keys"]:
        assert f"{key.replace('/', '_')}_confidence" in table
    # the overlay video is a video FFmpeg reads, one frame per prediction
    assert len(list(open_footage(out / "overlay.mp4", fps=10.0).frames())) == len(masks)
    assert cv2.imread(str(out / table["overlay_path"].iloc[0])).shape == (*table[["height", "width"]].iloc[0], 3)


def test_videos_landscape_and_portrait_give_the_pipeline_masks(pipeline, tmp_path):
    layout, masks, images = pipeline
    src = tmp_path / "src"
    turned = tmp_path / "turned"
    src.mkdir()
    turned.mkdir()
    for k, i in enumerate(sorted(images)):
        shutil.copy(images[i], src / f"{k:06d}.png")
        cv2.imwrite(str(turned / f"{k:06d}.png"), np.ascontiguousarray(np.rot90(cv2.imread(str(images[i])), 1)))
    lossless = ("-c:v", "libx264rgb", "-qp", "0")
    _encode(src, tmp_path / "landscape.mp4", *lossless)
    # a phone's portrait: pixels stored turned, the container's display rotation turns them back
    _encode(turned, tmp_path / "stored.mov", *lossless)
    subprocess.run([ffmpeg_executable(), "-hide_banner", "-loglevel", "error", "-y", "-display_rotation", "-90",
                    "-i", str(tmp_path / "stored.mov"), "-c", "copy", str(tmp_path / "portrait.mov")], check=True)
    order = {i: k for k, i in enumerate(sorted(images))}
    for clip in ("landscape.mp4", "portrait.mov"):
        out = tmp_path / clip.replace(".", "_")
        assert main(["--data", str(layout.root), "predict", str(tmp_path / clip), "--out", str(out),
                     "--model", "landmarks=none"]) == 0
        agree = _agreement(out, masks, layout, lambda i: f"{order[i]:06d}")
        assert np.mean(agree) >= 0.999, (clip, agree)
        table = pd.read_parquet(out / "predictions.parquet")
        np.testing.assert_allclose(table["time_s"], np.arange(len(table)) / 10.0)
        assert json.loads((out / "predict.json").read_text())["models"]["landmarks"] is None
    # a genuinely portrait clip (the knee filmed upright): masks at its own size, every frame
    _encode(turned, tmp_path / "upright.mp4", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "18")
    out = tmp_path / "upright"
    assert main(["--data", str(layout.root), "predict", str(tmp_path / "upright.mp4"), "--out", str(out),
                 "--every", "2", "--no-video"]) == 0
    table = pd.read_parquet(out / "predictions.parquet")
    h, w = cv2.imread(str(images[min(images)])).shape[:2]
    assert len(table) == -(-len(images) // 2) and (table["width"] == h).all() and (table["height"] == w).all()
    assert cv2.imread(str(out / table["mask_path"].iloc[0]), cv2.IMREAD_UNCHANGED).shape == (w, h)
    assert not (out / "overlay.mp4").exists()


def test_a_realsense_file_at_the_ingest_frames(pipeline, tmp_path):
    layout, masks, _ = pipeline
    frames = pd.read_parquet(layout.table_path("frames", S))
    out = tmp_path / "bag"
    assert main(["--data", str(layout.root), "predict", str(layout.raw_dir / f"{S}.bag"), "--out", str(out),
                 "--every", "2", "--model", "landmarks=none", "--no-video"]) == 0
    table = pd.read_parquet(out / "predictions.parquet")
    want = frames["color_frame_number"].to_numpy()[::2]
    n = min(len(want), len(table))
    assert n >= len(want) - 1 and (table["source_frame"].to_numpy()[:n] == want[:n]).all()


def test_bad_input_is_one_line_exit_2_and_keeps_the_previous_result(pipeline, tmp_path, capsys):
    layout, _, images = pipeline
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in sorted(images)[:2]:
        shutil.copy(images[i], folder / f"{i:06d}.png")
    (folder / "999999.png").write_bytes(b"broken")
    out = tmp_path / "pred"
    assert main(["--data", str(layout.root), "predict", str(folder), "--out", str(out), "--no-video"]) == 0
    run = json.loads((out / "predict.json").read_text())
    assert run["frames"] == 2 and run["skipped"][0]["name"] == "999999"
    assert "skipped 999999" in capsys.readouterr().err
    bad_video = tmp_path / "clip.mp4"
    bad_video.write_bytes(b"\0" * 4096)
    empty = tmp_path / "empty"
    empty.mkdir()
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("keep me")
    cases = [([str(bad_video), "--out", str(out)], "cannot be read as a video"),
             ([str(empty), "--out", str(out)], "has no images"),
             ([str(folder), "--out", str(other)], "is not a kneenav predict output"),
             ([str(folder), "--out", str(out), "--model", "segmentation=nope"], "no segmentation model version"),
             ([str(folder), "--out", str(out), "--model", "bones=1"], "--model")]
    for args, message in cases:
        assert main(["--data", str(layout.root), "predict", *args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("kneenav: error:") and message in err[0], err
    assert main(["--data", str(tmp_path / "no_models"), "predict", str(folder), "--out", str(tmp_path / "x")]) == 2
    assert "no trained segmentation model" in capsys.readouterr().err
    # the earlier result is whole, the other folder untouched, no partial folder left behind
    assert json.loads((out / "predict.json").read_text()) == run and (other / "thesis.tex").read_text() == "keep me"
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
