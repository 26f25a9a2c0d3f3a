"""`kneenav bench registration`, its speed part: the registration stage's work, frame by frame, on
10 fps sequences of the simulated surgical scene, against the named baselines on the same clouds.

Inputs: femur sequences (``sim.knee_views.knee_depth_views`` at 10 fps: the TKA exposure, the
hand-held camera's path, occluders, the realistic D435 at 848x480), each frame's cloud the bone's
ground-truth mask with 10 % border leaks, cleaned as the stage does (``clean_cloud``).

* Global registration, every frame: ours (``register`` without a previous pose: search,
  refinement, the success test and the rival search), Open3D FPFH + RANSAC, Open3D FGR, and
  KISS-Matcher (its FasterPFH front end and graduated non-convexity solver, the TEASER++ family);
  the baselines' poses get our ICP and depth refinement, and every pose is judged by the same
  success test. The model sides are built once per bone, outside the times.
* Tracking, on one core (``os.sched_setaffinity``): the stage's path (the previous frame's accepted
  pose, ``lib.registration.tracking``), and the same frames with the rival search added, which the
  tracking rule leaves out: what the rule costs in precision.
* ICP engines on the same starts (the truth turned by 3 deg / 3 mm and 10 deg / 10 mm): ours
  (numpy on the model's nearest-sample grid), Open3D's legacy and tensor ICP with the same Tukey
  loss, small_gicp's point-to-plane ICP (no robust kernel in its Python API) on a prebuilt tree.
Correct = true error < 3 deg and < 3 mm at the femur's knee centre.
"""

from __future__ import annotations

import os
import time

import numpy as np

from kneenav_pipeline.lib.registration.evaluation import REFERENCE_LANDMARK, pose_error

FPS = 10.0


def femur_sequences(n_subjects: int, frames: int, seed: int = 40, progress=print) -> list[tuple]:
    """[(subject, trimesh femur (mm), knee centre (model frame), [DepthView per 10 fps frame])]."""
    import trimesh

    from kneenav_pipeline.sim.bones import procedural_knee
    from kneenav_pipeline.sim.knee_views import knee_depth_views

    out = []
    for k in range(n_subjects):
        femur, tibia = procedural_knee(seed + k, "left" if k % 2 else "right", "F" if k % 3 == 1 else "M")
        views = knee_depth_views(femur, tibia, "femur", 0, seed + k, leak_fraction=0.1,
                                 times_s=np.arange(frames) / FPS)
        out.append((k, trimesh.Trimesh(femur.vertices, femur.faces), femur.landmarks[REFERENCE_LANDMARK], views))
        progress(f"speed: subject {k + 1}/{n_subjects}, {len(views)} frames")
    return out


def _judged(T, pts, mesh, prm, conf, view):
    """The same success test for every method's pose."""
    from kneenav_pipeline.lib.registration import prepare_model
    from kneenav_pipeline.lib.registration.confidence import pose_evidence

    return bool(pose_evidence(T, pts, prepare_model(mesh, prm), depth_mm=view.depth_mm, intr=view.intr,
                              params=conf).accepted)


def _kiss(points_mm, mesh, prm) -> np.ndarray:
    """T_scene_model by KISS-Matcher's own pipeline (model samples -> cloud), 2 mm voxels, in mm
    (it refuses voxels under its LiDAR-scale minimum in metres); its noise bounds (voxel x gain,
    2 and 1.5 mm, the D435's noise) not clamped to the 1.0 it clamps them to for metres."""
    from kiss_matcher import KISSMatcher, KISSMatcherConfig

    from kneenav_pipeline.lib.registration import prepare_model

    src = np.asarray(prepare_model(mesh, prm).dense_tree.data, np.float32)
    config = KISSMatcherConfig(voxel_size=2.0, enable_noise_bound_clamping=False)
    sol = KISSMatcher(config).estimate(src, np.asarray(points_mm, np.float32))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(sol.rotation), np.asarray(sol.translation).ravel()
    return T


def global_rows(seqs, prm, conf, progress=print) -> "pd.DataFrame":  # noqa: F821
    """One row per frame and method: seconds, true error, correct, accepted by the success test."""
    import pandas as pd

    from benchmarks.registration import fpfh_register, model_fpfh
    from kneenav_pipeline.lib.pointcloud import clean_cloud
    from kneenav_pipeline.lib.registration import prepare_model, register
    from kneenav_pipeline.lib.registration.refine import icp, refine_with_depth
    from kneenav_pipeline.lib.registration.scene import prepare_scene

    rows = []
    for subject, mesh, knee, views in seqs:
        prepare_model(mesh, prm).grid
        model_fpfh(mesh, prm)
        for i, v in enumerate(views):
            pts, nrm = clean_cloud(v.points_mm, normal_radius_mm=10.0)
            if len(pts) < prm.min_points:
                continue
            scene, _ = prepare_scene(pts, None, prm.voxel_mm, with_normals=False)
            for method in ("ours (2 point+normal sets)", "Open3D FPFH + RANSAC", "Open3D FGR", "KISS-Matcher"):
                t = time.perf_counter()
                if method.startswith("ours"):
                    r = register(pts, mesh, scene_normals=nrm, params=prm, depth_mm=v.depth_mm, intrinsics=v.intr,
                                 confidence=conf)
                    T, accepted = r.T_scene_model, bool(r.success)
                else:
                    T0 = (_kiss(pts, mesh, prm) if method == "KISS-Matcher"
                          else fpfh_register(pts, mesh, prm, "ransac" if "RANSAC" in method else "fgr", seed=i))
                    model = prepare_model(mesh, prm)
                    T = refine_with_depth(icp(scene, model, T0, prm), pts, model, v.depth_mm, v.intr, prm)
                    accepted = None
                secs = time.perf_counter() - t
                if accepted is None:
                    accepted = _judged(T, pts, mesh, prm, conf, v)
                rot, trans = pose_error(T, v.T_cam_model, knee)
                rows.append({"subject": subject, "frame": i, "method": method, "seconds": secs, "rot": rot,
                             "trans": trans, "correct": rot < 3 and trans < 3, "accepted": accepted})
        progress(f"speed: global registrations of subject {subject + 1}")
    return pd.DataFrame(rows)


def tracking_rows(seqs, prm, conf, progress=print) -> "pd.DataFrame":  # noqa: F821
    """The stage's tracked path over each sequence on one core, and per tracked frame what the
    rival search (with the previous pose as prior) would have done: one row per frame."""
    import pandas as pd

    from kneenav_pipeline.lib.pointcloud import clean_cloud
    from kneenav_pipeline.lib.registration import prepare_model, register
    from kneenav_pipeline.lib.registration.pipeline import settle_rivals, support_subset
    from kneenav_pipeline.lib.registration.scene import prepare_scene

    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    rows = []
    try:
        for subject, mesh, knee, views in seqs:
            model = prepare_model(mesh, prm)
            prev = None
            for i, v in enumerate(views):
                pts, nrm = clean_cloud(v.points_mm, normal_radius_mm=10.0)
                if len(pts) < prm.min_points:
                    prev = None
                    continue
                t = time.perf_counter()
                r = register(pts, mesh, scene_normals=nrm, init=prev, params=prm, depth_mm=v.depth_mm,
                             intrinsics=v.intr, confidence=conf)
                secs = time.perf_counter() - t
                rot, trans = pose_error(r.T_scene_model, v.T_cam_model, knee)
                row = {"subject": subject, "frame": i, "mode": r.mode, "tracked": prev is not None, "seconds": secs,
                       "accepted": bool(r.success), "correct": rot < 3 and trans < 3, "rot": rot, "trans": trans}
                if r.success and r.mode == "tracked":
                    scene, _ = prepare_scene(pts, None, prm.voxel_mm, with_normals=False)
                    t = time.perf_counter()
                    rr = settle_rivals(r, pts, scene, model, prm, conf, v.depth_mm, v.intr, prior=prev,
                                       support_pts=support_subset(pts, prm))
                    e = pose_error(rr.T_scene_model, v.T_cam_model, knee)
                    row.update(rival_seconds=time.perf_counter() - t, with_rivals_accepted=bool(rr.success),
                               with_rivals_correct=e[0] < 3 and e[1] < 3)
                rows.append(row)
                prev = r.T_scene_model if r.success else None
            progress(f"speed: tracking subject {subject + 1}")
    finally:
        os.sched_setaffinity(0, cores)
    return pd.DataFrame(rows)


def _perturbed(G: np.ndarray, centre: np.ndarray, deg: float, mm: float, rng) -> np.ndarray:
    """G turned by ``deg`` about a random axis through camera-frame ``centre`` and moved ``mm``."""
    from scipy.spatial.transform import Rotation

    from benchmarks.confidence_hypotheses import perturbed

    axis, d = rng.normal(size=3), rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    return perturbed(G, R, centre, mm * d / np.linalg.norm(d))


def icp_engine_rows(seqs, prm, every: int = 2, seed: int = 0) -> "pd.DataFrame":  # noqa: F821
    """Every ``every``-th frame's voxelized cloud from two starts, refined by each ICP engine."""
    import open3d as o3d
    import pandas as pd
    import small_gicp

    from kneenav_pipeline.lib.pointcloud import clean_cloud
    from kneenav_pipeline.lib.registration import prepare_model
    from kneenav_pipeline.lib.registration.refine import icp
    from kneenav_pipeline.lib.registration.scene import prepare_scene

    reg, treg = o3d.pipelines.registration, o3d.t.pipelines.registration
    k_tukey, reach = 2.0 * prm.sensor_sigma_mm, 4.0 * prm.inlier_threshold_mm
    rng = np.random.default_rng(seed)
    rows = []
    for subject, mesh, knee, views in seqs:
        model = prepare_model(mesh, prm)
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
        tgt.normals = o3d.utility.Vector3dVector(model.normals)
        tgt_t = o3d.t.geometry.PointCloud.from_legacy(tgt, o3d.core.float64)
        sg_tgt = small_gicp.PointCloud(model.points)
        sg_tree = small_gicp.KdTree(sg_tgt)
        small_gicp.estimate_normals(sg_tgt, sg_tree)

        def o3d_legacy(scene, T0):
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene))
            res = reg.registration_icp(src, tgt, reach, np.linalg.inv(T0), reg.TransformationEstimationPointToPlane(
                reg.TukeyLoss(k=k_tukey)), reg.ICPConvergenceCriteria(max_iteration=prm.icp_iterations))
            return np.linalg.inv(np.asarray(res.transformation))

        def o3d_tensor(scene, T0):
            src = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(scene, np.float64)))
            kernel = treg.robust_kernel.RobustKernel(treg.robust_kernel.RobustKernelMethod.TukeyLoss, k_tukey)
            res = treg.icp(src, tgt_t, reach, o3d.core.Tensor(np.linalg.inv(T0)),
                           treg.TransformationEstimationPointToPlane(kernel),
                           treg.ICPConvergenceCriteria(max_iteration=prm.icp_iterations))
            return np.linalg.inv(res.transformation.numpy())

        def sgicp(scene, T0):
            res = small_gicp.align(sg_tgt, small_gicp.PointCloud(np.asarray(scene, float)), sg_tree,
                                   np.linalg.inv(T0), registration_type="PLANE_ICP", max_correspondence_distance=reach,
                                   num_threads=1, max_iterations=prm.icp_iterations)
            return np.linalg.inv(np.asarray(res.T_target_source))

        engines = {"ours (numpy, model grid)": lambda s, T0: icp(s, model, T0, prm),
                   "Open3D legacy (Tukey)": o3d_legacy, "Open3D tensor (Tukey)": o3d_tensor,
                   "small_gicp PLANE_ICP": sgicp}
        for i, v in enumerate(views[::every]):
            pts, _ = clean_cloud(v.points_mm, normal_radius_mm=10.0)
            if len(pts) < prm.min_points:
                continue
            scene, _ = prepare_scene(pts, None, prm.voxel_mm, with_normals=False)
            centre = v.T_cam_model[:3, :3] @ knee + v.T_cam_model[:3, 3]
            for deg in (3.0, 10.0):
                T0 = _perturbed(v.T_cam_model, centre, deg, deg, rng)
                for name, f in engines.items():
                    t = time.perf_counter()
                    try:
                        T, failed = f(scene, T0), False
                    except RuntimeError:            # Open3D's tensor ICP raises on a singular 6x6 system
                        T, failed = T0, True
                    secs = time.perf_counter() - t
                    rot, trans = pose_error(T, v.T_cam_model, knee)
                    rows.append({"engine": name, "start": f"{deg:g} deg / {deg:g} mm", "points": len(scene),
                                 "seconds": secs, "rot": rot, "trans": trans, "correct": rot < 3 and trans < 3,
                                 "failed": failed})
    return pd.DataFrame(rows)


def _q(s, p):
    s = np.asarray(s, float)
    return float(np.percentile(s, p)) if len(s) else float("nan")


def _ms(s) -> str:
    """'median (IQR)' in ms."""
    s = 1000.0 * np.asarray(s, float)
    return f"{_q(s, 50):.0f} ({_q(s, 25):.0f}-{_q(s, 75):.0f})" if len(s) else "-"


def global_summary(df) -> "pd.DataFrame":  # noqa: F821
    import pandas as pd

    ours = df[df["method"].str.startswith("ours")]["seconds"].median()
    out = []
    for method, g in df.groupby("method", sort=False):
        acc, ok = g["accepted"].astype(bool), g["correct"].astype(bool)
        out.append({"method": method, "frames": len(g), "correct (< 3 deg, < 3 mm)": f"{ok.mean():.0%}",
                    "accepted by the success test": f"{acc.mean():.0%}", "correct and accepted": f"{(acc & ok).mean():.0%}",
                    "wrong accepted": int((acc & ~ok).sum()),
                    "rot / trans median, accepted": (f"{g.loc[acc, 'rot'].median():.2f} / {g.loc[acc, 'trans'].median():.2f}"
                                                     if acc.any() else "-"),
                    "ms a frame, median (IQR)": _ms(g["seconds"]),
                    "time / ours": f"{g['seconds'].median() / ours:.2f}"})
    return pd.DataFrame(out)


def tracking_summary(df) -> "pd.DataFrame":  # noqa: F821
    import pandas as pd

    rows = []
    tracked = df[df["mode"] == "tracked"]
    acc_t = tracked[tracked["accepted"]]
    for label, g in (("every frame (the stage's path)", df), ("tracked frames (the previous pose held)", tracked),
                     ("frames that lost the track or had none (global search)", df[df["mode"] != "tracked"])):
        acc, ok = g["accepted"].astype(bool), g["correct"].astype(bool)
        rows.append({"frames": label, "n": len(g), "ms a frame on one core, median (IQR)": _ms(g["seconds"]),
                     "accepted": int(acc.sum()), "wrong accepted": int((acc & ~ok).sum()),
                     "rot / trans median, accepted": (f"{g.loc[acc, 'rot'].median():.2f} / {g.loc[acc, 'trans'].median():.2f}"
                                                      if acc.any() else "-")})
    if len(acc_t) and "rival_seconds" in acc_t:
        acc, ok = acc_t["with_rivals_accepted"].astype(bool), acc_t["with_rivals_correct"].astype(bool)
        rows.append({"frames": "tracked and accepted, with the rival search added (the rule left out)",
                     "n": len(acc_t), "ms a frame on one core, median (IQR)": _ms(acc_t["seconds"] + acc_t["rival_seconds"]),
                     "accepted": int(acc.sum()), "wrong accepted": int((acc & ~ok).sum()), "rot / trans median, accepted": "-"})
    return pd.DataFrame(rows)


def icp_summary(df) -> "pd.DataFrame":  # noqa: F821
    import pandas as pd

    out = []
    for (engine, start), g in df.groupby(["engine", "start"], sort=False):
        out.append({"engine": engine, "start": start, "clouds": len(g), "points median": int(g["points"].median()),
                    "ms median (IQR)": _ms(g["seconds"]), "rot median (deg)": g["rot"].median(),
                    "trans median (mm)": g["trans"].median(), "< 3 deg and < 3 mm": f"{g['correct'].mean():.0%}",
                    "raised (start kept)": int(g["failed"].sum())})
    return pd.DataFrame(out)


def speed_markdown(n_subjects: int, frames: int, progress=print) -> str:
    """The speed part of the registration section (tables and their inputs)."""
    from kneenav_pipeline.config import stage_params
    from kneenav_pipeline.lib.registration.session import params_from_stage

    prm, conf = params_from_stage(stage_params("registration"))        # a D435 at 848x480, the stage's test
    seqs = femur_sequences(n_subjects, frames, progress=progress)
    t0 = time.perf_counter()
    g = global_rows(seqs, prm, conf, progress)
    tr = tracking_rows(seqs, prm, conf, progress)
    ic = icp_engine_rows(seqs, prm)
    n = sum(len(s[3]) for s in seqs)
    ours = g[g["method"].str.startswith("ours")]["seconds"].median()
    ransac = g[g["method"] == "Open3D FPFH + RANSAC"]["seconds"].median()
    tracked = tr[(tr["mode"] == "tracked")]["seconds"]
    progress(f"speed: {time.perf_counter() - t0:.0f} s")
    return "\n".join([
        "### Speed: the stage's registrations frame by frame (10 fps sequences)", "",
        f"{n} frames: {n_subjects} procedural knees, {frames} frames each at 10 fps of the simulated TKA scene "
        "(`sim.knee_views.knee_depth_views`: exposure, hand-held camera path, occluders), the femur's ground-truth mask "
        "with 10 % border leaks, 848x480 depth by the realistic D435, cleaned as the stage does. Model sides built "
        "once per bone, outside the times. The baselines' poses get our ICP and depth refinement, and every pose the "
        "same success test.", "",
        "**Global registration, every frame** (both cores):", "",
        global_summary(g).to_markdown(index=False), "",
        f"Ours against Open3D FPFH + RANSAC: {ransac / ours:.2f}x faster (median s a frame: {ours:.3f} against "
        f"{ransac:.3f}).", "",
        "**Tracking on one core** (`os.sched_setaffinity`; the previous frame's accepted pose, "
        "`lib/registration/tracking.py`; a frame that fails the test runs the global search):", "",
        tracking_summary(tr).to_markdown(index=False), "",
        f"Tracked frames: {1000 * tracked.median():.0f} ms median on one core." if len(tracked) else "", "",
        "**ICP engines on the same starts** (every other frame's voxelized cloud; the truth turned about a random "
        "axis through the knee centre and moved; correspondences within 8 mm, Tukey k = 2 sigma where the engine "
        "has a robust kernel):", "",
        icp_summary(ic).to_markdown(index=False, floatfmt=".2f"), ""])
