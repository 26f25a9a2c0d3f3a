"""Bone views from the simulated surgical scene: what the registration stage sees of a bone in a
TKA, for the benches' bone-by-bone rows.

Unlike :mod:`.views` (one mesh on its own, a synthetic collar of tissue), these are frames of the
whole knee scene (:class:`.scene.KneeScene`: the exposure through the arthrotomy, the other bone,
the menisci and fat pad, the envelope, markers, hands, retractors and saw), ray-cast from the
session's hand-held camera and measured by the simulated D435. The segmented cloud is the bone's
ground-truth mask plus ``leak_fraction`` of points from the pixels bordering it (a network's
mask errs at its border: tissue, meniscus, the other bone).
"""

from __future__ import annotations

import numpy as np

from ..lib.camera import Intrinsics, invert_T
from .bones import BoneModel
from .render import FrameRenderer, labels_from_hits
from .scene import LABELS, KneeScene
from .views import DepthView, view_sensor


def knee_scene(femur: BoneModel, tibia: BoneModel, seed: int, *, seconds: float = 10.0,
               flexion_deg: tuple[float, float] = (70.0, 100.0),
               camera_distance_mm: tuple[float, float] = (250.0, 600.0)) -> KneeScene:
    """The surgical scene of one simulated subject (exposure, camera path, occluders from ``seed``),
    with markers 0 (femur) and 1 (tibia) of DICT_4X4_50."""
    return KneeScene(femur, tibia, rng=np.random.default_rng(seed), seconds=seconds, flexion_deg=flexion_deg,
                     camera_distance_mm=camera_distance_mm, marker_ids={"femur": 0, "tibia": 1},
                     dictionary="DICT_4X4_50", marker_size_mm=20.0)


def knee_color_frames(femur: BoneModel, tibia: BoneModel, seed: int, times_s, intr: Intrinsics, *,
                      seconds: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(RGB (H,W,3) uint8, ground-truth classes (H,W) uint8)] of the color camera ``intr`` at
    ``times_s`` (s) of the subject's session: the images and labels a segmentation model learns."""
    scene = knee_scene(femur, tibia, seed, seconds=seconds)
    renderer = FrameRenderer(scene)
    lamp = scene.target() + 900.0 * scene.look.light_dir
    out = []
    for i, t in enumerate(times_s):
        rc, active = renderer.build(float(t))
        T_world_cam = scene.T_world_cam(float(t))
        hits = renderer.cast(rc, intr, T_world_cam)
        rgb, _ = renderer.shade(hits, active, float(t), lamp, np.random.default_rng([seed, i]), T_world_cam[:3, 3])
        out.append((rgb, labels_from_hits(hits.obj, active)))
    return out


def knee_depth_views(femur: BoneModel, tibia: BoneModel, bone: str, n_views: int, seed: int, *,
                     intr: Intrinsics | None = None, seconds: float = 10.0, leak_fraction: float = 0.1,
                     min_pixels: int = 150, sensor_model: str = "d435",
                     flexion_deg: tuple[float, float] = (70.0, 100.0),
                     camera_distance_mm: tuple[float, float] = (250.0, 600.0),
                     times_s=None) -> list[DepthView]:
    """Up to ``n_views`` views of ``bone`` ("femur" | "tibia") at times spread over a simulated
    session of ``seconds`` (subject exposure and camera path from ``seed``), or at ``times_s`` (s;
    then ``n_views`` is ignored: a 10 fps sequence for tracking); a time at which fewer
    than ``min_pixels`` of the bone return depth (an occluder, the camera's angle) is skipped.
    Default depth camera: 848x480, 87 deg. Points in the camera frame, mm; ``T_cam_model`` maps the
    pre-op model into it."""
    import cv2
    from scipy.spatial import cKDTree

    if bone not in LABELS:
        raise ValueError(f"bone must be femur or tibia, got {bone!r}")
    intr = intr or Intrinsics.from_hfov(848, 480, 87)
    rng = np.random.default_rng(seed)
    scene = knee_scene(femur, tibia, seed, seconds=seconds, flexion_deg=flexion_deg,
                       camera_distance_mm=camera_distance_mm)
    renderer = FrameRenderer(scene)
    sensor = view_sensor(intr, sensor_model)
    device = sensor.device(int(rng.integers(1 << 31)))
    lamp = scene.target() + 900.0 * scene.look.light_dir
    rays = intr.pixel_rays()
    out = []
    spread = np.linspace(0.0, seconds, n_views, endpoint=False) + rng.uniform(0, seconds / max(n_views, 1))
    for t in (spread if times_s is None else np.asarray(times_s, float)):
        rc, active = renderer.build(float(t))
        T_world_cam = scene.T_world_cam(float(t))
        hits = renderer.cast(rc, intr, T_world_cam)
        _, spec = renderer.shade(hits, active, float(t), lamp, rng, T_world_cam[:3, 3])
        cos_inc = np.abs(np.sum(hits.normal * hits.view, axis=-1))
        subsurface = renderer.subsurface_bias_mm(hits, active, sensor.params.tissue_depth_bias_mm,
                                                 sensor.params.cartilage_depth_bias_mm)
        z_true = np.where(np.isfinite(hits.z_mm), hits.z_mm, 0.0)
        depth = sensor.measure_depth(z_true, cos_inc, spec > 0.5, rng, device=device,
                                     subsurface_mm=subsurface).astype(np.float64)
        mask = labels_from_hits(hits.obj, active) == LABELS[bone]
        seg = mask & (depth > 0)
        if seg.sum() < min_pixels:
            continue
        pts_img = rays * depth[..., None]
        bone_pts = pts_img[seg]
        n_leak = int(round(leak_fraction / max(1e-9, 1 - leak_fraction) * len(bone_pts)))
        ring = cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool) & ~mask & (depth > 0)
        points = bone_pts
        if n_leak and ring.any():
            ry, rx = np.nonzero(ring)
            dist, _ = cKDTree(np.stack(np.nonzero(seg), 1)).query(np.stack([ry, rx], 1))
            order = np.argsort(dist)[: min(len(ry), n_leak)]
            points = np.concatenate([bone_pts, pts_img[ry[order], rx[order]]])
        T_cam_model = invert_T(T_world_cam) @ scene.T_world_bone_model(bone, float(t))
        out.append(DepthView(points, depth.astype(np.float32), intr, T_cam_model, leak_fraction, np.inf))
    return out
