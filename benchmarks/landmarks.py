"""`kneenav bench landmarks`: the learned landmark routes side by side with the geometric and the
fused one, on a materialized data root (``--data``; ``kneenav demo`` makes one).

Both learned methods are trained here, in one run, on the root's train-role sessions with the
same labels (``train_landmark_version``; models in a temporary folder, the root is not changed):
``heatmap`` (one network for the knee on its crop, each landmark end a channel read by its
soft-argmax, every knee shown as a right knee, started from the bone segmentation model) and ``binary`` (the thesis's sigmoid U-Net per
landmark, configured by its leave-one-subject-out search), each with the root's preset
(``--preset``). Each is applied to the test sessions (``predict_landmarks``, the asset's own
code). Reported per landmark and route: scored frames, failures, the median error with its
inter-quartile range in px (lines: the mean endpoint distance to the fitted line, as the thesis)
and in mm, the median angle (lines), beside the thesis's Whiteside's-line numbers; the geometric
route (the registered model's landmarks) and the fused one (geometric where the frame's
registration passed the success test, else the network's). And the training time of each method,
per landmark it trained; the share of test frames showing each landmark; the raters' spread on
the VSD femora as the human yardstick. A box plot of the pixel errors: benchmarks/landmarks_errors.png.
The tables' rows are built in :mod:`benchmarks.landmark_tables`.

``--seconds S``: the test session is a full-size one instead of the root's: the demo's test
subject simulated for S s with the full preset's 1920x1080 color camera (``bench full-size``'s
session) into a scratch copy of the root, its per-session path materialized with the root's
models; the networks still train on the root's training sessions.

``--train-subjects N``: N more subjects of the demo cohort are simulated into the scratch copy as
training sessions (their path to ``landmark_labels`` materialized there), both methods train on
all of them, and the heatmap network also on the root's own, for a learning curve on the same
test frames (the learned route's lever on 2 cores is the number of training subjects).
"""

from __future__ import annotations

import os
import platform
import shutil
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

from benchmarks.landmark_tables import (METHODS, comparison_rows, error_model_rows, fusion_rows,
                                       learning_curve_rows, must_show_rows, rater_rows)
from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"


def run(seconds: float | None = None, repeats: int = 1, results: Path = RESULTS, data: str | None = None,
        preset: str | None = None, train_subjects: int | None = None, progress=print) -> str:
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import test_sessions, training_sessions

    root = Path(data or os.environ.get("KNEENAV_DATA") or REPO / "data" / "demo")
    preset = preset or os.environ.get("KNEENAV_PRESET") or ("demo" if root.name.startswith("demo") else None)
    t0 = time.perf_counter()
    command = (f"kneenav bench landmarks --data {root}" + (f" --seconds {seconds:g}" if seconds else "")
               + (f" --train-subjects {train_subjects}" if train_subjects else ""))
    scratch, test_note, root_train, added = None, "", None, None
    try:
        if (seconds or train_subjects) and root.is_dir():
            from benchmarks.throughput import setup_root

            root_train = sorted(training_sessions(DataLayout(root), "landmark_labels"))
            scratch = Path(tempfile.mkdtemp(prefix="kneenav-landmarks-"))
            root = setup_root(str(root), scratch, progress)
            if train_subjects:
                test_note += add_training_subjects(root, int(train_subjects), preset or "demo", progress)
            if seconds:
                added, note = full_size_test_root(root, float(seconds), preset or "demo", progress)
                test_note += note
        layout = DataLayout(root)
        sessions = test_sessions(layout, "landmark_labels", "bone_masks") if root.is_dir() else []
        if added is not None:
            sessions = [s for s in sessions if s in added]
        train = training_sessions(layout, "landmark_labels") if root.is_dir() else {}
        subsets = {"the root's": root_train} if train_subjects and root_train else {}
        md = _report(layout, sessions, train, preset, command, test_note, t0, results, progress, subsets)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    return md


def _materialize(root: Path, preset: str, assets: list[str], session: str, progress) -> None:
    """Materialize ``assets`` of ``session`` in ``root`` in a fresh process (the CLI's own path)."""
    from benchmarks.throughput import timed_run

    env = {**os.environ, "KNEENAV_DATA": str(root), "DAGSTER_HOME": str(root / ".dagster"),
           "KNEENAV_PRESET": preset, "KNEENAV_DEPLOYMENT": "local"}
    progress(f"materializing {session}: {len(assets)} assets")
    secs, _ = timed_run([sys.executable, "-m", "kneenav_pipeline", "materialize", "--data", str(root), "--preset",
                         preset, "--select", ",".join(assets), "--session", session], env)
    progress(f"{session}: {secs:.0f} s")


def upstream_partitioned(key: str) -> list[str]:
    """The per-session assets ``key`` needs (itself included), upstream first."""
    from benchmarks.throughput import partitioned_assets
    from kneenav_pipeline.definitions import ALL_ASSETS

    deps = {k.to_user_string(): {d.to_user_string() for d in a.asset_deps[k]} for a in ALL_ASSETS for k in a.keys}
    need, todo = set(), [key]
    while todo:
        k = todo.pop()
        if k not in need:
            need.add(k)
            todo += deps.get(k, ())
    return [k for k in partitioned_assets() if k in need]


def add_training_subjects(root: Path, n: int, preset: str, progress) -> str:
    """Simulate ``n`` more subjects of the demo cohort (its seed, the subjects after its three) as
    train-role sessions ``s04``... into the scratch ``root``, materialize their path to
    ``landmark_labels``; returns a sentence for the table."""
    import dataclasses

    from kneenav_pipeline.config import load_stage_params
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.sim.cohort import subject_specs
    from kneenav_pipeline.sim.session import build_manifest, simulate_session, write_preop

    layout = DataLayout(root)
    params = load_stage_params("simulate", "demo", overrides={"subjects": 3 + n})
    assets = upstream_partitioned("landmark_labels")
    for k, spec in enumerate(subject_specs(params, seed=0)[3:], start=4):
        spec, key = dataclasses.replace(spec, role="train"), f"s{k:02d}"
        preop = write_preop(layout, spec)
        res = simulate_session(layout, key, spec, params)
        build_manifest(layout, key, spec, res.recording, preop, params)
        progress(f"simulated the training session {key} ({spec.side} knee): {res.frames} source frames")
        _materialize(root, preset, assets, key, progress)
    return (f"Training: the root's training sessions and {n} more subjects of the demo cohort ({params.seconds:g} s "
            f"each, `--train-subjects {n}`), their path to `landmark_labels` materialized here. ")


def full_size_test_root(root: Path, seconds: float, preset: str, progress):
    """({session: frames}, a sentence for the table): a full-size test session of ``seconds``
    simulated and materialized into the scratch ``root`` (module docstring)."""
    from benchmarks.full_size import full_color_sensor
    from benchmarks.throughput import add_test_sessions, partitioned_assets

    sensor = full_color_sensor()
    added = add_test_sessions(root, progress, (seconds,), sensor=sensor, prefix="f")
    for session in added:
        _materialize(root, preset, partitioned_assets(), session, progress)
    size = f"{sensor['color_width']}x{sensor['color_height']}"
    note = (f"Test session: the demo's test subject simulated for {seconds:g} s at {size} color (the full preset's "
            f"color camera; depth as the demo's), its per-session path materialized with the root's models "
            f"(`kneenav bench landmarks --seconds {seconds:g}`). ")
    return added, note


def warm_up_training() -> float:
    """Load, before either method is timed, what the first training of a process loads once
    (albumentations, the training modules, torch's optimizer, whose first instance imports
    ``torch._dynamo``: about 2 s), so that the method timed first does not pay it alone;
    returns its seconds."""
    t0 = time.perf_counter()
    import albumentations  # noqa: F401
    import torch

    from kneenav_pipeline.lib.segmentation import dataset, train  # noqa: F401

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    return time.perf_counter() - t0


def _trained_tables(layout, train, p, method: str, sessions, inputs, folder: Path):
    """(the trained version, its prediction tables on ``sessions``, routes renamed by ``method``)."""
    from kneenav_pipeline.lib.landmarks.models import load_landmark_models, reading_options
    from kneenav_pipeline.lib.landmarks.stages import predict_landmarks
    from kneenav_pipeline.lib.landmarks.version import train_landmark_version

    trained = train_landmark_version(layout, train, p, method=method, models_dir=folder, log=lambda m: None)
    models = load_landmark_models(trained.folder, "cpu", **reading_options(p))
    tables = []
    for s in sessions:
        table, _, _ = predict_landmarks(layout, s, models, **inputs[s], fusion=p.fusion, log=lambda m: None)
        table.insert(0, "session", s)
        # one geometric route (it does not depend on the network); dl and fused per method
        keep = table["method"].isin(["dl", "fused"]) | ((table["method"] != "dl") & (method == METHODS[0]))
        table = table[keep].copy()
        table["method"] = table["method"].map(lambda m: f"{m} {method}" if m in ("dl", "fused") else m)
        tables.append(table)
    return trained, tables


def _report(layout, sessions, train, preset, command: str, test_note: str, t0: float, results, progress,
            subsets: dict | None = None) -> str:
    """Train both methods on ``train``, score every route on ``sessions`` and write the section;
    ``subsets`` {label: sessions}: the heatmap also trained on each of these, for the learning curve."""
    import pandas as pd

    from kneenav_pipeline.config import stage_params
    from kneenav_pipeline.lib.landmarks.evaluation import error_boxplot_png

    parts = ["## Landmarks (`kneenav bench landmarks`)", ""]
    if not sessions or not train:
        parts.append(f"No train and test sessions with landmark labels under {layout.root}: run `kneenav demo` first.")
        md = "\n".join(parts) + "\n"
        write_results_section(results, "landmarks", md)
        return md
    p = stage_params("landmarks", preset)
    inputs = {s: {a: pd.read_parquet(layout.table_path(a, s)) for a in
                  ("recording", "frames", "inpainted_frames", "landmark_labels", "bone_registrations", "bone_masks")}
              for s in sessions}
    tables, timing, curve = [], [], {}
    warm_s = warm_up_training()
    with tempfile.TemporaryDirectory(prefix="bench_landmarks_") as tmp:
        for method in METHODS:
            progress(f"training {method} on {sorted(train)}")
            trained, got = _trained_tables(layout, train, p, method, sessions, inputs, Path(tmp) / method)
            tables += got
            n_trained = len(trained.index["models"])
            networks = len(trained.index.get("networks", {})) if method == "heatmap" else n_trained
            timing.append({"method": method, "networks": networks, "landmarks trained": n_trained,
                           "training s (all, incl. search)": round(trained.seconds, 1),
                           "s per landmark": round(trained.seconds / max(n_trained, 1), 1)})
            progress(f"{method}: {n_trained} landmarks in {trained.seconds:.0f} s")
            if method == "heatmap":
                curve["all training sessions"] = (sorted(train), trained.seconds, pd.concat(got, ignore_index=True))
        for k, (label, subset) in enumerate((subsets or {}).items()):
            progress(f"training heatmap on {label} sessions {subset}")
            trained, got = _trained_tables(layout, {s: train[s] for s in subset if s in train}, p, "heatmap",
                                           sessions, inputs, Path(tmp) / f"subset{k}")
            curve[f"{label} training sessions"] = (subset, trained.seconds, pd.concat(got, ignore_index=True))
    tables = pd.concat(tables, ignore_index=True)
    labels = pd.concat([inputs[s]["landmark_labels"] for s in sessions], ignore_index=True)
    ref_col = "truth_visible" if "truth_visible" in labels else "visible"
    visibility = (labels.assign(landmark=labels["bone"] + "/" + labels["landmark"])
                  .groupby("landmark", as_index=False)[ref_col].mean()
                  .rename(columns={ref_col: "share of test frames"}).round(2))
    raters = rater_rows()
    plot = error_boxplot_png(tables, Path(results).parent / "landmarks_errors.png",
                             "landmark errors on the test sessions (px)")
    ref = tables["reference"].iloc[0]
    parts += [f"Command: `{command}`; date {date.today()}; machine: {platform.machine()} "
              f"with {os.cpu_count()} cores, CPU; preset {preset or 'none'}; {time.perf_counter() - t0:.0f} s.", "",
              f"{test_note}Trained on {sorted(train)}, tested on {sessions}; reference: {ref} (the simulator's projection of "
              "the true landmark on visible bone). Scored: frames where the reference sees the landmark; a failure is "
              "a frame where the route gives nothing (learned: presence below `min_presence` / no pixel above the "
              "threshold / a line shorter than `min_line_length_px`; geometric: no registration passed the success "
              "test in that frame). A line's angle is scored where the reference segment is at least "
              "`min_line_length_px` long. The error columns are "
              "over the frames a route answers; `px median, a miss failed` counts each failure as an infinite error, "
              "so routes that answer in different frames compare on the same frames (`miss`: half or more failed).",
              "",
              pd.DataFrame(comparison_rows(tables)).to_markdown(index=False), "",
              "The heatmap routes per landmark on the same frames (medians, a miss counted as failed):", "",
              pd.DataFrame(must_show_rows(tables)).to_markdown(index=False), "",
              "Share of the test frames in which each landmark lies on visible bone (the simulator's reference; "
              "the camera path of `sim/camera_path.py`):", "",
              visibility.to_markdown(index=False), "",
              f"Training, both methods on the same frames in this run (after {warm_s:.1f} s of one-time loads "
              "that neither pays: `warm_up_training`):", "",
              pd.DataFrame(timing).to_markdown(index=False), ""]
    if len(curve) > 1:
        parts += ["The learned (heatmap) route by training set, on the same test frames (the networks trained in "
                  "this run):", "", pd.DataFrame(learning_curve_rows(dict(reversed(curve.items())))).to_markdown(index=False), ""]
    fusion = fusion_rows(tables)
    if fusion:
        parts += ["Which route wins where (the fused route: one route alone as it is; both, by their predicted errors: "
                  "their inverse-variance mean, or the one with the smaller predicted error where they disagree beyond "
                  "the gate; the binary networks have no error model, so there the geometric route wins):", "",
                  pd.DataFrame(fusion).to_markdown(index=False), ""]
    calibration = error_model_rows(tables)
    if calibration:
        parts += ["The routes' error models against their errors (geometric: the registration's predicted SD with the "
                  "sensor floor, `landmarks.fusion.geometric_floor_mm`; learned: the heatmap's spread):", "",
                  pd.DataFrame(calibration).to_markdown(index=False), ""]
    if raters:
        parts += ["The human yardstick: real raters' picks on the VSD femora (../shared/data/bones, 5 raters x 4 "
                  "trials), each pick's distance to the mean of the other raters' picks:", "",
                  pd.DataFrame(raters).to_markdown(index=False), ""]
    if plot:
        parts += [f"![landmark errors]({plot.name})", ""]
    parts += ["Landmarks with no row were not visible in any test frame; landmarks seen in fewer than "
              "`min_visible_frames` training frames get no model."]
    md = "\n".join(parts) + "\n"
    write_results_section(results, "landmarks", md)
    return md
