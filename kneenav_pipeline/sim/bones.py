"""Bone models for the simulator: procedural distal femur / proximal tibia, and real meshes.

Anatomical model frame (mm) used by every bone model here: RAS at the knee, i.e. +x toward the
patient's right, +y anterior, +z proximal (superior), origin at the knee centre of the bone. On a
left knee the medial side is +x, on a right knee -x: the procedural bones are built as left knees
and mirrored for right ones. The tibia's shaft runs down -z from its plateau at z = 0.

Procedural bones are smooth unions (polynomial smooth-min) of implicit primitives sampled on a
voxel grid and meshed with marching cubes (skimage). Landmarks are defined from the primitives and
snapped to the surface.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..lib.mesh import load_mesh_mm  # noqa: F401  (re-exported: the simulator loads real bones with it)
from .shapes import capsule_sdf, ellipsoid_sdf, mesh_from_sdf, smooth_max, smooth_min

FEMUR_LANDMARKS = ("knee_centre", "whitesides_line", "medial_epicondyle", "lateral_epicondyle",
                   "anterior_cortex", "distal_medial_condyle", "distal_lateral_condyle",
                   "posterior_medial_condyle", "posterior_lateral_condyle")
TIBIA_LANDMARKS = ("knee_centre", "ap_axis", "medial_plateau", "lateral_plateau")
LINE_LANDMARKS = ("whitesides_line", "ap_axis")


@dataclass
class BoneModel:
    """A bone mesh in its model frame (mm) with model-frame landmarks.

    ``landmarks[name]`` is (3,) for a point or (2,3) for a line (two points). ``T_anat_model`` maps
    model coordinates to the anatomical frame described in the module docstring (identity for the
    procedural bones; estimated for real meshes in their CT frame).
    """

    bone: str
    side: str
    vertices: np.ndarray
    faces: np.ndarray
    landmarks: dict[str, np.ndarray]
    T_anat_model: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = "procedural"
    landmark_raters: dict[str, np.ndarray] = field(default_factory=dict)

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def landmarks_json(self) -> dict:
        """The landmark file format (see ``write_landmarks``)."""
        out = {"bone": self.bone, "side": self.side, "units": "mm", "frame": "model", "source": self.source,
               "points": {}, "lines": {}}
        for name, p in self.landmarks.items():
            p = np.asarray(p, float)
            (out["lines"] if p.ndim == 2 else out["points"])[name] = p.round(4).tolist()
        if self.landmark_raters:
            out["raters"] = {k: [{"rater": int(r[0]), "xyz": np.round(r[1:], 4).tolist()} for r in np.asarray(v)]
                             for k, v in self.landmark_raters.items()}
        return out


def _snap(vertices, points):
    from scipy.spatial import cKDTree

    _, idx = cKDTree(vertices).query(np.atleast_2d(points))
    return vertices[idx]


def _mirror(model: BoneModel) -> BoneModel:
    M = np.diag([-1.0, 1.0, 1.0])
    model.vertices = model.vertices @ M
    model.faces = model.faces[:, ::-1].copy()
    model.landmarks = {k: np.asarray(v) @ M for k, v in model.landmarks.items()}
    model.side = "right" if model.side == "left" else "left"
    return model


def procedural_femur(rng: np.random.Generator, side: str = "right", scale: float = 1.0,
                     voxel_mm: float = 1.5, shaft_mm: float = 150.0) -> BoneModel:
    """A distal femur: two condyles (medial larger), trochlear groove, intercondylar notch,
    epicondyles, metaphyseal flare and shaft, with per-subject variation drawn from ``rng``."""
    s = scale * rng.normal(1.0, 0.03, size=6).clip(0.9, 1.1)
    mc = np.array([21.0 * s[0], -6.0, -2.0])          # medial condyle centre (+x medial: left knee)
    lc = np.array([-20.0 * s[1], -6.0, 0.0])
    mr = np.array([13.0, 29.0 * s[2], 25.0 * s[2]]) * scale
    lr = np.array([12.5, 28.0 * s[3], 23.5 * s[3]]) * scale
    shaft_r = 13.5 * s[4]
    flare_c, flare_r = np.array([0.0, -2.0, 24.0 * scale]), np.array([37.0, 24.0, 34.0]) * s[5] * scale
    groove_a, groove_b = np.array([0.0, 27.0 * scale, -4.0]), np.array([0.0, 22.0 * scale, 32.0 * scale])
    notch_a, notch_b = np.array([0.0, -40.0 * scale, -14.0 * scale]), np.array([0.0, 2.0 * scale, -14.0 * scale])
    notch_r = 9.0 * scale
    me_c, le_c = np.array([37.0 * scale, -8.0, 9.0 * scale]), np.array([-35.0 * scale, -8.0, 10.0 * scale])

    def sdf(p):
        d = smooth_min(ellipsoid_sdf(p, mc, mr), ellipsoid_sdf(p, lc, lr), 6.0)
        d = smooth_min(d, ellipsoid_sdf(p, flare_c, flare_r), 8.0)
        d = smooth_min(d, capsule_sdf(p, np.array([0, -3.0, 30.0]), np.array([0, 0.0, shaft_mm]), shaft_r), 10.0)
        d = smooth_min(d, ellipsoid_sdf(p, me_c, np.array([7.0, 9.0, 9.0])), 4.0)
        d = smooth_min(d, ellipsoid_sdf(p, le_c, np.array([6.0, 8.0, 8.0])), 4.0)
        d = smooth_max(d, -capsule_sdf(p, groove_a, groove_b, 7.0 * scale), 3.0)       # trochlear groove
        d = smooth_max(d, -capsule_sdf(p, notch_a, notch_b, notch_r), 3.0)             # intercondylar notch
        return smooth_max(d, p[:, 2] - shaft_mm, 1.0)                                 # cut shaft

    lo = np.array([-50.0, -45.0, -35.0]) * scale
    hi = np.array([50.0, 42.0, shaft_mm + 2])
    v, f = mesh_from_sdf(sdf, lo, hi, voxel_mm)

    def extreme(mask, axis, sign):
        sel = v[mask]
        return sel[np.argmax(sign * sel[:, axis])]

    near_m = (np.abs(v[:, 0] - mc[0]) < 5) & (v[:, 2] < 20)
    near_l = (np.abs(v[:, 0] - lc[0]) < 5) & (v[:, 2] < 20)
    notch_top = np.array([0.0, -6.0, notch_a[2] + notch_r])
    groove_deep = _snap(v, groove_a + np.array([0, 7.0 * scale + 3, 12.0]))[0]
    lm = {
        "knee_centre": _snap(v, notch_top)[0],
        "whitesides_line": np.stack([_snap(v, notch_top)[0], groove_deep]),
        "medial_epicondyle": extreme(v[:, 0] > 25, 0, +1),
        "lateral_epicondyle": extreme(v[:, 0] < -25, 0, -1),
        "anterior_cortex": _snap(v, np.array([0.0, 20.0, 70.0 * scale]))[0],
        "distal_medial_condyle": extreme(near_m, 2, -1),
        "distal_lateral_condyle": extreme(near_l, 2, -1),
        "posterior_medial_condyle": extreme(near_m, 1, -1),
        "posterior_lateral_condyle": extreme(near_l, 1, -1),
    }
    model = BoneModel("femur", "left", v, f, lm)
    return _mirror(model) if side == "right" else _set_side(model, side)


def procedural_tibia(rng: np.random.Generator, side: str = "right", scale: float = 1.0,
                     voxel_mm: float = 1.5, shaft_mm: float = 140.0) -> BoneModel:
    """A proximal tibia: plateau with two shallow concavities, intercondylar eminence, tibial
    tuberosity, metaphyseal cone and shaft (down -z), with per-subject variation."""
    s = scale * rng.normal(1.0, 0.03, size=4).clip(0.9, 1.1)
    plat_r = np.array([38.0 * s[0], 26.0 * s[1], 14.0])
    plat_c = np.array([0.0, -2.0, -12.0])
    mp_c = np.array([18.0 * scale, -4.0, 44.0])      # concavity sphere centres above the plateau
    lp_c = np.array([-18.0 * scale, -3.0, 45.0])
    cav_r = 46.0
    emin_c = np.array([0.0, -1.0, -1.0])
    tub_c = np.array([0.0, 24.0 * s[2], -38.0 * scale])
    shaft_r = 14.0 * s[3]

    def sdf(p):
        d = smooth_max(ellipsoid_sdf(p, plat_c, plat_r), p[:, 2] - 0.0, 2.0)            # flat-topped plateau
        d = smooth_min(d, ellipsoid_sdf(p, np.array([0.0, 0.0, -32.0 * scale]), np.array([30.0, 22.0, 30.0]) * scale), 8.0)
        d = smooth_min(d, capsule_sdf(p, np.array([0, 2.0, -40.0]), np.array([0, 4.0, -shaft_mm]), shaft_r), 10.0)
        d = smooth_min(d, ellipsoid_sdf(p, tub_c, np.array([10.0, 8.0, 15.0]) * scale), 5.0)
        d = smooth_max(d, -ellipsoid_sdf(p, mp_c, np.full(3, cav_r)), 2.0)                # medial concavity
        d = smooth_max(d, -ellipsoid_sdf(p, lp_c, np.full(3, cav_r)), 2.0)                # lateral concavity
        d = smooth_min(d, ellipsoid_sdf(p, emin_c, np.array([4.0, 9.0, 6.0])), 2.0)       # eminence
        return smooth_max(d, -(p[:, 2] + shaft_mm), 1.0)

    lo = np.array([-45.0, -35.0, -shaft_mm - 2]) * np.array([scale, scale, 1])
    hi = np.array([45.0, 40.0, 10.0]) * np.array([scale, scale, 1])
    v, f = mesh_from_sdf(sdf, lo, hi, voxel_mm)
    top = v[:, 2] > -6
    post = v[top & (np.abs(v[:, 0]) < 4)]
    tub = v[(np.abs(v[:, 0]) < 6) & (v[:, 2] < -20) & (v[:, 2] > -60)]
    lm = {
        "knee_centre": _snap(v, np.array([0.0, -2.0, 8.0]))[0],
        "ap_axis": np.stack([post[np.argmin(post[:, 1])], tub[np.argmax(tub[:, 1])]]),
        "medial_plateau": _snap(v, np.array([mp_c[0], mp_c[1], 5.0]))[0],
        "lateral_plateau": _snap(v, np.array([lp_c[0], lp_c[1], 5.0]))[0],
    }
    model = BoneModel("tibia", "left", v, f, lm)
    return _mirror(model) if side == "right" else _set_side(model, side)


def _set_side(model: BoneModel, side: str) -> BoneModel:
    if side not in ("left", "right"):
        raise ValueError(f"side must be left or right, got {side!r}")
    model.side = side
    return model


def procedural_knee(seed: int, side: str, sex: str) -> tuple[BoneModel, BoneModel]:
    """Femur and tibia of one simulated subject; women are on average about 8% smaller."""
    rng = np.random.default_rng(seed)
    scale = float(rng.normal(0.92 if sex == "F" else 1.0, 0.04))
    femur = procedural_femur(rng, side, scale)
    tibia = procedural_tibia(rng, side, scale)
    femur.side = tibia.side = side
    return femur, tibia


# ------------------------------------------------------------------ real meshes
VSD_KNEE_PICKS = {"MEC": "medial_epicondyle", "LEC": "lateral_epicondyle", "DMC": "distal_medial_condyle",
                  "DLC": "distal_lateral_condyle", "PMC": "posterior_medial_condyle",
                  "PLC": "posterior_lateral_condyle", "ICN": "knee_centre"}


def read_vsd_landmarks(path: str | Path, subject: str | None = None) -> tuple[dict, dict]:
    """VSD rater picks (``femur_landmarks_5raters.json``): (mean point per knee landmark,
    all picks per landmark as (n,4) rows ``rater, x, y, z``). Names are mapped to this project's ids."""
    data = json.loads(Path(path).read_text())
    subj = data[subject] if subject else next(iter(data.values()))
    means, picks = {}, {}
    for long_name, entries in subj["landmarks"].items():
        abbrev = long_name.rsplit("(", 1)[-1].rstrip(")").strip()
        if abbrev in VSD_KNEE_PICKS:
            pts = np.array([[e.get("rater", 0), *e["xyz_mm"]] for e in entries], float)
            means[VSD_KNEE_PICKS[abbrev]] = pts[:, 1:].mean(axis=0)
            picks[VSD_KNEE_PICKS[abbrev]] = pts
    return means, picks


# Patient axes of the CT frames met in practice: DICOM/VSD meshes are LPS (+x left, +z superior);
# OpenSim/JAM meshes have +x anterior, +y superior, +z right.
CT_FRAMES = {"LPS": {"superior": (0.0, 0.0, 1.0), "right": (-1.0, 0.0, 0.0)},
             "OpenSim": {"superior": (0.0, 1.0, 0.0), "right": (0.0, 0.0, 1.0)}}


def _knee_frame(v: np.ndarray, bone: str, side: str, lm: dict, ct_frame: str) -> np.ndarray:
    """Estimate ``T_anat_model`` (RAS at the knee) for a real bone: shaft axis by PCA oriented
    superior, the knee end (the femur's inferior end, the tibia's superior end), patient right
    from the epicondyle picks when known, else from the CT frame's convention."""
    axes = CT_FRAMES[ct_frame]
    sup, right = np.array(axes["superior"]), np.array(axes["right"])
    c = v.mean(axis=0)
    _, _, vt = np.linalg.svd(v - c, full_matrices=False)
    z = vt[0] * np.sign(vt[0] @ sup or 1.0)
    along = (v - c) @ z
    knee_end = v[along < along.min() + 40] if bone == "femur" else v[along > along.max() - 25]
    origin = knee_end.mean(axis=0)
    if bone == "femur" and "medial_epicondyle" in lm and "lateral_epicondyle" in lm:
        medial = lm["medial_epicondyle"] - lm["lateral_epicondyle"]
        x = medial if side == "left" else -medial          # medial is patient-right on a left knee
        origin = lm.get("knee_centre", origin)
    else:
        x = right
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)                                       # S x R = A
    R = np.stack([x, y, z])                                  # rows: anatomical axes in model coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ origin
    if bone == "tibia":
        top = v[along > along.max() - 3]
        T[2, 3] = -(R @ top.mean(axis=0))[2]
    return T


def load_real_bone(path: str | Path, bone: str, side: str, units: str | None = None,
                   landmarks_file: str | Path | None = None, ct_frame: str = "LPS") -> BoneModel:
    """A real mesh (CT frame) as a BoneModel: mm, anatomical frame estimated, landmarks from the
    landmark file where it has them, else defined geometrically in the estimated frame."""
    mesh = load_mesh_mm(path, units)
    if len(mesh.split(only_watertight=False)) > 1:
        mesh = max(mesh.split(only_watertight=False), key=lambda m: len(m.faces))
    v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    lm, raters = {}, {}
    if landmarks_file is not None and bone == "femur":
        lm, raters = read_vsd_landmarks(landmarks_file)
    T = _knee_frame(v, bone, side, lm, ct_frame)
    T_inv = np.linalg.inv(T)
    anat = v @ T[:3, :3].T + T[:3, 3]
    flip = np.diag([-1.0, 1.0, 1.0]) if side == "right" else np.eye(3)   # medial to +x
    geo = {k: np.asarray(p) @ flip for k, p in _geometric_landmarks(anat @ flip, bone).items()}
    for name, p in geo.items():
        if name not in lm:
            lm[name] = np.asarray(p) @ T_inv[:3, :3].T + T_inv[:3, 3]
    return BoneModel(bone, side, v, f, lm, T_anat_model=T, source=str(path), landmark_raters=raters)


def _geometric_landmarks(a: np.ndarray, bone: str) -> dict:
    """Landmarks from vertices ``a`` in the anatomical frame (RAS at the knee). Medial is +x for
    both sides here because callers mirror right knees' x before and after."""
    def ext(mask, axis, sign):
        sel = a[mask] if mask.any() else a
        return sel[np.argmax(sign * sel[:, axis])]

    if bone == "femur":
        low = a[:, 2] < 25
        med, lat = low & (a[:, 0] > 10), low & (a[:, 0] < -10)
        kc = _snap(a, np.array([0.0, -5.0, 0.0]))[0]
        front = ext(low & (np.abs(a[:, 0]) < 4), 1, +1)
        return {"knee_centre": kc, "whitesides_line": np.stack([kc, front]),
                "medial_epicondyle": ext(low, 0, +1), "lateral_epicondyle": ext(low, 0, -1),
                "anterior_cortex": ext((a[:, 2] > 50) & (a[:, 2] < 80) & (np.abs(a[:, 0]) < 5), 1, +1),
                "distal_medial_condyle": ext(med, 2, -1), "distal_lateral_condyle": ext(lat, 2, -1),
                "posterior_medial_condyle": ext(med, 1, -1), "posterior_lateral_condyle": ext(lat, 1, -1)}
    top = a[:, 2] > -8
    mid = np.abs(a[:, 0]) < 5
    return {"knee_centre": _snap(a, np.array([0.0, 0.0, 5.0]))[0],
            "ap_axis": np.stack([ext(top & mid, 1, -1), ext(mid & (a[:, 2] < -15) & (a[:, 2] > -60), 1, +1)]),
            "medial_plateau": ext(top & (a[:, 0] > 12) & (a[:, 0] < 25), 2, +1),
            "lateral_plateau": ext(top & (a[:, 0] < -12) & (a[:, 0] > -25), 2, +1)}


def write_landmarks(path: str | Path, model: BoneModel) -> Path:
    """One bone's landmark block (the format of :mod:`kneenav_pipeline.lib.landmarks.definitions`)."""
    from ..lib.atomic import write_text_atomic

    return write_text_atomic(path, json.dumps(model.landmarks_json(), indent=1))
