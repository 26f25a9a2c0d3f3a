"""Small triangle-mesh builders for the scene (mm): boxes, capsules, plates, implicit meshes."""

from __future__ import annotations

import numpy as np



# ------------------------------------------------------------------ implicit primitives (SDF, mm)
def ellipsoid_sdf(p, c, r):
    """Approximate signed distance (mm) of points ``p`` (...,3) to the ellipsoid centred at ``c`` with semi-axes ``r``."""
    q = (p - c) / r
    k = np.linalg.norm(q, axis=-1)
    return (k - 1.0) * np.min(r)


def capsule_sdf(p, a, b, r):
    """Signed distance (mm) to the capsule of radius ``r`` around the segment a-b."""
    pa, ba = p - a, b - a
    h = np.clip((pa @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1) - r


def smooth_min(a, b, k):
    """Polynomial smooth minimum of two SDFs (a union with blend radius ``k`` mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def smooth_max(a, b, k):
    """Smooth maximum of two SDFs (an intersection, or with -b a subtraction; blend ``k`` mm)."""
    return -smooth_min(-a, -b, k)


def mesh_from_sdf(sdf, lo, hi, voxel):
    """(vertices, faces) of the zero level of ``sdf`` sampled on a ``voxel`` mm grid from ``lo`` to ``hi`` (marching cubes)."""
    from skimage.measure import marching_cubes

    axes = [np.arange(lo[i], hi[i] + voxel, voxel) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    vol = sdf(grid.reshape(-1, 3)).reshape(grid.shape[:3])
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(voxel,) * 3)
    verts += np.asarray(lo, float)
    return verts, faces.astype(np.int64)


def box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box centred at the origin with half extents ``half`` (3,), outward faces."""
    hx, hy, hz = half
    v = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    return v, f


def cylinder(radius: float, length: float, sections: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder along +z from z=0 to z=length."""
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    v = np.vstack([np.c_[ring, np.zeros(sections)], np.c_[ring, np.full(sections, length)],
                   [[0, 0, 0], [0, 0, length]]])
    f = []
    for i in range(sections):
        j = (i + 1) % sections
        f += [[i, j, sections + j], [i, sections + j, sections + i],
              [2 * sections, j, i], [2 * sections + 1, sections + i, sections + j]]
    return v, np.array(f, np.int64)


def plate(size: float, thickness: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """A square plate in the xy plane, front face at z = 0 facing +z."""
    v, f = box(np.array([size / 2, size / 2, thickness / 2]))
    return v - np.array([0, 0, thickness / 2]), f


def implicit(sdf, lo, hi, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes mesh of ``sdf`` (negative inside) over the box [lo, hi]."""
    return mesh_from_sdf(sdf, np.asarray(lo, float), np.asarray(hi, float), voxel)


def gloved_hand(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A coarse gloved hand: palm ellipsoid and four fingers + thumb as capsules; fingers along +z."""
    spread = rng.uniform(0.0, 0.25)

    def sdf(p):
        d = ellipsoid_sdf(p, np.array([0, 0, 0.0]), np.array([42.0, 14.0, 48.0]))
        for k, x in enumerate((-27.0, -9.0, 9.0, 27.0)):
            tip = np.array([x * (1 + spread), -8.0 * k / 3, 95.0 - abs(x) * 0.6])
            d = smooth_min(d, capsule_sdf(p, np.array([x, 0, 35.0]), tip, 8.0), 6.0)
        d = smooth_min(d, capsule_sdf(p, np.array([38.0, 0, 5.0]), np.array([70.0, -12.0, 45.0]), 9.0), 6.0)
        return d

    return implicit(sdf, [-60, -30, -55], [85, 25, 110], 4.0)
