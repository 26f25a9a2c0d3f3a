"""A session as a folder that 3D Slicer loads: pre-op models, bone clouds, registrations, landmarks.

Reads what the pipeline wrote under a data root (the manifest, the pre-op meshes and landmark
file, the ``bone_point_clouds``, ``bone_registrations``, ``landmark_predictions``, ``frames`` and
``recording`` tables) and writes, with :mod:`.slicer`'s formats::

    README.txt                                 what each file is, its frame and direction
    models/<bone>.vtk                          pre-op mesh, model frame
    landmarks/<bone>_reference.mrk.json|.fcsv  the landmark file's landmarks, model frame
    frames/<frame_index>/<bone>_cloud.vtk      bone cloud, camera frame, point data distance_mm
    frames/<frame_index>/<bone>_T_cam_model.tfm  the registration (ITK, resampling direction)
    frames/<frame_index>/<bone>_landmarks_camera.mrk.json   each route's landmarks, camera frame
    frames/<frame_index>/<bone>_landmarks_model.mrk.json    the same mapped into the model frame

Landmark routes: ``reference`` (the landmark file posed by the simulator's true pose; simulated
sessions only), ``geometric`` (posed by the registration), ``dl`` and ``fused`` (the predicted
pixels lifted onto the surface by the frame's aligned depth, 5x5 median). Into the model frame the
camera-frame points go by the inverse of the registration, and only where it passed the success
test: a failed pose would put them anywhere. The folder is built beside ``out`` and swapped in
whole (:func:`.atomic.built_dir`): a failed export leaves the previous one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import transform_points
from .errors import InputError
from .layout import DataLayout

ROUTE_COLORS = {"reference": (0.1, 0.8, 0.1), "geometric": (0.2, 0.5, 1.0), "dl": (1.0, 0.55, 0.0),
                "fused": (0.9, 0.1, 0.9)}


@dataclass
class SlicerExport:
    folder: Path
    frames: list[int]
    files: int
    skipped: dict[str, str] = field(default_factory=dict)      # what was left out, and why


def choose_frames(registrations, which: str) -> list[int]:
    """Frame indices to export: ``all`` (every registered frame), ``successful`` (a bone passed the
    success test) or ``N,M,...``; InputError naming the frames there are when one is not."""
    registered = sorted({int(i) for i in registrations["frame_index"]})
    if which == "all":
        return registered
    if which == "successful":
        return sorted({int(i) for i in registrations.loc[registrations["success"].astype(bool), "frame_index"]})
    try:
        asked = [int(v) for v in which.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"--frames {which!r}: expected all, successful or frame indices like 3,17") from None
    missing = sorted(set(asked) - set(registered))
    if missing or not asked:
        shown = ", ".join(map(str, registered[:12])) + (" ..." if len(registered) > 12 else "")
        raise InputError(f"--frames {which!r}: frame(s) {', '.join(map(str, missing)) or 'none'} not registered; "
                         f"registered frames: {shown}")
    return sorted(set(asked))


def _landmark_points(lm) -> list[tuple[str, np.ndarray]]:
    """[(label, (3,) mm)] of a landmark: one point, or a line's two ends."""
    if lm.kind == "point":
        return [(lm.name, lm.points_mm[0])]
    return [(f"{lm.name} {end}", p) for end, p in zip(("start", "end"), lm.points_mm)]


def _markups(route: str, bone: str, items: list[tuple[str, str, np.ndarray, str]]) -> list[dict]:
    """Markups of one route: its points as one Fiducial node, each line a Line node. ``items``
    (landmark, kind, (1,3) or (2,3) mm, description)."""
    from .slicer import markup

    color = ROUTE_COLORS[route]
    points = [(name, p[0], d) for name, kind, p, d in items if kind == "point"]
    out = [markup("Fiducial", f"{bone} {route}", points, color)] if points else []
    out += [markup("Line", f"{bone} {route} {name}", [(f"{name} start", p[0], d), (f"{name} end", p[1], d)], color)
            for name, kind, p, d in items if kind == "line"]
    return out


def lifted_predictions(pred_rows, depth_mm, intr) -> dict[str, list]:
    """{route: [(landmark, kind, points (k,3) camera mm, description)]} of the dl and fused
    predictions of one frame and bone (``landmark_predictions`` rows), lifted onto the surface by
    the frame's aligned depth; predictions without depth are left out."""
    from .landmarks.postprocess import surface_point_mm

    out: dict[str, list] = {}
    if depth_mm is None:
        return out
    for r in pred_rows.itertuples(index=False):
        if r.method not in ("dl", "fused") or not bool(r.detected) or not np.isfinite(r.pred_u0):
            continue
        uv = [(r.pred_u0, r.pred_v0)] + ([(r.pred_u1, r.pred_v1)] if r.kind == "line" else [])
        pts = np.array([surface_point_mm(np.array(p), depth_mm, intr) for p in uv])
        if np.isfinite(pts).all():
            conf = f"confidence {r.confidence:.2f}" if np.isfinite(r.confidence) else ""
            out.setdefault(r.method, []).append((r.landmark, r.kind, pts, conf))
    return out


def posed_landmarks(landmarks, bone: str, T: np.ndarray, note: str) -> list:
    """[(landmark, kind, points (k,3) mm, note)] of ``bone``'s landmarks moved by ``T`` (4x4)."""
    return [(lm.name, lm.kind, transform_points(T, lm.points_mm), note) for lm in landmarks if lm.bone == bone]


@dataclass
class SessionGeometry:
    """What a session's 3D views need, read once from the data root (:func:`session_geometry`)."""

    layout: DataLayout
    session: str
    registrations: object                   # the bone_registrations table
    meshes: dict                            # {bone: trimesh.Trimesh}, model frame, mm
    landmarks: list                         # [Landmark] of the landmark file ([] without one)
    skipped: dict[str, str]
    _clouds: dict = field(default_factory=dict)     # {(frame_index, bone): PLY path}
    _preds: object = None
    _recording: object = None
    _truth: dict = field(default_factory=dict)
    _color_number: dict = field(default_factory=dict)
    _depth_path: dict = field(default_factory=dict)
    _depth: dict = field(default_factory=dict)
    _raycasters: dict = field(default_factory=dict)

    def pose(self, frame_index: int, bone: str):
        """(T_cam_model 4x4, its registration row) of a frame and bone, or (None, row or None)."""
        rows = self.registrations[(self.registrations["frame_index"] == frame_index)
                                  & (self.registrations["bone"] == bone)]
        if rows.empty:
            return None, None
        r = next(rows.itertuples(index=False))
        return (None if r.T_cam_model is None else np.asarray(r.T_cam_model, float).reshape(4, 4)), r

    def cloud(self, frame_index: int, bone: str) -> np.ndarray | None:
        """(N,3) camera-frame bone cloud (mm) of a frame, or None."""
        from .registration.session import read_ply_points

        rel = self._clouds.get((frame_index, bone))
        if not rel:
            return None
        return read_ply_points(self.layout.asset_dir("bone_point_clouds", self.session) / rel)[0]

    def distance_mm(self, bone: str, T_cam_model: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
        """(N,) distance (mm) of camera-frame points to the model posed by ``T_cam_model``."""
        from .registration.model import mesh_raycaster, surface_distance_mm

        if bone not in self._raycasters:
            self._raycasters[bone] = mesh_raycaster(self.meshes[bone].vertices, self.meshes[bone].faces)
        return surface_distance_mm(self._raycasters[bone], T_cam_model, points_mm)

    def routes(self, frame_index: int, bone: str) -> dict[str, list]:
        """{route: [(landmark, kind, points (k,3) camera mm, description)]} at a frame (module
        docstring: reference, geometric, dl, fused; each where it exists)."""
        from .depth_reads import aligned_depth
        from .recording import stream_intrinsics

        T, r = self.pose(frame_index, bone)
        if not self.landmarks or T is None:
            return {}
        verdict = "accepted" if r.success else f"not accepted: {r.reason or 'failed the success test'}"
        routes = {"geometric": posed_landmarks(self.landmarks, bone, T, f"registration {verdict}")}
        true = self._truth.get(self._color_number.get(frame_index, -1), ({}, None))[0].get(bone)
        if true is not None:
            routes["reference"] = posed_landmarks(self.landmarks, bone, true, "simulator's true pose")
        if self._preds is not None:
            if frame_index not in self._depth:
                self._depth[frame_index] = aligned_depth(self.layout.asset_dir("frames", self.session),
                                                         self._depth_path.get(frame_index, ""), self._recording)
            rows = self._preds[(self._preds["frame_index"] == frame_index) & (self._preds["bone"] == bone)]
            routes.update(lifted_predictions(rows, self._depth[frame_index], stream_intrinsics(self._recording, "color")))
        return routes


def session_geometry(layout: DataLayout, session: str) -> SessionGeometry:
    """Read a session's registrations, clouds, meshes, landmarks and predictions for its 3D views;
    InputError when it has no registrations."""
    import pandas as pd

    from .landmarks.stages import session_landmarks, simulator_truth
    from .manifest import load_manifest
    from .mesh import load_preop_meshes

    reg_path = layout.table_path("bone_registrations", session)
    if not reg_path.is_file():
        raise InputError(f"session {session}: no bone_registrations table ({reg_path}); materialize it first")
    manifest = load_manifest(layout.manifest_path(session))
    skipped: dict[str, str] = {}
    if manifest.landmarks:
        _, landmarks, meshes = session_landmarks(layout, session)
    else:
        landmarks, meshes = [], load_preop_meshes(manifest, layout.root)
        skipped["landmarks"] = "the manifest names no landmark file"
    g = SessionGeometry(layout, session, pd.read_parquet(reg_path), meshes, landmarks, skipped)
    clouds = pd.read_parquet(layout.table_path("bone_point_clouds", session))
    g._clouds = {(int(r.frame_index), r.bone): r.path for r in clouds.itertuples(index=False) if r.path}
    preds_path = layout.table_path("landmark_predictions", session)
    if preds_path.is_file():
        g._preds = pd.read_parquet(preds_path)
    elif landmarks:
        skipped["dl, fused"] = "no landmark_predictions table"
    frames = pd.read_parquet(layout.table_path("frames", session))
    g._recording = pd.read_parquet(layout.table_path("recording", session))
    g._truth = simulator_truth(layout, session) or {}
    if not g._truth and landmarks:
        skipped["reference (camera frame)"] = "not a simulated session: no true pose"
    g._color_number = dict(zip(frames["frame_index"].astype(int), frames["color_frame_number"].astype(int)))
    g._depth_path = dict(zip(frames["frame_index"].astype(int), frames["depth_path"]))
    return g


def export_session(layout: DataLayout, session: str, out_dir: str | Path, *, frames: str = "successful",
                   log=print) -> SlicerExport:
    """Write the Slicer folder of ``session`` at ``out_dir`` (module docstring); returns what it wrote."""
    from .atomic import built_dir
    from .slicer import write_fcsv, write_markups, write_transform, write_vtk_polydata

    g = session_geometry(layout, session)
    chosen = choose_frames(g.registrations, frames)
    files = 0
    with built_dir(Path(out_dir)) as tmp:
        for bone, mesh in g.meshes.items():
            write_vtk_polydata(tmp / "models" / f"{bone}.vtk", mesh.vertices, triangles=mesh.faces, kind=f"{bone} model")
            files += 1
            mine = [lm for lm in g.landmarks if lm.bone == bone]
            if mine:
                items = [(lm.name, lm.kind, lm.points_mm, "landmark file") for lm in mine]
                write_markups(tmp / "landmarks" / f"{bone}_reference.mrk.json", _markups("reference", bone, items))
                write_fcsv(tmp / "landmarks" / f"{bone}_reference.fcsv",
                           [(label, p, "model frame - landmark file") for lm in mine for label, p in _landmark_points(lm)])
                files += 2
        for k, fi in enumerate(chosen):
            fdir = tmp / "frames" / f"{fi:06d}"
            for bone in g.meshes:
                T, r = g.pose(fi, bone)
                pts = g.cloud(fi, bone)
                if T is None or pts is None:
                    continue
                if len(pts):
                    write_vtk_polydata(fdir / f"{bone}_cloud.vtk", pts, kind=f"{bone} cloud, camera frame",
                                       scalars={"distance_mm": g.distance_mm(bone, T, pts)})
                    files += 1
                write_transform(fdir / f"{bone}_T_cam_model.tfm", T)
                files += 1
                routes = g.routes(fi, bone)
                if not routes:
                    continue
                write_markups(fdir / f"{bone}_landmarks_camera.mrk.json",
                              [m for route, items in routes.items() for m in _markups(route, bone, items)])
                files += 1
                if r.success:
                    inv = np.linalg.inv(T)
                    model = [m for route, items in routes.items() if route != "geometric"
                             for m in _markups(route, bone, [(n, kd, transform_points(inv, p), d)
                                                             for n, kd, p, d in items])]
                    if model:
                        write_markups(fdir / f"{bone}_landmarks_model.mrk.json", model)
                        files += 1
            log(f"slicer export {session}: frame {fi} ({k + 1}/{len(chosen)})")
        (tmp / "README.txt").write_text(readme_text(session, chosen, g.skipped))
        files += 1
    return SlicerExport(Path(out_dir), chosen, files, g.skipped)


def readme_text(session: str, frames: list[int], skipped: dict[str, str]) -> str:
    """The folder's README: what each file is, its frame and the transforms' direction."""
    left = "".join(f"- {what}: {why}\n" for what, why in skipped.items()) or "- nothing\n"
    return f"""KneeNav session {session}: a folder for 3D Slicer (drag it onto Slicer's window, or File > Add Data)
Frames exported: {len(frames)} ({', '.join(map(str, frames[:20]))}{' ...' if len(frames) > 20 else ''})

Coordinates: millimetres. Every file is written in LPS (models: SPACE=LPS in the header; markups:
"coordinateSystem": "LPS"; ITK transforms are LPS by convention). Slicer shows the project's own
coordinates in its RAS world: the model frame of each pre-op mesh, and the color camera frame
(x right, y down, z forward, camera at the origin).

models/<bone>.vtk                 the pre-operative mesh, model frame
landmarks/<bone>_reference.*      the landmark file's landmarks, model frame (.mrk.json; .fcsv for
                                  older readers); lines are two points on the bone surface
frames/<frame>/<bone>_cloud.vtk   the bone's point cloud from the depth camera, camera frame; point
                                  data distance_mm = distance to the registered model's surface
frames/<frame>/<bone>_T_cam_model.tfm
                                  the registration. ITK stores the resampling direction: the file
                                  holds T_model_cam (camera -> model, LPS). Put models/<bone>.vtk
                                  (and landmarks/) under this transform in Slicer's Data module:
                                  Slicer applies the inverse of the file, T_cam_model, so the model
                                  lands on the cloud in the camera frame.
frames/<frame>/<bone>_landmarks_camera.mrk.json
                                  landmarks in the camera frame, one node per route: reference (the
                                  simulator's true pose; simulated sessions), geometric (the
                                  registered model's), dl and fused (predicted pixels lifted onto
                                  the surface by the aligned depth)
frames/<frame>/<bone>_landmarks_model.mrk.json
                                  the reference, dl and fused landmarks mapped into the model frame
                                  by the inverse registration (only where the registration passed
                                  the success test)

Left out:
{left}"""
