"""Landmark predictions of one session by three methods, and their errors (thesis 5.1.2).

Methods: ``dl`` (the landmark networks, :meth:`.models.LandmarkModels.locate`), ``geometric``
(the model-frame landmark projected with the frame's own successful registration), ``fused`` (the
two combined by their predicted errors, :mod:`.fusion`; ``source`` says which route it took, or
``both``; ``predicted_err_px`` holds each route's predicted error), and, where the landmark file carries several observers' picks, ``rater<k>`` (observer k's mean pick projected with
the reference pose: the second-observer yardstick). Reference: the simulator's projection on
simulated sessions (``truth_*`` columns of landmark_labels), else the landmark labels themselves
(the thesis protocol). Errors in mm: for points the 3D distance to the reference point (the DL
prediction's 3D point is the surface its pixel sees in the depth image; the geometric and rater
ones are posed landmarks); for lines the pixel error at the reference's depth. Only frames where the
reference is visible are scored; a method that gives
nothing there is a failure (``detected`` False, reason recorded); a ``dl`` detection where the
reference is not visible is counted as a false positive. A line's angle is scored only where the
reference segment is at least as long as the models' ``min_line_px`` (:mod:`.postprocess`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from .fusion import RouteEstimate, fuse, geometric_sd_mm
from .labels import geometry_error_px, reference_endpoints
from .postprocess import MIN_LINE_PX, mm_per_px, surface_point_mm


def _ref_prefix(labels_table) -> tuple[str, str]:
    simulated = "truth_visible" in labels_table and labels_table["truth_visible"].notna().any()
    return ("truth_", "simulator") if simulated else ("", "labels")


def _errors(kind: str, ref_row, prefix: str, pred: np.ndarray, depth_mm, intr: Intrinsics,
            pred_3d: np.ndarray | None = None, min_line_px: float = MIN_LINE_PX) -> dict:
    """Pixel error (and angle) of a prediction, and its error in mm: lines by the pixel error at the
    reference's depth (no angle where the reference is shorter than ``min_line_px``); points by the
    3D distance to the reference point, the prediction in 3D being ``pred_3d`` (a posed landmark)
    or else the surface point its pixel sees in the depth image."""
    ref = reference_endpoints(ref_row, prefix)
    err, angle = geometry_error_px(kind, ref, pred, min_line_px)
    if kind == "line":
        z = np.nanmean([getattr(ref_row, f"{prefix}z0_mm"), getattr(ref_row, f"{prefix}z1_mm")])
        err_mm = float(err * mm_per_px(z, intr))
    else:
        truth3d = np.array([getattr(ref_row, f"{prefix}{c}_mm") for c in "xyz"], float)
        if pred_3d is None and depth_mm is not None:
            pred_3d = surface_point_mm(pred[0], depth_mm, intr)
        err_mm = float(np.linalg.norm(pred_3d - truth3d)) if pred_3d is not None else float("nan")
    return {"err_px": err, "angle_deg": angle, "err_mm": err_mm}


def _project(points_model: np.ndarray, T: np.ndarray, intr: Intrinsics):
    """((k,2) pixels, (3,) camera-frame first point) of posed model points, or (None, None) behind."""
    p = points_model @ T[:3, :3].T + T[:3, 3]
    return (intr.project(p), p[0]) if (p[:, 2] > 1.0).all() else (None, None)


def _geometric_sd_px(lm, reg_row, T: np.ndarray, knee_centre_mm: np.ndarray | None, intr: Intrinsics,
                     floor_mm: float) -> float:
    """The geometric route's predicted error (px) for landmark ``lm`` posed by ``T`` with the
    registration row's predicted SDs (NaN where the table has none): :func:`.fusion.geometric_sd_mm`
    with the lever from the bone's knee centre (the point translations are measured at), at the
    landmark's mean depth."""
    trans_sd = getattr(reg_row, "predicted_trans_sd_mm", float("nan"))
    rot_sd = getattr(reg_row, "predicted_rot_sd_deg", float("nan"))
    lever = 0.0 if knee_centre_mm is None else float(np.linalg.norm(lm.points_mm - knee_centre_mm, axis=1).max())
    z = float(np.mean(lm.points_mm @ T[2, :3] + T[2, 3]))
    return geometric_sd_mm(trans_sd, rot_sd, lever, floor_mm) / float(mm_per_px(z, intr))


def predict_session(*, labels_table, landmarks, images: dict, depth_of, models, registrations,
                    intr: Intrinsics, bone_mask_of=None, side: str | None = None, geometric_floor_mm: float = 3.0,
                    gate_sigma: float = 3.0, log=print):
    """One row per (frame, landmark, method). ``images``: {frame_index: RGB path};
    ``depth_of(frame_index)``: aligned depth (mm) or None; ``models``: a
    :class:`.models.LandmarkModels` (None: no learned route); ``bone_mask_of(frame_index)``: the
    frame's bone mask or None (the heatmap networks' knee crop); ``side``: the knee's side
    ("left" | "right", for networks trained on one side's view); ``landmarks``:
    :class:`.definitions.Landmark` list (model-frame points and raters); ``geometric_floor_mm``
    and ``gate_sigma``: the fusion's (:mod:`.fusion`). Frames are read side by side on the
    step's threads (:mod:`..frame_pool`), so ``depth_of`` and ``bone_mask_of`` must only read.

    Returns (table, {frame_index: {key: {method: predicted (k,2) px}}}) for the overlays.
    """
    import pandas as pd

    from ..frame_pool import chunks, map_frames
    from ..images import read_rgb

    prefix, reference = _ref_prefix(labels_table)
    lm_of = {lm.key: lm for lm in landmarks}
    reg = registrations[registrations["success"]]
    reg_row = {(int(r.frame_index), r.bone): r for r in reg.itertuples(index=False)}
    centre_of = {lm.bone: lm.points_mm[0] for lm in landmarks if lm.name == "knee_centre"}
    rows, drawn = [], {}
    frames = sorted(set(labels_table["frame_index"].astype(int)) & set(images))
    min_line_px = models.min_line_px if models else MIN_LINE_PX

    def load(i: int):
        """A frame's RGB image, depth and bone mask (decoding is most of a full-size frame's time)."""
        return read_rgb(images[i]), depth_of(i), bone_mask_of(i) if bone_mask_of else None

    def loaded():
        # chunks decoded side by side on the step's threads (lib/frame_pool), then used in order
        for chunk in chunks(frames):
            yield from zip(chunk, map_frames(load, chunk))

    for n_done, (i, (rgb, depth_mm, mask)) in enumerate(loaded()):
        sel = labels_table[labels_table["frame_index"] == i]
        guesses = models.locate([rgb], [mask], sides=[side])[0] if models else {}
        for r in sel.itertuples(index=False):
            key, kind = f"{r.bone}/{r.landmark}", r.kind
            lm = lm_of.get(key)
            visible = bool(getattr(r, f"{prefix}visible")) if getattr(r, f"{prefix}visible") == getattr(r, f"{prefix}visible") else False
            preds, pred_3d, sd, routes = {}, {}, {}, {}
            if key in guesses:
                g = guesses[key]
                preds["dl"], sd["dl"] = g.points_px, g.sd_px
                if g.points_px is not None:
                    # the surface point its pixel sees: read once, for the fusion and the error
                    if kind == "point" and depth_mm is not None:
                        pred_3d["dl"] = surface_point_mm(g.points_px[0], depth_mm, intr)
                    p_mm = pred_3d.get("dl")
                    routes["dl"] = RouteEstimate(g.points_px, g.sd_px,
                                                 p_mm if p_mm is not None and np.isfinite(p_mm).all() else None)
            if lm is not None and (i, r.bone) in reg_row:
                T = np.asarray(reg_row[(i, r.bone)].T_cam_model).reshape(4, 4)
                preds["geometric"], pred_3d["geometric"] = _project(lm.points_mm, T, intr)
                if preds["geometric"] is not None:
                    sd["geometric"] = _geometric_sd_px(lm, reg_row[(i, r.bone)], T, centre_of.get(r.bone), intr,
                                                       geometric_floor_mm)
                    routes["geometric"] = RouteEstimate(preds["geometric"], sd["geometric"], pred_3d["geometric"])
            elif lm is not None:
                preds["geometric"] = None
            if "dl" in preds or "geometric" in preds:
                fused, source = fuse(routes.get("geometric"), routes.get("dl"), gate_sigma)
                preds["fused"] = None if fused is None else fused.points_px
                pred_3d["fused"] = None if fused is None else fused.point_mm
                sd["fused"] = float("nan") if fused is None else fused.sd_px
            T_ref = getattr(r, f"{prefix}T_cam_model", None)
            if lm is not None and len(lm.raters) and T_ref is not None and visible:
                for rater in np.unique(lm.raters[:, 0]).astype(int):
                    pts = lm.points_mm.copy()
                    pts[0] = lm.raters[lm.raters[:, 0] == rater, 1:].mean(axis=0)   # this observer's mean pick
                    m = f"rater{rater}"
                    preds[m], pred_3d[m] = _project(pts, np.asarray(T_ref).reshape(4, 4), intr)
            for method, pred in preds.items():
                row = {"frame_index": i, "bone": r.bone, "landmark": r.landmark, "kind": kind, "method": method,
                       "reference": reference, "reference_visible": visible, "detected": pred is not None,
                       "err_px": np.nan, "angle_deg": np.nan, "err_mm": np.nan, "reason": "",
                       "confidence": guesses[key].confidence if method == "dl" and key in guesses else np.nan,
                       "predicted_err_px": sd.get(method, np.nan),
                       "source": source if method == "fused" else method}
                if pred is not None:
                    row.update({"pred_u0": pred[0, 0], "pred_v0": pred[0, 1],
                                "pred_u1": pred[-1, 0] if kind == "line" else np.nan,
                                "pred_v1": pred[-1, 1] if kind == "line" else np.nan})
                if visible and pred is not None:
                    row.update(_errors(kind, r, prefix, pred, depth_mm, intr, pred_3d.get(method), min_line_px))
                    drawn.setdefault(i, {}).setdefault(key, {})[method] = pred
                elif visible:
                    dl_reason = (guesses[key].reason if key in guesses else "") or "the network finds nothing"
                    row["reason"] = {"dl": dl_reason, "fused": "neither route finds it"}.get(
                        method, "no successful registration in this frame")
                elif pred is not None and method == "dl":
                    row["reason"] = "false positive: the reference is not visible"
                rows.append(row)
            if visible:
                drawn.setdefault(i, {}).setdefault(key, {})["reference"] = reference_endpoints(r, prefix)
        if (n_done + 1) % 10 == 0 or n_done + 1 == len(frames):
            log(f"{n_done + 1}/{len(frames)} frames predicted")
    return pd.DataFrame(rows), drawn


def summarize_predictions(table):
    """Per landmark and method: scored frames, failures, false positives, median/p90 errors."""
    import pandas as pd

    if table.empty:
        return pd.DataFrame()
    scored = table[table["reference_visible"]]
    g = scored.groupby(["bone", "landmark", "method"])
    out = g.agg(frames=("frame_index", "count"), failures=("detected", lambda d: int((~d).sum())),
                err_px_median=("err_px", "median"), err_px_p90=("err_px", lambda e: e.quantile(0.9)),
                angle_deg_median=("angle_deg", "median"), err_mm_median=("err_mm", "median")).reset_index()
    fp = table[(table["method"] == "dl") & ~table["reference_visible"] & table["detected"]]
    fp = fp.groupby(["bone", "landmark"]).size().rename("false_positives").reset_index()
    out = out.merge(fp.assign(method="dl"), on=["bone", "landmark", "method"], how="left")
    out["false_positives"] = out["false_positives"].fillna(0).astype(int)
    return out


def error_boxplot_png(table, path: Path, title: str) -> Path | None:
    """Pixel-error distributions per landmark, methods side by side (like thesis figure 5.4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import write_figure_png

    scored = table[table["reference_visible"] & table["detected"]] if len(table) else table
    if scored.empty:
        return None
    keys = sorted({(r.bone, r.landmark) for r in scored.itertuples(index=False)})
    methods = sorted(scored["method"].unique(), key=lambda m: (not m.startswith("dl"), m != "geometric", m))
    colours = {"dl": "tab:red", "dl heatmap": "tab:red", "dl binary": "tab:orange", "geometric": "tab:blue",
               "fused": "tab:purple", "fused heatmap": "tab:purple", "fused binary": "tab:pink"}
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(keys) * max(1, len(methods)) / 2), 4.5))
    width = 0.8 / len(methods)
    for j, method in enumerate(methods):
        data = [scored[(scored["bone"] == b) & (scored["landmark"] == n) & (scored["method"] == method)]["err_px"]
                .dropna().to_numpy() for b, n in keys]
        pos = np.arange(len(keys)) + (j - (len(methods) - 1) / 2) * width
        bp = ax.boxplot([d if len(d) else [np.nan] for d in data], positions=pos, widths=width * 0.9,
                        patch_artist=True, showfliers=True)
        for patch in bp["boxes"]:
            patch.set_facecolor(colours.get(method, "tab:gray"))
            patch.set_alpha(0.6)
        ax.plot([], [], color=colours.get(method, "tab:gray"), lw=6, alpha=0.6, label=method)
    ax.set_xticks(np.arange(len(keys)), [f"{b}\n{n}" for b, n in keys], fontsize=7, rotation=30)
    ax.set_ylabel("error (px)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return write_figure_png(fig, path)


LANDMARK_COLOURS_BGR = {"reference": (0, 200, 0), "dl": (0, 0, 230), "geometric": (230, 120, 0)}


def draw_landmarks(img_bgr: np.ndarray, drawn: dict) -> np.ndarray:
    """Draw ``drawn`` {key: {method: (k,2) px}} on a BGR image in place (reference green,
    deep-learning red, geometric blue; lines as segments, points as circles); returns it."""
    import cv2

    for key, preds in drawn.items():
        for method, g in preds.items():
            if method not in LANDMARK_COLOURS_BGR or g is None:
                continue
            pts = np.round(np.asarray(g)).astype(int)
            colour = LANDMARK_COLOURS_BGR[method]
            if len(pts) == 2:
                cv2.line(img_bgr, tuple(map(int, pts[0])), tuple(map(int, pts[1])), colour, 2, cv2.LINE_AA)
            else:
                cv2.circle(img_bgr, tuple(map(int, pts[0])), 4, colour, 2, cv2.LINE_AA)
    return img_bgr


def overlay_png(rgb: np.ndarray, drawn: dict, path: Path) -> Path:
    """Reference, deep-learning and geometric landmarks drawn on a frame (like thesis figures
    5.5/5.6, :func:`draw_landmarks`), written as PNG."""
    import cv2

    from ..atomic import atomic_path

    img = draw_landmarks(np.ascontiguousarray(rgb[..., ::-1].copy()), drawn)
    with atomic_path(path) as tmp:
        cv2.imwrite(str(tmp), img)
    return Path(path)


def rater_spread_mm(picks: np.ndarray) -> np.ndarray:
    """Distances (mm) of each pick to the mean of the other raters' picks of the same landmark:
    the human yardstick of a landmark. ``picks``: (n,4) rows ``rater, x, y, z`` (mm; several trials
    per rater allowed); a landmark picked by fewer than two raters gives an empty array."""
    picks = np.asarray(picks, float).reshape(-1, 4)
    raters = np.unique(picks[:, 0])
    if len(raters) < 2:
        return np.zeros(0)
    out = [np.linalg.norm(p[1:] - picks[picks[:, 0] != p[0], 1:].mean(axis=0)) for p in picks]
    return np.asarray(out, float)
