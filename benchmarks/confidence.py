"""`kneenav bench confidence`: which registrations to accept, the thesis rule against the free-space test.

Simulated depth frames around posed bones (procedural femora and tibiae, and the real VSD meshes in
../shared/data/bones when present; ``kneenav_pipeline.sim.views.render_depth_view``): D435-like
noise, a soft-tissue collar, the leg and drapes behind; segmented clouds that are the whole visible
bone or a 20-30 mm patch of it, with 0-40 % leaks from the collar at the mask border. Pose
hypotheses per view: the output of ``register`` itself, robust ICP from the true pose perturbed by
5-30 deg and up to 15 mm (local minima: wrong poses with high inlier ratios), and ICP from the true
pose flipped 180 deg about the viewing axis; each refined with the depth image as ``register``
does (``refine_with_depth``). A hypothesis is correct within 3 deg and 3 mm (translation at the
cloud's centroid). For every hypothesis the free-space test accepts, the strongest distinct rival
(``lib/registration/rivals.py``) gives the margin ``rival_ratio``.

The views are split in two: the thresholds of the new test (support floor, free-space violation
limit, depth-confirmed surface floor) are chosen on the calibration half (highest recall with
precision >= 98 % over all leak rates), and every number in the tables is measured on the other
half. The plot (benchmarks/confidence_roc.png) sweeps each rule's threshold on the evaluation half.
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
SHARED_BONES = REPO.parent / "shared" / "data" / "bones"
LEAKS = (0.0, 0.1, 0.2, 0.3, 0.4)
PATCHES = (np.inf, 30.0, 20.0)
RIVAL_SWEEP = (0.8, 0.85, 0.9, 0.95, 1.0)


def _meshes(seed: int):
    import trimesh

    from kneenav_pipeline.sim.bones import procedural_femur, procedural_tibia

    out = []
    for k in range(2):
        out.append(("procedural femur", trimesh.Trimesh(*_vf(procedural_femur(np.random.default_rng(seed + k))))))
        out.append(("procedural tibia", trimesh.Trimesh(*_vf(procedural_tibia(np.random.default_rng(seed + 10 + k))))))
    if SHARED_BONES.is_dir():
        from kneenav_pipeline.lib.mesh import load_mesh_mm

        for sub in ("vsd_z013", "vsd_z027"):
            for bone in ("Femur_L", "Tibia_L"):
                p = SHARED_BONES / sub / f"{bone}.ply"
                if p.exists():
                    out.append((f"real {sub} {bone}", load_mesh_mm(p)))
    return out


def _vf(b):
    return b.vertices, b.faces


def _knee_end(V: np.ndarray, name: str) -> np.ndarray:
    z = V[:, 2]
    return (V[z < z.min() + 80] if "tibia" not in name.lower() else V[z > z.max() - 80]).mean(axis=0)


def _rot(axis, deg):
    from kneenav_pipeline.lib.camera import rotation_about

    return rotation_about(axis, deg)


def _about(T_cam_model: np.ndarray, R: np.ndarray, centre_cam: np.ndarray, t=np.zeros(3)) -> np.ndarray:
    """T_cam_model rotated by R about a camera-frame point, then shifted by t."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = centre_cam - R @ centre_cam + t
    return M @ T_cam_model


def hypotheses(views_per_cell: int, seed: int, progress=print) -> list[dict]:
    """Evidence rows for every hypothesis of every simulated view."""
    from kneenav_pipeline.lib.camera import rotation_error_deg, translation_error_mm
    from kneenav_pipeline.lib.registration import (RegistrationParams, _icp, _prepare_scene, prepare_model,
                                                   refine_with_depth, register)
    from kneenav_pipeline.lib.registration.confidence import ConfidenceParams, mesh_raycaster, pose_evidence
    from kneenav_pipeline.lib.registration.rivals import strongest_rival
    from kneenav_pipeline.sim.views import render_depth_view

    import trimesh

    rng = np.random.default_rng(seed)
    prm = RegistrationParams()
    rows = []
    meshes = _meshes(seed)
    for m_i, (name, mesh) in enumerate(meshes):
        V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        model = prepare_model(mesh, prm)
        rc = mesh_raycaster(V, F)
        bbox = trimesh.bounds.corners(mesh.bounds)
        view_id = 0
        for leak in LEAKS:
            for patch in PATCHES:
                for _ in range(views_per_cell):
                    v = render_depth_view(V, F, rng, distance_mm=rng.uniform(300, 500), leak_fraction=leak,
                                          patch_radius_mm=patch, target_mm=_knee_end(V, name))
                    if len(v.points_mm) < prm.min_points:
                        continue
                    centre = v.points_mm.mean(axis=0)
                    scene_pts, _ = _prepare_scene(v.points_mm, None, prm.voxel_mm)
                    cands = [("register", register(v.points_mm, mesh, params=prm, depth_mm=v.depth_mm,
                                                   intrinsics=v.intr).T_scene_model)]
                    for _k in range(3):
                        R = _rot(rng.normal(size=3), rng.uniform(5, 30))
                        T0 = _about(v.T_cam_model, R, centre, rng.normal(0, 6, 3))
                        cands.append(("perturbed+ICP", _icp(scene_pts, model, T0, prm)))
                    cands.append(("flipped+ICP", _icp(scene_pts, model, _about(v.T_cam_model, _rot(centre, 180), centre),
                                                      prm)))
                    # every hypothesis gets the depth refinement that register() applies
                    cands = [(src, T if src == "register" else refine_with_depth(T, v.points_mm, model, v.depth_mm,
                                                                                  v.intr, prm))
                             for src, T in cands]
                    for source, T in cands:
                        ev = pose_evidence(T, v.points_mm, rc, bbox, model.dense_tree, depth_mm=v.depth_mm,
                                           intr=v.intr)
                        # the margin to the strongest distinct rival, for the poses the free-space test accepts
                        rival = (strongest_rival(T, ev, v.points_mm, scene_pts, model, prm, ConfidenceParams(),
                                                 depth_mm=v.depth_mm, intr=v.intr) if ev.accepted else None)
                        rot = rotation_error_deg(T[:3, :3], v.T_cam_model[:3, :3])
                        trans = translation_error_mm(T, v.T_cam_model, centre)
                        rows.append({"mesh": name, "view": f"{m_i}-{view_id}", "half": view_id % 2, "leak": leak,
                                     "patch_mm": patch, "source": source, "rot_err_deg": rot, "trans_err_mm": trans,
                                     "correct": rot <= 3.0 and trans <= 3.0, "support": ev.support,
                                     "violation_ratio": ev.violation_ratio, "consistent_ratio": ev.consistent_ratio,
                                     "residual_mm": ev.residual_mm,
                                     "tested_pixels": ev.tested_pixels, "T": T.ravel().tolist(),
                                     "rival_ratio": (rival.ratio if rival else 0.0) if ev.accepted else np.nan,
                                     "centre": centre.tolist()})
                    view_id += 1
        progress(f"{name}: {view_id} views, {len(rows)} hypotheses so far")
    return rows


def _pr(accept: np.ndarray, correct: np.ndarray) -> tuple[float, float]:
    tp = int((accept & correct).sum())
    precision = tp / int(accept.sum()) if accept.any() else float("nan")
    recall = tp / int(correct.sum()) if correct.any() else float("nan")
    return precision, recall


def accept(df, s: float, v: float, c: float, min_tested: int = 50) -> np.ndarray:
    """The new test's decision for evidence rows (support, violations, confirmed surface)."""
    return ((df["support"].to_numpy() >= s) & (df["violation_ratio"].to_numpy() <= v)
            & (df["consistent_ratio"].to_numpy() >= c) & (df["tested_pixels"].to_numpy() >= min_tested))


def accept_unrivalled(df, s: float, v: float, c: float, r: float) -> np.ndarray:
    """:func:`accept`, and no distinct rival with ``r`` or more of the pose's confirmed pixels
    (``rival_ratio``; NaN = not computed, counted as no rival)."""
    return accept(df, s, v, c) & (df["rival_ratio"].fillna(0.0).to_numpy() < r)


def rival_sweep(df, s: float, v: float, c: float, leaks=(0.2, None)) -> "pd.DataFrame":
    """Precision and recall with the rival margin at several ratios (inf = off), at each of ``leaks``
    (None = all rows)."""
    import pandas as pd

    rows = []
    for r in RIVAL_SWEEP + (np.inf,):
        row = {"refuse when a rival has >= this share": "off" if np.isinf(r) else f"{r:.2f}"}
        for leak in leaks:
            d = df if leak is None else df[np.isclose(df["leak"], leak)]
            p, rc = _pr(accept_unrivalled(d, s, v, c, r), d["correct"].to_numpy())
            tag = "all" if leak is None else f"{int(leak * 100)} % leaks"
            row[f"precision ({tag})"], row[f"recall ({tag})"] = p, rc
        rows.append(row)
    return pd.DataFrame(rows)


def calibrate(df, min_precision: float = 0.98) -> tuple[float, float, float]:
    """(min_support, max_violation_ratio, min_consistent_ratio) with the highest recall at
    precision >= ``min_precision`` (ties: the strictest violation limit)."""
    best = (-1.0, 0.5, 0.02, 0.5)
    correct = df["correct"].to_numpy()
    for s in (0.4, 0.5, 0.6, 0.7):
        for v in (0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.1):
            for c in (0.2, 0.3, 0.4, 0.5, 0.6):
                p, r = _pr(accept(df, s, v, c), correct)
                if p == p and p >= min_precision and r > best[0]:
                    best = (r, s, v, c)
    return best[1], best[2], best[3]


def roc_png(df, s: float, v: float, c: float, path: Path) -> Path:
    """Precision against recall at 20 and 40 % leaks: the thesis rule sweeping its inlier-ratio
    threshold, the free-space test sweeping its violation limit at the calibrated support and
    confirmed-surface floors, and the whole test sweeping the rival margin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kneenav_pipeline.lib.atomic import write_figure_png

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, leak in zip(axes, (0.2, 0.4)):
        d = df[np.isclose(df["leak"], leak)]
        correct = d["correct"].to_numpy()
        pts = [_pr(d["support"].to_numpy() >= t, correct) for t in np.linspace(0.3, 1.0, 36)]
        ax.plot([r for _, r in pts], [p for p, _ in pts], "o-", ms=3, label="thesis: inlier ratio >= t")
        pts = [_pr(accept(d, s, v, c), correct) for v in np.concatenate([[0.0], np.logspace(-3, 0, 30)])]
        ax.plot([r for _, r in pts], [p for p, _ in pts], "s-", ms=3, label="free space: violations <= v")
        pts = [_pr(accept_unrivalled(d, s, v, c, r), correct) for r in np.linspace(0.5, 1.5, 21)]
        ax.plot([r for _, r in pts], [p for p, _ in pts], "^-", ms=3,
                label=f"free space (v = {v:.1%}) + rival share < r")
        ax.axhline(0.98, color="gray", lw=0.8, ls="--")
        ax.axvline(0.90, color="gray", lw=0.8, ls="--")
        ax.set_xlabel("recall (correct poses accepted)")
        ax.set_ylabel("precision (accepted poses that are correct)")
        ax.set_title(f"{int(leak * 100)} % leaks, evaluation half")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return write_figure_png(fig, path)


def run(seconds: float | None = None, repeats: int = 2, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    """``repeats``: views per (mesh, leak rate, patch size) cell."""
    import pandas as pd

    from kneenav_pipeline.lib.registration.confidence import ConfidenceParams

    t0 = time.perf_counter()
    df = pd.DataFrame(hypotheses(max(2, repeats), seed=3, progress=progress))
    # the raw evidence, so that other thresholds can be studied without a rerun
    df.drop(columns=["T", "centre"]).to_csv(Path(results).parent / "confidence_hypotheses.csv", index=False)
    cal, ev = df[df["half"] == 0], df[df["half"] == 1]
    s, v, c = calibrate(cal)
    r_max = ConfidenceParams().max_rival_ratio
    table = []
    for leak in LEAKS:
        d = ev[np.isclose(ev["leak"], leak)]
        correct = d["correct"].to_numpy()
        thesis = d["support"].to_numpy() >= 0.8
        new = accept(d, s, v, c)
        for rule, acc in (("thesis (>= 80 % within 2 mm)", thesis), ("free space + support", new),
                          (f"+ rival margin (< {r_max:.0%})", accept_unrivalled(d, s, v, c, r_max))):
            p, r = _pr(acc, correct)
            table.append({"leaks": f"{int(leak * 100)} %", "rule": rule, "hypotheses": len(d),
                          "correct": int(correct.sum()), "accepted": int(acc.sum()),
                          "precision": p, "recall": r,
                          "wrong accepted": int((acc & ~correct).sum()), "correct refused": int((~acc & correct).sum())})
    plot = roc_png(ev, s, v, c, Path(results).parent / "confidence_roc.png")
    by_source = []
    for source, d in ev.groupby("source"):
        p, r = _pr(accept_unrivalled(d, s, v, c, r_max), d["correct"].to_numpy())
        pt, rt = _pr(d["support"].to_numpy() >= 0.8, d["correct"].to_numpy())
        by_source.append({"hypotheses from": source, "n": len(d), "correct": int(d["correct"].sum()),
                          "new precision": p, "new recall": r, "thesis precision": pt, "thesis recall": rt})
    sep = ev.groupby("correct")["violation_ratio"].describe(percentiles=[0.5, 0.95])[["count", "50%", "95%", "max"]]
    parts = ["## Registration success test (`kneenav bench confidence`)", "",
             f"Command: `kneenav bench confidence --repeats {max(2, repeats)}`; date {date.today()}; machine: "
             f"{platform.machine()} with {os.cpu_count()} cores; {time.perf_counter() - t0:.0f} s.", "",
             f"Inputs: {df['view'].nunique()} simulated depth views of {df['mesh'].nunique()} bone meshes "
             f"({', '.join(sorted(df['mesh'].unique()))}); leaks {', '.join(f'{int(x * 100)} %' for x in LEAKS)}; "
             "segmentation = all visible bone, or a 30 or 20 mm patch of it; "
             f"{len(df)} pose hypotheses (register, ICP from perturbed and flipped truth). Correct: within 3 deg "
             "and 3 mm of the truth.", "",
             f"Calibrated on half of the views (precision >= 98 % over all leak rates, highest recall): support "
             f">= {s}, free-space violations <= {v:.1%}, depth-confirmed surface >= {c:.0%}. Measured on the other "
             "half:", "",
             pd.DataFrame(table).to_markdown(index=False, floatfmt=".3f"), "",
             f"The rival margin (`lib/registration/rivals.py`; default {r_max:.2f}, chosen on this bench and "
             "`bench confidence-scene` together) at other ratios, evaluation half:", "",
             rival_sweep(ev, s, v, c).to_markdown(index=False, floatfmt=".3f"), "",
             "By where the hypotheses come from (all leak rates, evaluation half; new = the whole test):", "",
             pd.DataFrame(by_source).to_markdown(index=False, floatfmt=".3f"), "",
             "Free-space violation ratio of correct and wrong hypotheses (evaluation half):", "",
             sep.rename(index={True: "correct", False: "wrong"}).to_markdown(floatfmt=".3f"), "",
             f"![precision and recall]({plot.name})", ""]
    md = "\n".join(parts) + "\n"
    write_results_section(results, "confidence", md)
    return md
