"""`kneenav --data ROOT bench predict`: `kneenav predict` on footage made from a materialized
data root's test sessions (e.g. a `kneenav demo` root), against the pipeline itself.

Inputs, all from the session's marker-free frames (``inpainted_frames``), in the order of the
frames: the PNG folder itself; an MP4 in lossless RGB H.264; MP4s in H.264 yuv420p at CRF 18, 23
and 28 (what phones, microscopes and video libraries deliver: the colour subsampled, the pixels
compressed); a phone-style portrait MOV (pixels stored turned, the container's display rotation
turning them back; lossless). Reported per input, ``--repeats`` runs each: the pixel agreement of
the masks with the ``bone_masks`` asset's (the same frames through the pipeline), the IoU against
the simulator's truth masks (``--labels``), and the frames per second of the whole loop
(decoding, inference, writing masks, overlays and the overlay video). The PNG folder runs twice:
segmentation only, and with every landmark model and no labels (what a lab sees on its own
unlabelled footage: the masks are the first row's, so no IoU is repeated). One overlay frame of
that run is saved as ``benchmarks/predict_overlay.png`` for the README.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
OVERLAY = REPO / "benchmarks" / "predict_overlay.png"
CODECS = {"lossless RGB": ("-c:v", "libx264rgb", "-qp", "0"),
          **{f"yuv420p CRF {q}": ("-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", str(q)) for q in (18, 23, 28)}}


def _test_sessions(layout) -> list[str]:
    """The test sessions with bone masks, else the last session that has them."""
    from kneenav_pipeline.lib.manifest import test_sessions

    return test_sessions(layout, "bone_masks") or \
        [s for s in layout.session_keys() if layout.table_path("bone_masks", s).is_file()][-1:]


def _clips(layout, session: str, work: Path) -> tuple[dict, Path, list]:
    """({label: input path}, labels folder, the bone_masks rows in frame order)."""
    import cv2
    import pandas as pd

    from kneenav_pipeline.lib.frames import ffmpeg_executable

    inpainted = pd.read_parquet(layout.table_path("inpainted_frames", session)).sort_values("frame_index")
    masks = pd.read_parquet(layout.table_path("bone_masks", session)).set_index("frame_index")
    img_dir = layout.asset_dir("inpainted_frames", session)
    truth = layout.sim_ground_truth_dir(session) / "masks"
    folder, turned, labels = work / "png", work / "turned", work / "labels"
    for d in (folder, turned, labels):
        d.mkdir(parents=True)
    rows = []
    for k, r in enumerate(inpainted.itertuples(index=False)):
        shutil.copy(img_dir / r.path, folder / f"{k:06d}.png")
        cv2.imwrite(str(turned / f"{k:06d}.png"), np.ascontiguousarray(np.rot90(cv2.imread(str(img_dir / r.path)), 1)))
        m = masks.loc[int(r.frame_index)]
        if (truth / f"{int(m.color_frame_number):06d}.png").is_file():
            shutil.copy(truth / f"{int(m.color_frame_number):06d}.png", labels / f"{k:06d}.png")
        rows.append(layout.asset_dir("bone_masks", session) / m.mask_path)
    exe = ffmpeg_executable()

    def encode(src, out, *codec, pre=()):
        subprocess.run([exe, "-hide_banner", "-loglevel", "error", "-y", *pre, "-framerate", "10",
                        "-i", str(src / "%06d.png"), *codec, str(out)], check=True)

    clips = {"PNG folder": folder}
    for name, codec in CODECS.items():
        clips[f"MP4 {name}"] = work / f"{name.replace(' ', '_')}.mp4"
        encode(folder, clips[f"MP4 {name}"], *codec)
    encode(turned, work / "stored.mov", *CODECS["lossless RGB"])
    clips["MOV portrait (display rotation), lossless"] = work / "portrait.mov"
    subprocess.run([exe, "-hide_banner", "-loglevel", "error", "-y", "-display_rotation", "-90", "-i",
                    str(work / "stored.mov"), "-c", "copy", str(work / "portrait.mov")], check=True)
    return clips, labels, rows


def _agreement(out: Path, pipeline_masks: list) -> np.ndarray:
    import cv2

    return np.array([float((cv2.imread(str(out / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                            == cv2.imread(str(p), cv2.IMREAD_UNCHANGED)).mean()) for k, p in enumerate(pipeline_masks)])


def run(repeats: int = 3, results: Path = RESULTS, data: str | None = None, progress=print) -> str:
    from kneenav_pipeline.lib.errors import InputError
    from kneenav_pipeline.lib.footage.inference import load_model_set
    from kneenav_pipeline.lib.landmarks.models import reading_options
    from kneenav_pipeline.lib.footage.reader import open_footage
    from kneenav_pipeline.lib.footage.run import predict_footage
    from kneenav_pipeline.lib.layout import DataLayout, resolve_data_root

    root = resolve_data_root(data)
    layout = DataLayout(root)
    sessions = _test_sessions(layout)
    if not sessions:
        raise InputError(f"{root} has no session with bone_masks: run `kneenav demo` (or materialize) first")
    t0 = time.perf_counter()
    from kneenav_pipeline.config import stage_params

    lp = stage_params("landmarks")
    full = load_model_set(layout, landmark_options=reading_options(lp))
    seg_only = load_model_set(layout, landmarks="none")
    lines, best = [], None
    for s in sessions:
        with tempfile.TemporaryDirectory(prefix="bench_predict_") as tmp:
            work = Path(tmp)
            clips, labels, pipeline_masks = _clips(layout, s, work)
            plan = [("PNG folder", full)] + [(name, seg_only) for name in clips]
            for name, models in plan:
                fps_runs, agree, scores = [], None, None
                for rep in range(max(1, repeats)):
                    out = work / "out"
                    run_ = predict_footage(open_footage(clips[name], fps=10.0), models, out,
                                           labels_dir=None if models is full else labels)
                    fps_runs.append(run_.frames_per_s)
                    agree = _agreement(out, pipeline_masks)
                    scores = run_.table
                    if models is full and best is None:
                        k = int(scores["femur_px"].add(scores["tibia_px"]).idxmax())
                        shutil.copy(out / scores["overlay_path"].iloc[k], OVERLAY)
                        best = (s, scores["name"].iloc[k])
                    shutil.rmtree(out)
                f = np.array(fps_runs)
                lm = f"+ landmarks ({models.landmarks.method}, {len(models.landmarks)})" if models.landmarks else "segmentation only"
                iou = " | ".join(f"{scores[f'iou_{b}'].median():.3f}" if f"iou_{b}" in scores else "-"
                                 for b in ("femur", "tibia"))
                lines.append(f"| {s} | {name} | {lm} | {len(scores)} | {100 * np.mean(agree):.2f} | "
                             f"{100 * np.min(agree):.2f} | {iou} | {np.median(f):.2f} | {f.min():.2f}-{f.max():.2f} |")
                progress(f"{s} {name} ({lm}): agreement {100 * np.mean(agree):.2f} %, {np.median(f):.2f} frames/s")
    md = "\n".join([
        "## Predict on footage (`kneenav predict`)", "",
        f"Command: `kneenav --data {root} bench predict --repeats {repeats}`; date {date.today()}; machine: "
        f"{platform.machine()} with {os.cpu_count()} cores, CPU inference; models: segmentation "
        f"{full.segmentation_version}, landmarks {full.landmarks_version}; {time.perf_counter() - t0:.0f} s.", "",
        "Inputs made from the test sessions' marker-free frames (10 fps). Agreement: share of pixels whose class "
        "equals the `bone_masks` asset's on the same frame (mean and worst frame). IoU: median against the "
        "simulator's truth masks (`--labels`). Frames/s: the whole loop (decode, inference, masks, overlays, "
        f"overlay video), median and range over {max(1, repeats)} runs.", "",
        "| session | input | models | frames | agreement mean % | agreement min % | femur IoU | tibia IoU | "
        "frames/s | range |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|", *lines, "",
        f"Overlay: `benchmarks/predict_overlay.png` (session {best[0]}, frame {best[1]}: femur yellow, tibia "
        "cyan, landmarks red)." if best else ""])
    write_results_section(results, "predict", md)
    return md
