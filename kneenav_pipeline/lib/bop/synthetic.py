"""Training images for the BOP instance masks: the dataset's coloured models rendered at random
poses over real photographs, as the thesis composited rendered objects on NYU frames.

Each image places 3-6 of the objects at 500-1400 mm (the test range of LM-O) in random
orientations, some overlapping, lit by a random Lambertian light; the label is the front-most
object's class (1..K in ``obj_ids`` order, 0 = background). The backgrounds are random crops of
real RGB frames (``../shared/data/rgbd``), flipped and colour-jittered.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from .estimate import ObjectModel


def vertex_colors(mesh) -> np.ndarray:
    """(V,3) float RGB in [0,1] of a mesh's vertices (grey when it has none)."""
    vc = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    if vc is None or len(vc) != len(mesh.vertices):
        return np.full((len(mesh.vertices), 3), 0.6)
    return np.asarray(vc, float)[:, :3] / 255.0


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()


def render_scene(models: list[ObjectModel], poses: list[np.ndarray], intr: Intrinsics, light_cam: np.ndarray,
                 ambient: float = 0.35) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H,W,3) float in [0,1], index (H,W) int: -1 background, else the object's position
    in ``models``, depth (H,W) mm) of posed coloured meshes, z-buffered by one ray cast."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for m, T in zip(models, poses):
        v = np.asarray(m.mesh.vertices, float) @ T[:3, :3].T + T[:3, 3]
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(m.mesh.faces, np.uint32)))
    rays = intr.pixel_rays().astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([np.zeros_like(rays), rays], -1)))
    t = hit["t_hit"].numpy()
    geom = hit["geometry_ids"].numpy().astype(np.int64)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy()
    nrm = hit["primitive_normals"].numpy()
    ok = np.isfinite(t)
    index = np.where(ok, geom, -1)
    rgb = np.zeros(t.shape + (3,))
    for k, m in enumerate(models):
        sel = index == k
        if not sel.any():
            continue
        faces = np.asarray(m.mesh.faces)[prim[sel]]
        col = vertex_colors(m.mesh)
        w1, w2 = uv[sel][:, 0:1], uv[sel][:, 1:2]
        albedo = (1 - w1 - w2) * col[faces[:, 0]] + w1 * col[faces[:, 1]] + w2 * col[faces[:, 2]]
        n = nrm[sel]
        n = n * np.where(np.einsum("ij,ij->i", n, rays[sel])[:, None] > 0, -1.0, 1.0)    # face the camera
        lam = np.clip(n @ light_cam, 0.0, None)[:, None]
        rgb[sel] = albedo * (ambient + (1 - ambient) * lam)
    return rgb, index, np.where(ok, t, 0.0)


def _background(paths: list[Path], rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    import cv2

    H, W = size
    img = cv2.imread(str(paths[int(rng.integers(len(paths)))]), cv2.IMREAD_COLOR)[..., ::-1].astype(float) / 255.0
    h, w = img.shape[:2]
    s = rng.uniform(0.5, 1.0)
    ch, cw = int(h * s), int(w * s)
    y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    img = cv2.resize(img[y:y + ch, x:x + cw], (W, H), interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        img = img[:, ::-1]
    return np.clip(img * rng.uniform(0.6, 1.3, 3) + rng.uniform(-0.1, 0.1), 0, 1)


def background_images(folder: str | Path) -> list[Path]:
    """The RGB photographs under ``folder`` (jpg, png, ppm), depth maps excluded."""
    folder = Path(folder)
    out = [p for p in sorted(folder.rglob("*")) if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".ppm")
           and "depth" not in str(p.relative_to(folder)).lower()]
    return out


def synthetic_image(models: list[ObjectModel], intr: Intrinsics, backgrounds: list[Path], rng: np.random.Generator):
    """(rgb uint8 (H,W,3), label uint8 (H,W)) of one training image; label k+1 = ``models[k]``."""
    import cv2

    n = int(rng.integers(min(3, len(models)), min(6, len(models)) + 1))
    pick = rng.choice(len(models), size=n, replace=False)
    poses = []
    for _ in pick:
        z = rng.uniform(500, 1400)
        u, v = rng.uniform(0.1, 0.9) * intr.width, rng.uniform(0.1, 0.9) * intr.height
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [(u - intr.ppx) / intr.fx * z, (v - intr.ppy) / intr.fy * z, z]
        poses.append(T)
    light = rng.normal(size=3)
    light[2] = -abs(light[2]) - 0.5                        # from the camera's side
    rgb, index, _ = render_scene([models[k] for k in pick], poses, intr, light / np.linalg.norm(light),
                                 ambient=rng.uniform(0.25, 0.5))
    bg = _background(backgrounds, rng, (intr.height, intr.width))
    fg = index >= 0
    img = np.where(fg[..., None], rgb, bg)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
    img = np.clip(img + rng.normal(0, 0.015, img.shape), 0, 1)
    label = np.zeros(index.shape, np.uint8)
    label[fg] = pick[index[fg]] + 1
    return (img * 255).astype(np.uint8), label


def write_training_set(models: list[ObjectModel], intr: Intrinsics, backgrounds: list[Path], out_dir: str | Path,
                       count: int, seed: int = 0, progress=None) -> list:
    """``count`` synthetic images as PNG under ``out_dir``; returns training Samples whose labels
    are the arrays (class ids up to the number of objects, which the bone-label PNG reader refuses)."""
    import cv2

    from ..atomic import atomic_path
    from ..segmentation.train import Sample

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    samples = []
    for k in range(count):
        img_path = out_dir / f"{k:05d}_rgb.png"
        rgb, label = synthetic_image(models, intr, backgrounds, rng)
        with atomic_path(img_path) as tmp:
            cv2.imwrite(str(tmp), rgb[..., ::-1])
        samples.append(Sample(img_path, label, f"synthetic/{k}"))
        if progress and ((k + 1) % 50 == 0 or k + 1 == count):
            progress(f"synthetic images: {k + 1}/{count}")
    return samples
