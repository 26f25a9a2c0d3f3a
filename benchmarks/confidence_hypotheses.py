"""Pose hypotheses and their evidence for `kneenav bench confidence` (see :mod:`benchmarks.confidence`).

Simulated depth frames around posed bones (procedural femora and tibiae, and the real VSD meshes in
../shared/data/bones when present; ``kneenav_pipeline.sim.views.render_depth_view``) measured by
the simulated D435, segmented clouds with 0-40 % leaks; per view the output of ``register``, ICP
from the truth perturbed by 5-30 deg, and ICP from the truth flipped 180 deg, each refined with the
depth image as ``register`` does. Errors: ``lib.registration.evaluation.pose_error`` (translation at
the bone's knee centre). Also the tibia as a TKA exposes it (``sim.knee_views``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.registration.evaluation import REFERENCE_LANDMARK, pose_error

REPO = Path(__file__).resolve().parents[1]
SHARED_BONES = REPO.parent / "shared" / "data" / "bones"
LEAKS = (0.0, 0.1, 0.2, 0.3, 0.4)
PATCHES = (np.inf, 30.0, 20.0)
K_SIGMAS = (1.0, 2.0, 3.0)        # free-space tolerance: tol_mm + k x the stereo noise (calibrated)
DEPTH_SIZES = ((848, 480), (424, 240))   # the thesis's (and the full preset's) depth, and the demo's


def bench_meshes(seed: int) -> list[tuple[str, object, np.ndarray]]:
    """(name, trimesh in mm, knee centre in the model frame) of the bench's bones: two procedural
    femora and tibiae, and the VSD left femur and tibia of two subjects when ../shared/data has them."""
    import trimesh

    from kneenav_pipeline.sim.bones import load_real_bone, procedural_femur, procedural_tibia

    bones = []
    for k in range(2):
        bones.append(("procedural femur", procedural_femur(np.random.default_rng(seed + k))))
        bones.append(("procedural tibia", procedural_tibia(np.random.default_rng(seed + 10 + k))))
    if SHARED_BONES.is_dir():
        for sub in ("vsd_z013", "vsd_z027"):
            for bone in ("Femur_L", "Tibia_L"):
                p = SHARED_BONES / sub / f"{bone}.ply"
                if p.exists():
                    bones.append((f"real {sub} {bone}", load_real_bone(p, bone.split("_")[0].lower(), "left")))
    return [(name, trimesh.Trimesh(b.vertices, b.faces), np.asarray(b.landmarks[REFERENCE_LANDMARK])) for name, b in bones]


def _knee_end(V: np.ndarray, name: str) -> np.ndarray:
    z = V[:, 2]
    return (V[z < z.min() + 80] if "tibia" not in name.lower() else V[z > z.max() - 80]).mean(axis=0)


def perturbed(T_cam_model: np.ndarray, R: np.ndarray, centre_cam: np.ndarray, t=np.zeros(3)) -> np.ndarray:
    """T_cam_model rotated by R about a camera-frame point, then shifted by t."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = centre_cam - R @ centre_cam + t
    return M @ T_cam_model


def view_hypotheses(v, mesh, model, prm, rng, knee_centre: np.ndarray) -> list[dict]:
    """Evidence rows of one depth view (``sim.views.DepthView``): the pose ``register`` gives, ICP
    from the truth perturbed by 5-30 deg (three times) and turned 180 deg about the viewing ray,
    each refined with depth as ``register`` does; evidence at every k of ``K_SIGMAS``. ``model``:
    the mesh prepared (``prepare_model``); errors by ``pose_error`` at ``knee_centre`` (model frame)."""
    from dataclasses import replace

    from kneenav_pipeline.lib.camera import rotation_about
    from kneenav_pipeline.lib.registration import register
    from kneenav_pipeline.lib.registration.confidence import ConfidenceParams, depth_noise_params, pose_evidence
    from kneenav_pipeline.lib.registration.refine import icp, refine_with_depth
    from kneenav_pipeline.lib.registration.rivals import strongest_rival
    from kneenav_pipeline.lib.registration.scene import prepare_scene

    centre = v.points_mm.mean(axis=0)
    conf = ConfidenceParams(**depth_noise_params(v.intr.fx))
    scene_pts, _ = prepare_scene(v.points_mm, None, prm.voxel_mm)
    cands = [("register", register(v.points_mm, mesh, params=prm, depth_mm=v.depth_mm,
                                   intrinsics=v.intr, confidence=conf).T_scene_model)]
    for _k in range(3):
        R = rotation_about(rng.normal(size=3), rng.uniform(5, 30))
        T0 = perturbed(v.T_cam_model, R, centre, rng.normal(0, 6, 3))
        cands.append(("perturbed+ICP", icp(scene_pts, model, T0, prm)))
    cands.append(("flipped+ICP", icp(scene_pts, model, perturbed(v.T_cam_model, rotation_about(centre, 180), centre), prm)))
    # every hypothesis gets the depth refinement that register() applies
    cands = [(src, T if src == "register" else refine_with_depth(T, v.points_mm, model, v.depth_mm, v.intr, prm))
             for src, T in cands]
    rows = []
    for source, T in cands:
        by_k = {k: pose_evidence(T, v.points_mm, model, depth_mm=v.depth_mm, intr=v.intr,
                                 params=replace(conf, k_sigma=k)) for k in K_SIGMAS}
        ev = by_k[conf.k_sigma]
        # the margin to the strongest distinct rival, for the poses the free-space test accepts
        rival = (strongest_rival(T, ev, v.points_mm, scene_pts, model, prm, conf,
                                 depth_mm=v.depth_mm, intr=v.intr) if ev.accepted else None)
        rot, trans = pose_error(T, v.T_cam_model, knee_centre)
        rows.append({"depth": f"{v.intr.width}x{v.intr.height}", "source": source, "rot_err_deg": rot,
                     "trans_err_mm": trans, "correct": rot <= 3.0 and trans <= 3.0, "support": ev.support,
                     "violation_ratio": ev.violation_ratio, "consistent_ratio": ev.consistent_ratio,
                     **{f"violation_ratio_k{k:g}": e.violation_ratio for k, e in by_k.items()},
                     **{f"consistent_ratio_k{k:g}": e.consistent_ratio for k, e in by_k.items()},
                     "residual_mm": ev.residual_mm,
                     "predicted_rot_sd_deg": ev.predicted_rot_sd_deg,
                     "predicted_trans_sd_mm": ev.predicted_trans_sd_mm,
                     "tested_pixels": ev.tested_pixels, "T": T.ravel().tolist(),
                     "rival_ratio": (rival.ratio if rival else 0.0) if ev.accepted else np.nan,
                     "centre": centre.tolist()})
    return rows


def hypotheses(views_per_cell: int, seed: int, progress=print) -> list[dict]:
    """Evidence rows for every hypothesis of every simulated view."""
    from kneenav_pipeline.lib.camera import Intrinsics
    from kneenav_pipeline.lib.registration import RegistrationParams, prepare_model
    from kneenav_pipeline.sim.views import render_depth_view

    rng = np.random.default_rng(seed)
    prm = RegistrationParams()
    rows = []
    for m_i, (name, mesh, knee_centre) in enumerate(bench_meshes(seed)):
        V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        model = prepare_model(mesh, prm)
        view_id = 0
        for leak in LEAKS:
            for patch in PATCHES:
                for _ in range(views_per_cell):
                    w, h = DEPTH_SIZES[(view_id // 2) % 2]        # both halves see both resolutions
                    v = render_depth_view(V, F, rng, distance_mm=rng.uniform(300, 500), leak_fraction=leak,
                                          patch_radius_mm=patch, target_mm=_knee_end(V, name),
                                          intr=Intrinsics.from_hfov(w, h, 87))
                    if len(v.points_mm) < prm.min_points:
                        continue
                    for row in view_hypotheses(v, mesh, model, prm, rng, knee_centre):
                        rows.append({"mesh": name, "view": f"{m_i}-{view_id}", "half": view_id % 2, "leak": leak,
                                     "patch_mm": patch, **row})
                    view_id += 1
        progress(f"{name}: {view_id} views, {len(rows)} hypotheses so far")
    return rows


def tibia_exposure_hypotheses(n_subjects: int, views_per_subject: int, seed: int = 11, progress=print) -> list[dict]:
    """Evidence rows for tibiae as a TKA exposes them (``sim.knee_views``: frames of the whole
    surgical scene, the tibia's true mask with 10-20 % border leaks, 848x480 depth): held out from
    the calibration, the thesis's failure mode (small local clouds that ICP fits wrongly)."""
    import trimesh

    from kneenav_pipeline.lib.registration import RegistrationParams, prepare_model
    from kneenav_pipeline.sim.bones import procedural_knee
    from kneenav_pipeline.sim.knee_views import knee_depth_views

    rng = np.random.default_rng(seed)
    prm = RegistrationParams()
    rows = []
    for k in range(n_subjects):
        femur, tibia = procedural_knee(seed + k, "left" if k % 2 else "right", "F" if k % 3 == 1 else "M")
        mesh = trimesh.Trimesh(tibia.vertices, tibia.faces)
        model = prepare_model(mesh, prm)
        leak = float(rng.choice([0.1, 0.2]))
        for i, v in enumerate(knee_depth_views(femur, tibia, "tibia", views_per_subject, seed + k, leak_fraction=leak)):
            if len(v.points_mm) < prm.min_points:
                continue
            for row in view_hypotheses(v, mesh, model, prm, rng, tibia.landmarks[REFERENCE_LANDMARK]):
                rows.append({"mesh": "procedural tibia (knee scene)", "view": f"tibia{k}-{i}", "leak": leak,
                             "points": len(v.points_mm), **row})
        progress(f"tibia exposures: subject {k + 1}/{n_subjects}, {len(rows)} hypotheses so far")
    return rows
