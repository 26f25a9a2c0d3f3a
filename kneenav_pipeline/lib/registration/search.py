"""The global search: the 2 point+normal-sets method (Raposo & Barreto 2017).

Scene bases are drawn in the model table's length band, their invariants looked up in the hashed
model pairs (:mod:`.pairs`), a closed-form pose per match; hypotheses are scored on a fixed random
subset of the scene points (the fraction within 2 x the inlier threshold of the tangent plane of
their nearest model sample, looked up in :attr:`.model.PreparedModel.grid`), first on 30 points for
every hypothesis, then on the whole subset for the best 300; the best ``refine_top`` distinct ones
(5 mm apart) go on to refinement. Camera frame, mm.
"""

from __future__ import annotations

import numpy as np

from . import pairs as P
from .model import PreparedModel
from .params import RegistrationParams


def hypothesis_scores(T: np.ndarray, scene_pts: np.ndarray, grid, threshold_mm: float, spacing_mm: float,
                      chunk: int = 2048) -> np.ndarray:
    """(N,) fraction of ``scene_pts`` within ``threshold_mm`` of the model surface for each of the
    (N,4,4) T_scene_model: the distance to the tangent plane of the nearest model sample in ``grid``
    (:class:`.icp.NearestSampleGrid`, samples ``spacing_mm`` apart; a score, not the reported ratio:
    the distance to the nearest sample itself would count points up to half a spacing off the
    surface out, and rank a flipped pose above the right one on a 20 %-leak D435 view)."""
    R = T[:, :3, :3]
    inv_t = -np.einsum("nji,nj->ni", R, T[:, :3, 3])
    out = np.empty(len(T))
    for s in range(0, len(T), chunk):
        # R^T p for every pose and point as one batched matrix product, (m,3) @ (n,3,3): about 10x
        # an einsum over the same indices (300 poses x 1000 points: 8 against 93 ms)
        local = scene_pts @ R[s:s + chunk] + inv_t[s:s + chunk, None, :]
        d = grid.plane_distance_mm(local.reshape(-1, 3), threshold_mm + spacing_mm)
        out[s:s + chunk] = (d <= threshold_mm).reshape(len(local), -1).mean(axis=1)
    return out


def global_hypotheses(scene_pts: np.ndarray, scene_nrm: np.ndarray, model: PreparedModel,
                      prm: RegistrationParams, rng: np.random.Generator) -> list[np.ndarray]:
    """The best distinct T_scene_model hypotheses (at most ``prm.refine_top``) for the voxelized
    scene (``scene_pts``, ``scene_nrm``: (N,3)); [] when no base finds a matching model pair."""
    n = len(scene_pts)
    # bases: a random first point, and as its partner the first of 16 random points in the length
    # band (uniform over the band's points, as a draw among the first point's band neighbours is)
    first = rng.integers(0, n, prm.bases * 3)
    partners = rng.integers(0, n, (len(first), 16))
    dist = np.linalg.norm(scene_pts[partners] - scene_pts[first][:, None], axis=2)
    in_band = (dist >= prm.band_mm[0]) & (dist <= prm.band_mm[1])
    has = in_band.any(axis=1)
    b1 = first[has][: prm.bases]
    b2 = partners[has, np.argmax(in_band[has], axis=1)][: prm.bases]
    if not len(b1):
        return []
    L, t1, t2, phi, ok = P.invariants(scene_pts[b1], scene_nrm[b1], scene_pts[b2], scene_nrm[b2])
    b1, b2 = b1[ok], b2[ok]
    k, mi, mj = P.lookup(model.table, L[ok], t1[ok], t2[ok], phi[ok], prm.max_hits_per_base, rng)
    if len(k) == 0:
        return []
    T = P.poses_from_matches(scene_pts[b1[k]], scene_nrm[b1[k]], scene_pts[b2[k]], scene_nrm[b2[k]],
                             model.points[mi], model.normals[mi], model.points[mj], model.normals[mj])
    sub = scene_pts[rng.choice(n, min(n, prm.score_points), replace=False)]
    coarse = hypothesis_scores(T, sub[:30], model.grid, 2 * prm.inlier_threshold_mm, prm.model_spacing_mm)
    T = T[np.argsort(-coarse)[:300]]
    scores = hypothesis_scores(T, sub, model.grid, 2 * prm.inlier_threshold_mm, prm.model_spacing_mm)
    picked = []
    for idx in np.argsort(-scores):
        if len(picked) >= prm.refine_top:
            break
        if all(np.linalg.norm(T[idx][:3, 3] - T[j][:3, 3]) > 5 for j in picked):
            picked.append(idx)
    return [T[i] for i in picked]
