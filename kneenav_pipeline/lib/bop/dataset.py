"""A BOP-format dataset on disk (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md).

Layout read here (one dataset folder, e.g. ``lmo/``)::

    models[_eval]/obj_OOOOOO.ply, models_info.json      mesh (mm), diameter, symmetries
    camera.json                                           default camera
    test/SSSSSS/scene_camera.json                         per image: cam_K (3x3 row-major), depth_scale
    test/SSSSSS/scene_gt.json                             per image: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
    test/SSSSSS/scene_gt_info.json                        per image: [{bbox_visib, px_count_*, visib_fract}]
    test/SSSSSS/rgb/IIIIII.png, depth/IIIIII.png          images; depth in units of depth_scale mm
    test_targets_bop19.json                               [{scene_id, im_id, obj_id, inst_count}]

Poses are model-to-camera: x_cam = R x_model + t, t in mm (BOP convention).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..errors import InputError


@dataclass(frozen=True)
class ObjectInfo:
    """One object model: ``diameter_mm``, and its symmetries as a list of 4x4 model-frame
    transforms (identity first; discrete ones as given, continuous ones sampled every
    ``continuous_step_deg``, as bop_toolkit's ``get_symmetry_transformations``)."""

    obj_id: int
    diameter_mm: float
    symmetries: tuple[np.ndarray, ...]
    model_path: Path


@dataclass(frozen=True)
class GtInstance:
    obj_id: int
    T_cam_model: np.ndarray          # 4x4, mm
    visib_fract: float | None = None


@dataclass
class BopImage:
    scene_id: int
    im_id: int
    K: np.ndarray                    # 3x3
    depth_scale: float               # mm per depth unit
    gt: list[GtInstance] = field(default_factory=list)
    rgb_path: Path | None = None
    depth_path: Path | None = None
    width: int = 640                 # px, from the image files (else camera.json)
    height: int = 480

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, float(self.K[0, 0]), float(self.K[1, 1]), float(self.K[0, 2]),
                          float(self.K[1, 2]))

    def depth_mm(self) -> np.ndarray | None:
        """(H,W) float32 depth in mm (0 = no measurement), or None when the image has no depth."""
        if self.depth_path is None:
            return None
        import cv2

        raw = cv2.imread(str(self.depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise InputError(f"depth image {self.depth_path} cannot be read as a 16-bit single-channel PNG")
        return raw.astype(np.float32) * np.float32(self.depth_scale)

    def rgb(self) -> np.ndarray | None:
        if self.rgb_path is None:
            return None
        import cv2

        bgr = cv2.imread(str(self.rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"image {self.rgb_path} cannot be read")
        return bgr[..., ::-1].copy()


def _read_json(path: Path):
    if not path.is_file():
        raise InputError(f"BOP file {path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"BOP file {path} is not valid JSON: {e}") from None


def pose_matrix(R, t) -> np.ndarray:
    """4x4 from a row-major 3x3 rotation (9 values) and a translation (3 values, mm)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, float).reshape(3, 3)
    T[:3, 3] = np.asarray(t, float).reshape(3)
    return T


def symmetry_transforms(info: dict, continuous_step_deg: float = 5.0) -> list[np.ndarray]:
    """The symmetry transforms of one ``models_info.json`` entry (identity first)."""
    from ..camera import make_T, rotation_about

    out = [np.eye(4)]
    discrete = [np.asarray(m, float).reshape(4, 4) for m in info.get("symmetries_discrete", [])]
    continuous = info.get("symmetries_continuous", [])
    conts = [np.eye(4)]
    for c in continuous:
        axis = np.asarray(c["axis"], float)
        offset = np.asarray(c.get("offset", [0, 0, 0]), float)
        for k in range(1, int(round(360.0 / continuous_step_deg))):
            R = rotation_about(axis, k * continuous_step_deg)
            conts.append(make_T(R, offset - R @ offset))
    for d in [np.eye(4), *discrete]:
        for c in conts:
            S = d @ c
            if not any(np.allclose(S, o) for o in out):
                out.append(S)
    return out


class BopDataset:
    """A BOP dataset folder; ``split`` is the images' folder (``test``)."""

    def __init__(self, root: str | Path, split: str = "test", models: str = "models"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"BOP dataset folder {self.root} does not exist")
        self.split_dir = self.root / split
        self.models_dir = self.root / models
        if not self.split_dir.is_dir():
            raise InputError(f"BOP dataset {self.root} has no {split}/ folder")
        if not (self.models_dir / "models_info.json").is_file():
            raise InputError(f"BOP dataset {self.root} has no {models}/models_info.json")

    @cached_property
    def objects(self) -> dict[int, ObjectInfo]:
        """{obj_id: ObjectInfo} of the models with a mesh file (models_info.json may list more)."""
        info = _read_json(self.models_dir / "models_info.json")
        out = {}
        for key, entry in info.items():
            oid = int(key)
            path = self.models_dir / f"obj_{oid:06d}.ply"
            if "diameter" not in entry:
                raise InputError(f"{self.models_dir / 'models_info.json'}: object {oid} has no diameter")
            out[oid] = ObjectInfo(oid, float(entry["diameter"]), tuple(symmetry_transforms(entry)), path)
        return out

    def mesh(self, obj_id: int):
        """The object's mesh (trimesh, mm; vertex colours kept)."""
        import trimesh

        path = self.objects[obj_id].model_path if obj_id in self.objects else None
        if path is None or not path.is_file():
            raise InputError(f"BOP dataset {self.root}: no model file for object {obj_id}")
        return trimesh.load(path, force="mesh", process=False)

    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def images(self, scene_id: int) -> list[BopImage]:
        """Every annotated image of a scene, with its ground truth and the image files that exist."""
        d = self.split_dir / f"{scene_id:06d}"
        cams = _read_json(d / "scene_camera.json")
        gts = _read_json(d / "scene_gt.json")
        info_path = d / "scene_gt_info.json"
        infos = _read_json(info_path) if info_path.is_file() else {}
        out = []
        for key in sorted(cams, key=int):
            cam = cams[key]
            if "cam_K" not in cam:
                raise InputError(f"{d / 'scene_camera.json'}: image {key} has no cam_K")
            K = np.asarray(cam["cam_K"], float).reshape(3, 3)
            gt = []
            for j, g in enumerate(gts.get(key, [])):
                vis = infos.get(key, [{}] * (j + 1))[j].get("visib_fract") if key in infos else None
                gt.append(GtInstance(int(g["obj_id"]), pose_matrix(g["cam_R_m2c"], g["cam_t_m2c"]), vis))
            im = int(key)
            rgb, depth = d / "rgb" / f"{im:06d}.png", d / "depth" / f"{im:06d}.png"
            img = BopImage(scene_id, im, K, float(cam.get("depth_scale", 1.0)), gt,
                           rgb if rgb.is_file() else None, depth if depth.is_file() else None)
            if img.rgb_path is not None or img.depth_path is not None:
                import cv2

                probe = cv2.imread(str(img.rgb_path or img.depth_path), cv2.IMREAD_UNCHANGED)
                if probe is not None:
                    img.height, img.width = probe.shape[:2]
            else:
                default = self.root / "camera.json"
                if default.is_file():
                    c = _read_json(default)
                    img.width, img.height = int(c.get("width", 640)), int(c.get("height", 480))
            out.append(img)
        return out

    def targets(self, name: str = "test_targets_bop19.json") -> list[dict]:
        """[{scene_id, im_id, obj_id, inst_count}] of the benchmark's targets."""
        rows = _read_json(self.root / name)
        for r in rows:
            missing = {"scene_id", "im_id", "obj_id", "inst_count"} - set(r)
            if missing:
                raise InputError(f"{self.root / name}: a target lacks {sorted(missing)[0]}")
        return [{k: int(r[k]) for k in ("scene_id", "im_id", "obj_id", "inst_count")} for r in rows]
