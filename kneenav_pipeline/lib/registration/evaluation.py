"""The thesis's registration evaluation (section 3.4.2), with the marker as the reference.

The bone marker is rigid to the bone, so every successful registration expressed in the marker
frame, T_marker_model = T_cam_marker^-1 T_cam_model, should be the same transform. T_gt is their
median: the rotation is the medoid (the sample with the least summed geodesic distance to the
others) and the translation the component-wise median. Per frame dT = T_i^-1 T_gt; rotation error
arccos((tr R - 1) / 2) in degrees; the thesis's translation error |t| of dT (mm), kept as
``thesis_trans_err_mm``: it is the displacement of the mesh's origin, and mixes the rotation error
times the origin's distance from the bone into the millimetres.

The translation error of every table of the project (``trans_err_mm``, ``true_trans_err_mm``, the
benches) is one measure: the distance between where the two poses put the bone's knee centre
landmark (:data:`REFERENCE_LANDMARK`, model frame; :func:`pose_error`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import invert_T, rotation_error_deg, translation_error_mm

REFERENCE_LANDMARK = "knee_centre"      # where every translation error is measured


def reference_points(landmarks) -> dict[str, np.ndarray]:
    """{bone: (3,) model-frame knee centre} from :func:`..landmarks.definitions.load_landmarks`'s
    list (bones whose file lacks it are left out)."""
    return {lm.bone: np.asarray(lm.points_mm, float).reshape(-1, 3)[0] for lm in landmarks
            if lm.name == REFERENCE_LANDMARK}


def pose_error(T_est: np.ndarray, T_true: np.ndarray, reference_point_model: np.ndarray) -> tuple[float, float]:
    """(rotation error in deg, translation error in mm at ``reference_point_model``, the bone's knee
    centre in the model frame) of a T_cam_model against the true one."""
    return (rotation_error_deg(T_est[:3, :3], T_true[:3, :3]),
            translation_error_mm(T_est, T_true, reference_point_model))


def median_transform(Ts: np.ndarray) -> np.ndarray:
    """(4,4) median of (N,4,4) rigid transforms (rotation medoid, component-wise translation)."""
    R = Ts[:, :3, :3]
    cos = (np.einsum("aji,bji->ab", R, R) - 1.0) / 2.0          # trace(Ra^T Rb)
    dist = np.arccos(np.clip(cos, -1.0, 1.0)).sum(axis=1)
    T = np.eye(4)
    T[:3, :3] = R[int(np.argmin(dist))]
    T[:3, 3] = np.median(Ts[:, :3, 3], axis=0)
    return T


def bone_marker_poses(marker_poses) -> dict[tuple[int, str], tuple[int, np.ndarray]]:
    """{(frame_index, bone): (marker id, T_cam_marker)} of the accepted detections of each bone's
    own marker (with several in a frame, the lowest reprojection error)."""
    markers = marker_poses[marker_poses["accepted"] & marker_poses["bone"].isin(["femur", "tibia"])]
    markers = markers.sort_values("reprojection_px").drop_duplicates(["frame_index", "bone"])
    return {(int(r.frame_index), r.bone): (int(r.marker_id), np.asarray(r.T_cam_marker).reshape(4, 4))
            for r in markers.itertuples(index=False)}


def _marker_pairs(registrations, m_of: dict, bone: str) -> list:
    """[(registration row, marker id, T_marker_model)] of a bone's successful registrations in
    frames where its marker was detected."""
    ok = registrations[(registrations["bone"] == bone) & registrations["success"]]
    pairs = []
    for r in ok.itertuples(index=False):
        key = (int(r.frame_index), bone)
        if key in m_of:
            pairs.append((r, m_of[key][0], invert_T(m_of[key][1]) @ np.asarray(r.T_cam_model).reshape(4, 4)))
    return pairs


def marker_model_transforms(registrations, marker_poses) -> dict[str, np.ndarray]:
    """{bone: T_marker_model}: the thesis's model-to-anatomy registration, the median of the
    successful registrations in the bone marker's frame (bones without any are left out)."""
    m_of = bone_marker_poses(marker_poses)
    out = {}
    for bone in ("femur", "tibia"):
        pairs = _marker_pairs(registrations, m_of, bone)
        if pairs:
            out[bone] = median_transform(np.stack([p[2] for p in pairs]))
    return out


def marker_protocol(registrations, marker_poses, frames_total: int, reference_points: dict | None = None):
    """(per-frame table, per-bone summary) of the thesis protocol.

    ``registrations``: bone_registrations rows; ``marker_poses``: marker_poses rows (accepted
    detections of the bone's own marker are used; with several, the lowest reprojection error);
    ``reference_points``: {bone: (3,) knee centre, model frame} (:func:`reference_points`) where
    ``trans_err_mm`` is measured (NaN for a bone without one); ``thesis_trans_err_mm`` is |t| of dT.
    """
    import pandas as pd

    m_of = bone_marker_poses(marker_poses)
    rows, summary = [], []
    for bone in ("femur", "tibia"):
        ok = registrations[(registrations["bone"] == bone) & registrations["success"]]
        pairs = _marker_pairs(registrations, m_of, bone)
        tried = registrations[(registrations["bone"] == bone) & (registrations["mode"] != "none")]
        entry = {"bone": bone, "images": frames_total, "registered": len(tried), "successful": len(ok),
                 "successful_with_marker": len(pairs), "rot_err_deg_median": np.nan, "trans_err_mm_median": np.nan,
                 "thesis_trans_err_mm_median": np.nan}
        ref = (reference_points or {}).get(bone)
        if pairs:
            T_gt = median_transform(np.stack([p[2] for p in pairs]))
            for r, marker_id, T in pairs:
                dT = invert_T(T) @ T_gt
                row = {"frame_index": int(r.frame_index), "bone": bone, "marker_id": marker_id,
                       "rot_err_deg": rotation_error_deg(np.eye(3), dT[:3, :3]),
                       "trans_err_mm": translation_error_mm(T, T_gt, ref) if ref is not None else np.nan,
                       "thesis_trans_err_mm": float(np.linalg.norm(dT[:3, 3]))}
                for c in ("true_rot_err_deg", "true_trans_err_mm"):
                    if hasattr(r, c):
                        row[c] = float(getattr(r, c))
                rows.append(row)
            sel = [x for x in rows if x["bone"] == bone]
            entry["rot_err_deg_median"] = float(np.median([x["rot_err_deg"] for x in sel]))
            entry["trans_err_mm_median"] = float(np.median([x["trans_err_mm"] for x in sel]))
            entry["thesis_trans_err_mm_median"] = float(np.median([x["thesis_trans_err_mm"] for x in sel]))
        if "true_rot_err_deg" in ok and len(ok):
            entry["true_rot_err_deg_median"] = float(ok["true_rot_err_deg"].median())
            entry["true_trans_err_mm_median"] = float(ok["true_trans_err_mm"].median())
        entry["success_rate"] = float(len(ok) / len(tried)) if len(tried) else np.nan
        if "thesis_success" in tried:
            entry["thesis_success_rate"] = float(tried["thesis_success"].mean()) if len(tried) else np.nan
        summary.append(entry)
    cols = ["frame_index", "bone", "marker_id", "rot_err_deg", "trans_err_mm", "thesis_trans_err_mm",
            "true_rot_err_deg", "true_trans_err_mm"]
    table = pd.DataFrame(rows)
    table = table.reindex(columns=[c for c in cols if c in table.columns] or cols)
    return table, pd.DataFrame(summary)


def error_plot_png(table, path: Path, title: str) -> Path:
    """Distributions of the rotation and translation errors per bone (like thesis figure 3.13)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import write_figure_png

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (col, unit) in zip(axes, (("rot_err_deg", "deg"), ("trans_err_mm", "mm"))):
        data = [table.loc[table["bone"] == b, col].dropna().to_numpy() for b in ("femur", "tibia")]
        ax.boxplot([d if len(d) else [np.nan] for d in data])
        ax.set_xticks([1, 2], ["femur", "tibia"])
        ax.set_title(f"{'rotation' if unit == 'deg' else 'translation'} error ({unit}), marker protocol")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return write_figure_png(fig, path)
