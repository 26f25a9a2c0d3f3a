"""The tables of `kneenav bench landmarks` (:mod:`benchmarks.landmarks` runs the bench): rows built
from the concatenated prediction tables of every route (``method``: ``dl heatmap``, ``dl binary``,
``geometric``, ``fused heatmap``, ...), and the raters' spread on the VSD femora."""

from __future__ import annotations

from pathlib import Path

from benchmarks.registration import SHARED_BONES

THESIS = {"femur/whitesides_line": "DL 4.94 px median; 7.25 px between two acquisitions by one surgeon"}
METHODS = ("heatmap", "binary")


def iqr_text(s) -> str:
    """``median (q25-q75)`` of a series with two decimals; ``-`` when it holds no number."""
    s = s.dropna()
    if s.empty:
        return "-"
    return f"{s.median():.2f} ({s.quantile(.25):.2f}-{s.quantile(.75):.2f})"


def comparison_rows(tables) -> list[dict]:
    """Rows per (bone, landmark, route) over the concatenated prediction tables (``method`` the
    route: ``dl heatmap``, ``dl binary``, ``geometric``, ``fused heatmap``, ...)."""
    rows = []
    scored = tables[tables["reference_visible"]]
    for (bone, name, method), g in scored.groupby(["bone", "landmark", "method"]):
        ok = g[g["detected"]]
        key = f"{bone}/{name}"
        # a route that gives nothing in a frame has failed there: its error counts as infinite
        with_misses = g["err_px"].where(g["detected"], float("inf")).median()
        rows.append({"landmark": key, "route": method, "sessions": g["session"].nunique(), "frames": len(g),
                     "failures": int((~g["detected"]).sum()), "error px median (IQR)": iqr_text(ok["err_px"]),
                     "px median, a miss failed": "miss" if with_misses == float("inf") else f"{with_misses:.2f}",
                     "angle deg median": f"{ok['angle_deg'].median():.1f}" if ok["angle_deg"].notna().any() else "-",
                     "error mm median (IQR)": iqr_text(ok["err_mm"]), "thesis": THESIS.get(key, "")})
    order = {"dl heatmap": 0, "dl binary": 1, "geometric": 2, "fused heatmap": 3, "fused binary": 4}
    return sorted(rows, key=lambda r: (r["landmark"], order.get(r["route"], 5), r["route"]))


def fusion_rows(tables) -> list[dict]:
    """Which route wins where, per learned method: the fused route's frames by source (geometric,
    the network, or both averaged, :mod:`kneenav_pipeline.lib.landmarks.fusion`), each source's
    median error there, and on the frames where both routes answer, how often the geometric one is
    the closer."""
    import pandas as pd

    rows = []
    scored = tables[tables["reference_visible"]]
    for method in METHODS:
        fused = scored[(scored["method"] == f"fused {method}") & scored["detected"]]
        for source, g in fused.groupby("source"):
            rows.append({"learned method": method, "fused frames from": source, "frames": len(g),
                         "error px median": round(float(g["err_px"].median()), 2)})
        key = ["session", "frame_index", "bone", "landmark"]
        both = scored[scored["method"] == "geometric"].merge(
            scored[scored["method"] == f"dl {method}"], on=key, suffixes=("_geo", "_dl"))
        both = both[both["detected_geo"] & both["detected_dl"]]
        if len(both):
            rows.append({"learned method": method, "fused frames from": "both answer: geometric closer",
                         "frames": len(both), "error px median": "",
                         "share": round(float((both["err_px_geo"] < both["err_px_dl"]).mean()), 2)})
    return pd.DataFrame(rows).astype(object).fillna("").to_dict("records") if rows else []


def error_model_rows(tables) -> list[dict]:
    """How well each route's predicted error (``predicted_err_px``) foretells its error: per route
    with an error model, the scored frames, the median predicted and true error (px), the median
    of their ratio, and the share of frames within 1 and 2 predicted SDs (a calibrated Gaussian
    model: 39 % and 86 % for a 2D radial error)."""
    scored = tables[tables["reference_visible"] & tables["detected"] & tables["predicted_err_px"].notna()]
    rows = []
    for route, g in scored.groupby("method"):
        ratio = g["err_px"] / g["predicted_err_px"]
        rows.append({"route": route, "frames": len(g), "predicted px median": round(float(g["predicted_err_px"].median()), 2),
                     "error px median": round(float(g["err_px"].median()), 2),
                     "error / predicted, median": round(float(ratio.median()), 2),
                     "within 1 SD": round(float((ratio <= 1).mean()), 2), "within 2 SD": round(float((ratio <= 2).mean()), 2)})
    return rows


def must_show_rows(tables) -> list[dict]:
    """Per landmark, the heatmap routes on the same frames (a miss counted as failed): DL, geometric
    and fused median px and mm, and whether the fused one is at or below the better of the two."""
    import numpy as np

    scored = tables[tables["reference_visible"]]
    rows = []
    for (bone, name), g in scored.groupby(["bone", "landmark"]):
        row = {"landmark": f"{bone}/{name}", "frames": int(g["frame_index"].nunique())}
        med = {}
        for route in ("dl heatmap", "geometric", "fused heatmap"):
            r = g[g["method"] == route]
            if r.empty:
                med[route] = (np.inf, np.inf)
            else:
                med[route] = tuple(float(r[c].where(r["detected"], np.inf).median()) for c in ("err_px", "err_mm"))
            row[f"{route} px / mm"] = "miss" if not np.isfinite(med[route][0]) else \
                f"{med[route][0]:.2f} / {med[route][1]:.2f}"
        best = min(med["dl heatmap"][0], med["geometric"][0])
        row["fused <= min(DL, geometric)"] = "-" if not np.isfinite(best) and not np.isfinite(med["fused heatmap"][0]) \
            else ("yes" if med["fused heatmap"][0] <= best + 1e-9 else "no")
        rows.append(row)
    return rows


def learning_curve_rows(runs: dict) -> list[dict]:
    """The heatmap route by training set: ``runs`` {label: (training sessions, training s, its
    prediction tables)}; per set, Whiteside's line's DL median px, mm and angle deg over the frames
    it answers, and the median over landmarks of each landmark's DL median px (a miss failed)."""
    import numpy as np

    rows = []
    for label, (sessions, seconds, t) in runs.items():
        d = t[t["reference_visible"] & (t["method"] == "dl heatmap")]
        per_landmark = d.assign(err=d["err_px"].where(d["detected"], np.inf)).groupby(["bone", "landmark"])["err"].median()
        w = d[(d["bone"] == "femur") & (d["landmark"] == "whitesides_line") & d["detected"]]
        rows.append({"trained on": label, "sessions": len(sessions), "training s": round(seconds, 1),
                     "Whiteside's line px / mm / deg": "-" if w.empty else
                     f"{w['err_px'].median():.2f} / {w['err_mm'].median():.2f} / {w['angle_deg'].median():.1f}",
                     "median over landmarks, px (a miss failed)": "-" if per_landmark.empty else
                     ("miss" if not np.isfinite(per_landmark.median()) else f"{per_landmark.median():.2f}"),
                     "landmarks scored": len(per_landmark)})
    return rows


def rater_rows(bones_dir: Path = SHARED_BONES) -> list[dict]:
    """The human yardstick: per femoral landmark, the median and IQR (mm) of each rater's pick
    to the mean of the other raters' (VSD femora, 5 raters x 4 trials; empty without the data)."""
    import numpy as np
    import pandas as pd

    from kneenav_pipeline.lib.landmarks.evaluation import rater_spread_mm
    from kneenav_pipeline.sim.bones import read_vsd_landmarks

    spread: dict[str, list] = {}
    files = sorted(Path(bones_dir).glob("vsd_*/femur_landmarks_5raters.json")) if Path(bones_dir).is_dir() else []
    for f in files:
        for name, picks in read_vsd_landmarks(f)[1].items():
            spread.setdefault(f"femur/{name}", []).append(rater_spread_mm(picks))
    return [{"landmark": k, "femora": len(v), "picks": int(sum(len(x) for x in v)),
             "rater to the others' mean, mm median (IQR)": iqr_text(pd.Series(np.concatenate(v)))}
            for k, v in sorted(spread.items())]
