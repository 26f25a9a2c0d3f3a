"""Landmark labels of one session (thesis 5.1.1), and the simulator's reference geometry.

Pose per frame: T_cam_model = T_cam_marker (the bone marker tracked in that frame) @ T_marker_model
(the model-to-anatomy registration: the median of the session's successful registrations in the
marker frame, :func:`..registration.evaluation.marker_model_transforms`). Frames without a tracked
marker get no label (recorded). On a simulated session the simulator's pose can stand in
(``pose``: "simulator", or "auto" for a bone with no model-to-anatomy registration, e.g. when a
tiny CI model registers nothing); the ``pose`` column says which was used. Visibility: the bone's label (``propagated_labels``) and the depth
test of :mod:`.projection`. Masks: one uint16 PNG per frame under
``out/landmark_labels/<session>/<frame_index>.png``, bit ``k`` set where landmark ``k`` (the
``bit`` column) is labelled. On simulated sessions the same projection with the simulator's pose
and true bone mask gives the reference (``truth_*`` columns) and the label's own error.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..errors import InputError
from .definitions import Landmark, surface_path
from .postprocess import LineFit, line_errors
from .projection import LandmarkView, pose_depth_offset_mm, project_landmark, rasterize

BONE_LABEL = {"femur": 1, "tibia": 2}


@dataclass
class LabelParams:
    band_width_px: int = 9
    disc_radius_px: int = 8
    depth_tol_mm: float = 5.0
    line_step_mm: float = 1.0
    pose: str = "auto"         # "marker" | "simulator" | "auto" (marker, else the simulator's pose)
    max_pose_offset_mm: float = 10.0   # a marker pose farther than this from the measured depth labels nothing
    depth_search_mm: float = 6.0       # a marker-posed landmark's depth test looks this far around its projection

    @classmethod
    def from_stage(cls, p) -> "LabelParams":
        """The labelling settings of the landmarks stage's parameters (``params.LandmarksParams``)."""
        return cls(band_width_px=p.band_width_px, disc_radius_px=p.disc_radius_px,
                   depth_tol_mm=p.depth_tolerance_mm, line_step_mm=p.line_step_mm, pose=p.pose,
                   max_pose_offset_mm=p.max_pose_offset_mm, depth_search_mm=p.depth_search_mm)


def geometry_columns(view: LandmarkView, prefix: str = "") -> dict:
    """u0, v0, u1, v1 (px), z0_mm, z1_mm and the 3D point (camera frame, mm) of a view."""
    e, z = view.endpoints_px, view.endpoints_z_mm
    row = {f"{prefix}visible": view.visible, f"{prefix}seen_samples": int(view.seen.sum()),
           f"{prefix}u0": e[0, 0], f"{prefix}v0": e[0, 1], f"{prefix}z0_mm": z[0],
           f"{prefix}u1": e[-1, 0] if view.kind == "line" else np.nan,
           f"{prefix}v1": e[-1, 1] if view.kind == "line" else np.nan,
           f"{prefix}z1_mm": z[-1] if view.kind == "line" else np.nan}
    return row


def reference_endpoints(row, prefix: str = "") -> np.ndarray:
    """(2,2) line or (1,2) point pixel geometry of a label-table row (``prefix`` "truth_" for the
    simulator's)."""
    g = lambda k: float(getattr(row, f"{prefix}{k}"))  # noqa: E731
    if row.kind == "line":
        return np.array([[g("u0"), g("v0")], [g("u1"), g("v1")]])
    return np.array([[g("u0"), g("v0")]])


def geometry_error_px(kind: str, reference: np.ndarray, predicted: np.ndarray,
                      min_line_px: float = 0.0) -> tuple[float, float]:
    """(error px, angle deg or NaN) of a predicted geometry (same layout as ``reference``); a
    reference line shorter than ``min_line_px`` has no angle (:func:`.postprocess.line_errors`)."""
    if kind == "line":
        return line_errors(reference, LineFit.through(predicted[0], predicted[1]), min_line_px)
    return float(np.linalg.norm(reference[0] - predicted[0])), float("nan")


def posed_point(landmark: Landmark, T_cam_model: np.ndarray) -> np.ndarray:
    """(3,) camera-frame position (mm) of a point landmark (first point of a line)."""
    p = landmark.points_mm[0]
    return T_cam_model[:3, :3] @ p + T_cam_model[:3, 3]


def label_frame(landmarks: list[Landmark], paths: dict[str, np.ndarray], poses: dict[str, np.ndarray],
                bone_labels: np.ndarray | None, depth_mm: np.ndarray | None, intr: Intrinsics,
                params: LabelParams, raycasters: dict | None = None, depth_offsets_mm: dict | None = None,
                depth_search_mm: dict | None = None) -> tuple[np.ndarray, list[tuple[Landmark, LandmarkView | None]]]:
    """(uint16 bitmask (H,W), [(landmark, view or None when its bone has no pose)]) of one frame.

    ``poses``: {bone: T_cam_model}; ``bone_labels``: (H,W) 0/1/2 label image (None: no label test);
    ``raycasters``: {bone: its mesh's raycaster} for the self-occlusion test, and
    ``depth_offsets_mm`` {bone: the pose's depth offset} (:func:`pose_depth_offsets`) for the
    depth test, of :func:`.projection.project_landmark` (None: the depth test against the raw pose);
    ``depth_search_mm``: {bone: the depth test's search radius, mm} for bones whose pose is off in
    the image plane (a marker's; ``params.depth_search_mm``); other bones (None: all) are tested at
    the projected pixel only.
    """
    shape = (intr.height, intr.width)
    bits = np.zeros(shape, np.uint16)
    out = []
    for k, lm in enumerate(landmarks):
        T = poses.get(lm.bone)
        if T is None:
            out.append((lm, None))
            continue
        bone_mask = None if bone_labels is None else bone_labels == BONE_LABEL[lm.bone]
        view = project_landmark(paths[lm.key], lm.kind, T, intr, bone_mask, depth_mm, params.depth_tol_mm,
                                raycaster=(raycasters or {}).get(lm.bone),
                                depth_offset_mm=(depth_offsets_mm or {}).get(lm.bone, 0.0),
                                depth_search_mm=(depth_search_mm or {}).get(lm.bone, 0.0))
        m = rasterize(view, shape, band_width_px=params.band_width_px, disc_radius_px=params.disc_radius_px,
                      clip_mask=bone_mask)
        bits[m] |= np.uint16(1 << k)
        out.append((lm, view))
    return bits, out


def pose_depth_offsets(poses: dict[str, np.ndarray], raycasters: dict, bone_labels: np.ndarray | None,
                       depth_mm, intr: Intrinsics) -> dict[str, float]:
    """{bone: the pose's depth offset, mm (NaN: not measurable)} of a frame's posed bones
    (:func:`.projection.pose_depth_offset_mm` on the bone's labelled pixels)."""
    if bone_labels is None or depth_mm is None:
        return {b: float("nan") for b in poses}
    return {b: pose_depth_offset_mm(raycasters[b], T, intr, bone_labels == BONE_LABEL[b], depth_mm)
            for b, T in poses.items()}


def landmark_paths(landmarks: list[Landmark], meshes: dict, step_mm: float) -> dict[str, np.ndarray]:
    """{landmark key: (n,3) model-frame surface path} for every landmark."""
    if len(landmarks) > 16:
        raise InputError(f"{len(landmarks)} landmarks do not fit the 16 bits of a label PNG")
    return {lm.key: surface_path(lm, meshes[lm.bone], step_mm) for lm in landmarks}


def bit_mask(bits_png: np.ndarray, bit: int) -> np.ndarray:
    """(H,W) uint8 0/1 mask of landmark ``bit`` from a label PNG."""
    return ((np.asarray(bits_png, np.uint16) >> np.uint16(bit)) & 1).astype(np.uint8)

