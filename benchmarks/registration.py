"""`kneenav bench registration`: ours against Open3D FPFH+RANSAC and FGR on the same clouds.

Clouds: partial views of the procedural femur and tibia and of the real meshes in
../shared/data/bones (when present), at the thesis's conditions: cameras 300-500 mm away, an
848x480 87 deg depth camera, 10-30 % segmentation-leak outliers; the depth measured by the realistic
D435 model (sim/sensor.py, each view a device of its own) and, on the same camera poses, by the
first round's ideal sensor (independent noise, subpixel 0.08), so that one run shows both. Each
baseline gets the same robust refinement (Tukey point-to-plane ICP) as ours. Success is the thesis
criterion (>= 80 % of points within 2 mm after refinement); errors are true errors against the
known pose, the translation at the bone's knee centre landmark
(``lib.registration.evaluation.pose_error``, the project's one translation error).
"""

from __future__ import annotations

import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section

from kneenav_pipeline.lib.registration.evaluation import REFERENCE_LANDMARK, pose_error

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
SHARED_BONES = REPO.parent / "shared" / "data" / "bones"


def partial_views(n_per_bone: int, seed: int, sensor_model: str = "d435") -> list[tuple]:
    """(bone model name, mesh (mm), view (``sim.views.render_view``), knee centre (model frame))
    per view: ``n_per_bone`` views of each procedural bone and of up to 3 real meshes, the camera
    300-500 mm from the knee centre in the bone's front hemisphere (its anatomical frame)."""
    import trimesh

    from kneenav_pipeline.sim.bones import procedural_femur, procedural_tibia
    from kneenav_pipeline.sim.views import render_view

    from kneenav_pipeline.lib.camera import Intrinsics

    rng = np.random.default_rng(seed)
    intr = Intrinsics.from_hfov(848, 480, 87)
    bones = [("procedural femur", procedural_femur(np.random.default_rng(seed))),
             ("procedural tibia", procedural_tibia(np.random.default_rng(seed + 1)))]
    models = list(bones)
    if SHARED_BONES.is_dir():
        from kneenav_pipeline.sim.bones import load_real_bone

        knee_bones = [p for p in sorted(SHARED_BONES.glob("*/*")) if p.suffix.lower() in (".stl", ".ply", ".obj")
                      and any(b in p.stem.lower() for b in ("femur", "tibia"))]
        for p in knee_bones[:3]:
            bone = "femur" if "femur" in p.stem.lower() else "tibia"
            side = "left" if p.stem.endswith("_L") else "right"
            frame = "OpenSim" if p.parent.name.startswith("jam_") else "LPS"      # ../shared/data/README.md
            try:
                real = load_real_bone(p, bone, side, ct_frame=frame)
            except Exception:  # noqa: BLE001  (a mesh that is not a bone is simply not used)
                continue
            models.append((f"real {p.stem}", real))
    out = []
    for name, b in models:
        V, F = np.asarray(b.vertices), np.asarray(b.faces)
        mesh, knee_centre = trimesh.Trimesh(V, F), np.asarray(b.landmarks[REFERENCE_LANDMARK])
        R_model_anat = np.linalg.inv(b.T_anat_model)[:3, :3]
        for _ in range(n_per_bone):
            z, leaks = rng.uniform(300, 500), rng.uniform(0.1, 0.3)
            view_dir, view_seed = rng.normal(size=3), int(rng.integers(1 << 31))
            view_dir[1] = abs(view_dir[1]) + 0.5           # the front (anterior, +y) hemisphere of the knee
            view = render_view(V, F, np.random.default_rng(view_seed), distance_mm=z, intr=intr,
                               sensor_model=sensor_model, outlier_fraction=leaks, view_dir=R_model_anat @ view_dir,
                               target_mm=knee_centre)
            out.append((name, mesh, view, knee_centre))
    return out


def refine_baseline(points, mesh, T0, prm):
    """(T_scene_model, inlier ratio) after ours's robust ICP from a baseline's ``T0``: every
    method's result is refined the same way."""
    from kneenav_pipeline.lib.registration import prepare_model
    from kneenav_pipeline.lib.registration.refine import icp
    from kneenav_pipeline.lib.registration.scene import prepare_scene

    model = prepare_model(mesh, prm)
    scene, _ = prepare_scene(points, None, prm.voxel_mm)
    T = icp(scene, model, T0, prm)
    ratio, _ = model.inlier_stats(T, points, prm.inlier_threshold_mm)
    return T, ratio


FPFH_VOXEL_MM = 2.0


def fpfh_features(points_mm: np.ndarray, voxel_mm: float = FPFH_VOXEL_MM):
    """(Open3D cloud voxelized at ``voxel_mm`` with normals, its FPFH features): normals within 3
    voxels, features within 10 (registration.md's settings for bone)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_mm, float))).voxel_down_sample(voxel_mm)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_mm, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return pc, o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=10 * voxel_mm, max_nn=100))


_MODEL_FEATURES: dict = {}


def model_fpfh(mesh, prm):
    """The model's FPFH features on the same dense samples (1 mm) that ours scores against, built
    once per mesh as our model side is (``prepare_model``)."""
    from kneenav_pipeline.lib.registration import prepare_model
    from kneenav_pipeline.lib.registration.model import mesh_digest

    key = mesh_digest(mesh)
    if key not in _MODEL_FEATURES:
        _MODEL_FEATURES[key] = fpfh_features(np.asarray(prepare_model(mesh, prm).dense_tree.data))
    return _MODEL_FEATURES[key]


def fpfh_register(points_mm, mesh, prm, method: str, seed: int) -> np.ndarray:
    """T_scene_model from Open3D's FPFH matching: ``ransac`` (RANSAC with the edge-length and
    distance checkers) or ``fgr`` (Fast Global Registration); the model's features cached."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    v = FPFH_VOXEL_MM
    src, fs = model_fpfh(mesh, prm)
    tgt, ft = fpfh_features(points_mm)
    if method == "ransac":
        res = reg.registration_ransac_based_on_feature_matching(
            src, tgt, fs, ft, True, 1.5 * v, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
    else:
        res = reg.registration_fgr_based_on_feature_matching(
            src, tgt, fs, ft, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * v))
    return np.asarray(res.transformation)


def tibia_exposure_rows(n_subjects: int, views_per_subject: int, seed: int = 7, progress=print) -> "pd.DataFrame":
    """The tibia as a TKA exposes it (``sim.knee_views``: the plateau's anterior half and rim through
    the arthrotomy, under menisci, fat pad, the femur and the hands), 848x480 depth, 10-20 % border
    leaks: small local clouds, the thesis's failure mode. Ours registers as the pipeline does
    (``clean_cloud``, ``register`` with the frame's depth and the success test); FPFH + RANSAC gets
    the same ICP and the thesis rule. One row per cloud and method."""
    import pandas as pd
    import trimesh

    from kneenav_pipeline.lib.pointcloud import clean_cloud
    from kneenav_pipeline.lib.registration import RegistrationParams, register
    from kneenav_pipeline.sim.bones import procedural_knee
    from kneenav_pipeline.sim.knee_views import knee_depth_views

    from kneenav_pipeline.config import stage_params
    from kneenav_pipeline.lib.registration.session import params_from_stage

    prm, conf = params_from_stage(stage_params("registration"))    # a D435 at 848x480, the stage's test
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_subjects):
        femur, tibia = procedural_knee(seed + k, "left" if k % 2 else "right", "F" if k % 3 == 1 else "M")
        mesh = trimesh.Trimesh(tibia.vertices, tibia.faces)
        views = knee_depth_views(femur, tibia, "tibia", views_per_subject, seed + k,
                                 leak_fraction=float(rng.uniform(0.1, 0.2)))
        for i, v in enumerate(views):
            pts, normals = clean_cloud(v.points_mm, normal_radius_mm=10.0)
            if len(pts) < prm.min_points:
                continue
            knee_centre = tibia.landmarks[REFERENCE_LANDMARK]
            G = v.T_cam_model
            t = time.perf_counter()
            r = register(pts, mesh, scene_normals=normals, params=prm, depth_mm=v.depth_mm, intrinsics=v.intr,
                         confidence=conf)
            t_ours = time.perf_counter() - t
            t = time.perf_counter()
            T0 = fpfh_register(pts, mesh, prm, "ransac", seed=k * 100 + i)
            T_f, ratio_f = refine_baseline(pts, mesh, T0, prm)
            t_f = time.perf_counter() - t
            for method, T, thesis, test, secs in (
                    ("ours (2 point+normal sets)", r.T_scene_model, r.inlier_ratio >= prm.min_inlier_ratio,
                     bool(r.success), t_ours),
                    ("Open3D FPFH + RANSAC", T_f, ratio_f >= prm.min_inlier_ratio, None, t_f)):
                rot, trans = pose_error(T, G, knee_centre)
                rows.append({"subject": k, "view": i, "points": len(pts), "method": method, "rot": rot,
                             "trans": trans, "correct": rot < 3 and trans < 3, "thesis_rule": thesis,
                             "success_test": test, "seconds": secs})
        progress(f"tibia exposures: subject {k + 1}/{n_subjects}, {len(rows) // 2} clouds")
    return pd.DataFrame(rows)


def tibia_exposure_summary(df: "pd.DataFrame") -> "pd.DataFrame":  # noqa: F821
    """Per method and rule: how many poses are correct (< 3 deg and < 3 mm, true error), how many
    each rule accepts, the wrong ones it accepts (as a share of the wrong poses: the false success
    rate; and of those it accepts) and the correct ones it accepts (recall)."""
    import pandas as pd

    out = []
    for method, g in df.groupby("method", sort=False):
        for rule in ("thesis_rule", "success_test"):
            if g[rule].isna().all():
                continue
            acc = g[rule].astype(bool)
            ok = g["correct"].astype(bool)
            out.append({"method": method, "rule": "thesis (>= 80 % within 2 mm)" if rule == "thesis_rule"
                        else "success test (defaults)", "clouds": len(g), "correct": int(ok.sum()),
                        "accepted": int(acc.sum()), "wrong accepted": int((acc & ~ok).sum()),
                        "false success (of wrong)": float((acc & ~ok).sum() / max(1, (~ok).sum())),
                        "wrong share of accepted": float((acc & ~ok).sum() / max(1, acc.sum())),
                        "correct accepted (recall)": float((acc & ok).sum() / max(1, ok.sum())),
                        "rot median (deg)": float(g["rot"].median()), "trans median (mm)": float(g["trans"].median()),
                        "points median": float(g["points"].median()), "s/cloud median": float(g["seconds"].median())})
    return pd.DataFrame(out)


TUKEY_SIGMAS = (1.0, 0.5, 1.0, 2.0)     # first: a fixed 1 mm (the first round); then x the stereo sigma
NORMAL_RADII_MM = (6.0, 10.0)


def calibration_sweep(n_views: int = 16, seed: int = 100, progress=print) -> "pd.DataFrame":
    """The refinement's scales on the realistic sensor, chosen on calibration views only (seed
    apart from the evaluation's): depth views at 424x240 with 20 % leaks, cleaned and
    registered as the pipeline does (``clean_cloud`` with each normal radius, ``register`` with the
    frame's depth image and the success test); the Tukey scale of ICP (``sensor_sigma_mm``) fixed
    at 1 mm or set to a multiple of the stereo noise at 400 mm. One row per setting: true-error
    medians over all views, the share within 3 deg / 3 mm, the share accepted, s per cloud."""
    from dataclasses import replace

    import pandas as pd
    import trimesh

    from kneenav_pipeline.lib.camera import Intrinsics
    from kneenav_pipeline.lib.pointcloud import clean_cloud
    from kneenav_pipeline.lib.registration import RegistrationParams, register
    from kneenav_pipeline.lib.registration.confidence import ConfidenceParams, stereo_sigma_mm
    from kneenav_pipeline.sim.bones import procedural_femur, procedural_tibia
    from kneenav_pipeline.sim.views import render_depth_view

    intr = Intrinsics.from_hfov(424, 240, 87)
    sigma400 = stereo_sigma_mm(intr.fx)
    conf = ConfidenceParams(sensor_sigma_mm=sigma400)
    rng = np.random.default_rng(seed)
    views = []
    for k in range(n_views):
        b = (procedural_femur if k % 2 == 0 else procedural_tibia)(np.random.default_rng(seed + k))
        V = b.vertices
        end = V[V[:, 2] < V[:, 2].min() + 80] if k % 2 == 0 else V[V[:, 2] > V[:, 2].max() - 80]
        v = render_depth_view(V, b.faces, rng, distance_mm=rng.uniform(300, 500), intr=intr, leak_fraction=0.2,
                              target_mm=end.mean(axis=0))
        views.append((trimesh.Trimesh(V, b.faces), v, b.landmarks[REFERENCE_LANDMARK]))
    rows = []
    for i, m in enumerate(TUKEY_SIGMAS):
        tukey = 1.0 if i == 0 else m * sigma400
        label = "fixed 1 mm (first round)" if i == 0 else f"{m:g} x stereo sigma ({tukey:.2f} mm)"
        for radius in NORMAL_RADII_MM:
            prm = replace(RegistrationParams(), sensor_sigma_mm=tukey)
            errs = []
            for mesh, v, knee_centre in views:
                pts, normals = clean_cloud(v.points_mm, normal_radius_mm=radius)
                t = time.perf_counter()
                r = register(pts, mesh, scene_normals=normals, params=prm, depth_mm=v.depth_mm, intrinsics=v.intr,
                             confidence=conf)
                errs.append((*pose_error(r.T_scene_model, v.T_cam_model, knee_centre), r.success,
                             time.perf_counter() - t))
            e = pd.DataFrame(errs, columns=["rot", "trans", "success", "s"])
            ok = (e["rot"] < 3) & (e["trans"] < 3)
            rows.append({"ICP Tukey scale (sensor_sigma_mm)": label, "normal radius (mm)": radius,
                         "rot median (deg)": e["rot"].median(), "trans median (mm)": e["trans"].median(),
                         "< 3 deg and < 3 mm": f"{ok.mean():.0%}", "accepted": f"{e['success'].mean():.0%}",
                         "wrong accepted": int((e["success"] & ~ok).sum()), "s/cloud median": e["s"].median(),
                         "_tukey_x": 0.0 if i == 0 else m, "_score": float(ok.mean()) - 1e-3 * e["trans"].median()})
            progress(f"calibration: {label}, normal radius {radius:g} mm: {rows[-1]['< 3 deg and < 3 mm']} within")
    return pd.DataFrame(rows)


def run(seconds: float | None = None, repeats: int = 5, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    """``repeats`` views per bone model; writes the registration section of RESULTS.md."""
    import pandas as pd

    from kneenav_pipeline.lib.camera import rotation_error_deg, translation_error_mm
    from kneenav_pipeline.lib.registration import RegistrationParams, register

    from benchmarks.registration_speed import speed_markdown

    speed = speed_markdown(max(2, repeats), 30, progress=progress)
    sweep = calibration_sweep(progress=progress)
    best = sweep.loc[sweep["_score"].idxmax()]
    tib = tibia_exposure_rows(max(2, repeats), 6, progress=progress)
    tib.to_csv(Path(results).parent / "registration_tibia_exposures.csv", index=False)
    prm = RegistrationParams()
    clouds = [(sensor, *c) for sensor in ("d435", "ideal") for c in partial_views(repeats, seed=0, sensor_model=sensor)]
    rows = []
    for _, _, mesh, _, _ in clouds:     # the model sides, once per mesh and outside the per-cloud times
        from kneenav_pipeline.lib.registration import prepare_model

        prepare_model(mesh, prm).grid
        model_fpfh(mesh, prm)
    for k, (sensor, name, mesh, view, knee_centre) in enumerate(clouds):
        progress(f"cloud {k + 1}/{len(clouds)} ({sensor} sensor, {name}, {len(view.points_mm)} points)")
        G = view.T_cam_model
        origin = np.zeros(3)            # the mesh's origin: where the first round measured it
        for method in ("ours (2 point+normal sets)", "Open3D FPFH + RANSAC", "Open3D FGR"):
            t = time.perf_counter()
            if method.startswith("ours"):
                r = register(view.points_mm, mesh, params=prm)
                T, ratio = r.T_scene_model, r.inlier_ratio
            else:
                T0 = fpfh_register(view.points_mm, mesh, prm, "ransac" if "RANSAC" in method else "fgr", seed=k)
                T, ratio = refine_baseline(view.points_mm, mesh, T0, prm)
            secs = time.perf_counter() - t
            rows.append({"sensor": sensor, "method": method, "bone": name, "success": ratio >= prm.min_inlier_ratio,
                         "rot": rotation_error_deg(T, G), "trans": translation_error_mm(T, G, knee_centre),
                         "trans_origin": translation_error_mm(T, G, origin),
                         "seconds": secs, "outliers": view.outlier_fraction})
    df = pd.DataFrame(rows)

    def summary(g):
        ok = g[g["success"]]
        q = lambda s, p: float(np.percentile(s, p)) if len(s) else float("nan")  # noqa: E731
        return pd.Series({"clouds": len(g), "success rate": g["success"].mean(),
                          "rot median (deg)": q(ok["rot"], 50), "rot p90": q(ok["rot"], 90),
                          "trans median (mm)": q(ok["trans"], 50), "trans p90": q(ok["trans"], 90),
                          "trans at the mesh origin, median (mm)": q(ok["trans_origin"], 50),
                          "all clouds: rot median": q(g["rot"], 50),
                          "all clouds: < 3 deg and < 3 mm": f"{((g['rot'] < 3) & (g['trans'] < 3)).mean():.0%}",
                          "s/cloud median (IQR)": f"{q(g['seconds'], 50):.2f} ({q(g['seconds'], 25):.2f}-"
                                                  f"{q(g['seconds'], 75):.2f})"})

    overall = df.groupby(["sensor", "method"]).apply(summary, include_groups=False).reset_index()
    per_bone = df[df["sensor"] == "d435"].groupby(["bone", "method"]).apply(summary, include_groups=False).reset_index()
    overall["sensor"] = overall["sensor"].map({"d435": "d435 (realistic)", "ideal": "ideal (first round)"})
    md = "\n".join([
        "## Registration (`kneenav bench registration`)", "",
        f"Command: `kneenav bench registration --repeats {repeats}`; date {date.today()}; machine: "
        f"{platform.machine()} with {os.cpu_count()} cores.",
        f"Input: {len(clouds) // 2} partial views ({repeats} per bone model: "
        f"{', '.join(sorted(set(df['bone'])))}), camera 300-500 mm from the knee end, 848x480 depth, "
        "10-30 % leak outliers, each measured by the realistic D435 model and, on the same camera poses, by the "
        "ideal sensor of the first round. The model sides (our pair table and grid, the model's FPFH features) are "
        "built once per mesh, outside the times. Every method gets the same Tukey point-to-plane ICP; success = >= 80 % of "
        "points within 2 mm (counted over all points, outliers included, so a cloud with 30 % leaks cannot "
        "pass even when the pose is right: see 'all clouds: rot median'); errors are true errors (median "
        "and 90th percentile over successful clouds; translation at the bone's knee centre landmark, and beside "
        "it at the mesh's origin, the measure before issue 21: a CT mesh's origin lies far from the knee).",
        "", "### All clouds", "", overall.to_markdown(index=False, floatfmt=".3g"),
        "", "### Per bone model (realistic sensor)", "", per_bone.to_markdown(index=False, floatfmt=".3g"),
        "", "### The refinement's scales on the realistic sensor (calibration views)", "",
        "16 depth views (procedural femora and tibiae, seeds apart from the views above) at 424x240 "
        "with 20 % leaks, cleaned and registered as the pipeline does (normal radius of `clean_cloud`; the ICP "
        "Tukey scale; the frame's depth image and the success test). Best (most views within 3 deg / 3 mm, then "
        f"the lowest translation median): {best['ICP Tukey scale (sensor_sigma_mm)']}, normal radius "
        f"{best['normal radius (mm)']:g} mm.", "",
        sweep.drop(columns=["_tukey_x", "_score"]).to_markdown(index=False, floatfmt=".3g"), "",
        "### Tibia only: the exposures of a TKA (the thesis's failure mode)", "",
        f"{tib['view'].groupby(tib['subject']).nunique().sum()} clouds of {tib['subject'].nunique()} procedural "
        "knees (`sim.knee_views.knee_depth_views`): frames of the full simulated surgical scene (arthrotomy, "
        "everted patella, menisci, fat pad, hands, retractors, saw), the tibia's ground-truth mask with 10-20 % "
        "border leaks (tissue, meniscus, femur), 848x480 depth by the realistic D435, 250-600 mm. Correct = "
        "true error < 3 deg and < 3 mm (translation at the tibia's knee centre); per-cloud rows in "
        "`benchmarks/registration_tibia_exposures.csv`.", "",
        tibia_exposure_summary(tib).to_markdown(index=False, floatfmt=".3g"), "", speed])
    write_results_section(results, "registration", md)
    return md
