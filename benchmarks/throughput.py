"""`kneenav bench throughput`: the per-session path on one machine, by executor and session length.

Setup (not timed): a demo-preset cohort is simulated and materialized in full (two train subjects
and a test subject, so the segmentation and landmark models are trained), unless ``--data`` names a
root where that was done already; the root is copied to a scratch folder, never changed. Test
sessions of the demo's test subject are then simulated at 1, 2 and 4 s (10, 20, 40 frames at 10 fps).

Timed: every per-session asset (ingest through the session report) of each test session, as one
Dagster run in a fresh process, with the multiprocess executor (each step its own process, as the
UI and the daemon run them: forked from a preloaded forkserver with the per-step thread budget
that follows the running steps, the same with the budget fixed at the fork, the same without a
budget, and Dagster's default spawn) and, as the baseline, the in-process
executor (what ``kneenav materialize`` uses); repeats alternate the order. Per run: wall time, and the peak of the
summed RSS of the whole process tree (polled every 0.1 s). Per step (multiprocess runs): its time
from the run's events and its own peak RSS (``process_peak_rss_mb`` of its materialization).

The sizing table extrapolates to a full-size session (10 min at 10 fps = 6000 frames, 1920x1080
color): per step, time = a + b * frames fitted over the three sizes, scaled by the pixel ratio
for the steps that touch full-resolution pixels; memory is the measured peak where it does not
grow with frames.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
SIZES_S = (1.0, 2.0, 4.0)
MULTIPROCESS_SPAWN = "multiprocess (spawn, Dagster's default)"
MULTIPROCESS_NO_BUDGET = "multiprocess (forkserver, no thread budget)"
MULTIPROCESS_FIXED = "multiprocess (forkserver, fixed thread budget)"
FULL_FRAMES = 6000                      # 10 min at 10 fps
FULL_PIXELS = 1920 * 1080
# steps whose work is per full-resolution pixel (decode, PNG writes, inpainting, point clouds);
# the networks run at their fixed input size and the registration on subsampled clouds
PIXEL_BOUND = ("frames", "marker_poses", "inpainted_frames", "bone_point_clouds", "session_report")


def partitioned_assets() -> list[str]:
    from kneenav_pipeline.cli.runner import toposorted_asset_keys
    from kneenav_pipeline.definitions import ALL_ASSETS

    part = {k.to_user_string() for a in ALL_ASSETS if a.partitions_def is not None for k in a.keys}
    return [k for k in toposorted_asset_keys() if k in part]


def _trained(root: Path) -> bool:
    tables = root / "out" / "tables"
    return all((tables / a / "all.parquet").is_file() for a in ("segmentation_model", "landmark_model"))


def setup_root(data: str | None, scratch: Path, progress) -> Path:
    """A trained demo root in ``scratch`` (copied from ``data`` when that one is trained)."""
    root = scratch / "root"
    if data and _trained(Path(data)):
        progress(f"copying the trained root {data}")
        shutil.copytree(data, root, symlinks=True)
        return root
    progress(f"no trained root given: running kneenav demo into {root} (about 11 minutes on 2 cores)")
    subprocess.run([sys.executable, "-m", "kneenav_pipeline", "demo", "--data", str(root)], check=True,
                   stdout=subprocess.DEVNULL)
    return root


def add_test_sessions(root: Path, progress, sizes_s=SIZES_S, sensor: dict | None = None,
                      prefix: str = "t") -> dict[str, int]:
    """Simulate the demo's test subject at each of ``sizes_s`` (s) into ``root``, with the demo
    preset's sensor or ``sensor`` (overrides of its settings); returns {session: 10 fps frames}."""
    from kneenav_pipeline.config import load_stage_params
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.sim.cohort import subject_specs
    from kneenav_pipeline.sim.session import build_manifest, simulate_session, write_preop

    layout = DataLayout(root)
    out = {}
    for seconds in sizes_s:
        params = load_stage_params("simulate", "demo", overrides={"seconds": seconds, "sensor": sensor or {}})
        spec = subject_specs(params, seed=0)[-1]          # the test subject of the demo cohort
        key = f"{prefix}{int(round(seconds * 10)):03d}"
        preop = write_preop(layout, spec)
        res = simulate_session(layout, key, spec, params)
        build_manifest(layout, key, spec, res.recording, preop, params)
        out[key] = int(round(seconds * 10))
        progress(f"simulated {key}: {seconds} s, {res.frames} source frames")
    return out


def _tree_rss_mb(proc) -> float:
    import psutil

    try:
        procs = [proc, *proc.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0.0
    total = 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2**20


def timed_run(cmd: list[str], env: dict) -> tuple[float, float]:
    """Run ``cmd``; returns (seconds, peak summed RSS of its process tree in MB)."""
    import psutil

    # the log goes to a file: a pipe nobody reads while the run lasts fills up and blocks Dagster
    with tempfile.TemporaryFile(mode="w+") as log:
        t0 = time.perf_counter()
        popen = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
        proc = psutil.Process(popen.pid)
        peak = 0.0
        while popen.poll() is None:
            peak = max(peak, _tree_rss_mb(proc))
            time.sleep(0.1)
        seconds = time.perf_counter() - t0
        if popen.returncode != 0:
            log.seek(0)
            tail = "\n".join(log.read().strip().splitlines()[-15:])
            raise RuntimeError(f"{' '.join(cmd[:4])} ... failed ({popen.returncode}):\n{tail}")
    return seconds, peak


def step_records(root: Path, run_id: str | None = None) -> dict[str, dict]:
    """{run_id: {step: {"seconds", "rss_mb", "train_s" (steps that train a model)}}} from the
    root's Dagster instance."""
    from dagster import DagsterEventType, DagsterInstance

    os.environ["DAGSTER_HOME"] = str(root / ".dagster")
    with DagsterInstance.get() as instance:
        runs = {}
        for run in instance.get_runs():
            if run_id and run.run_id != run_id:
                continue
            starts, steps = {}, {}
            for e in instance.all_logs(run.run_id):
                ev = e.dagster_event
                if ev is None or not ev.step_key:
                    continue
                if ev.event_type == DagsterEventType.STEP_START:
                    starts[ev.step_key] = e.timestamp
                elif ev.event_type == DagsterEventType.STEP_SUCCESS and ev.step_key in starts:
                    steps.setdefault(ev.step_key, {})["seconds"] = e.timestamp - starts[ev.step_key]
                elif ev.event_type == DagsterEventType.ASSET_MATERIALIZATION:
                    md = ev.event_specific_data.materialization.metadata
                    if "process_peak_rss_mb" in md:
                        steps.setdefault(ev.step_key, {})["rss_mb"] = float(md["process_peak_rss_mb"].value)
                    if "train_seconds" in md:          # a step that trains a model says how long that took
                        steps.setdefault(ev.step_key, {})["train_s"] = float(md["train_seconds"].value)
            runs[run.run_id] = {"run_id": run.run_id, "tags": dict(run.tags), "steps": steps}
        return runs


def latest_run_id(root: Path) -> str:
    """The id of the newest run in the root's Dagster instance (the one just timed)."""
    from dagster import DagsterInstance

    os.environ["DAGSTER_HOME"] = str(root / ".dagster")
    with DagsterInstance.get() as instance:
        latest = instance.get_runs(limit=1)
        return latest[0].run_id if latest else ""


def fit_line(frames, values):
    import numpy as np

    b, a = np.polyfit(np.asarray(frames, float), np.asarray(values, float), 1)
    return float(a), float(b)


def run(seconds: float | None = None, repeats: int = 2, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    import numpy as np
    import pandas as pd

    scratch = Path(tempfile.mkdtemp(prefix="kneenav-throughput-"))
    try:
        root = setup_root(data or os.environ.get("KNEENAV_DATA"), scratch, progress)
        sessions = add_test_sessions(root, progress)
        assets = partitioned_assets()
        env = {**os.environ, "KNEENAV_DATA": str(root), "DAGSTER_HOME": str(root / ".dagster"),
               "KNEENAV_PRESET": "demo", "KNEENAV_DEPLOYMENT": "local"}
        from dagster import DagsterInstance

        os.environ["DAGSTER_HOME"] = env["DAGSTER_HOME"]
        with DagsterInstance.get() as instance:
            instance.add_dynamic_partitions("sessions", list(sessions))
        dagster = lambda s: [sys.executable, "-m", "dagster", "asset", "materialize", "-m",  # noqa: E731
                             "kneenav_pipeline.definitions", "--select", ",".join(assets), "--partition", s]
        from kneenav_pipeline.defs.step_threads import step_threads

        fixed = str(step_threads())            # cores // concurrent steps, set once at each fork
        commands = {   # executor: (command, its environment)
            "multiprocess": (dagster, {**env, "KNEENAV_START_METHOD": "forkserver"}),
            MULTIPROCESS_FIXED: (dagster, {**env, "KNEENAV_START_METHOD": "forkserver", "KNEENAV_STEP_THREADS": fixed}),
            MULTIPROCESS_NO_BUDGET: (dagster, {**env, "KNEENAV_START_METHOD": "forkserver", "KNEENAV_STEP_THREADS": "0"}),
            MULTIPROCESS_SPAWN: (dagster, {**env, "KNEENAV_START_METHOD": "spawn"}),
            "in-process": (lambda s: [sys.executable, "-m", "kneenav_pipeline", "materialize", "--data", str(root),
                                      "--preset", "demo", "--select", ",".join(assets), "--session", s], env),
        }
        rows, executor_of = [], {}
        for rep in range(repeats):
            for session, frames in sessions.items():
                order = list(commands) if rep % 2 == 0 else list(commands)[::-1]
                for executor in order:
                    command, run_env = commands[executor]
                    secs, peak = timed_run(command(session), run_env)
                    executor_of[latest_run_id(root)] = executor
                    rows.append({"executor": executor, "session": session, "frames": frames, "repeat": rep,
                                 "seconds": secs, "tree_peak_rss_mb": peak})
                    progress(f"{executor} {session} ({frames} frames) repeat {rep + 1}/{repeats}: "
                             f"{secs:.1f} s, peak {peak:.0f} MB")
        runs = pd.DataFrame(rows)
        step_rows = []
        for rec in step_records(root).values():
            part = rec["tags"].get("dagster/partition")
            if part not in sessions or rec["tags"].get("kneenav/cli") == "materialize":
                continue                       # in-process runs: per-step RSS is the run's, not the step's
            if executor_of.get(rec["run_id"]) != "multiprocess":
                continue                       # the per-step table: the default (forkserver) runs
            for step, v in rec["steps"].items():
                step_rows.append({"session": part, "frames": sessions[part], "step": step, **v})
        steps = pd.DataFrame(step_rows)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    # the measurements themselves, so the tables can be re-derived without re-running
    runs.to_csv(Path(results).parent / "throughput_runs.csv", index=False)
    steps.to_csv(Path(results).parent / "throughput_steps.csv", index=False)
    return write_section(runs, steps, repeats, results)


def med_iqr(s, fmt="{:.1f}") -> str:
    return f"{fmt.format(s.median())} ({fmt.format(s.quantile(.25))}-{fmt.format(s.quantile(.75))})"


def write_section(runs, steps, repeats: int, results: Path) -> str:
    """The throughput section of ``results`` from the measurements (``runs``: one row per run;
    ``steps``: one per step of the default multiprocess runs), as written beside it in
    throughput_runs.csv and throughput_steps.csv; returns the markdown."""
    import pandas as pd

    from kneenav_pipeline.config import load_stage_params

    sensor = load_stage_params("simulate", "demo").sensor
    pixel_ratio = FULL_PIXELS / (sensor.color_width * sensor.color_height)
    lines = ["## Throughput and sizing (`kneenav bench throughput`)", "",
             f"Command: `kneenav bench throughput --repeats {repeats}`; date {date.today()}; machine: "
             f"{platform.machine()} with {os.cpu_count()} cores, Python {platform.python_version()}.",
             f"Inputs: the demo-preset test subject simulated at {', '.join(f'{s:g}' for s in SIZES_S)} s "
             f"({', '.join(str(int(s * 10)) for s in SIZES_S)} frames at 10 fps; {sensor.color_width}x"
             f"{sensor.color_height} color), models trained by `kneenav demo`. Each run materializes every "
             f"per-session asset of one session in a fresh process; {repeats} alternating repeats per executor.", "",
             "### Per-session path by executor", ""]
    table = []
    for (executor, frames), g in runs.groupby(["executor", "frames"]):
        table.append({"executor": executor, "frames": frames, "seconds, median (IQR)": med_iqr(g["seconds"]),
                      "frames/s": f"{frames / g['seconds'].median():.2f}",
                      "peak RSS of all processes (MB), median (IQR)": med_iqr(g["tree_peak_rss_mb"], "{:.0f}")})
    lines += [pd.DataFrame(table).to_markdown(index=False), ""]
    med = runs.groupby(["executor", "frames"])["seconds"].median().unstack(0)
    for mp in ("multiprocess", MULTIPROCESS_FIXED, MULTIPROCESS_NO_BUDGET, MULTIPROCESS_SPAWN):
        if {mp, "in-process"} <= set(med.columns):
            ratio = (med["in-process"] / med[mp]).round(2)
            lines += [f"Speed-up of the {mp} executor over in-process, by frames: "
                      + ", ".join(f"{f}: {r}x" for f, r in ratio.items()), ""]
    lines += ["The multiprocess executor runs each step in its own process: `multiprocess` forks them from "
              "Dagster's `forkserver` with the pipeline's modules preloaded, the garbage collector frozen on them, and "
              "each step's thread pools sized to the cores // the steps running at that moment (a registry of the "
              "step processes, read at each chunk of frames and each training epoch; `defs/deployment.py: "
              "local_executor`, `defs/step_threads.py`, `lib/frame_pool.py`; the default); `fixed thread budget` "
              "is the same with the budget fixed at each fork to cores // concurrent steps (`KNEENAV_STEP_THREADS`, "
              "the default before 2026-12-25's dynamic budget); `no thread budget` with `KNEENAV_STEP_THREADS=0` "
              "(every step sizes its pools to the whole machine); `spawn` starts each step from a fresh interpreter "
              "that imports Dagster, torch and Open3D again.", ""]
    cohort_s = runs[runs.executor == "multiprocess"].groupby("frames")["seconds"].median()
    a, b = fit_line(cohort_s.index, cohort_s.values)
    if b > 0:
        lines += [f"Growth (multiprocess): {a:.1f} s per session + {b:.2f} s per frame (least squares over the sizes); "
                  f"a cohort of N sessions of F frames takes about N x ({a:.0f} + {b:.2f} F) s here.", ""]
    else:
        lines += [f"Growth (multiprocess): the longer sessions ran faster than the shorter ones (a slope of {b:.2f} s "
                  "a frame over the sizes), so no per-frame growth can be read from this run.", ""]
    lines += ["### Per step (multiprocess runs): time and the step process's own peak RSS", ""]
    per, falling = [], []
    for step, g in steps.groupby("step"):
        row = {"step": step}
        for frames, gg in g.groupby("frames"):
            row[f"s @ {frames} fr"] = med_iqr(gg["seconds"])
        for frames, gg in g.groupby("frames"):
            row[f"MB @ {frames} fr"] = f"{gg['rss_mb'].median():.0f}" if gg["rss_mb"].notna().any() else "-"
        sec = g.groupby("frames")["seconds"].median()
        sa, sb = fit_line(sec.index, sec.values)
        if sb < 0 and step in (*PIXEL_BOUND, "propagated_labels", "bone_registrations"):
            falling.append(step)
        sb = max(sb, 0.0)                   # a negative slope is noise: no growth with frames
        scale = pixel_ratio if step in PIXEL_BOUND else 1.0
        row["full-size session, h (extrapolated)"] = f"{(sa + sb * FULL_FRAMES * scale) / 3600:.2f}"
        mem = g.groupby("frames")["rss_mb"].median()
        if mem.notna().all() and len(mem) > 1:
            ma, mb = fit_line(mem.index, mem.values)
            row["MB growth per frame"] = f"{mb:.2f}"
        per.append(row)
    total_h = sum(float(r["full-size session, h (extrapolated)"]) for r in per)
    lines += [pd.DataFrame(per).to_markdown(index=False), "",
              f"**A full-size session's per-session path, extrapolated: {total_h:.1f} h** on these {os.cpu_count()} "
              "cores (the sum of the steps; the multiprocess executor overlaps independent steps, so the run "
              "itself can be shorter).", ""]
    if falling:
        lines += [f"**Not a sizing:** {len(falling)} of the steps that carry the per-frame cost ({', '.join(falling)}) "
                  "took longer on the shorter sessions than on the longer ones in this run, so their slopes were cut "
                  "to 0 and the extrapolation above leaves their per-frame cost out. `kneenav bench full-size` "
                  "measures the full-size path directly.", ""]
    lines += [f"Extrapolation: per step, time = a + b x frames fitted over the three sizes, at {FULL_FRAMES} frames; "
              f"steps that work on full-resolution pixels ({', '.join(PIXEL_BOUND)}) are scaled by the pixel ratio "
              f"{pixel_ratio:.1f} (1920x1080 / demo color). The networks run at their fixed input size, the "
              f"registration on subsampled clouds, so their per-frame cost does not scale with the color size. "
              f"A step whose memory grows with frames holds per-frame data; the others stream.", ""]
    md = "\n".join(lines)
    write_results_section(results, "throughput", md)
    return md
