"""`kneenav bench confidence`: which registrations to accept, the thesis rule against the free-space test.

Simulated depth frames around posed bones (procedural femora and tibiae, and the real VSD meshes in
../shared/data/bones when present; ``kneenav_pipeline.sim.views.render_depth_view``) measured by
the simulated D435 (sim/sensor.py: correlated disparity noise, each view's own device flatness and
scale errors, imager shadow; 848x480 and 424x240 depth), a soft-tissue collar, the leg and drapes behind; segmented clouds that are the whole visible
bone or a 20-30 mm patch of it, with 0-40 % leaks from the collar at the mask border. Pose
hypotheses per view: the output of ``register`` itself, robust ICP from the true pose perturbed by
5-30 deg and up to 15 mm (local minima: wrong poses with high inlier ratios), and ICP from the true
pose flipped 180 deg about the viewing axis; each refined with the depth image as ``register``
does (``refine_with_depth``); :mod:`benchmarks.confidence_hypotheses` makes them. A hypothesis is
correct within 3 deg and 3 mm (translation at the bone's knee centre). For every hypothesis the free-space test accepts, the strongest distinct rival
(``lib/registration/rivals.py``) gives the margin ``rival_ratio``.

The views are split in two: the thresholds of the new test (support floor, free-space violation
limit, depth-confirmed surface floor) are chosen on the calibration half (highest recall with
precision >= 98 % over all leak rates), and every number in the tables is measured on the other
half. The plot (benchmarks/confidence_roc.png) sweeps each rule's threshold on the evaluation half.
"""

from __future__ import annotations

import itertools
import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from benchmarks.confidence_hypotheses import K_SIGMAS, LEAKS, hypotheses, tibia_exposure_hypotheses
from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
SHARED_BONES = REPO.parent / "shared" / "data" / "bones"
RIVAL_SWEEP = (0.8, 0.85, 0.9, 0.95, 1.0)


def precision_recall(accept: np.ndarray, correct: np.ndarray) -> tuple[float, float]:
    """(precision, recall) of boolean decisions against boolean truth (NaN when undefined)."""
    tp = int((accept & correct).sum())
    precision = tp / int(accept.sum()) if accept.any() else float("nan")
    recall = tp / int(correct.sum()) if correct.any() else float("nan")
    return precision, recall


def accept(df, s: float, v: float, c: float, min_tested: int = 50, k: float | None = None,
           pred: tuple[float, float] = (np.inf, np.inf)) -> np.ndarray:
    """The new test's decision for evidence rows (support, violations, confirmed surface, the
    predicted SD of rotation and translation ``pred``), with the free-space tolerance at ``k``
    stereo sigmas (None: the evidence of the default)."""
    tag = "" if k is None else f"_k{k:g}"
    return ((df["support"].to_numpy() >= s) & (df[f"violation_ratio{tag}"].to_numpy() <= v)
            & (df[f"consistent_ratio{tag}"].to_numpy() >= c) & (df["tested_pixels"].to_numpy() >= min_tested)
            & (df["predicted_rot_sd_deg"].to_numpy() <= pred[0]) & (df["predicted_trans_sd_mm"].to_numpy() <= pred[1]))


def accept_unrivalled(df, s: float, v: float, c: float, r: float, k: float | None = None,
                      pred: tuple[float, float] = (np.inf, np.inf)) -> np.ndarray:
    """:func:`accept`, and no distinct rival with ``r`` or more of the pose's confirmed pixels
    (``rival_ratio``; NaN = not computed, counted as no rival; computed at the default ``k``)."""
    return accept(df, s, v, c, k=k, pred=pred) & (df["rival_ratio"].fillna(0.0).to_numpy() < r)


def rival_sweep(df, s: float, v: float, c: float, k: float | None = None, leaks=(0.2, None),
                pred: tuple[float, float] = (np.inf, np.inf)) -> "pd.DataFrame":
    """Precision and recall with the rival margin at several ratios (inf = off), at each of ``leaks``
    (None = all rows)."""
    import pandas as pd

    rows = []
    for r in RIVAL_SWEEP + (np.inf,):
        row = {"refuse when a rival has >= this share": "off" if np.isinf(r) else f"{r:.2f}"}
        for leak in leaks:
            d = df if leak is None else df[np.isclose(df["leak"], leak)]
            p, rc = precision_recall(accept_unrivalled(d, s, v, c, r, k, pred), d["correct"].to_numpy())
            tag = "all" if leak is None else f"{int(leak * 100)} % leaks"
            row[f"precision ({tag})"], row[f"recall ({tag})"] = p, rc
        rows.append(row)
    return pd.DataFrame(rows)


PRED_ROT_DEG = (np.inf, 20.0, 15.0, 10.0, 7.0, 5.0)
PRED_TRANS_MM = (np.inf, 10.0, 7.0, 5.0, 3.0)


def calibrate(df, min_precision: float = 0.98) -> dict:
    """The thresholds with the highest recall at precision >= ``min_precision`` (ties: the first
    found, the loosest predicted-error limits and the strictest others); when none reaches it,
    the highest precision. {s, v, c, k, pred, precision, recall} (on ``df``)."""
    correct = df["correct"].to_numpy()
    best, fallback = None, None
    grid = itertools.product(K_SIGMAS, (0.3, 0.4, 0.5, 0.6, 0.7), (0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.1),
                             (0.2, 0.3, 0.4, 0.5, 0.6), PRED_ROT_DEG, PRED_TRANS_MM)
    for k, s, v, c, pr, pt in grid:
        p, r = precision_recall(accept(df, s, v, c, k=k, pred=(pr, pt)), correct)
        if p != p or r != r:
            continue
        cand = {"s": s, "v": v, "c": c, "k": k, "pred": (pr, pt), "precision": p, "recall": r}
        if p >= min_precision and (best is None or r > best["recall"]):
            best = cand
        if r >= 0.5 and (fallback is None or p > fallback["precision"]):
            fallback = cand
    return best or fallback


def roc_png(df, s: float, v: float, c: float, k: float, path: Path) -> Path:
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
        pts = [precision_recall(d["support"].to_numpy() >= t, correct) for t in np.linspace(0.3, 1.0, 36)]
        ax.plot([r for _, r in pts], [p for p, _ in pts], "o-", ms=3, label="thesis: inlier ratio >= t")
        pts = [precision_recall(accept(d, s, vv, c, k=k), correct) for vv in np.concatenate([[0.0], np.logspace(-3, 0, 30)])]
        ax.plot([r for _, r in pts], [p for p, _ in pts], "s-", ms=3, label="free space: violations <= v")
        pts = [precision_recall(accept_unrivalled(d, s, v, c, r, k), correct) for r in np.linspace(0.5, 1.5, 21)]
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
    best = calibrate(cal)
    s, v, c, k, pred = best["s"], best["v"], best["c"], best["k"], best["pred"]
    r_max = ConfidenceParams().max_rival_ratio
    table = []
    for leak in LEAKS:
        d = ev[np.isclose(ev["leak"], leak)]
        correct = d["correct"].to_numpy()
        thesis = d["support"].to_numpy() >= 0.8
        for rule, acc in (("thesis (>= 80 % within 2 mm)", thesis),
                          ("free space + support", accept(d, s, v, c, k=k)),
                          ("+ predicted error", accept(d, s, v, c, k=k, pred=pred)),
                          (f"+ rival margin (< {r_max:.0%})", accept_unrivalled(d, s, v, c, r_max, k, pred))):
            p, r = precision_recall(acc, correct)
            table.append({"leaks": f"{int(leak * 100)} %", "rule": rule, "hypotheses": len(d),
                          "correct": int(correct.sum()), "accepted": int(acc.sum()),
                          "precision": p, "recall": r,
                          "wrong accepted": int((acc & ~correct).sum()), "correct refused": int((~acc & correct).sum())})
    whole = accept_unrivalled(ev, s, v, c, r_max, k, pred)
    p_all, r_all = precision_recall(whole, ev["correct"].to_numpy())
    wrong = ev[whole & ~ev["correct"].to_numpy()]
    plot = roc_png(ev, s, v, c, k, Path(results).parent / "confidence_roc.png")
    by_source = []
    for source, d in ev.groupby("source"):
        p, r = precision_recall(accept_unrivalled(d, s, v, c, r_max, k, pred), d["correct"].to_numpy())
        pt, rt = precision_recall(d["support"].to_numpy() >= 0.8, d["correct"].to_numpy())
        by_source.append({"hypotheses from": source, "n": len(d), "correct": int(d["correct"].sum()),
                          "new precision": p, "new recall": r, "thesis precision": pt, "thesis recall": rt})
    by_patch = []
    for (depth, patch), d in ev.groupby(["depth", "patch_mm"]):
        p, r = precision_recall(accept_unrivalled(d, s, v, c, r_max, k, pred), d["correct"].to_numpy())
        by_patch.append({"depth": depth, "segmented": "all visible bone" if np.isinf(patch) else f"a {patch:.0f} mm patch",
                         "hypotheses": len(d), "correct": int(d["correct"].sum()),
                         "register within 3 deg / 3 mm": f"{d[d['source'] == 'register']['correct'].mean():.0%}",
                         "precision": p, "recall": r})
    tib = pd.DataFrame(tibia_exposure_hypotheses(max(3, 2 * repeats), 6, progress=progress))
    tib.drop(columns=["T", "centre"]).to_csv(Path(results).parent / "confidence_tibia_hypotheses.csv", index=False)
    tib_table = []
    for source in ("all", "register"):
        d = tib if source == "all" else tib[tib["source"] == "register"]
        correct = d["correct"].to_numpy()
        # analysis, not adopted: confirmed share of the surface the sensor can see (occluded pixels
        # left out), the tibia being mostly behind the femur, menisci and fat pad
        seen = d.copy()
        for col in [x for x in d.columns if x.startswith("consistent_ratio")]:
            viol = d[col.replace("consistent", "violation")]
            seen[col] = d[col] / (d[col] + viol).clip(lower=1e-9)
        for rule, acc in (("thesis (>= 80 % within 2 mm)", d["support"].to_numpy() >= 0.8),
                          ("the whole test (calibrated above)", accept_unrivalled(d, s, v, c, r_max, k, pred)),
                          ("analysis: confirmed share of the unoccluded surface", accept_unrivalled(seen, s, v, c, r_max,
                                                                                                   k, pred))):
            p, r = precision_recall(acc, correct)
            tib_table.append({"hypotheses": "all" if source == "all" else "register only", "rule": rule, "n": len(d),
                              "correct": int(correct.sum()), "accepted": int(acc.sum()),
                              "wrong accepted": int((acc & ~correct).sum()),
                              "false success (of wrong)": float((acc & ~correct).sum() / max(1, (~correct).sum())),
                              "precision": p, "recall (correct accepted)": r})
    sep = ev.groupby("correct")[f"violation_ratio_k{k:g}"].describe(percentiles=[0.5, 0.95])[["count", "50%", "95%", "max"]]
    pred_txt = ("off" if np.isinf(pred[0]) and np.isinf(pred[1]) else
                f"predicted SD <= {pred[0]:g} deg and <= {pred[1]:g} mm")
    reached = "precision >= 98 %" if best["precision"] >= 0.98 else (
        f"no setting reached precision 98 %: the most precise with recall >= 50 % ({best['precision']:.3f})")
    parts = ["## Registration success test (`kneenav bench confidence`)", "",
             f"Command: `kneenav bench confidence --repeats {max(2, repeats)}`; date {date.today()}; machine: "
             f"{platform.machine()} with {os.cpu_count()} cores; {time.perf_counter() - t0:.0f} s.", "",
             f"Inputs: {df['view'].nunique()} simulated depth views of {df['mesh'].nunique()} bone meshes "
             f"({', '.join(sorted(df['mesh'].unique()))}); leaks {', '.join(f'{int(x * 100)} %' for x in LEAKS)}; "
             "segmentation = all visible bone, or a 30 or 20 mm patch of it; depth measured by the realistic D435 "
             "model at 848x480 and 424x240 (87 deg: stereo noise sigma 1.15 and 2.3 mm at 400 mm; each view a "
             "device of its own); "
             f"{len(df)} pose hypotheses (register, ICP from perturbed and flipped truth). Correct: within 3 deg "
             "and 3 mm of the truth.", "",
             f"Calibrated on half of the views (over all leak rates, highest recall at precision >= 98 %; {reached}): "
             f"support >= {s}, free-space violations <= {v:.1%} at a tolerance of 1.5 mm + {k:g} sigma(z) (the stereo "
             f"noise of the view's depth camera), depth-confirmed surface >= {c:.0%}, predicted error (uncertainty.py): "
             f"{pred_txt}. Measured on the other half: the whole test (with the rival margin) precision {p_all:.3f}, "
             f"recall {r_all:.3f}; {len(wrong)} wrong poses accepted "
             f"({(len(wrong) / max(1, int(whole.sum()))):.1%} of the accepted; their true error median "
             f"{wrong['rot_err_deg'].median() if len(wrong) else float('nan'):.1f} deg / "
             f"{wrong['trans_err_mm'].median() if len(wrong) else float('nan'):.1f} mm, "
             f"{int(((wrong['rot_err_deg'] > 10) | (wrong['trans_err_mm'] > 10)).sum())} beyond 10 deg or 10 mm).", "",
             pd.DataFrame(table).to_markdown(index=False, floatfmt=".3f"), "",
             f"The rival margin (`lib/registration/rivals.py`; default {r_max:.2f}, chosen on this bench and "
             "`bench confidence-scene` together) at other ratios, evaluation half:", "",
             rival_sweep(ev, s, v, c, k, pred=pred).to_markdown(index=False, floatfmt=".3f"), "",
             "By where the hypotheses come from (all leak rates, evaluation half; new = the whole test):", "",
             pd.DataFrame(by_source).to_markdown(index=False, floatfmt=".3f"), "",
             "By depth resolution and the size of the segmented patch (the whole test, evaluation half): on the realistic sensor a small "
             "patch does not fix the pose to 3 deg / 3 mm however it is registered:", "",
             pd.DataFrame(by_patch).to_markdown(index=False, floatfmt=".3f"), "",
             "Free-space violation ratio of correct and wrong hypotheses (evaluation half):", "",
             sep.rename(index={True: "correct", False: "wrong"}).to_markdown(floatfmt=".3f"), "",
             f"![precision and recall]({plot.name})", "",
             "### Tibia only: the exposures of a TKA (held out)", "",
             f"{tib['view'].nunique()} views of {tib['view'].str.split('-').str[0].nunique()} procedural knees "
             "(`sim.knee_views.knee_depth_views`: frames of the whole simulated surgical scene; the tibia's true "
             "mask, its anterior plateau and rim, with 10 or 20 % border leaks onto tissue, menisci and the femur; "
             f"848x480 depth; median {tib.groupby('view')['points'].first().median():.0f} points), hypotheses as "
             "above, judged with the thresholds calibrated above (none of these views took part). False success = "
             "wrong poses accepted / wrong poses. Rows in `benchmarks/confidence_tibia_hypotheses.csv`.", "",
             pd.DataFrame(tib_table).to_markdown(index=False, floatfmt=".3f"), ""]
    md = "\n".join(parts) + "\n"
    write_results_section(results, "confidence", md)
    return md
