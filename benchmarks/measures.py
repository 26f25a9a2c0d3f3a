"""`kneenav bench measures`: the four measurement fixes of issue 21, each measured side by side.

1. Translation error at one named point. The same registrations of partial views (procedural and
   real bones, realistic D435, 848x480 depth) scored three ways: at the mesh's origin (the first
   round's tables and the thesis's |t|), at the cloud's centroid (the previous "true" error), and at
   the bone's knee centre landmark (now, ``lib.registration.evaluation.pose_error``).
2. The z-buffer. The analytic occluder scene (``sim.occluder``: a plane behind a square at 350 mm,
   the color camera 50 mm to the side) at the demo's and the full preset's sizes: background points
   that stay visible where the color camera sees the square, the plane's depth drawn there in the
   aligned depth image, time per frame, with one color pixel per depth point (before) and with footprints (now).
3. Pair invariants at +-180 deg. Oriented pairs of the bone models' own samples, their normals
   turned by 3 deg of noise: how many of the pairs within 10 deg of the seam cross it (lost by
   unwrapped bins before; matched now), and the pose error of those matches now.
4. Inlier statistics. At the true pose of each view: the inlier ratio and distances by the
   nearest 1 mm surface sample (before) and by the exact point-to-mesh distance (now).
"""

from __future__ import annotations

import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"


def translation_rows(views) -> "pd.DataFrame":
    """One row per view: the registration's rotation error and its translation error at the mesh
    origin, the cloud centroid and the knee centre (mm), with the knee centre's distance from the
    origin (the lever arm)."""
    import pandas as pd

    from kneenav_pipeline.lib.camera import invert_T, transform_points, translation_error_mm
    from kneenav_pipeline.lib.registration import register
    from kneenav_pipeline.lib.registration.evaluation import pose_error

    rows = []
    for name, mesh, view, knee in views:
        r = register(view.points_mm, mesh)
        G = view.T_cam_model
        centroid_model = transform_points(invert_T(G), view.points_mm.mean(axis=0)[None])[0]
        rot, at_knee = pose_error(r.T_scene_model, G, knee)
        rows.append({"bone": name, "accepted": r.success, "rot_err_deg": rot,
                     "at_origin_mm": translation_error_mm(r.T_scene_model, G, np.zeros(3)),
                     "at_centroid_mm": translation_error_mm(r.T_scene_model, G, centroid_model),
                     "at_knee_centre_mm": at_knee, "knee_from_origin_mm": float(np.linalg.norm(knee))})
    return pd.DataFrame(rows)


def zbuffer_rows(repeats: int) -> "pd.DataFrame":
    import pandas as pd

    from kneenav_pipeline.lib.camera import Intrinsics
    from kneenav_pipeline.lib.pointcloud import depth_points_in_color, zbuffer_depth
    from kneenav_pipeline.sim.occluder import leaked_points, occluder_scene

    rows = []
    for preset, ds, cs in (("demo", (424, 240), (640, 360)), ("demo (848x480 depth)", (848, 480), (640, 360)),
                           ("full", (848, 480), (1920, 1080))):
        depth, color = Intrinsics.from_hfov(*ds, 87), Intrinsics.from_hfov(*cs, 69)
        raw, T, sees = occluder_scene(depth, color)
        for footprints in (False, True):
            secs = []
            for _ in range(repeats):
                t = time.perf_counter()
                dc = depth_points_in_color(raw, 0.001, depth, color, T, footprints=footprints)
                aligned = zbuffer_depth(dc, color)
                secs.append(time.perf_counter() - t)
            rows.append({"sizes": f"{preset}: {ds[0]}x{ds[1]} depth, {cs[0]}x{cs[1]} color",
                         "color px / depth px": round(cs[0] * cs[1] / (ds[0] * ds[1]), 2),
                         "z-buffer": "footprints (now)" if footprints else "one pixel per point (before)",
                         "plane points leaking through the square": leaked_points(dc, sees),
                         "plane depth drawn where the square is seen (px)": int(((np.abs(aligned - 600) < 1) & sees).sum()),
                         "square's color pixels": int(sees.sum()),
                         "ms/frame median (IQR)": _iqr(1000 * np.array(secs), 0)})
    return pd.DataFrame(rows)


def seam_rows(views, rng) -> "pd.DataFrame":
    """Pairs of each bone model's samples with phi within 10 deg of +-180 deg, the scene copy's
    normals turned by 3 deg RMS: the share that crosses the seam, and for those the matched pose."""
    import pandas as pd

    from kneenav_pipeline.lib.camera import rotation_about, rotation_error_deg
    from kneenav_pipeline.lib.registration import prepare_model
    from kneenav_pipeline.lib.registration.pairs import invariants, lookup, poses_from_matches

    rows = []
    seen = set()
    for name, mesh, _, _ in views:
        if name in seen:
            continue
        seen.add(name)
        m = prepare_model(mesh)
        t = m.table
        phi = invariants(t.points[t.i], t.normals[t.i], t.points[t.j], t.normals[t.j])[3]
        near = np.flatnonzero(np.abs(phi) > np.radians(170))
        pick = rng.choice(near, min(400, len(near)), replace=False)
        i, j = t.i[pick], t.j[pick]
        noisy = []
        for n in (t.normals[i], t.normals[j]):
            axes = rng.normal(size=n.shape)
            noisy.append(np.stack([rotation_about(a, d) @ v for a, d, v in zip(axes, rng.normal(0, 3.0, len(n)), n)]))
        L, t1, t2, phi_s, ok = invariants(t.points[i], noisy[0], t.points[j], noisy[1])
        crossed = ok & (np.sign(phi_s) != np.sign(phi[pick]))
        found, errs = 0, []
        for k in np.flatnonzero(crossed):
            kk, mi, mj = lookup(t, L[k:k + 1], t1[k:k + 1], t2[k:k + 1], phi_s[k:k + 1], 10 ** 6, rng)
            hit = (mi == i[k]) & (mj == j[k])
            found += int(hit.any())
            T = poses_from_matches(t.points[i[k:k + 1]], noisy[0][k:k + 1], t.points[j[k:k + 1]], noisy[1][k:k + 1],
                                   t.points[i[k:k + 1]], t.normals[i[k:k + 1]], t.points[j[k:k + 1]],
                                   t.normals[j[k:k + 1]])[0]
            errs.append(rotation_error_deg(T, np.eye(4)))
        rows.append({"bone": name, "model pairs": len(t.keys),
                     "within 10 deg of the seam": f"{len(near) / len(t.keys):.1%}",
                     "sampled": len(pick), "cross the seam with 3 deg noise": int(crossed.sum()),
                     "their own model pair found now": int(found),
                     "pose error of those matches now, median (deg)": float(np.median(errs)) if errs else float("nan")})
    return pd.DataFrame(rows)


def inlier_rows(views, threshold_mm: float = 2.0) -> "pd.DataFrame":
    import pandas as pd

    from kneenav_pipeline.lib.registration import prepare_model

    rows = []
    for name, mesh, view, _ in views:
        m = prepare_model(mesh)
        inv = np.linalg.inv(view.T_cam_model)
        local = view.points_mm @ inv[:3, :3].T + inv[:3, 3]
        d_sample = m.dense_tree.query(local)[0]
        d_exact = m.surface_distance_mm(view.T_cam_model, view.points_mm)
        band = (d_exact > threshold_mm - 1.0) & (d_exact <= threshold_mm)
        rows.append({"bone": name, "points": len(local),
                     "inlier ratio, nearest 1 mm sample (before)": float((d_sample <= threshold_mm).mean()),
                     "inlier ratio, exact distance (now)": float((d_exact <= threshold_mm).mean()),
                     "overestimate median (mm)": float(np.median(d_sample - d_exact)),
                     "overestimate p95 (mm)": float(np.percentile(d_sample - d_exact, 95)),
                     "overestimate max (mm)": float(np.max(d_sample - d_exact)),
                     "inliers within 1 mm of the threshold counted out before": int((band & (d_sample > threshold_mm)).sum())})
    return pd.DataFrame(rows)


def _iqr(v, digits: int = 2) -> str:
    v = np.asarray(v, float)
    return f"{np.median(v):.{digits}f} ({np.percentile(v, 25):.{digits}f}-{np.percentile(v, 75):.{digits}f})"


def run(seconds: float | None = None, repeats: int = 3, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    """``repeats`` views per bone model; writes the measures section of RESULTS.md."""
    from benchmarks.registration import partial_views

    t0 = time.perf_counter()
    views = partial_views(repeats, seed=21, sensor_model="d435")
    progress(f"{len(views)} views; registering")
    trans = translation_rows(views)
    by_bone = trans.groupby("bone").agg(
        views=("rot_err_deg", "size"), rot_median_deg=("rot_err_deg", "median"),
        knee_from_origin_mm=("knee_from_origin_mm", "first"), at_origin_mm=("at_origin_mm", "median"),
        at_centroid_mm=("at_centroid_mm", "median"), at_knee_centre_mm=("at_knee_centre_mm", "median")).reset_index()
    progress("z-buffer")
    zb = zbuffer_rows(max(repeats, 3))
    progress("pair seam")
    seam = seam_rows(views, np.random.default_rng(21))
    progress("inlier statistics")
    inl = inlier_rows(views)
    md = "\n".join([
        "## Measurement fixes (`kneenav bench measures`)", "",
        f"Command: `kneenav bench measures --repeats {repeats}`; date {date.today()}; machine: {platform.machine()} "
        f"with {os.cpu_count()} cores; {time.perf_counter() - t0:.0f} s in all. Each fix of issue 21 measured side by "
        "side with what it replaced, on the same inputs (benchmarks/measures.py says how).", "",
        f"### 1. Translation error: at the mesh origin, the cloud centroid, the knee centre", "",
        f"{len(views)} partial views ({repeats} per bone model, realistic D435, 848x480, 10-30 % leaks), registered by "
        "`register`; medians per bone model. `knee_from_origin_mm`: the lever arm that a rotation error swings the "
        "origin by.", "",
        by_bone.to_markdown(index=False, floatfmt=".3g"), "",
        f"Over all views: at the origin {trans['at_origin_mm'].median():.2f} mm, at the centroid "
        f"{trans['at_centroid_mm'].median():.2f} mm, at the knee centre {trans['at_knee_centre_mm'].median():.2f} mm "
        "(medians).", "",
        "### 2. The z-buffer: one color pixel per depth point against its footprint", "",
        zb.to_markdown(index=False), "",
        "### 3. Pair invariants at +-180 deg", "",
        seam.to_markdown(index=False, floatfmt=".3g"), "",
        "A pair that crosses the seam had its phi bin at the other end of the range, which the unwrapped neighbour "
        "search never visited; its frame, built from a/|a| + b/|b|, also flipped by 180 deg there. Now the bins "
        "wrap and the frame is built from the half angle, on the scene pair's side of the seam.", "",
        "### 4. Inlier statistics: nearest surface sample against the exact distance", "",
        "At the true pose of each view (threshold 2 mm).", "",
        inl.groupby("bone").median(numeric_only=True).reset_index().to_markdown(index=False, floatfmt=".3g"), ""])
    write_results_section(results, "measures", md)
    return md
