"""The BOP 2019 pose-error functions and Average Recall, from their published definitions
(Hodan et al., "BOP Challenge 2020 on 6D Object Localization", ECCV-W 2020, section 2.2).

* MSSD (mm): min over the object's symmetries S of the max over model points x of
  ||P_est x - P_gt S x||. Correct below theta * diameter, theta in 0.05..0.50.
* MSPD (px): the same distance between the points' image projections. Correct below
  r * width / 640, r in 5..50 px.
* VSD: the distance maps (camera centre to surface, mm) of the model rendered at both poses are
  compared where the object is visible in the test depth image (visibility tolerance
  delta = 15 mm); e = 1 - (pixels visible in both whose distances differ by < tau) / (pixels
  visible in either), tau in 0.05..0.50 * diameter; correct below theta in 0.05..0.50.
* AR per error: the recall of the targets (``test_targets_bop19.json``; ground-truth instances
  at least 10 % visible) averaged over the thresholds (over tau x theta for VSD); a target counts
  as found at one threshold when an estimate of its object (the top ``inst_count`` by score) is
  matched to it with an error below the threshold, each estimate and instance matched at most
  once, greedily by score. AR = mean of AR_VSD, AR_MSSD, AR_MSPD.
"""

from __future__ import annotations

import numpy as np

from ..camera import Intrinsics

MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)          # x diameter
MSPD_THRESHOLDS_PX = np.arange(5, 51, 5)                 # x width / 640
VSD_TAUS = np.arange(0.05, 0.51, 0.05)                   # x diameter
VSD_THETAS = np.arange(0.05, 0.51, 0.05)
VSD_DELTA_MM = 15.0
VISIB_GT_MIN = 0.1


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def mssd(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray, symmetries) -> float:
    """Maximum Symmetry-aware Surface Distance (mm); ``points_model``: (N,3) model vertices (mm),
    ``symmetries``: 4x4 model-frame transforms, identity included."""
    est = _apply(T_est, points_model)
    return float(min(np.linalg.norm(est - _apply(T_gt @ S, points_model), axis=1).max() for S in symmetries))


def mspd(T_est: np.ndarray, T_gt: np.ndarray, points_model: np.ndarray, symmetries, intr: Intrinsics) -> float:
    """Maximum Symmetry-aware Projection Distance (px)."""
    est = intr.project(_apply(T_est, points_model))
    return float(min(np.linalg.norm(est - intr.project(_apply(T_gt @ S, points_model)), axis=1).max()
                     for S in symmetries))


def distance_map(depth_mm: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H,W) distance from the camera centre (mm) of each pixel's z-depth (mm); 0 stays 0."""
    return np.asarray(depth_mm, float) * np.linalg.norm(intr.pixel_rays(), axis=-1)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    # BOP19 visibility: rendered, and not behind the measured surface by more than delta (a
    # pixel without a measurement counts as visible)
    return (dist_model > 0) & ((dist_model - dist_test <= delta) | (dist_test == 0))


def vsd(dist_est: np.ndarray, dist_gt: np.ndarray, dist_test: np.ndarray, diameter_mm: float,
        taus=VSD_TAUS, delta_mm: float = VSD_DELTA_MM) -> np.ndarray:
    """Visible Surface Discrepancy, one error per tau (x diameter), from the distance maps (mm) of
    the model at the estimated and true poses and of the test depth image."""
    visib_gt = _visible(dist_test, dist_gt, delta_mm)
    visib_est = _visible(dist_test, dist_est, delta_mm) | (visib_gt & (dist_est > 0))
    inter, union = visib_gt & visib_est, visib_gt | visib_est
    n_union = int(union.sum())
    if n_union == 0:
        return np.ones(len(taus))
    diff = np.abs(dist_gt[inter] - dist_est[inter]) / diameter_mm
    n_comp = n_union - int(inter.sum())
    return np.array([(int((diff >= tau).sum()) + n_comp) / n_union for tau in taus])


def match_and_recall(errors: dict, targets: list[dict], thresholds) -> np.ndarray:
    """Recall of ``targets`` at each threshold.

    ``errors``: {(scene_id, im_id, obj_id): (scores (E,), errors (E, G) or (E, G, T) against the G
    counted ground-truth instances of that object)}; ``targets``: dicts with scene_id, im_id,
    obj_id, inst_count (instances that count). ``thresholds``: (T,) for (E, G) errors, or the
    thresholds of the last axis otherwise, where each error cell holds one error per threshold
    set (VSD: one per tau)."""
    thresholds = np.asarray(thresholds, float)
    found = None
    total = 0
    for tg in targets:
        key = (tg["scene_id"], tg["im_id"], tg["obj_id"])
        total += tg["inst_count"]
        if key not in errors:
            continue
        scores, err = errors[key]
        order = np.argsort(-np.asarray(scores, float), kind="stable")[: tg["inst_count"]]
        err = np.asarray(err, float)[order]
        hits = _greedy(err, thresholds)
        found = hits if found is None else found + hits
    if total == 0 or found is None:            # nothing to find, or nothing estimated
        return np.zeros(len(thresholds))
    return found / total


def _greedy(err: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Matched instances per threshold: estimates in score order each take the free instance of
    least error if it is below the threshold. ``err`` (E, G) or (E, G, K); result (T,) or (K, T)."""
    if err.ndim == 2:
        err = err[..., None]
    E, G, K = err.shape
    out = np.zeros((K, len(thresholds)))
    for k in range(K):
        for j, th in enumerate(thresholds):
            taken = np.zeros(G, bool)
            for e in range(E):
                cand = np.where(~taken & (err[e, :, k] < th), err[e, :, k], np.inf)
                if np.isfinite(cand).any():
                    taken[int(np.argmin(cand))] = True
            out[k, j] = taken.sum()
    return out[0] if K == 1 else out
