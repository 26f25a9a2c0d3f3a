"""Simulator-side evaluation of a simulated session: its true poses, and the sensor-only floor of
registration accuracy (:mod:`.floor`) over a few frames per bone.

Both read the session's ground truth folder (``sim/<session>/ground_truth/`` of the data layout:
``frames.parquet`` with ``T_cam_<bone>`` per color frame, ``masks/``, ``camera.json``). Errors are
measured as everywhere (:func:`..lib.registration.evaluation.pose_error`: rotation in deg,
translation in mm at the bone's knee centre).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def true_poses(gt_dir: Path, frames) -> dict[tuple[int, str], np.ndarray] | None:
    """{(frame_index, bone): true T_cam_model} of the ``frames`` table's frames (their
    ``color_frame_number``), or None when the session has no ground truth."""
    import pandas as pd

    path = Path(gt_dir) / "frames.parquet"
    if not path.exists():
        return None
    gt = pd.read_parquet(path).set_index("frame_number")
    out = {}
    for r in frames.itertuples(index=False):
        if int(r.color_frame_number) in gt.index:
            for bone in ("femur", "tibia"):
                out[(int(r.frame_index), bone)] = np.asarray(gt.loc[int(r.color_frame_number), f"T_cam_{bone}"]).reshape(4, 4)
    return out


def sensor_floor(gt_dir: Path, frames, meshes: dict, reference_points: dict, prm, normal_radius_mm: float,
                 per_bone: int = 6, seed: int = 0) -> dict:
    """{bone: {floor_frames, floor_rot_err_deg_median, floor_trans_err_mm_median}}: noise-only clouds
    of the true visible surface (:func:`.floor.sensor_floor_cloud`) of ``per_bone`` spread frames,
    registered with ``prm`` (:class:`..lib.registration.RegistrationParams`); {} without ground
    truth. ``meshes``: {bone: trimesh, mm}; ``reference_points``: {bone: knee centre, model frame}."""
    import cv2

    from ..params import SensorParams
    from ..lib.pointcloud import clean_cloud
    from ..lib.registration import register
    from ..lib.registration.evaluation import pose_error
    from .floor import sensor_floor_cloud
    from .sensor import D435

    gt_dir = Path(gt_dir)
    if not (gt_dir / "camera.json").exists():
        return {}
    cam = json.loads((gt_dir / "camera.json").read_text())
    sensor = D435.from_params(SensorParams(**cam["sensor_params"]))
    truth = true_poses(gt_dir, frames) or {}
    rng = np.random.default_rng(seed)
    out = {}
    for bone, label in (("femur", 1), ("tibia", 2)):
        mesh = meshes[bone]
        if bone not in reference_points:
            continue
        errs = []
        picks = frames.iloc[np.unique(np.linspace(0, len(frames) - 1, per_bone).round().astype(int))]
        for r in picks.itertuples(index=False):
            mask = cv2.imread(str(gt_dir / "masks" / f"{int(r.color_frame_number):06d}.png"), cv2.IMREAD_UNCHANGED)
            key = (int(r.frame_index), bone)
            if mask is None or key not in truth:
                continue
            pts = sensor_floor_cloud(mesh.vertices, mesh.faces, truth[key], sensor, mask, label, rng,
                                     device=sensor.device(cam.get("device_seed")))
            if len(pts) < 200:
                continue
            p, n = clean_cloud(pts, normal_radius_mm=normal_radius_mm)
            reg = register(p, mesh, scene_normals=n, params=prm)
            errs.append(pose_error(reg.T_scene_model, truth[key], reference_points[bone]))
        if errs:
            e = np.array(errs)
            out[bone] = {"floor_frames": len(e), "floor_rot_err_deg_median": float(np.median(e[:, 0])),
                         "floor_trans_err_mm_median": float(np.median(e[:, 1]))}
    return out
