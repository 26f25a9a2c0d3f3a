"""Session-level landmark work on the data layout: labels, training samples, predictions.

Plain functions over the asset tables (pandas in, pandas out) and the files the assets wrote; the
Dagster assets in ``defs/landmarks.py`` only wire them.
"""

from __future__ import annotations

import numpy as np

from ..atomic import Generation
from ..errors import InputError
from ..layout import DataLayout
from ..depth_reads import aligned_depth
from .definitions import Landmark, load_landmarks
from .labels import (LabelParams, geometry_columns, geometry_error_px, label_frame, landmark_paths, pose_depth_offsets,
                     posed_point)


def session_landmarks(layout: DataLayout, session: str):
    """(manifest, landmarks, meshes) of a session; InputError when its manifest names no landmark file."""
    from ..manifest import load_manifest
    from ..mesh import load_preop_meshes

    manifest = load_manifest(layout.manifest_path(session))
    if not manifest.landmarks:
        raise InputError(f"session {session}: its manifest names no landmark file (field 'landmarks')")
    meshes = load_preop_meshes(manifest, layout.root)
    extent = {b: float(np.linalg.norm(m.extents)) for b, m in meshes.items()}
    return manifest, load_landmarks(manifest.resolve(layout.root, manifest.landmarks), extent), meshes


def simulator_truth(layout: DataLayout, session: str) -> dict | None:
    """{color frame number: ({bone: T_cam_model}, mask path)} of a simulated session, or None."""
    import pandas as pd

    gt = layout.sim_ground_truth_dir(session)
    if not (gt / "frames.parquet").exists():
        return None
    out = {}
    for r in pd.read_parquet(gt / "frames.parquet").itertuples(index=False):
        poses = {b: np.asarray(getattr(r, f"T_cam_{b}")).reshape(4, 4) for b in ("femur", "tibia")}
        out[int(r.frame_number)] = (poses, gt / "masks" / f"{int(r.frame_number):06d}.png")
    return out


def label_session(layout: DataLayout, session: str, *, recording, frames, propagated_labels, marker_poses,
                  bone_registrations, params: LabelParams, progress=None):
    """Landmark labels of every frame, frames side by side on :func:`..frame_pool.frame_workers`
    threads (the mesh ray casters are read-only once built); returns (table, summary). See
    :mod:`.labels`."""
    import cv2
    import pandas as pd

    from ..frame_pool import map_frames
    from ..recording import stream_intrinsics
    from ..registration.evaluation import bone_marker_poses, marker_model_transforms
    from ..results import read_asset_table
    from ..segmentation.labels import read_mask_png
    from ..segmentation.stages import write_mask_png

    from ..registration.model import mesh_raycaster

    _, landmarks, meshes = session_landmarks(layout, session)
    paths = landmark_paths(landmarks, meshes, params.line_step_mm)
    raycasters = {b: mesh_raycaster(m.vertices, m.faces) for b, m in meshes.items()}
    intr = stream_intrinsics(recording, "color")
    T_marker_model = marker_model_transforms(bone_registrations, marker_poses)
    markers = bone_marker_poses(marker_poses)
    truth = simulator_truth(layout, session)
    label_of = dict(zip(propagated_labels["frame_index"].astype(int), propagated_labels["label_path"]))
    frames_dir, lab_dir = layout.asset_dir("frames", session), layout.asset_dir("propagated_labels", session)
    out_dir = layout.asset_dir("landmark_labels", session)
    gen = Generation.for_table(out_dir, read_asset_table(layout, "landmark_labels", session), "mask_path")

    def one_frame(r) -> list[dict]:
        rows = []
        i, n = int(r.frame_index), int(r.color_frame_number)
        depth_mm = aligned_depth(frames_dir, r.depth_path, recording, on_demand=True)   # read at a few pixels
        labels = read_mask_png(lab_dir / label_of[i]) if i in label_of else None
        poses, source = {}, {}
        for b in ("femur", "tibia"):
            if params.pose != "simulator" and b in T_marker_model and (i, b) in markers:
                poses[b], source[b] = markers[(i, b)][1] @ T_marker_model[b], "marker"
            elif (params.pose == "simulator" or (params.pose == "auto" and b not in T_marker_model)) \
                    and truth is not None and n in truth:
                poses[b], source[b] = truth[n][0][b], "simulator"
        offsets = pose_depth_offsets(poses, raycasters, labels, depth_mm, intr)
        rejected = {}
        for b in [b for b, src in source.items() if src == "marker"]:
            # a marker pose the measured depth contradicts (or cannot check) labels nothing: its
            # "not visible" would teach the networks that a landmark in plain view is absent
            if not abs(offsets[b]) <= params.max_pose_offset_mm:
                rejected[b] = (f"the marker pose disagrees with the measured depth by {offsets[b]:.0f} mm" if
                               np.isfinite(offsets[b]) else "the marker pose does not cover the labelled bone")
                del poses[b], source[b]
        # only a marker's pose is off in the image plane: the simulator's is searched nowhere
        search = {b: params.depth_search_mm for b, src in source.items() if src == "marker"}
        bits, views = label_frame(landmarks, paths, poses, labels, depth_mm, intr, params, raycasters, offsets,
                                  search)
        name = f"{i:06d}.png"
        write_mask_png(gen.dir / name, bits)
        truth_views = {}
        if truth is not None and n in truth:
            t_poses, t_mask = truth[n]
            t_labels = cv2.imread(str(t_mask), cv2.IMREAD_UNCHANGED)
            _, tv = label_frame(landmarks, paths, t_poses, t_labels, depth_mm, intr, params, raycasters,
                                pose_depth_offsets(t_poses, raycasters, t_labels, depth_mm, intr))
            truth_views = {lm.key: (v, t_poses[lm.bone]) for lm, v in tv}
        for k, (lm, view) in enumerate(views):
            row = {"frame_index": i, "color_frame_number": n, "bone": lm.bone, "landmark": lm.name,
                   "kind": lm.kind, "bit": k, "mask_path": name, "depth": depth_mm is not None,
                   "pose": source.get(lm.bone, "none"),
                   "reason": "" if view is not None else rejected.get(lm.bone) or (
                       f"no {lm.bone} marker tracked in this frame" if lm.bone in T_marker_model
                       else f"no successful {lm.bone} registration with its marker (no T_marker_model)"),
                   "label_px": int(((bits >> k) & 1).sum())}
            if view is not None:
                row["T_cam_model"] = poses[lm.bone].ravel().tolist()
                row.update(geometry_columns(view))
                row.update(zip(("x_mm", "y_mm", "z_mm"), posed_point(lm, poses[lm.bone])))
            else:
                row["visible"] = False
            if lm.key in truth_views:
                tv, T = truth_views[lm.key]
                row["truth_T_cam_model"] = T.ravel().tolist()
                row.update(geometry_columns(tv, "truth_"))
                row.update(zip(("truth_x_mm", "truth_y_mm", "truth_z_mm"), posed_point(lm, T)))
                if row["visible"] and tv.visible:
                    row["label_err_px"], _ = geometry_error_px(lm.kind, tv.endpoints_px, view.endpoints_px)
            rows.append(row)
        return rows

    rows = [row for frame in map_frames(one_frame, frames.itertuples(index=False), progress=progress)
            for row in frame]
    table = gen.commit(pd.DataFrame(rows), "mask_path", legacy=tuple(f.name for f in out_dir.glob("[0-9]*.png")))
    summary = {"frames": len(frames), "landmarks": len(landmarks),
               "poses": {f"{b}/{src}": int(c) for (b, src), c in
                         table.drop_duplicates(["frame_index", "bone"]).groupby(["bone", "pose"]).size().items()},
               "visible_frames": {f"{b}/{n}": int(c) for (b, n), c in
                                  table[table["visible"]].groupby(["bone", "landmark"])["frame_index"].nunique().items()}}
    if "label_err_px" in table and table["label_err_px"].notna().any():
        summary["label_err_px_median"] = float(table["label_err_px"].median())
    return table, summary


def landmark_bits(table) -> dict[str, int]:
    """{"bone/landmark": bit} of a landmark_labels table."""
    first = table.drop_duplicates(["bone", "landmark"])
    return {f"{r.bone}/{r.landmark}": int(r.bit) for r in first.itertuples(index=False)}


def training_samples(layout: DataLayout, session: str, labels_table, inpainted, key: str,
                     propagated_labels) -> list:
    """Samples of one landmark (``"bone/name"``) in one session: every frame where its bone is
    labelled, with the landmark's binary mask (empty where it is not visible: the model learns
    to stay silent there)."""
    import cv2

    from ..segmentation.train import Sample
    from .labels import bit_mask

    bone, name = key.split("/")
    bit = landmark_bits(labels_table)[key]
    px_col = f"{bone}_px"
    has_bone = set(propagated_labels.loc[propagated_labels[px_col] > 0, "frame_index"].astype(int))
    img_dir, lab_dir = layout.asset_dir("inpainted_frames", session), layout.asset_dir("landmark_labels", session)
    path_of = dict(zip(inpainted["frame_index"].astype(int), inpainted["path"]))
    sel = labels_table[(labels_table["bone"] == bone) & (labels_table["landmark"] == name)]
    out = []
    for r in sel.itertuples(index=False):
        i = int(r.frame_index)
        if i not in has_bone or i not in path_of or r.pose == "none":
            continue
        bits = cv2.imread(str(lab_dir / r.mask_path), cv2.IMREAD_UNCHANGED)
        out.append(Sample(img_dir / path_of[i], bit_mask(bits, bit), f"{session}/{i}"))
    return out


def knee_training_samples(layout: DataLayout, session: str, labels_table, inpainted, propagated_labels,
                          mirror: bool = False, bones=("femur", "tibia")) -> tuple[list, dict[str, list[int]], dict[str, int]]:
    """A heatmap network's samples in one session: every frame where one of ``bones`` is labelled
    and posed. Channels: one per point landmark of those bones, two per line (its ends), in bit
    order; a sample's ``points`` are the labels' pixels of each channel (None where the landmark
    is not labelled in that frame), its ``unknown`` the channels of a bone with no pose there; its
    crop is placed by the frame's bone label (both bones: the knee); flipped left-right when
    ``mirror`` (a left knee shown as a right one). Returns
    (samples, {key: its channels}, {key: frames where the landmark is labelled})."""
    from ..segmentation.config import Sample

    sel = labels_table[labels_table["bone"].isin(bones)]
    first = sel.drop_duplicates(["bone", "landmark"]).sort_values("bit")
    channels, n = {}, 0
    for r in first.itertuples(index=False):
        width = 2 if r.kind == "line" else 1
        channels[f"{r.bone}/{r.landmark}"] = list(range(n, n + width))
        n += width
    has_bone = set()
    for bone in bones:
        has_bone |= set(propagated_labels.loc[propagated_labels[f"{bone}_px"] > 0, "frame_index"].astype(int))
    label_of = dict(zip(propagated_labels["frame_index"].astype(int), propagated_labels["label_path"]))
    img_dir, lab_dir = layout.asset_dir("inpainted_frames", session), layout.asset_dir("landmark_labels", session)
    bones_dir = layout.asset_dir("propagated_labels", session)
    path_of = dict(zip(inpainted["frame_index"].astype(int), inpainted["path"]))
    samples, positives = [], {k: 0 for k in channels}
    for i, g in sel.groupby("frame_index"):
        i = int(i)
        if i not in has_bone or i not in path_of or (g["pose"] == "none").all():
            continue
        points, unknown = [None] * n, []
        for r in g.itertuples(index=False):
            key = f"{r.bone}/{r.landmark}"
            if r.pose == "none":
                unknown += channels[key]        # no pose: the frame says nothing of this landmark
            elif r.label_px > 0 and bool(r.visible):
                positives[key] += 1
                ends = [(r.u0, r.v0), (r.u1, r.v1)] if r.kind == "line" else [(r.u0, r.v0)]
                for c, pt in zip(channels[key], ends):
                    points[c] = (float(pt[0]), float(pt[1]))
        samples.append(Sample(img_dir / path_of[i], lab_dir / g["mask_path"].iloc[0], f"{session}/{i}",
                              roi_mask=bones_dir / label_of[i], mirror=mirror, points=tuple(points),
                              unknown=tuple(unknown)))
    return samples, channels, positives


def predict_landmarks(layout: DataLayout, session: str, models, *, recording, frames, inpainted_frames,
                      landmark_labels, bone_registrations, bone_masks, fusion=None, log=print):
    """:func:`.evaluation.predict_session` on a session of the layout with ``models``
    (:class:`.models.LandmarkModels`): its frames, aligned depth, bone masks (the heatmap crop),
    registrations and knee side; ``fusion``: the stage's ``FusionParams`` (None: their defaults).
    Returns (table, drawn, {frame_index: image path})."""
    from ..recording import stream_intrinsics
    from ..segmentation.labels import read_mask_png
    from .evaluation import predict_session

    masks_dir = layout.asset_dir("bone_masks", session)
    mask_path = {int(r.frame_index): masks_dir / r.mask_path for r in bone_masks.itertuples(index=False)}
    manifest, landmarks, _ = session_landmarks(layout, session)
    img_dir = layout.asset_dir("inpainted_frames", session)
    images = {int(r.frame_index): img_dir / r.path for r in inpainted_frames.itertuples(index=False)}
    depth_path = dict(zip(frames["frame_index"].astype(int), frames["depth_path"]))
    frames_dir = layout.asset_dir("frames", session)
    table, drawn = predict_session(
        labels_table=landmark_labels, landmarks=landmarks, images=images, models=models,
        depth_of=lambda i: aligned_depth(frames_dir, depth_path.get(i, ""), recording, on_demand=True),
        bone_mask_of=lambda i: read_mask_png(mask_path[i]) if i in mask_path else None,
        registrations=bone_registrations, intr=stream_intrinsics(recording, "color"), side=manifest.knee_side,
        **({} if fusion is None else {"geometric_floor_mm": fusion.geometric_floor_mm, "gate_sigma": fusion.gate_sigma}),
        log=log)
    return table, drawn, images


def landmark_list(labels_table) -> list[Landmark]:
    """Landmark identities (bone, name, kind) in bit order, from a landmark_labels table."""
    first = labels_table.drop_duplicates(["bone", "landmark"]).sort_values("bit")
    return [Landmark(r.bone, r.landmark, r.kind, np.zeros((1 if r.kind == "point" else 2, 3)))
            for r in first.itertuples(index=False)]
