"""`kneenav bench landmarks`: the deep-learning and geometric landmark methods side by side.

Reads the ``landmark_predictions`` tables of the test sessions of a data root where the landmark
stage has run (``kneenav demo`` makes one; ``--data`` or KNEENAV_DATA, default ``data/demo``) and
writes, per landmark and method, the scored frames, failures, the median error with its
inter-quartile range (px; for lines the mean endpoint distance to the fitted line, as the thesis),
the median angle (lines) and the median error in mm, beside the thesis's Whiteside's-line numbers;
and a box plot of the pixel errors (benchmarks/landmarks_errors.png).
"""

from __future__ import annotations

import os
import platform
from datetime import date
from pathlib import Path

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
THESIS = {"femur/whitesides_line": "DL 4.94 px median; 7.25 px between two acquisitions by one surgeon"}


def _iqr(s) -> str:
    s = s.dropna()
    if s.empty:
        return "-"
    return f"{s.median():.2f} ({s.quantile(.25):.2f}-{s.quantile(.75):.2f})"


def comparison_rows(tables) -> list[dict]:
    """Rows per (bone, landmark, method) over the concatenated prediction tables."""
    rows = []
    scored = tables[tables["reference_visible"]]
    for (bone, name, method), g in scored.groupby(["bone", "landmark", "method"]):
        ok = g[g["detected"]]
        key = f"{bone}/{name}"
        rows.append({"landmark": key, "method": method, "sessions": g["session"].nunique(), "frames": len(g),
                     "failures": int((~g["detected"]).sum()), "error px median (IQR)": _iqr(ok["err_px"]),
                     "angle deg median": f"{ok['angle_deg'].median():.1f}" if ok["angle_deg"].notna().any() else "-",
                     "error mm median (IQR)": _iqr(ok["err_mm"]), "thesis": THESIS.get(key, "")})
    order = {"dl": 0, "geometric": 1}
    return sorted(rows, key=lambda r: (r["landmark"], order.get(r["method"], 2), r["method"]))


def run(seconds: float | None = None, repeats: int = 5, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    import pandas as pd

    from kneenav_pipeline.lib.landmarks.evaluation import error_boxplot_png
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import load_manifest

    root = Path(data or os.environ.get("KNEENAV_DATA") or REPO / "data" / "demo")
    layout = DataLayout(root)
    parts = ["## Landmarks (`kneenav bench landmarks`)", "",
             f"Command: `kneenav bench landmarks --data {root}`; date {date.today()}; machine: {platform.machine()} "
             f"with {os.cpu_count()} cores.", ""]
    frames = []
    for s in layout.session_keys() if root.is_dir() else []:
        m = load_manifest(layout.manifest_path(s))
        path = layout.table_path("landmark_predictions", s)
        if m.role == "test" and path.exists():
            frames.append(pd.read_parquet(path))
    if not frames:
        parts.append(f"No test session with landmark predictions under {root}: run `kneenav demo` first.")
    else:
        tables = pd.concat(frames, ignore_index=True)
        progress(f"{len(tables)} prediction rows from {tables['session'].nunique()} test sessions")
        ref = tables["reference"].iloc[0]
        plot = error_boxplot_png(tables, Path(results).parent / "landmarks_errors.png",
                                 "landmark errors on the test sessions (px)")
        parts += [f"Inputs: test sessions {sorted(tables['session'].unique())} of `{root}`, models "
                  f"{sorted(tables['model_version'].unique())}; reference: {ref} "
                  "(the simulator's projection of the true landmark on visible bone). Scored: frames where the "
                  "reference sees the landmark; a failure is a frame where the method gives nothing (DL: no "
                  "pixel above the threshold; geometric: no successful registration in that frame).", "",
                  pd.DataFrame(comparison_rows(tables)).to_markdown(index=False), ""]
        if plot:
            parts += [f"![landmark errors]({plot.name})", ""]
        parts += ["Landmarks with no row were not visible in any test frame (the hand-held camera of the "
                  "simulated sessions looks at the anterior, flexed knee: the posterior condyles and "
                  "epicondyles are rarely on visible bone); landmarks seen in too few training frames get no "
                  "model (landmark_model table)."]
    md = "\n".join(parts) + "\n"
    write_results_section(results, "landmarks", md)
    return md
