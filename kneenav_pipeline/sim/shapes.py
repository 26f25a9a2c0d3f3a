"""Small triangle-mesh builders for the scene (mm): boxes, capsules, plates, implicit meshes."""

from __future__ import annotations

import numpy as np

from .bones import _capsule, _ellipsoid, _mesh_sdf, _smax, _smin  # noqa: F401  (re-exported SDF kit)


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
    return _mesh_sdf(sdf, np.asarray(lo, float), np.asarray(hi, float), voxel)


def gloved_hand(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A coarse gloved hand: palm ellipsoid and four fingers + thumb as capsules; fingers along +z."""
    spread = rng.uniform(0.0, 0.25)

    def sdf(p):
        d = _ellipsoid(p, np.array([0, 0, 0.0]), np.array([42.0, 14.0, 48.0]))
        for k, x in enumerate((-27.0, -9.0, 9.0, 27.0)):
            tip = np.array([x * (1 + spread), -8.0 * k / 3, 95.0 - abs(x) * 0.6])
            d = _smin(d, _capsule(p, np.array([x, 0, 35.0]), tip, 8.0), 6.0)
        d = _smin(d, _capsule(p, np.array([38.0, 0, 5.0]), np.array([70.0, -12.0, 45.0]), 9.0), 6.0)
        return d

    return implicit(sdf, [-60, -30, -55], [85, 25, 110], 4.0)
