"""Headless CPU rendering of the scene with open3d's RaycastingScene.

One ray per pixel (z = 1 in the camera frame, so the hit distance is the z-depth). Color: per-
material albedo with a 3D procedural texture fixed to each object, Lambert + Blinn-Phong
specular under a moving surgical lamp and a camera-mounted fill light, sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import zlib

import numpy as np

from ..lib.camera import Intrinsics
from .scene import KneeScene, SceneObject

MATERIALS = {  # albedo, specular strength, shininess
    "bone": ((0.86, 0.80, 0.66), 0.55, 40.0),
    "cartilage": ((0.84, 0.86, 0.90), 0.8, 60.0),
    "tissue": ((0.62, 0.20, 0.17), 0.35, 25.0),
    "patella": ((0.84, 0.82, 0.74), 0.5, 40.0),
    "meniscus": ((0.86, 0.80, 0.74), 0.7, 50.0),       # white-pink fibrocartilage, wet
    "fat": ((0.88, 0.74, 0.42), 0.45, 30.0),           # the infrapatellar fat pad
    "metal": ((0.66, 0.67, 0.70), 1.2, 80.0),
    "glove": ((0.86, 0.78, 0.58), 0.25, 15.0),
    "drape": ((0.20, 0.42, 0.55), 0.02, 5.0),
    "marker": ((1.0, 1.0, 1.0), 0.05, 10.0),
    "matte_bone": ((0.90, 0.88, 0.82), 0.04, 6.0),     # the thesis's matt-painted dry femur
    "wall": ((0.82, 0.82, 0.80), 0.02, 5.0),
}


@dataclass
class RayHits:
    z_mm: np.ndarray          # (H,W) z-depth, inf where nothing is hit
    obj: np.ndarray           # (H,W) int index into the frame's object list, -1 none
    normal: np.ndarray        # (H,W,3) world normals, facing the camera
    point: np.ndarray         # (H,W,3) world points
    view: np.ndarray          # (H,W,3) unit vectors from the point to the camera


def _noise3(p: np.ndarray, seed: int, scales=(9.0, 3.5, 1.3)) -> np.ndarray:
    """Band-limited 3D texture in [-1, 1]: sums of random plane waves (deterministic per seed)."""
    rng = np.random.default_rng(seed)
    out = np.zeros(p.shape[:-1])
    for s in scales:
        for _ in range(3):
            k = rng.normal(size=3)
            k *= 2 * np.pi / (s * np.linalg.norm(k))
            out += np.sin(p @ k + rng.uniform(0, 2 * np.pi)) / (3 * len(scales))
    return out * 1.6


def _articular(obj: SceneObject, local: np.ndarray) -> np.ndarray:
    """Bone points (object frame) under articular cartilage: distal femur, proximal tibia."""
    anat = local @ obj.T_parent_obj[:3, :3].T + obj.T_parent_obj[:3, 3]   # anatomical frame
    return (anat[:, 2] < 6.0) if obj.label == 1 else (anat[:, 2] > -5.0)


def _wound_and_fat(obj: SceneObject, local: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Tissue points inside the surgical opening, and the fat among them."""
    wound = obj.wound(local) if obj.wound else np.full(len(local), 10.0)
    inside = np.abs(wound) < 4.0
    return inside, (_noise3(local, seed + 3) > 0.35) & inside


def labels_from_hits(obj_index: np.ndarray, active) -> np.ndarray:
    """(H,W) uint8 ground-truth classes (0 background, 1 femur, 2 tibia) of the objects the rays
    hit (``RayHits.obj``, indices into the frame's ``active`` objects)."""
    lut = np.array([o.label for o, _ in active] + [0], dtype=np.uint8)
    return lut[np.where(obj_index >= 0, obj_index, len(active))]


class FrameRenderer:
    """Renders one time step: builds the ray-casting scene from the active objects' world poses."""

    def __init__(self, scene: KneeScene):
        self.scene = scene

    def build(self, t: float):
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        active: list[tuple[SceneObject, np.ndarray]] = []
        for obj in self.scene.objects:
            T = self.scene.T_world_obj(obj, t)
            if T is None:
                continue
            v = obj.vertices @ T[:3, :3].T + T[:3, 3]
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(obj.faces.astype(np.int32))
            rc.add_triangles(mesh)
            active.append((obj, T))
        return rc, active

    @staticmethod
    def cast(rc, intr: Intrinsics, T_world_cam: np.ndarray) -> RayHits:
        """One ray per pixel from the camera at ``T_world_cam``: (4, 4), or (H, 4, 4) for a
        rolling shutter (each image row seen from the camera pose at that row's exposure)."""
        import open3d as o3d

        d_cam = intr.pixel_rays()
        T = np.asarray(T_world_cam, np.float64)
        if T.ndim == 3:
            d_world = np.einsum("hij,hwj->hwi", T[:, :3, :3], d_cam)
            o = np.broadcast_to(T[:, None, :3, 3], d_world.shape)
        else:
            d_world = d_cam @ T[:3, :3].T
            o = np.broadcast_to(T[:3, 3], d_world.shape)
        rays = np.concatenate([o, d_world], axis=-1).astype(np.float32)
        ans = rc.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        invalid = gid == int(rc.INVALID_ID)
        gid[invalid] = -1
        t[invalid] = np.inf
        n = ans["primitive_normals"].numpy().astype(np.float64)
        point = o + d_world * np.where(np.isfinite(t), t, 0.0)[..., None]
        view = -d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)
        flip = np.sum(n * view, axis=-1) < 0
        n[flip] *= -1
        return RayHits(t, gid, n, point, view)

    def shade(self, hits: RayHits, active, t: float, lamp_world: np.ndarray, rng: np.random.Generator,
              cam_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H,W,3) uint8 RGB and (H,W) specular intensity."""
        look = self.scene.look
        H, W = hits.obj.shape
        albedo = np.zeros((H, W, 3))
        ks = np.zeros((H, W))
        shin = np.full((H, W), 10.0)
        for idx, (obj, T) in enumerate(active):
            sel = hits.obj == idx
            if not sel.any():
                continue
            local = (hits.point[sel] - T[:3, 3]) @ T[:3, :3]
            base, k, s = MATERIALS[obj.material]
            base = np.array(base, float)
            seed = zlib.crc32(obj.name.encode())
            tex = _noise3(local, seed)
            col = np.tile(base, (len(local), 1))
            if obj.material == "bone":
                artic = _articular(obj, local)
                col[artic] = MATERIALS["cartilage"][0]
                blood = _noise3(local * 0.6, seed + 7) > 0.45
                col[blood] = col[blood] * 0.5 + np.array([0.55, 0.06, 0.05]) * 0.5
                col *= (1.0 + 0.10 * tex)[:, None]
            elif obj.material == "tissue":
                inside, fat = _wound_and_fat(obj, local, seed)
                col[~inside] = look.skin_rgb
                col[fat] = (0.88, 0.74, 0.42)
                blood = (_noise3(local * 1.3, seed + 5) > 0.3) & inside
                col[blood] = (0.38, 0.03, 0.03)
                col *= (1.0 + 0.15 * tex)[:, None]
            elif obj.material == "glove":
                col[:] = look.glove_rgb
                col *= (1.0 + 0.05 * tex)[:, None]
            elif obj.material == "drape":
                col[:] = look.drape_rgb
                col *= (1.0 + 0.12 * np.sin(local[:, 0] * 1.7) * np.sin(local[:, 1] * 1.7) + 0.1 * tex)[:, None]
            elif obj.material == "marker":
                col = self._marker_color(obj, local)
            else:
                col *= (1.0 + 0.06 * tex)[:, None]
            albedo[sel] = col
            ks[sel] = k
            shin[sel] = s
        hit = hits.obj >= 0
        n, view = hits.normal, hits.view
        lamp_dir = lamp_world - hits.point
        lamp_dir /= np.linalg.norm(lamp_dir, axis=-1, keepdims=True)
        gain = look.light_gain * (1.0 + 0.15 * np.sin(0.7 * t + 1.0))
        diff = np.clip(np.sum(n * lamp_dir, axis=-1), 0, None) * gain
        fill = np.clip(np.sum(n * view, axis=-1), 0, None) * 0.35
        half = lamp_dir + view
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        spec = ks * np.clip(np.sum(n * half, axis=-1), 0, None) ** shin * gain
        rgb = albedo * (0.18 + 0.75 * diff + fill)[..., None] + spec[..., None] * 0.9
        rgb[~hit] = np.array(look.drape_rgb) * 0.3
        rgb = np.clip(rgb, 0, 1) ** (1 / 1.2)
        rgb = rgb * 255.0 + rng.normal(0, 2.0, size=rgb.shape)
        return np.clip(rgb, 0, 255).astype(np.uint8), np.where(hit, spec, 0.0)

    @staticmethod
    def subsurface_bias_mm(hits: RayHits, active, tissue_mm: float, cartilage_mm: float) -> np.ndarray:
        """(H, W) depth bias of translucent materials (the projected IR pattern scatters under
        the surface, so stereo matches it too far): ``tissue_mm`` on soft tissue and fat,
        ``cartilage_mm`` on articular cartilage, 0 elsewhere."""
        out = np.zeros(hits.obj.shape)
        for idx, (obj, T) in enumerate(active):
            if obj.material not in ("bone", "tissue", "meniscus", "fat"):
                continue
            sel = hits.obj == idx
            if not sel.any():
                continue
            if obj.material != "bone":
                out[sel] = tissue_mm
            else:
                local = (hits.point[sel] - T[:3, 3]) @ T[:3, :3]
                out[sel] = np.where(_articular(obj, local), cartilage_mm, 0.0)
        return out

    @staticmethod
    def _marker_color(obj: SceneObject, local: np.ndarray) -> np.ndarray:
        tex = obj.marker_texture
        S = tex.shape[0]
        half = obj.plate_mm / 2
        front = local[:, 2] > -0.3
        col = np.full((len(local), 3), 0.85)
        u = np.clip(((local[:, 0] + half) / obj.plate_mm * S).astype(int), 0, S - 1)
        v = np.clip(((half - local[:, 1]) / obj.plate_mm * S).astype(int), 0, S - 1)
        val = tex[v, u] / 255.0 * 0.92 + 0.04
        col[front] = val[front, None]
        return col
