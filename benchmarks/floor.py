"""`kneenav bench floor`: the registration error the depth sensor alone leaves (thesis Sec. 3.5.1).

The thesis's floor setup: a matt-painted dry femur with its marker on a stand, no tissue, no
occluders, steady light, the camera moving around it at 250-600 mm, 1920x1080 color and 848x480
depth; about 200 frames; median 1.13 deg / 1.78 mm by its marker protocol. Here: ``sessions``
simulated dry-femur sessions (``kneenav simulate --scene dry-femur``, 6 fps so the frames spread
over the camera's path), each frame's bone cloud cut from the depth by the ground-truth mask and
aligned to color with the recording's (nominal) calibration, registered globally with
``register`` and the frame's depth as evidence, the same stage parameters as the pipeline. Errors:

- the thesis's marker protocol (``lib.registration.evaluation.marker_protocol``: successful
  registrations in the detected marker's frame against their median);
- the true error against the simulator's pose (rotation; translation at the cloud's centroid).

Side by side: the realistic sensor (``sensor.model: d435``) and the first round's ideal one, on
the same scenes (same seeds).
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section as write_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
THESIS = {"rot_err_deg_median": 1.13, "trans_err_mm_median": 1.78}
FPS = 6


def _simulate(root: Path, model: str, sessions: int, frames_per_session: int, seed: int) -> list[dict]:
    from kneenav_pipeline.config import load_stage_params
    from kneenav_pipeline.sim.cohort import simulate_cohort

    params = load_stage_params("simulate", None, overrides={
        "subjects": sessions, "seconds": frames_per_session / FPS, "scene": {"kind": "dry-femur"},
        "sensor": {"fps": FPS, "model": model}})
    return simulate_cohort(root, params, seed=seed)


def _register_session(root: Path, row: dict, progress) -> tuple[list[dict], list[dict], dict]:
    """(registration rows, marker rows, {bone: knee centre}) of every frame of one simulated
    dry-femur session."""
    import cv2
    import pandas as pd

    from kneenav_pipeline.config import stage_params
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import load_manifest
    from kneenav_pipeline.lib.markers import detect_markers, make_detector
    from kneenav_pipeline.lib.mesh import load_preop_meshes
    from kneenav_pipeline.lib.pointcloud import bone_clouds, clean_cloud, depth_points_in_color, zbuffer_depth
    from kneenav_pipeline.lib.recording import open_recording
    from kneenav_pipeline.lib.registration import register
    from kneenav_pipeline.lib.registration.evaluation import pose_error
    from kneenav_pipeline.lib.registration.session import params_from_stage, session_reference_points

    layout = DataLayout(root)
    session = row["session"]
    manifest = load_manifest(layout.manifest_path(session))
    meshes = load_preop_meshes(manifest, layout.root)
    mesh, refs = meshes["femur"], session_reference_points(manifest, layout.root, meshes)
    gt_dir = layout.sim_ground_truth_dir(session)
    truth = pd.read_parquet(gt_dir / "frames.parquet").set_index("frame_number")
    p = stage_params("registration")
    detector = make_detector(manifest.markers.dictionary)
    max_px = stage_params("ingest").marker_poses.max_reprojection_px
    femur_ids = set(manifest.markers.femur)
    regs, markers = [], []
    with open_recording(row["recording"]) as rec:
        prm, conf = params_from_stage(p, rec.metadata_table())
        for c, d in zip(rec.iter_color(), rec.iter_depth()):
            k = int(c.frame_number)
            mask = cv2.imread(str(gt_dir / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            dc = depth_points_in_color(d.pixels, rec.depth_scale_m, rec.depth, rec.color, rec.T_color_depth)
            pts = bone_clouds(dc, mask, labels={"femur": 1}, depth_range_mm=(105.0, 2000.0))["femur"]
            G = np.asarray(truth.loc[k, "T_cam_femur"]).reshape(4, 4)
            entry = {"frame_index": k, "bone": "femur", "success": False, "thesis_success": False, "mode": "none",
                     "points": len(pts), "T_cam_model": None}
            if len(pts) >= prm.min_points:
                pc, normals = clean_cloud(pts, normal_radius_mm=p.normal_radius_mm)
                depth = zbuffer_depth(dc, rec.color)
                t0 = time.perf_counter()
                reg = register(pc, mesh, scene_normals=normals, params=prm, depth_mm=depth, intrinsics=rec.color,
                               confidence=conf)
                entry.update(success=bool(reg.success), thesis_success=bool(reg.thesis_success), mode=reg.mode,
                             reason=reg.reason,
                             T_cam_model=reg.T_scene_model.ravel().tolist(), seconds=time.perf_counter() - t0)
                entry["true_rot_err_deg"], entry["true_trans_err_mm"] = pose_error(reg.T_scene_model, G, refs["femur"])
            regs.append(entry)
            for det in detect_markers(c.pixels, rec.color, manifest.markers.size_mm, detector):
                if det.marker_id in femur_ids:
                    markers.append({"frame_index": k, "bone": "femur", "marker_id": det.marker_id,
                                    "accepted": det.reprojection_px <= max_px, "reprojection_px": det.reprojection_px,
                                    "T_cam_marker": det.T_cam_marker.ravel().tolist()})
            progress(f"{session} frame {k}: {len(pts)} points, success {entry['success']} "
                     f"({entry.get('reason', '')}), true {entry.get('true_rot_err_deg', np.nan):.2f} deg "
                     f"{entry.get('true_trans_err_mm', np.nan):.2f} mm")
    return regs, markers, refs


REAL_D435 = REPO.parent / "shared" / "data" / "realsense" / "d435_single_depth_color_640x480.bag"
WALL_ROI = "40,20,200,200"       # the real frame's wall patch (../shared/data/README.md)


def _wall_calibration(work: Path, devices: int, progress) -> list[dict]:
    """`kneenav sensor-quality` on the real D435 frame and on simulated walls at 1740 mm with its
    depth intrinsics (640x480, fx 390.43 px), one per simulated device."""
    from kneenav_pipeline.config import load_stage_params
    from kneenav_pipeline.lib.depth_quality import recording_depth_quality
    from kneenav_pipeline.sim.cohort import simulate_cohort

    rows = []
    if REAL_D435.is_file():
        m = recording_depth_quality(REAL_D435, roi=WALL_ROI)["median"]
        rows.append({"source": "real D435 frame (librealsense test file)", **m})
    for k in range(1, devices + 1):
        progress(f"wall: simulated device {k}/{devices}")
        params = load_stage_params("simulate", "ci", overrides={
            "subjects": 1, "seconds": 0.2, "scene": {"kind": "wall", "wall_distance_mm": 1740.0},
            "sensor": {"depth_width": 640, "depth_height": 480, "depth_hfov_deg": 78.66, "device_seed": k}})
        rec = simulate_cohort(work / f"wall{k}", params, seed=k)[0]["recording"]
        m = recording_depth_quality(rec, roi=WALL_ROI, true_distance_mm=1740.0)["median"]
        rows.append({"source": f"simulated d435, device {k}", **m})
    return rows


def _evaluate(per_session: list[tuple[list[dict], list[dict], dict]]) -> dict:
    """Medians and IQRs over the sessions' frames. The marker protocol runs per session (each
    knee has its own marker-to-model transform, the median of that session's registrations)."""
    import pandas as pd

    from kneenav_pipeline.lib.registration.evaluation import marker_protocol

    tables, regs = [], []
    accepted = 0
    for session_regs, session_markers, refs in per_session:
        reg_df, mk_df = pd.DataFrame(session_regs), pd.DataFrame(session_markers)
        accepted += int(reg_df["success"].sum())
        # the thesis's protocol with the thesis's success criterion (inlier ratio): the project's
        # success test is tuned on knee scenes, and refuses most clean dry-femur views (see the column)
        reg_df["success"] = reg_df["thesis_success"]
        if len(mk_df):
            tables.append(marker_protocol(reg_df, mk_df, len(reg_df), refs)[0])
        regs.append(reg_df)
    table = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=["rot_err_deg", "trans_err_mm", "thesis_trans_err_mm"])
    reg_df = pd.concat(regs, ignore_index=True)
    ok = reg_df[reg_df["success"]]

    def q(v):
        v = np.asarray(v, float)
        return [float(np.percentile(v, 25)), float(np.percentile(v, 75))] if len(v) else [None, None]

    def med(v):
        return float(np.median(v)) if len(v) else float("nan")

    clinical = ((ok["true_rot_err_deg"] < 3.0) & (ok["true_trans_err_mm"] < 3.0)).mean() if len(ok) else np.nan
    return {"frames": int(len(reg_df)), "successful": int(len(ok)), "with_marker": int(len(table)),
            "accepted_by_success_test": accepted,
            "rot_err_deg_median": med(table["rot_err_deg"]), "rot_err_deg_iqr": q(table["rot_err_deg"]),
            "trans_err_mm_median": med(table["trans_err_mm"]), "trans_err_mm_iqr": q(table["trans_err_mm"]),
            "thesis_trans_err_mm_median": med(table["thesis_trans_err_mm"]),
            "thesis_trans_err_mm_iqr": q(table["thesis_trans_err_mm"]),
            "true_rot_err_deg_median": med(ok["true_rot_err_deg"]), "true_rot_err_deg_iqr": q(ok["true_rot_err_deg"]),
            "true_trans_err_mm_median": med(ok["true_trans_err_mm"]),
            "true_trans_err_mm_iqr": q(ok["true_trans_err_mm"]),
            "within_3deg_3mm": float(clinical), "seconds_median": med(ok["seconds"]) if len(ok) else None}


def run(frames: int = 40, sessions: int = 2, repeats: int = 1, results: Path = RESULTS, json_path: str | None = None,
        seed: int = 19, progress=print) -> str:
    """Simulate, register and score; writes the RESULTS.md section (and ``json_path``)."""
    import pandas as pd

    per_session = max(2, int(np.ceil(frames / sessions)))
    work = Path(tempfile.mkdtemp(prefix="kneenav-bench-floor-"))
    out = {}
    try:
        walls = _wall_calibration(work, 5, progress)
        for model in ("d435", "ideal"):
            progress(f"{model}: simulating {sessions} dry-femur sessions of {per_session} frames (1920x1080 / 848x480)")
            rows = _simulate(work / model, model, sessions, per_session, seed)
            out[model] = _evaluate([_register_session(work / model, row, progress) for row in rows])
            progress(f"{model}: {out[model]}")
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def fmt(med, iqr, digits=2):
        return f"{med:.{digits}f} ({iqr[0]:.{digits}f}-{iqr[1]:.{digits}f})" if iqr[0] is not None else f"{med:.{digits}f}"

    table = pd.DataFrame([{
        "sensor model": {"d435": "d435 (realistic, the default)", "ideal": "ideal (first round)"}[m],
        "frames": r["frames"], "successful (thesis)": r["successful"], "with marker": r["with_marker"],
        "success test accepts": r["accepted_by_success_test"],
        "marker protocol rot (deg)": fmt(r["rot_err_deg_median"], r["rot_err_deg_iqr"]),
        "marker protocol trans at the knee centre (mm)": fmt(r["trans_err_mm_median"], r["trans_err_mm_iqr"]),
        "marker protocol |t| (mm, thesis)": fmt(r["thesis_trans_err_mm_median"], r["thesis_trans_err_mm_iqr"]),
        "true rot (deg)": fmt(r["true_rot_err_deg_median"], r["true_rot_err_deg_iqr"]),
        "true trans (mm)": fmt(r["true_trans_err_mm_median"], r["true_trans_err_mm_iqr"]),
        "< 3 deg and < 3 mm (true)": f"{100 * r['within_3deg_3mm']:.0f} %"} for m, r in out.items()])
    wall = pd.DataFrame([{"depth frames": w["source"], "fill rate": f"{w['fill_rate']:.3f}",
                          "plane RMS (mm)": f"{w['plane_rms_mm']:.2f}", "% of distance": f"{w['plane_rms_percent']:.2f}",
                          "subpixel RMS (px)": f"{w['subpixel_rms_px']:.3f}", "corr 1 px": f"{w['corr_1px']:.3f}",
                          "corr 5 px": f"{w['corr_5px']:.3f}",
                          "1/e at (px)": "-" if w["corr_length_px"] is None else f"{w['corr_length_px']:.0f}",
                          "Z accuracy": "-" if w["z_accuracy_percent"] is None else f"{w['z_accuracy_percent']:+.2f} %"}
                         for w in walls])
    md = "\n".join([
        "## Sensor floor (`kneenav bench floor`)",
        "",
        f"Command: `kneenav bench floor --frames {frames}`; date {date.today()}; machine: {platform.machine()} with "
        f"{os.cpu_count()} cores, Python {platform.python_version()}.",
        f"Input: {sessions} simulated dry-femur sessions (thesis Sec. 3.5.1: a matt femur with its marker on a stand, "
        f"no tissue, no occluders; camera 250-600 mm), 1920x1080 color and 848x480 depth at {FPS} fps, "
        f"{per_session} frames each; clouds cut by the ground-truth masks, registered globally with `register`.",
        "Medians (IQR). Marker protocol: the thesis's (registrations successful by its inlier criterion, in the "
        "marker frame, against their median; translation at the femur's knee centre, and the thesis's |t| of dT, "
        "the displacement of the mesh's origin); true: against the simulator's pose, translation at the knee "
        "centre. `success test accepts`: how many of the frames the project's success test accepts (its free-space "
        "evidence was tuned on knee scenes, where tissue, not a far backdrop, surrounds the bone).",
        "",
        table.to_markdown(index=False),
        "",
        f"Thesis (real D435, matt dry femur, about 200 frames): {THESIS['rot_err_deg_median']} deg / "
        f"{THESIS['trans_err_mm_median']} mm (|t|) by the marker protocol. Aim for the realistic model: marker protocol "
        "0.8-1.5 deg and 1.3-2.4 mm, true translation 0.6-2.4 mm.",
        "",
        "### The depth model against the real D435 frame (`kneenav sensor-quality --roi 40,20,200,200`)",
        "",
        "A matte wall at 1740 mm seen with the real file's depth intrinsics (640x480, fx 390.43 px); medians over "
        "each recording's depth frames. Aim: plane RMS within 25 %, correlations within 0.1, fill rate within 0.1.",
        "",
        wall.to_markdown(index=False),
        "",
    ])
    write_section(results, "floor", md)
    if json_path:
        Path(json_path).write_text(json.dumps({**out["d435"], "ideal": out["ideal"]}, indent=1))
    return md
