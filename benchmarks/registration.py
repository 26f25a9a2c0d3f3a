"""`kneenav bench registration`: ours against Open3D FPFH+RANSAC and FGR on the same clouds.

Clouds: partial views of the procedural femur and tibia and of the real meshes in
../shared/data/bones (when present), at the thesis's conditions: cameras 300-500 mm away, D435
depth noise (sigma = z^2 * 0.08 / (fx_px * 50 mm), fx of an 848 px wide 87 deg depth camera), 10-30 %
segmentation-leak outliers. Each baseline gets the same robust refinement (Tukey point-to-plane
ICP) as ours. Success is the thesis criterion (>= 80 % of points within 2 mm after refinement);
errors are true errors against the known pose.
"""

from __future__ import annotations

import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
SHARED_BONES = REPO.parent / "shared" / "data" / "bones"


def _clouds(n_per_bone: int, seed: int):
    import trimesh

    from kneenav_pipeline.sim.bones import procedural_femur, procedural_tibia
    from kneenav_pipeline.sim.views import render_view

    rng = np.random.default_rng(seed)
    fx = (848 / 2) / np.tan(np.radians(87) / 2)
    bones = [("procedural femur", procedural_femur(np.random.default_rng(seed))),
             ("procedural tibia", procedural_tibia(np.random.default_rng(seed + 1)))]
    meshes = [(name, trimesh.Trimesh(b.vertices, b.faces)) for name, b in bones]
    if SHARED_BONES.is_dir():
        from kneenav_pipeline.lib.mesh import load_mesh_mm

        knee_bones = [p for p in sorted(SHARED_BONES.glob("*/*")) if p.suffix.lower() in (".stl", ".ply", ".obj")
                      and any(b in p.stem.lower() for b in ("femur", "tibia"))]
        for p in knee_bones[:3]:
            try:
                meshes.append((f"real {p.stem}", load_mesh_mm(p)))
            except Exception:  # noqa: BLE001  (a mesh that is not a bone is simply not used)
                continue
    out = []
    for name, mesh in meshes:
        V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        # look at the knee end: the 80 mm of the bone nearest its top or bottom, by z extent
        zc = V[:, 2]
        end = V[zc < zc.min() + 80] if "tibia" not in name else V[zc > zc.max() - 80]
        for _ in range(n_per_bone):
            z = rng.uniform(300, 500)
            sigma = z ** 2 * 0.08 / (fx * 50.0)
            view = render_view(V, F, rng, distance_mm=z, noise_sigma_mm=sigma,
                               outlier_fraction=rng.uniform(0.1, 0.3), target_mm=end.mean(axis=0))
            out.append((name, mesh, view))
    return out


def _refine(points, mesh, T0, prm):
    from kneenav_pipeline.lib.registration import _icp, _inlier_stats, _prepare_scene, prepare_model

    model = prepare_model(mesh, prm)
    scene, _ = _prepare_scene(points, None, prm.voxel_mm)
    T = _icp(scene, model, T0, prm)
    ratio, _ = _inlier_stats(T, points, model.dense_tree, prm.inlier_threshold_mm)
    return T, ratio


def _fpfh(points, mesh, prm, method: str, seed: int):
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    v = 2.0

    def feat(pc):
        pc = pc.voxel_down_sample(v)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * v, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc, reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=10 * v, max_nn=100))

    from kneenav_pipeline.lib.registration import prepare_model

    # the same dense model samples (1 mm) that ours scores against
    model_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(prepare_model(mesh, prm).dense_tree.data)))
    src, fs = feat(model_pc)
    tgt, ft = feat(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    if method == "ransac":
        res = reg.registration_ransac_based_on_feature_matching(
            src, tgt, fs, ft, True, 1.5 * v, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
    else:
        res = reg.registration_fgr_based_on_feature_matching(
            src, tgt, fs, ft, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * v))
    return np.asarray(res.transformation)


def run(seconds: float | None = None, repeats: int = 5, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    """``repeats`` views per bone model; writes the registration section of RESULTS.md."""
    import pandas as pd

    from kneenav_pipeline.lib.camera import rotation_error_deg
    from kneenav_pipeline.lib.registration import RegistrationParams, register

    prm = RegistrationParams()
    clouds = _clouds(repeats, seed=0)
    rows = []
    for k, (name, mesh, view) in enumerate(clouds):
        progress(f"cloud {k + 1}/{len(clouds)} ({name}, {len(view.points_mm)} points)")
        G = view.T_cam_model
        for method in ("ours (2 point+normal sets)", "Open3D FPFH + RANSAC", "Open3D FGR"):
            t = time.perf_counter()
            if method.startswith("ours"):
                r = register(view.points_mm, mesh, params=prm)
                T, ratio = r.T_scene_model, r.inlier_ratio
            else:
                T0 = _fpfh(view.points_mm, mesh, prm, "ransac" if "RANSAC" in method else "fgr", seed=k)
                T, ratio = _refine(view.points_mm, mesh, T0, prm)
            secs = time.perf_counter() - t
            rows.append({"method": method, "bone": name, "success": ratio >= prm.min_inlier_ratio,
                         "rot": rotation_error_deg(T, G), "trans": float(np.linalg.norm(T[:3, 3] - G[:3, 3])),
                         "seconds": secs, "outliers": view.outlier_fraction})
    df = pd.DataFrame(rows)

    def summary(g):
        ok = g[g["success"]]
        q = lambda s, p: float(np.percentile(s, p)) if len(s) else float("nan")  # noqa: E731
        return pd.Series({"clouds": len(g), "success rate": g["success"].mean(),
                          "rot median (deg)": q(ok["rot"], 50), "rot p90": q(ok["rot"], 90),
                          "trans median (mm)": q(ok["trans"], 50), "trans p90": q(ok["trans"], 90),
                          "all clouds: rot median": q(g["rot"], 50),
                          "s/cloud median (IQR)": f"{q(g['seconds'], 50):.2f} ({q(g['seconds'], 25):.2f}-"
                                                  f"{q(g['seconds'], 75):.2f})"})

    overall = df.groupby("method").apply(summary, include_groups=False).reset_index()
    per_bone = df.groupby(["bone", "method"]).apply(summary, include_groups=False).reset_index()
    md = "\n".join([
        "## Registration (`kneenav bench registration`)", "",
        f"Command: `kneenav bench registration --repeats {repeats}`; date {date.today()}; machine: "
        f"{platform.machine()} with {os.cpu_count()} cores.",
        f"Input: {len(clouds)} partial views ({repeats} per bone model: "
        f"{', '.join(sorted(set(df['bone'])))}), camera 300-500 mm from the knee end, D435 depth noise, "
        "10-30 % leak outliers. Every method gets the same Tukey point-to-plane ICP; success = >= 80 % of "
        "points within 2 mm (counted over all points, outliers included, so a cloud with 30 % leaks cannot "
        "pass even when the pose is right: see 'all clouds: rot median'); errors are true errors (median "
        "and 90th percentile over successful clouds).",
        "", "### All clouds", "", overall.to_markdown(index=False, floatfmt=".3g"),
        "", "### Per bone model", "", per_bone.to_markdown(index=False, floatfmt=".3g"), ""])
    write_results_section(results, "registration", md)
    return md
