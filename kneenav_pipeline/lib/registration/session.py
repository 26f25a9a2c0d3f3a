"""Register every cloud of a session, in frame order, with tracking; overlays of the result.

Tracking: when the previous frame's registration of that bone succeeded, ``register`` starts from
its pose and falls back to the global search when the refinement fails the success test.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..camera import Intrinsics, transform_points
from .confidence import ConfidenceParams, depth_noise_params
from .evaluation import pose_error, reference_points
from .params import Registration, RegistrationParams
from .pipeline import register


def params_from_stage(p, recording=None) -> tuple[RegistrationParams, ConfidenceParams]:
    """(search and refinement parameters, success-test parameters) from the ``registration``
    stage's parameters (``config.RegistrationStageParams``: assets_config/registration.yaml) and
    the ``recording`` asset table's depth camera (focal length, Stereo Baseline; without it a
    D435 at 848x480 and 50 mm), which set the depth noise the success test tolerates."""
    prm = RegistrationParams(voxel_mm=p.voxel_mm, inlier_threshold_mm=p.inlier_threshold_mm,
                             min_inlier_ratio=p.thesis_min_inlier_ratio, min_points=p.min_points, seed=p.seed)
    test = p.success_test.model_dump()
    fx, baseline = 447.0, 50.0
    if recording is not None:
        from ..recording import stream_intrinsics

        fx = stream_intrinsics(recording, "depth").fx
        b = recording["stereo_baseline_mm"].iloc[0] if "stereo_baseline_mm" in recording else None
        baseline = float(b) if b is not None and np.isfinite(b) and b > 0 else baseline
    noise = depth_noise_params(fx, baseline, test.pop("subpixel_rms"), test.pop("noise_correlation_px"))
    if p.icp_tukey_sigmas > 0:          # ICP's robust scale follows the sensor's noise
        prm = replace(prm, sensor_sigma_mm=p.icp_tukey_sigmas * noise["sensor_sigma_mm"])
    return prm, ConfidenceParams(**test, **noise, inlier_threshold_mm=p.inlier_threshold_mm)


def session_reference_points(manifest, root: Path, meshes: dict) -> dict[str, np.ndarray]:
    """{bone: (3,) knee centre, model frame, mm} from the manifest's landmark file, where the
    translation errors are measured ({} when the manifest names none)."""
    from ..landmarks.definitions import load_landmarks

    if not manifest.landmarks:
        return {}
    extent = {b: float(np.linalg.norm(m.extents)) for b, m in meshes.items()}
    return reference_points(load_landmarks(manifest.resolve(Path(root), manifest.landmarks), extent))


def read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (N,3), normals (N,3) or None) of a PLY cloud."""
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points), (np.asarray(pc.normals) if pc.has_normals() else None)


class FrameDepths:
    """Each frame's depth image, computed once for all the bones registered in it and dropped
    when the last of them has read it: the bones' chains run on their own threads, each in frame
    order, so at most a few frames are held. ``needed``: {frame_index: how many reads}."""

    def __init__(self, depth_of, needed: dict[int, int]):
        self._depth_of, self._left = depth_of, dict(needed)
        self._lock = threading.Lock()
        self._slots: dict[int, dict] = {}

    @property
    def held(self) -> list[int]:
        """The frames whose depth is held now (computed, or being computed, and not read by all)."""
        with self._lock:
            return sorted(self._slots)

    def get(self, k: int):
        """Frame ``k``'s ``depth_of(k)``: computed by the first reader, the others wait for it;
        its error is raised to every reader."""
        with self._lock:
            slot = self._slots.get(k)
            first = slot is None
            if first:
                slot = self._slots[k] = {"ready": threading.Event(), "value": None, "error": None}
        if first:
            try:
                slot["value"] = self._depth_of(k)
            except BaseException as e:      # the other bone's read raises it too
                slot["error"] = e
            slot["ready"].set()
        slot["ready"].wait()
        with self._lock:
            self._left[k] -= 1
            if self._left[k] <= 0:
                self._slots.pop(k, None)
        if slot["error"] is not None:
            raise slot["error"]
        return slot["value"]


def register_session(clouds_dir: Path, clouds, meshes: dict, params: RegistrationParams, *, tracking: bool = True,
                     truth: dict | None = None, reference_points: dict | None = None, depth_of=None,
                     intrinsics: Intrinsics | None = None, confidence=None, progress=None,
                     workers: int | None = None):
    """One row per cloud row (frame, bone): success (the confidence test), thesis_success,
    inlier_ratio, the evidence (violation_ratio, consistent_ratio, tested_pixels, rival_ratio, and the
    pose's predicted SDs predicted_rot_sd_deg / predicted_trans_sd_mm, :mod:`.uncertainty`), rmse_mm,
    T_cam_model (16 floats, row-major), seconds, points, mode (global | tracked | none), reason,
    and, when ``truth`` ({(frame_index, bone): T_cam_model}) is given, the true rotation (deg) and
    translation (mm, at the bone's knee centre in ``reference_points`` {bone: (3,) model frame};
    NaN without one) error (:func:`.evaluation.pose_error`). ``depth_of(frame_index)``: the frame's depth (mm) aligned to
    ``intrinsics`` (the color camera), the free-space evidence of the test; called once a frame,
    from any thread.

    Each bone is a chain in frame order (a frame tracks from the same bone's previous pose); the
    chains are independent and run on ``workers`` threads (default: one per bone, at most
    :func:`..frame_pool.frame_workers`), which gives the rows the serial loop gives: ICP's numpy and
    Open3D's ray casts release the GIL for much of a registration. ``seconds`` is each
    registration's own wall time, so with several threads it includes waiting for a core."""
    import pandas as pd

    from ..frame_pool import frame_workers, map_frames

    ordered = clouds.sort_values(["frame_index", "bone"], kind="stable").reset_index(drop=True)
    needed = ordered[ordered["path"].astype(bool)]["frame_index"].astype(int).value_counts().to_dict()
    depths = FrameDepths(depth_of, needed) if depth_of is not None else None
    by_bone = {b: g for b, g in ordered.groupby("bone", sort=False)}
    n_threads = max(1, min(len(by_bone), workers or frame_workers()))
    progress_lock = threading.Lock()

    def chain(bone: str) -> list[tuple[int, dict]]:
        out = []
        previous = None
        for pos, r in zip(by_bone[bone].index, by_bone[bone].itertuples(index=False)):
            row = {"frame_index": int(r.frame_index), "bone": r.bone, "success": False, "thesis_success": False,
                   "inlier_ratio": np.nan, "violation_ratio": np.nan, "consistent_ratio": np.nan, "tested_pixels": 0,
                   "rival_ratio": np.nan, "predicted_rot_sd_deg": np.nan, "predicted_trans_sd_mm": np.nan,
                   "rmse_mm": np.nan, "T_cam_model": None, "seconds": 0.0, "points": int(r.points), "mode": "none",
                   "reason": r.reason}
            if r.path:
                pts, normals = read_ply_points(Path(clouds_dir) / r.path)
                depth = depths.get(int(r.frame_index)) if depths is not None else None
                reg: Registration = register(pts, meshes[r.bone], scene_normals=normals,
                                             init=previous if tracking else None, params=params,
                                             depth_mm=depth, intrinsics=intrinsics if depth is not None else None,
                                             confidence=confidence)
                ev = reg.evidence
                row.update(success=bool(reg.success), thesis_success=bool(reg.thesis_success),
                           inlier_ratio=reg.inlier_ratio, rmse_mm=reg.rmse_mm,
                           T_cam_model=reg.T_scene_model.ravel().tolist(), seconds=reg.seconds, mode=reg.mode,
                           reason=reg.reason)
                if ev is not None:
                    row.update(violation_ratio=ev.violation_ratio, consistent_ratio=ev.consistent_ratio,
                               tested_pixels=ev.tested_pixels, rival_ratio=ev.rival_ratio,
                               predicted_rot_sd_deg=ev.predicted_rot_sd_deg,
                               predicted_trans_sd_mm=ev.predicted_trans_sd_mm)
                previous = reg.T_scene_model if reg.success else None
                key = (int(r.frame_index), r.bone)
                if truth is not None and key in truth:
                    ref = (reference_points or {}).get(r.bone)
                    rot, trans = pose_error(reg.T_scene_model, truth[key], ref if ref is not None else np.zeros(3))
                    row["true_rot_err_deg"], row["true_trans_err_mm"] = rot, trans if ref is not None else np.nan
            else:
                previous = None
            out.append((pos, row))
            if progress:
                with progress_lock:
                    progress(1)
        return out

    done = dict(p_row for rows in map_frames(chain, list(by_bone), workers=n_threads) for p_row in rows)
    return pd.DataFrame([done[pos] for pos in ordered.index])


def overlay_model(rgb: np.ndarray, mesh, T_cam_model: np.ndarray, intr: Intrinsics, colour=(0, 255, 0),
                  alpha: float = 0.45) -> np.ndarray:
    """The posed model's silhouette (its projected triangles) blended onto an (H,W,3) RGB frame,
    outlined, like the thesis's figures 3.16 / 3.17."""
    import cv2

    v = transform_points(T_cam_model, np.asarray(mesh.vertices))
    front = v[:, 2] > 1.0
    uv = np.zeros((len(v), 2))
    uv[front] = intr.project(v[front])
    faces = np.asarray(mesh.faces)
    faces = faces[front[faces].all(axis=1)]
    sil = np.zeros(rgb.shape[:2], np.uint8)
    cv2.fillPoly(sil, list(np.round(uv[faces]).astype(np.int32)), 1)
    out = rgb.copy()
    m = sil > 0
    out[m] = (out[m] * (1 - alpha) + np.array(colour) * alpha).astype(np.uint8)
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, colour, 1)
    return out
