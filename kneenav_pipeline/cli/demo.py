"""`kneenav demo`: simulate a small cohort, materialize every built stage, print the result table."""

from __future__ import annotations

import resource
import time
from pathlib import Path

from ..lib.layout import DataLayout, resolve_data_root


def run_demo(args) -> int:
    from tqdm import tqdm

    from .verbs import run_materialize
    from ..config import load_stage_params
    from .runner import toposorted_asset_keys, use_data_root
    from ..lib.results import build_result_table, format_result_table, write_result_json
    from ..sim.cohort import simulate_cohort

    t0 = time.perf_counter()
    root = resolve_data_root(getattr(args, "data", None) or Path("data") / "demo")
    layout = use_data_root(root)
    over = {k: v for k, v in (("subjects", args.subjects), ("seconds", args.seconds)) if v is not None}
    params = load_stage_params("simulate", "demo", overrides=over)
    if not layout.session_keys():
        print(f"simulating {params.subjects} sessions ({params.seconds} s each, demo preset) into {root}")
        simulate_cohort(root, params, seed=args.seed,
                        progress_factory=lambda s, n: tqdm(total=n, desc=f"simulate {s}", unit="frame"))
    else:
        print(f"using the {len(layout.session_keys())} sessions already in {root}")
    keys = list(toposorted_asset_keys())
    run_materialize(DataLayout(root), keys, layout.session_keys(), "demo", debug=getattr(args, "debug", False))
    table = build_result_table(DataLayout(root))
    table["seconds"] = round(time.perf_counter() - t0, 1)
    table["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    table["stages"] = keys
    print(format_result_table(table))
    reports = DataLayout(root).out_dir / "session_report"
    for key in layout.session_keys():
        if (reports / key / "report.html").is_file():
            print(f"report {key}: {reports / key / 'report.html'}")
    if (reports / "index.html").is_file():
        print(f"cohort index: {reports / 'index.html'}")
    print(f"sessions: {root / 'sessions'}; contact sheets: {root / 'sim'}/<session>/contact_sheet.png")
    print(f"{table['seconds']} s, peak RSS {table['peak_rss_mb']} MB")
    if args.json:
        print(f"wrote {write_result_json(table, args.json)}")
    if getattr(args, "results", None):
        print(f"wrote the demo section of {write_demo_section(args.results, table, params)}")
    return 0


def write_demo_section(results: Path, table: dict, params) -> Path:
    """The ``demo`` section of benchmarks/RESULTS.md: the command, machine, time and the result
    table of the run (the README quotes the demo's numbers from here)."""
    import os
    import platform
    from datetime import date

    from ..lib.results import landmark_table_markdown, result_table_markdown, write_results_section

    md = "\n".join([
        "## Demo (`kneenav demo --results benchmarks/RESULTS.md`)", "",
        f"Command: `kneenav demo --data DIR --results benchmarks/RESULTS.md` into an empty DIR; date {date.today()}; "
        f"machine: {platform.machine()} with {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"{table['seconds']:.0f} s wall time, peak RSS {table['peak_rss_mb']:.0f} MB.",
        f"Input: {params.subjects} simulated demo-preset sessions of {params.seconds} s (sensor model "
        f"`{params.sensor.model}`); rows: the test sessions. Registration columns: `success test` and "
        "`thesis rule` are shares of the attempted frames; `accepted and < 3 deg, < 3 mm` the share whose accepted "
        "pose is within the clinical requirement (true error); true errors are medians over accepted poses, "
        "translation at the bone's knee centre; `floor` the session's sensor-only floor (6 spread frames per "
        "bone: the true visible surface under the ground-truth mask, measured by the session's sensor without tissue "
        "or occluders, registered alike) and `/ floor` the ratio of the two medians.", "",
        result_table_markdown(table), "",
        "Landmarks, per route (`landmark_predictions`; the reference is the simulator's projection of the true "
        "landmark on visible bone; medians over the frames a route answers, px at the color resolution and mm on "
        "the bone; a failure is a frame the route gives nothing in):", "",
        landmark_table_markdown(table), ""])
    return write_results_section(results, "demo", md)
