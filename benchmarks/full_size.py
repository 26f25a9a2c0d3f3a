"""`kneenav bench full-size`: the per-session path measured at the full preset's color size.

`bench throughput` times the path on demo-size sessions (640x360 color). A full-size session is
1920x1080 color (the thesis's D435 setting; depth stays 848x480), 10 min at 10 fps (6000 frames),
and the throughput bench had to guess how each step grows with pixels. This bench measures it:

Setup (not timed): a trained demo root (``--data``, copied and never changed, or made by
``kneenav demo``); the demo's test subject simulated with the full preset's color camera at 1 and
3 s (10 and 30 frames at 10 fps).

Timed: every per-session asset of each session, in-process (``kneenav materialize`` in a fresh
process; the executor does not change a step's own work), ``repeats`` alternating runs a size.
Per step: its time from the run's events; time = a + b x frames fitted over the two sizes, then
evaluated at 6000 frames. No pixel scaling: every step already ran on full-size frames.
"""

from __future__ import annotations

import os
import platform
import shutil
import sys
import tempfile
from datetime import date
from pathlib import Path

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
SIZES_S = (1.0, 3.0)              # 10 and 30 frames: the slope over 20 frames of difference
FULL_FRAMES = 6000                      # 10 min at 10 fps


def full_color_sensor() -> dict:
    """The full preset's color camera (simulate.yaml without a preset), as sensor overrides."""
    from kneenav_pipeline.config import load_stage_params

    s = load_stage_params("simulate").sensor
    return {"color_width": s.color_width, "color_height": s.color_height, "color_hfov_deg": s.color_hfov_deg}


def run_ids(root: Path) -> set[str]:
    """The ids of every run in the root's Dagster instance."""
    from dagster import DagsterInstance

    os.environ["DAGSTER_HOME"] = str(root / ".dagster")
    with DagsterInstance.get() as instance:
        return {r.run_id for r in instance.get_runs()}


def run(repeats: int = 2, results: Path = RESULTS, data: str | None = None, progress=print) -> str:
    import pandas as pd

    from benchmarks.throughput import add_test_sessions, partitioned_assets, setup_root, step_records, timed_run

    sensor = full_color_sensor()
    scratch = Path(tempfile.mkdtemp(prefix="kneenav-full-size-"))
    try:
        root = setup_root(data or os.environ.get("KNEENAV_DATA"), scratch, progress)
        sessions = add_test_sessions(root, progress, SIZES_S, sensor=sensor, prefix="f")
        assets = partitioned_assets()
        env = {**os.environ, "KNEENAV_DATA": str(root), "DAGSTER_HOME": str(root / ".dagster"),
               "KNEENAV_PRESET": "demo", "KNEENAV_DEPLOYMENT": "local"}
        rows, steps = [], []
        for rep in range(repeats):
            order = list(sessions) if rep % 2 == 0 else list(sessions)[::-1]
            for session in order:
                cmd = [sys.executable, "-m", "kneenav_pipeline", "materialize", "--data", str(root), "--preset", "demo",
                       "--select", ",".join(assets), "--session", session]
                known = run_ids(root)
                secs, peak = timed_run(cmd, env)
                rows.append({"session": session, "frames": sessions[session], "repeat": rep, "seconds": secs,
                             "tree_peak_rss_mb": peak})
                for run_id in run_ids(root) - known:        # materialize may split the path into runs
                    for step, v in step_records(root, run_id)[run_id]["steps"].items():
                        steps.append({"session": session, "frames": sessions[session], "repeat": rep, "step": step,
                                      "seconds": v.get("seconds", float("nan")),
                                      "train_s": v.get("train_s", float("nan"))})
                progress(f"{session} ({sessions[session]} frames at {sensor['color_width']}x{sensor['color_height']}) "
                         f"repeat {rep + 1}/{repeats}: {secs:.1f} s, peak {peak:.0f} MB")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    runs, steps = pd.DataFrame(rows), pd.DataFrame(steps)
    steps.to_csv(Path(results).parent / "full_size_steps.csv", index=False)
    return results_markdown(runs, steps, repeats, sensor, results)


def results_markdown(runs, steps, repeats: int, sensor: dict, results: Path) -> str:
    """The section's markdown from the runs (frames, seconds, tree_peak_rss_mb) and the step
    times (frames, repeat, step, seconds, train_s), written into ``results``."""
    import pandas as pd

    from benchmarks.throughput import fit_line, med_iqr

    size = f"{sensor['color_width']}x{sensor['color_height']}"
    lines = ["## A full-size session (`kneenav bench full-size`)", "",
             f"Command: `kneenav bench full-size --repeats {repeats}`; date {date.today()}; machine: "
             f"{platform.machine()} with {os.cpu_count()} cores, Python {platform.python_version()}.",
             f"Inputs: the demo-preset test subject simulated with {size} color (the full preset's camera; depth "
             f"848x480) at {', '.join(f'{s:g}' for s in SIZES_S)} s ({', '.join(str(int(s * 10)) for s in SIZES_S)} "
             f"frames at 10 fps), models trained by `kneenav demo`. Each run materializes every per-session asset of "
             f"one session in-process in a fresh process; {repeats} alternating repeats a size.", ""]
    table = [{"frames": f, "seconds, median (IQR)": med_iqr(g["seconds"]),
              "peak RSS (MB), median": f"{g['tree_peak_rss_mb'].median():.0f}"} for f, g in runs.groupby("frames")]
    lines += [pd.DataFrame(table).to_markdown(index=False), "", "### Per step", ""]
    per, totals = [], {}
    for step, g in steps.groupby("step"):
        row = {"step": step}
        for frames, gg in g.groupby("frames"):
            row[f"s @ {frames} fr, median (IQR)"] = med_iqr(gg["seconds"])
        trains = g["train_s"].notna().all()
        # a step that trains a model (propagated_labels: on at most K manual frames, at least
        # min_steps steps) trains as long whatever the session's length: its training time is a
        # constant, and only the rest (predicting and writing every frame) is fitted to frames
        g = g.assign(rest=g["seconds"] - g["train_s"].fillna(0))

        def hours_and_slope(sel):
            a, b = fit_line(*zip(*sel.groupby("frames")["rest"].median().items()))
            b = max(b, 0.0)                  # a negative slope is noise: no growth with frames
            if trains:
                a += float(sel["train_s"].median())
            return (a + b * FULL_FRAMES) / 3600, b

        h, b = hours_and_slope(g)
        slopes = []                          # the same fit on each repeat alone: the run-to-run spread
        for rep, gg in g.groupby("repeat"):
            hr, br = hours_and_slope(gg)
            totals[rep] = totals.get(rep, 0.0) + hr
            slopes.append(br)
        if trains:
            row["step"] = f"{step} (training {g['train_s'].median():.0f} s of it)"
        row["ms a frame (repeats)"] = f"{1000 * b:.0f} ({1000 * min(slopes):.0f}-{1000 * max(slopes):.0f})"
        row["6000 frames, h"] = f"{h:.2f}"
        per.append(row)
    per.sort(key=lambda r: -float(r["6000 frames, h"]))
    total_h = sum(float(r["6000 frames, h"]) for r in per)
    spread = f" ({min(totals.values()):.1f}-{max(totals.values()):.1f} h fitted on each repeat alone)" \
        if len(totals) > 1 else ""
    lines += [pd.DataFrame(per).to_markdown(index=False), "",
              f"**A full-size session's per-session path (6000 frames at {size}), from these measurements: "
              f"{total_h:.1f} h**{spread} on these {os.cpu_count()} cores (the sum of the steps' a + b x 6000, each "
              "fitted over the sizes on the medians of the repeats; steps that do not depend on each other could "
              "overlap under the multiprocess executor).", ""]
    md = "\n".join(lines)
    write_results_section(results, "full-size", md)
    return md
