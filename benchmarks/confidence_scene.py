"""`kneenav bench confidence-scene`: the success test on the full simulated surgical scene.

`kneenav bench confidence` calibrates on single-bone depth views. Here the hypotheses come from a
materialized data root (``--data``, e.g. a `kneenav demo` root): for every other frame of every
session, the registration stage's own cloud (the network's mask), the frame's aligned depth (leg,
drapes, tissue, the other bone) and the simulator's true pose. Hypotheses per cloud: the pose
``bone_registrations`` accepted or refused, ``register`` without tracking, ICP from the truth
perturbed by 5-30 deg (twice), and ICP from the truth turned 180 deg about the viewing ray, the
bone's long axis and their normal; each refined with depth as ``register`` does. Correct: within
3 deg and 3 mm (translation at the bone's knee centre; one row also scores them by the translation
at the cloud's centroid, the measure before issue 21). Each pose the free-space test accepts also faces its strongest distinct rival
(``lib/registration/rivals.py``). Reported: precision and recall of the new test and of the thesis
rule, and the wrong poses the new test accepts.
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


def scene_hypotheses(root: Path, every: int = 2, progress=print) -> list[dict]:
    import pandas as pd

    from benchmarks.confidence_hypotheses import perturbed
    from kneenav_pipeline.lib.camera import invert_T, rotation_about, transform_points, translation_error_mm
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import load_manifest
    from kneenav_pipeline.lib.mesh import load_preop_meshes
    from kneenav_pipeline.lib.depth_reads import aligned_depth
    from kneenav_pipeline.lib.recording import stream_intrinsics
    from kneenav_pipeline.config import stage_params
    from kneenav_pipeline.lib.registration import prepare_model, register
    from kneenav_pipeline.lib.registration.confidence import pose_evidence
    from kneenav_pipeline.lib.registration.evaluation import pose_error
    from kneenav_pipeline.lib.registration.refine import icp, refine_with_depth
    from kneenav_pipeline.lib.registration.rivals import strongest_rival
    from kneenav_pipeline.lib.registration.scene import prepare_scene
    from kneenav_pipeline.lib.registration.session import params_from_stage, read_ply_points, session_reference_points
    from kneenav_pipeline.sim.evaluation import true_poses

    layout = DataLayout(root)
    rng = np.random.default_rng(0)
    rows = []
    for s in layout.session_keys():
        def table(asset):
            return pd.read_parquet(layout.table_path(asset, s))

        frames, rec, clouds, regs = table("frames"), table("recording"), table("bone_point_clouds"), \
            table("bone_registrations")
        # the stage's own parameters, with the success test's noise from this recording's depth camera
        prm, cparams = params_from_stage(stage_params("registration"), rec)
        manifest = load_manifest(layout.manifest_path(s))
        meshes = load_preop_meshes(manifest, layout.root)
        models = {b: prepare_model(m, prm) for b, m in meshes.items()}
        refs = session_reference_points(manifest, layout.root, meshes)
        truth = true_poses(layout.sim_ground_truth_dir(s), frames)
        intr = stream_intrinsics(rec, "color")
        depth_path = dict(zip(frames["frame_index"].astype(int), frames["depth_path"]))
        accepted = {(int(r.frame_index), r.bone): np.asarray(r.T_cam_model).reshape(4, 4)
                    for r in regs.itertuples() if r.T_cam_model is not None}
        stage_success = {(int(r.frame_index), r.bone): bool(r.success) for r in regs.itertuples()}
        for k in sorted(clouds["frame_index"].unique())[::every]:
            depth = aligned_depth(layout.asset_dir("frames", s), depth_path.get(int(k), ""), rec)
            for r in clouds[(clouds["frame_index"] == k) & (clouds["path"] != "")].itertuples():
                pts, normals = read_ply_points(layout.asset_dir("bone_point_clouds", s) / r.path)
                G, centre, model = truth[(int(k), r.bone)], pts.mean(axis=0), models[r.bone]
                scene_pts, _ = prepare_scene(pts, None, prm.voxel_mm)

                def refined(T0):
                    return refine_with_depth(icp(scene_pts, model, T0, prm), pts, model, depth, intr, prm)

                cands = [("bone_registrations", accepted.get((int(k), r.bone))),
                         ("register", register(pts, meshes[r.bone], scene_normals=normals, params=prm,
                                               depth_mm=depth, intrinsics=intr, confidence=cparams).T_scene_model)]
                for _ in range(2):
                    R = rotation_about(rng.normal(size=3), rng.uniform(5, 30))
                    cands.append(("perturbed+ICP", refined(perturbed(G, R, centre, rng.normal(0, 6, 3)))))
                ray = centre / np.linalg.norm(centre)
                for name, axis in (("flipped about the ray", ray), ("flipped about the long axis", G[:3, 2]),
                                   ("flipped about their normal", np.cross(ray, G[:3, 2]))):
                    cands.append((name, refined(perturbed(G, rotation_about(axis, 180), centre))))
                for source, T in cands:
                    if T is None:
                        continue
                    ev = pose_evidence(T, pts, model, depth_mm=depth, intr=intr, params=cparams)
                    rival = (strongest_rival(T, ev, pts, scene_pts, model, prm, cparams, depth_mm=depth,
                                             intr=intr) if ev.accepted else None)
                    rot, trans = pose_error(T, G, refs[r.bone])
                    # the measure before issue 21: at the model point under the cloud's centroid
                    trans_centroid = translation_error_mm(T, G, transform_points(invert_T(G), centre[None])[0])
                    rows.append({"session": s, "frame": int(k), "bone": r.bone, "source": source, "rot_err_deg": rot,
                                 "trans_err_mm": trans, "correct": rot <= 3.0 and trans <= 3.0,
                                 "trans_err_centroid_mm": trans_centroid,
                                 "correct_by_centroid": rot <= 3.0 and trans_centroid <= 3.0,
                                 "support": ev.support, "violation_ratio": ev.violation_ratio,
                                 "consistent_ratio": ev.consistent_ratio, "tested_pixels": ev.tested_pixels,
                                 "predicted_rot_sd_deg": ev.predicted_rot_sd_deg,
                                 "predicted_trans_sd_mm": ev.predicted_trans_sd_mm,
                                 "accepted": ev.accepted,
                                 "rival_ratio": (rival.ratio if rival else 0.0) if ev.accepted else np.nan,
                                 "rival": f"{rival.start} ({rival.rotation_deg:.0f} deg)" if rival else "",
                                 "stage_success": stage_success.get((int(k), r.bone), False)
                                 if source == "bone_registrations" else None})
        progress(f"{s}: {len(rows)} hypotheses so far")
    return rows


def run(seconds: float | None = None, repeats: int = 2, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    import pandas as pd

    from benchmarks import confidence as conf
    from kneenav_pipeline.lib.errors import InputError

    root = Path(data or os.environ.get("KNEENAV_DATA") or REPO / "data" / "demo")
    if not (root / "out" / "tables" / "bone_registrations").is_dir():
        raise InputError(f"{root} has no bone_registrations: run kneenav demo (or materialize) there first")
    from kneenav_pipeline.config import stage_params

    dflt = stage_params("registration").success_test       # the stage's thresholds
    s, v, c, r_max = dflt.min_support, dflt.max_violation_ratio, dflt.min_consistent_ratio, dflt.max_rival_ratio
    t0 = time.perf_counter()
    df = pd.DataFrame(scene_hypotheses(root, progress=progress))
    df.to_csv(Path(results).parent / "confidence_scene_hypotheses.csv", index=False)
    pred = (dflt.max_predicted_rot_deg, dflt.max_predicted_trans_mm)
    df["accepted_unrivalled"] = conf.accept_unrivalled(df, s, v, c, r_max, pred=pred)   # the defaults: as "accepted"
    correct = df["correct"].to_numpy()
    table = []
    for rule, acc in (("thesis (>= 80 % within 2 mm)", df["support"].to_numpy() >= 0.8),
                      ("free space + support + predicted error (defaults)", df["accepted"].to_numpy()),
                      (f"+ rival margin (< {r_max:.0%})", df["accepted_unrivalled"].to_numpy())):
        p, r = conf.precision_recall(acc, correct)
        table.append({"rule": rule, "hypotheses": len(df), "correct": int(correct.sum()), "accepted": int(acc.sum()),
                      "precision": p, "recall": r, "wrong accepted": int((acc & ~correct).sum())})
    by_centroid = df["correct_by_centroid"].to_numpy()
    p, r = conf.precision_recall(df["accepted"].to_numpy(), by_centroid)
    table.append({"rule": "the defaults, correct by the translation at the cloud's centroid (before issue 21)",
                  "hypotheses": len(df), "correct": int(by_centroid.sum()), "accepted": int(df["accepted"].sum()),
                  "precision": p, "recall": r, "wrong accepted": int((df["accepted"].to_numpy() & ~by_centroid).sum())})
    stage = df[df["source"] == "bone_registrations"]
    p, r = conf.precision_recall(stage["stage_success"].astype(bool).to_numpy(), stage["correct"].to_numpy())
    table.append({"rule": "the stage's decisions (bone_registrations.success, tracked)", "hypotheses": len(stage),
                  "correct": int(stage["correct"].sum()),
                  "accepted": int(stage["stage_success"].sum()), "precision": p, "recall": r,
                  "wrong accepted": int((stage["stage_success"].astype(bool) & ~stage["correct"]).sum())})
    by_source = []
    for source, d in df.groupby("source", sort=False):
        p, r = conf.precision_recall(d["accepted_unrivalled"].to_numpy(), d["correct"].to_numpy())
        by_source.append({"hypotheses from": source, "n": len(d), "correct": int(d["correct"].sum()),
                          "accepted": int(d["accepted_unrivalled"].sum()), "precision": p, "recall": r})
    by_bone = []
    for bone, d in df.groupby("bone"):
        acc, ok = d["accepted_unrivalled"].to_numpy(), d["correct"].to_numpy()
        p, r = conf.precision_recall(acc, ok)
        by_bone.append({"bone": bone, "hypotheses": len(d), "correct": int(ok.sum()), "accepted": int(acc.sum()),
                        "wrong accepted": int((acc & ~ok).sum()),
                        "false success (of wrong)": float((acc & ~ok).sum() / max(1, (~ok).sum())),
                        "precision": p, "recall (correct accepted)": r})
    wrong = df[df["accepted"] & ~df["correct"]]
    wrong_tab = wrong[["session", "frame", "source", "rot_err_deg", "trans_err_mm", "support", "violation_ratio",
                       "consistent_ratio", "rival_ratio", "rival"]]
    lines = ["## Registration success test on full simulated scenes (`kneenav bench confidence-scene`)", "",
             f"Command: `kneenav --data {root} bench confidence-scene`; date {date.today()}; machine: "
             f"{platform.machine()} with {os.cpu_count()} cores; {time.perf_counter() - t0:.0f} s.",
             f"Inputs: every other frame of the {df['session'].nunique()} sessions of {root}: the registration "
             f"stage's clouds ({', '.join(sorted(df['bone'].unique()))}; the bones the network segmented) with "
             "the frame's depth and the simulator's truth; hypotheses as in the module docstring.", "",
             pd.DataFrame(table).to_markdown(index=False, floatfmt=".3f"), "",
             "The rival margin at other ratios:", "",
             conf.rival_sweep(df, s, v, c, leaks=(None,), pred=pred).to_markdown(index=False, floatfmt=".3f"), "",
             "By bone (the whole test; false success = wrong poses accepted / wrong poses):", "",
             pd.DataFrame(by_bone).to_markdown(index=False, floatfmt=".3f"), "",
             "By where the hypotheses come from (the whole test):", "",
             pd.DataFrame(by_source).to_markdown(index=False, floatfmt=".3f"), "",
             f"Wrong poses the test accepts: {len(wrong)}; {int(((wrong['rot_err_deg'] > 5) | (wrong['trans_err_mm'] > 5)).sum())} "
             f"beyond 5 deg or 5 mm, {int(((wrong['rot_err_deg'] > 10) | (wrong['trans_err_mm'] > 10)).sum())} beyond 10 deg or "
             "10 mm (a wrong basin). Per session, median true error of those accepted wrongly:", "",
             wrong.groupby("session")[["rot_err_deg", "trans_err_mm"]].median().reset_index()
             .to_markdown(index=False, floatfmt=".2f") if len(wrong) else "none", "",
             "Each, with its strongest rival (refused when its share "
             f">= {r_max:.2f}):", "", wrong_tab.to_markdown(index=False, floatfmt=".3f")
             if len(wrong_tab) else "none", ""]
    md = "\n".join(lines)
    write_results_section(results, "confidence-scene", md)
    return md
