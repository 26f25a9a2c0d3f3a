"""Simulate one session: render the scene with the D435 model, write the recording and the
ground truth (``sim/<session>/ground_truth/``), the pre-op models, the manifest and manual labels.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..params import SimulateParams
from ..lib.atomic import atomic_path, write_parquet_atomic, write_text_atomic
from ..lib.camera import Intrinsics, invert_T
from ..lib.layout import DataLayout
from ..lib.manifest import MarkerSpec, PreopModel, PreopModels, SessionManifest, write_manifest
from .bones import BoneModel
from .realsense_writer import DeviceInfo, RealSenseBagWriter, convert_bag_to_db3
from .render import FrameRenderer, labels_from_hits
from .scene import KneeScene
from .sensor import D435

DEPTH_TIME_OFFSET_NS = 1_000_000   # depth stamped 1 ms after color (separate sensors)


@dataclass
class SubjectSpec:
    subject: str
    side: str
    sex: str
    role: str
    femur: BoneModel
    tibia: BoneModel
    marker_ids: dict[str, int]
    seed: int


@dataclass
class SessionResult:
    session: str
    recording: Path
    frames: int
    seconds_wall: float
    bytes: int


def write_preop(layout: DataLayout, spec: SubjectSpec) -> dict[str, Path]:
    """The pre-op models as a surgeon's CT would give them: meshes in their model frame (mm) and
    one landmark file for both bones."""
    out = {}
    d = layout.preop_dir / spec.subject
    for bone, model in (("femur", spec.femur), ("tibia", spec.tibia)):
        with atomic_path(d / f"{bone}.ply") as tmp:
            model.trimesh().export(tmp)
        out[bone] = d / f"{bone}.ply"
    lm = {"format": "kneenav-landmarks/1", "units": "mm", "subject": spec.subject,
          "femur": spec.femur.landmarks_json(), "tibia": spec.tibia.landmarks_json()}
    out["landmarks"] = write_text_atomic(d / "landmarks.json", json.dumps(lm, indent=1))
    return out


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    with atomic_path(path) as tmp:
        if img.ndim == 3:
            img = img[..., ::-1]
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"cannot write {path}")


def simulate_session(layout: DataLayout, session: str, spec: SubjectSpec, params: SimulateParams,
                     progress=None) -> SessionResult:
    """Render and write one session; returns where the recording is and how long it took."""
    t_start = time.perf_counter()
    sensor = D435.from_params(params.sensor)
    sp = params.sensor
    device_seed = sp.device_seed if sp.device_seed is not None else spec.seed
    camera = sensor.device(device_seed)          # the camera's true calibration and its own errors
    rng = np.random.default_rng(spec.seed)
    scene = KneeScene(spec.femur, spec.tibia, rng=rng, seconds=params.seconds,
                      flexion_deg=tuple(params.scene.flexion_deg),
                      camera_distance_mm=tuple(params.scene.camera_distance_mm),
                      marker_ids=spec.marker_ids, dictionary=params.scene.aruco_dictionary,
                      marker_size_mm=params.scene.marker_size_mm, occluders=params.scene.occluders,
                      markers=params.scene.markers, kind=params.scene.kind,
                      wall_distance_mm=params.scene.wall_distance_mm, stations=params.scene.camera_stations)
    # depth is exposed this long after the color frame's mid-exposure (and stamped so)
    depth_offset_ns = int(round(sp.color_depth_offset_ms * 1e6)) if sensor.realistic else DEPTH_TIME_OFFSET_NS
    readout_s = sp.color_readout_ms / 1000.0 if sensor.realistic else 0.0
    renderer = FrameRenderer(scene)
    gt_dir = layout.sim_ground_truth_dir(session)
    masks_dir = gt_dir / "masks"
    manual_dir = layout.manual_labels_dir(session)
    n_frames = int(round(params.seconds * sensor.fps))
    bag_path = layout.raw_dir / f"{session}.bag"
    tmp_bag = bag_path.with_name(f".{session}.sim.bag") if params.format == "db3" else bag_path
    lamp = scene.target() + 900.0 * scene.look.light_dir
    frame_rows, lm_rows, marker_rows = [], [], []
    device = DeviceInfo(name="Intel RealSense D435I", serial=f"{abs(spec.seed) % 10**12:012d}")
    # Annotators label the exported 10 fps frames: every manual_label_every-th of them, named by
    # the recording's frame number (the identity of a frame whatever fps the ingest uses).
    from ..lib.frames import kept_source_frame

    n_kept = int(np.ceil(n_frames * 10.0 / sensor.fps))
    manual_frames = {kept_source_frame(k, sensor.fps, 10.0) for k in range(0, n_kept, params.scene.manual_label_every)}
    sheet_at = set(np.linspace(0, n_frames - 1, min(6, n_frames)).round().astype(int).tolist())
    sheet = []
    with RealSenseBagWriter(tmp_bag, depth=sensor.depth, color=sensor.color, fps=sensor.fps,
                            T_color_depth=sensor.T_color_depth, sdk_trailer=params.sdk_trailer,
                            device=device, baseline_mm=sp.baseline_mm) as writer:
        for i in range(n_frames):
            t = i / sensor.fps
            t_ns = int(round(t * 1e9))
            frame_rng = np.random.default_rng([spec.seed, i])
            rc, active = renderer.build(t)
            T_world_cam = scene.T_world_cam(t)            # the color camera at mid-exposure: the truth
            hits = renderer.cast(rc, camera.color_true, _rolling_shutter_poses(scene, t, readout_s,
                                                                               camera.color_true.height))
            rgb, _ = renderer.shade(hits, active, t, lamp, frame_rng, T_world_cam[:3, 3])
            t_depth = t + depth_offset_ns / 1e9 if sensor.realistic else t
            T_world_depth = scene.T_world_cam(t_depth) @ camera.T_color_depth_true
            if sensor.realistic and t_depth != t:
                rc, active_d = renderer.build(t_depth)
            else:
                active_d = active
            dh = renderer.cast(rc, sensor.depth, T_world_depth)
            _, spec_d = renderer.shade(dh, active_d, t_depth, lamp, frame_rng, T_world_depth[:3, 3])
            cos_inc = np.abs(np.sum(dh.normal * dh.view, axis=-1))
            subsurface = (renderer.subsurface_bias_mm(dh, active_d, sp.tissue_depth_bias_mm, sp.cartilage_depth_bias_mm)
                          if sensor.realistic else None)
            depth_raw = sensor.measure_depth(dh.z_mm, cos_inc, spec_d > 0.5, frame_rng, device=camera,
                                             subsurface_mm=subsurface)
            writer.write_color(i, t_ns, rgb)
            writer.write_depth(i, t_ns + depth_offset_ns, depth_raw)

            mask = labels_from_hits(hits.obj, active)
            if i in sheet_at:
                sheet.append((i, rgb, depth_raw, mask))
            _write_png(masks_dir / f"{i:06d}.png", mask)
            if i in manual_frames:
                _write_png(manual_dir / f"{i:06d}.png", _annotator_noise(mask, frame_rng))
            T_cam_world = invert_T(T_world_cam)
            row = {"frame_number": i, "t_ns": t_ns, "flexion_deg": scene.flexion_deg(t),
                   "camera_distance_mm": float(np.linalg.norm(T_world_cam[:3, 3] - scene.target())),
                   "femur_px": int((mask == 1).sum()), "tibia_px": int((mask == 2).sum())}
            for bone in ("femur", "tibia"):
                row[f"T_cam_{bone}"] = (T_cam_world @ scene.T_world_bone_model(bone, t)).ravel().tolist()
            frame_rows.append(row)
            for obj, T in active:
                if obj.marker_id is not None:
                    marker_rows.append({"frame_number": i, "marker_id": obj.marker_id, "bone": obj.parent,
                                        "T_cam_marker": (T_cam_world @ T).ravel().tolist(),
                                        "size_mm": params.scene.marker_size_mm})
            lm_rows += _landmark_rows(i, scene, t, T_cam_world, camera.color_true, hits, active)
            if progress:
                progress(1)
    if params.format == "db3":
        rec_path = convert_bag_to_db3(tmp_bag, layout.raw_dir / f"{session}.db3")
        tmp_bag.unlink()
    else:
        rec_path = bag_path

    import pandas as pd

    write_parquet_atomic(pd.DataFrame(frame_rows), gt_dir / "frames.parquet")
    write_parquet_atomic(pd.DataFrame(marker_rows, columns=["frame_number", "marker_id", "bone", "T_cam_marker",
                                                            "size_mm"]), gt_dir / "markers.parquet")
    write_parquet_atomic(pd.DataFrame(lm_rows), gt_dir / "landmarks.parquet")
    cam = {"color": sensor.color.to_dict(), "depth": sensor.depth.to_dict(), "fps": sensor.fps,
           "T_color_depth": sensor.T_color_depth.tolist(), "depth_scale_m": 0.001,
           "depth_time_offset_ns": depth_offset_ns, "seed": spec.seed, "device_seed": device_seed,
           "true_calibration": {"color": camera.color_true.to_dict(),
                                "T_color_depth": camera.T_color_depth_true.tolist(),
                                "depth_scale_factor": camera.depth_scale_factor,
                                "flatness_pp_fraction": camera.flatness_pp_fraction,
                                "color_readout_ms": readout_s * 1000.0},
           "sensor_params": params.sensor.model_dump(), "scene_params": params.scene.model_dump(),
           "femur_source": spec.femur.source, "tibia_source": spec.tibia.source}
    write_text_atomic(gt_dir / "camera.json", json.dumps(cam, indent=1))
    write_contact_sheet(gt_dir.parent / "contact_sheet.png", sheet, session)
    return SessionResult(session, rec_path, n_frames, time.perf_counter() - t_start, rec_path.stat().st_size)


def _rolling_shutter_poses(scene: KneeScene, t: float, readout_s: float, rows: int) -> np.ndarray:
    """The color camera's pose per image row (rows, 4, 4): row v exposed at
    t + (v / (rows - 1) - 0.5) x readout (the camera moves; the scene is taken as still within a
    frame); one pose when there is no readout time."""
    if readout_s <= 0:
        return scene.T_world_cam(t)
    # the pose changes smoothly: 16 bands interpolate it closely and cost 16 look-ups, not ``rows``
    band_t = t + (np.linspace(0.0, 1.0, 16) - 0.5) * readout_s
    poses = np.stack([scene.T_world_cam(tb) for tb in band_t])
    row_band = np.minimum((np.arange(rows) / max(rows - 1, 1) * 15.0).round().astype(int), 15)
    return poses[row_band]


def _annotator_noise(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A hand label: the true mask with the boundary moved by about a pixel, as annotators do."""
    import cv2

    k = np.ones((3, 3), np.uint8)
    out = mask.copy()
    for label in (1, 2):
        m = (mask == label).astype(np.uint8)
        m = cv2.dilate(m, k) if rng.random() < 0.5 else cv2.erode(m, k)
        out[(out == label) & (m == 0)] = 0
        out[(m == 1) & (out == 0)] = label
    return out


def _landmark_rows(i, scene: KneeScene, t, T_cam_world, color: Intrinsics, hits, active) -> list[dict]:
    """Ground-truth landmark rows of frame ``i``, projected with the color camera's true intrinsics."""
    rows = []
    labels = np.array([o.label for o, _ in active] + [0])
    H, W = hits.obj.shape
    for (bone, name), pts_w in scene.landmarks_world(t).items():
        pts_c = pts_w @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        uv = color.project(pts_c)
        for k, (p, q) in enumerate(zip(pts_c, uv)):
            u, v = int(round(q[0])), int(round(q[1]))
            visible = False
            if p[2] > 0 and 0 <= u < W and 0 <= v < H:
                obj = hits.obj[v, u]
                same_bone = labels[obj] == (1 if bone == "femur" else 2)
                visible = bool(same_bone and abs(hits.z_mm[v, u] - p[2]) < 3.0)
            rows.append({"frame_number": i, "bone": bone, "landmark": name, "point": k,
                         "x_mm": p[0], "y_mm": p[1], "z_mm": p[2], "u_px": q[0], "v_px": q[1],
                         "visible": visible})
    return rows


def build_manifest(layout: DataLayout, session: str, spec: SubjectSpec, rec_path: Path,
                   preop: dict[str, Path], params: SimulateParams) -> Path:
    rel = lambda p: str(Path(p).relative_to(layout.root))  # noqa: E731
    m = SessionManifest(
        session=session, subject=spec.subject, knee_side=spec.side, sex=spec.sex,
        sensor="D435", role=spec.role, recording=rel(rec_path),
        preop=PreopModels(femur=PreopModel(path=rel(preop["femur"]), units="mm"),
                          tibia=PreopModel(path=rel(preop["tibia"]), units="mm")),
        landmarks=rel(preop["landmarks"]),
        markers=MarkerSpec(dictionary=params.scene.aruco_dictionary, size_mm=params.scene.marker_size_mm,
                           femur=[spec.marker_ids["femur"]], tibia=[spec.marker_ids["tibia"]]),
        simulated=True)
    return write_manifest(layout.manifest_path(session), m)


def write_contact_sheet(path: Path, frames: list, title: str) -> Path:
    """Rows of (color | depth, colour-mapped, 0 black | ground-truth mask over color)."""
    import cv2

    rows = []
    for i, rgb, depth_raw, mask in frames:
        h, w = rgb.shape[:2]
        d = depth_raw.astype(np.float32)
        valid = d > 0
        lo, hi = (np.percentile(d[valid], [2, 98]) if valid.any() else (0.0, 1.0))
        d8 = np.clip((d - lo) / max(hi - lo, 1.0) * 255, 0, 255).astype(np.uint8)
        dc = cv2.applyColorMap(255 - d8, cv2.COLORMAP_TURBO)[..., ::-1].copy()
        dc[~valid] = 0
        dc = cv2.resize(dc, (w, h), interpolation=cv2.INTER_NEAREST)
        ov = rgb.astype(np.float32)
        for label, colour in ((1, (40, 220, 60)), (2, (60, 90, 255))):
            ov[mask == label] = 0.45 * ov[mask == label] + 0.55 * np.array(colour)
        row = np.hstack([rgb, dc, ov.astype(np.uint8)])
        cv2.putText(row, f"{title} frame {i}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        rows.append(row)
    sheet = np.vstack(rows)
    scale = min(1.0, 1800.0 / sheet.shape[1])
    if scale < 1.0:
        sheet = cv2.resize(sheet, (int(sheet.shape[1] * scale), int(sheet.shape[0] * scale)),
                           interpolation=cv2.INTER_AREA)
    _write_png(path, sheet)
    return path
