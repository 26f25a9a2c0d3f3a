"""Score pose estimates on a BOP dataset: errors of every estimate against the ground truth of its
object in its image, then AR_MSSD, AR_MSPD, AR_VSD (and their mean) over the BOP19 targets."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import metrics as M
from .dataset import BopDataset, BopImage
from .results import Estimate


@dataclass
class BopScores:
    ar_mssd: float
    ar_mspd: float
    ar_vsd: float            # NaN when no target image has depth
    ar: float                # mean of the three (of MSSD and MSPD without depth)
    targets: int             # ground-truth instances that count
    images: int
    estimates: int
    time_per_image_s: float  # mean over the images with estimates (the CSV's time column)
    which_targets: str
    per_object: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "per_object"}


def _counted_gt(img: BopImage, obj_id: int) -> list:
    return [g for g in img.gt if g.obj_id == obj_id and (g.visib_fract is None or g.visib_fract >= M.VISIB_GT_MIN)]


def evaluate(ds: BopDataset, estimates: list[Estimate], *, targets: str = "depth", models: dict | None = None,
             progress=None) -> BopScores:
    """``targets``: "depth" (the BOP19 targets whose image has a depth image; VSD needs one, and a
    depth-based method runs only there) or "all" (every target; VSD over those with depth).
    ``models``: {obj_id: :class:`.estimate.ObjectModel`} already loaded (the others are loaded here)."""
    from .estimate import load_models, render_depth

    if targets not in ("depth", "all"):
        raise ValueError(f"targets must be 'depth' or 'all', got {targets!r}")
    images = {(im.scene_id, im.im_id): im for sid in ds.scene_ids() for im in ds.images(sid)}
    tgts = [t for t in ds.targets() if (t["scene_id"], t["im_id"]) in images]
    if targets == "depth":
        tgts = [t for t in tgts if images[(t["scene_id"], t["im_id"])].depth_path is not None]
    # inst_count from the file, bounded by the instances that are visible enough
    for t in tgts:
        t["inst_count"] = min(t["inst_count"], len(_counted_gt(images[(t["scene_id"], t["im_id"])], t["obj_id"])))
    wanted = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in tgts}
    by_key: dict[tuple, list[Estimate]] = {}
    for e in estimates:
        if (e.scene_id, e.im_id, e.obj_id) in wanted:
            by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    models = dict(models or {})
    err_mssd, err_mspd, err_vsd = {}, {}, {}
    depth_cache: dict[tuple, np.ndarray | None] = {}
    for n, (key, ests) in enumerate(sorted(by_key.items())):
        sid, im_id, oid = key
        img = images[(sid, im_id)]
        info = ds.objects[oid]
        if oid not in models:
            models.update(load_models(ds, [oid]))
        model, pts = models[oid], np.asarray(models[oid].mesh.vertices, float)
        gts = _counted_gt(img, oid)
        intr = img.intrinsics
        scores = [e.score for e in ests]
        err_mssd[key] = (scores, [[M.mssd(e.T_cam_model, g.T_cam_model, pts, info.symmetries) for g in gts]
                                  for e in ests])
        err_mspd[key] = (scores, [[M.mspd(e.T_cam_model, g.T_cam_model, pts, info.symmetries, intr)
                                   for g in gts] for e in ests])
        if (sid, im_id) not in depth_cache:
            d = img.depth_mm()
            depth_cache[(sid, im_id)] = None if d is None else M.distance_map(d, intr)
        dist_test = depth_cache[(sid, im_id)]
        if dist_test is not None:
            def dist(T, model=model):
                return M.distance_map(render_depth(model, T, intr), intr)

            gt_maps = [dist(g.T_cam_model) for g in gts]
            err_vsd[key] = (scores, [[M.vsd(dist(e.T_cam_model), gm, dist_test, info.diameter_mm) for gm in gt_maps]
                                     for e in ests])
        if progress:
            progress(f"scored {n + 1}/{len(by_key)} (scene {sid}, image {im_id}, object {oid})")
    width = next(iter(images.values())).width if images else 640
    # MSSD thresholds scale with each object's diameter: compare normalized errors instead
    norm = {k: (s, np.asarray(e, float) / ds.objects[k[2]].diameter_mm if len(e) else e) for k, (s, e) in err_mssd.items()}
    r_mssd = M.match_and_recall(norm, tgts, M.MSSD_THRESHOLDS)
    r_mspd = M.match_and_recall(err_mspd, tgts, M.MSPD_THRESHOLDS_PX * width / 640.0)
    vsd_tgts = [t for t in tgts if images[(t["scene_id"], t["im_id"])].depth_path is not None]
    if vsd_tgts:
        r_vsd = M.match_and_recall(err_vsd, vsd_tgts, M.VSD_THETAS)      # (taus, thetas)
        ar_vsd = float(np.mean(r_vsd))
    else:
        ar_vsd = float("nan")
    ar_mssd, ar_mspd = float(np.mean(r_mssd)), float(np.mean(r_mspd))
    parts = [ar_mssd, ar_mspd] + ([ar_vsd] if ar_vsd == ar_vsd else [])
    times = {}
    for e in estimates:
        if (e.scene_id, e.im_id) in images and e.time_s >= 0:
            times[(e.scene_id, e.im_id)] = e.time_s
    per_object = []
    for oid in sorted({t["obj_id"] for t in tgts}):
        ot = [t for t in tgts if t["obj_id"] == oid]
        ov = [t for t in vsd_tgts if t["obj_id"] == oid]
        per_object.append({"obj_id": oid, "targets": sum(t["inst_count"] for t in ot),
                           "AR_MSSD": float(np.mean(M.match_and_recall(norm, ot, M.MSSD_THRESHOLDS))),
                           "AR_MSPD": float(np.mean(M.match_and_recall(err_mspd, ot, M.MSPD_THRESHOLDS_PX * width / 640.0))),
                           "AR_VSD": float(np.mean(M.match_and_recall(err_vsd, ov, M.VSD_THETAS))) if ov else float("nan")})
    return BopScores(ar_mssd, ar_mspd, ar_vsd, float(np.mean(parts)), sum(t["inst_count"] for t in tgts),
                     len({(t["scene_id"], t["im_id"]) for t in tgts}), sum(len(v) for v in by_key.values()),
                     float(np.mean(list(times.values()))) if times else float("nan"), targets, per_object)
