"""`kneenav demo`: simulate a small cohort, materialize every built stage, print the result table."""

from __future__ import annotations

import resource
import time
from pathlib import Path

from ..lib.layout import DataLayout, resolve_data_root


def built_asset_keys() -> list[str]:
    """Every asset key, in topological order."""
    from ..defs.runner import toposorted_asset_keys

    return list(toposorted_asset_keys())


def run_demo(args) -> int:
    from tqdm import tqdm

    from ..cli import run_materialize
    from ..config import load_stage_params
    from ..defs.runner import use_data_root
    from ..lib.results import build_result_table, format_result_table, write_result_json
    from .cohort import simulate_cohort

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
    keys = built_asset_keys()
    if keys:
        run_materialize(DataLayout(root), keys, layout.session_keys(), "demo", debug=getattr(args, "debug", False))
    else:
        print("no pipeline stage is built yet beyond the simulator: nothing to materialize")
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
    return 0
