"""The session report: one self-contained HTML page per session (figures embedded as base64 PNG,
and kept beside it as files), and a cohort index linking the sessions.

Reads only what the assets wrote (their Parquet tables and figures), so a report can be rebuilt at
any time; sections whose stage has not run say so instead of failing.
"""

from __future__ import annotations

import base64
import html
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_text_atomic
from .layout import DataLayout
from .results import read_asset_table


@dataclass
class SessionReport:
    path: Path                                        # the HTML file
    figures: dict[str, Path] = field(default_factory=dict)
    markdown: str = ""                                # the key figures, for the Dagster UI
    views_3d: int = 0                                 # interactive 3D views on the page


def contact_sheet_png(images: list[tuple[str, np.ndarray]], path: Path, columns: int = 4, width: int = 320) -> Path:
    """A grid of captioned RGB frames (each scaled to ``width`` px) as one PNG."""
    import cv2

    tiles = []
    for caption, rgb in images:
        h = int(round(rgb.shape[0] * width / rgb.shape[1]))
        t = cv2.resize(np.ascontiguousarray(rgb[..., ::-1]), (width, h), interpolation=cv2.INTER_AREA)
        cv2.putText(t, caption, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    with atomic_path(path) as tmp:
        cv2.imwrite(str(tmp), np.vstack(rows))
    return Path(path)


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"><figcaption>' \
           f'{html.escape(alt)}</figcaption></figure>'


def _df_html(df) -> str:
    # spaces for underscores: a header can then wrap instead of widening its column
    df = df.rename(columns=lambda c: str(c).replace("_", " "))
    return df.to_html(index=False, float_format=lambda v: f"{v:.3g}", border=0, na_rep="-")


def _recording_facts(rec) -> "pd.DataFrame":  # noqa: F821
    """One row per fact, one column per stream: two streams' fourteen facts fit a page's width."""
    cols = [c for c in ("kind", "width", "height", "fps", "frames", "dropped_frames", "encoding",
                        "distortion_model", "duration_s", "format", "truncated", "device", "serial") if c in rec]
    facts = rec.set_index("stream")[cols].T if "stream" in rec else rec[cols].T
    return facts.reset_index().rename(columns={"index": "fact"})


def build_session_report(layout: DataLayout, session: str, *, contact_sheet_frames: int = 12,
                         view_3d_frame: int | None = None) -> SessionReport:
    """Write ``out/session_report/<session>/report.html`` (+ PNGs) and refresh the cohort index.
    The page's 3D views (:mod:`.report_3d`) load ``../plotly.min.js``, written once beside the
    session folders."""
    import pandas as pd

    from .manifest import load_manifest
    from .images import read_rgb

    out = layout.asset_dir("session_report", session)
    out.mkdir(parents=True, exist_ok=True)
    m = load_manifest(layout.manifest_path(session))
    rep = SessionReport(out / "report.html")
    body, md = [], [f"## {session} ({m.subject}, {m.knee_side} knee, role {m.role})"]

    rec = read_asset_table(layout, "recording", session)
    body.append("<h2>Recording</h2>")
    body.append(_df_html(_recording_facts(rec)) if rec is not None else "<p>recording not materialized</p>")

    frames = read_asset_table(layout, "inpainted_frames", session)
    if frames is not None and len(frames):
        pick = frames.iloc[np.unique(np.linspace(0, len(frames) - 1, min(contact_sheet_frames, len(frames)))
                                     .round().astype(int))]
        d = layout.asset_dir("inpainted_frames", session)
        sheet = contact_sheet_png([(f"frame {int(r.frame_index)}", read_rgb(d / r.path)) for r in pick.itertuples()],
                                  out / "contact_sheet.png")
        rep.figures["contact_sheet"] = sheet
        body += ["<h2>Frames</h2>", f"<p>{len(frames)} frames at 10 fps, markers inpainted.</p>",
                 _img(sheet, "contact sheet")]

    masks = read_asset_table(layout, "bone_masks", session)
    body.append("<h2>Segmentation</h2>")
    if masks is None:
        body.append("<p>bone_masks not materialized</p>")
    else:
        rows = []
        for bone in ("femur", "tibia"):
            if f"iou_{bone}" in masks:
                iou, dice = masks[f"iou_{bone}"].dropna(), masks[f"dice_{bone}"].dropna()
                rows.append({"bone": bone, "frames scored": len(iou), "IoU median": iou.median(),
                             "IoU IQR": f"{iou.quantile(.25):.3f}-{iou.quantile(.75):.3f}" if len(iou) else "-",
                             "Dice median": dice.median()})
        if rows:
            seg = pd.DataFrame(rows)
            body.append(_df_html(seg))
            md.append("**Segmentation**\n\n" + seg.to_markdown(index=False, floatfmt=".3f"))
        seg_dir = layout.asset_dir("bone_masks", session)
        for name, alt in (("metrics.png", "IoU and Dice per frame"),):
            if (seg_dir / name).exists():
                rep.figures["segmentation_metrics"] = seg_dir / name
                body.append(_img(seg_dir / name, alt))
        for p in sorted((seg_dir / "overlays").glob("*.png"))[:2]:
            body.append(_img(p, f"mask overlay, frame {p.stem} (green: agrees, red: false positive, blue: missed)"))

    regs = read_asset_table(layout, "bone_registrations", session)
    ev = read_asset_table(layout, "registration_evaluation", session)
    body.append("<h2>Registration</h2>")
    if regs is None:
        body.append("<p>bone_registrations not materialized</p>")
    else:
        rows = []
        for bone in ("femur", "tibia"):
            tried = regs[(regs["bone"] == bone) & (regs["mode"] != "none")]
            ok = tried[tried["success"]]
            row = {"bone": bone, "attempted": len(tried), "success rate": tried["success"].mean() if len(tried) else None,
                   "thesis-rule rate": tried["thesis_success"].mean() if "thesis_success" in tried and len(tried)
                   else None, "seconds median": tried["seconds"].median() if len(tried) else None}
            if "true_rot_err_deg" in ok:
                row["true rot deg median"] = ok["true_rot_err_deg"].median()
                row["true trans mm median"] = ok["true_trans_err_mm"].median()
            if ev is not None and len(ev[ev["bone"] == bone]):
                row["marker-protocol rot deg"] = ev.loc[ev["bone"] == bone, "rot_err_deg"].median()
                row["marker-protocol trans mm (knee centre)"] = ev.loc[ev["bone"] == bone, "trans_err_mm"].median()
                if "thesis_trans_err_mm" in ev:
                    row["marker-protocol |t| mm (thesis)"] = ev.loc[ev["bone"] == bone, "thesis_trans_err_mm"].median()
            rows.append(row)
        reg = pd.DataFrame(rows)
        body.append(_df_html(reg))
        md.append("**Registration**\n\n" + reg.to_markdown(index=False, floatfmt=".3g"))
        plot = layout.asset_dir("registration_evaluation", session) / "errors.png"
        if plot.exists():
            rep.figures["registration_errors"] = plot
            body.append(_img(plot, "registration errors (marker protocol)"))
        for p in sorted((layout.asset_dir("bone_registrations", session) / "overlays").glob("*.png"))[:2]:
            body.append(_img(p, f"registered model, {p.stem}"))
        from .report_3d import plotly_js, views_html

        views, rep.views_3d = views_html(layout, session, view_3d_frame)
        if rep.views_3d:
            plotly_js(out.parent)
        body += ["<h3>In 3D</h3><p>Drag to turn, scroll to zoom; the cloud's colour is its distance to the "
                 "registered model; click a legend entry to hide it.</p>", views]

    preds = read_asset_table(layout, "landmark_predictions", session)
    body.append("<h2>Landmarks</h2>")
    if preds is None:
        body.append("<p>landmark_predictions not materialized</p>")
    else:
        from .landmarks.evaluation import summarize_predictions

        summary = summarize_predictions(preds)
        if len(summary):
            body.append(_df_html(summary))
            md.append("**Landmarks** (reference: " + str(preds["reference"].iloc[0]) + ")\n\n"
                      + summary.to_markdown(index=False, floatfmt=".3g"))
        lm_dir = layout.asset_dir("landmark_predictions", session)
        if (lm_dir / "errors.png").exists():
            rep.figures["landmark_errors"] = lm_dir / "errors.png"
            body.append(_img(lm_dir / "errors.png", "landmark errors per method"))
        for p in sorted((lm_dir / "overlays").glob("*.png"))[:2]:
            body.append(_img(p, f"landmarks, frame {p.stem} (green: reference, red: DL, blue: geometric)"))

    versions = {}
    if masks is not None and "model_version" in masks:
        versions["segmentation"] = str(masks["model_version"].iloc[0])
    if preds is not None and len(preds) and "model_version" in preds:
        versions["landmarks"] = str(preds["model_version"].iloc[0])
    body += ["<h2>Model versions</h2>", "<ul>" + "".join(f"<li>{k}: <code>{html.escape(v)}</code></li>"
                                                       for k, v in versions.items()) + "</ul>"]
    md.append("Model versions: " + (", ".join(f"{k} `{v}`" for k, v in versions.items()) or "none"))
    title = f"KneeNav session {session}"
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{title}</title><style>"
            "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 8px}"
            # wide tables scroll inside themselves instead of widening the page; long cells wrap
            "table{border-collapse:collapse;display:block;max-width:100%;overflow-x:auto}"
            "td,th{padding:2px 8px;border-bottom:1px solid #ddd;text-align:right;overflow-wrap:break-word;"
            "max-width:22em}img{max-width:100%}figure{margin:1em 0}</style>"
            + ("<script src='../plotly.min.js' charset='utf-8'></script>" if rep.views_3d else "") + "</head><body>"
            f"<h1>{title}</h1><p>subject {html.escape(m.subject)}, {m.knee_side} knee, sex {m.sex}, sensor "
            f"{html.escape(m.sensor)}, role {m.role}; generated {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}"
            f"</p>{''.join(body)}<p><a href='../index.html'>all sessions</a></p></body></html>")
    write_text_atomic(rep.path, page)
    rep.markdown = "\n\n".join(md)
    write_cohort_index(layout)
    return rep


def thumbnail_markdown(path: Path, alt: str, width: int = 360) -> str:
    """A markdown image of a small JPEG thumbnail as a data URI (for the Dagster UI's metadata)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return ""
    h = int(round(img.shape[0] * width / img.shape[1]))
    ok, buf = cv2.imencode(".jpg", cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA),
                           [cv2.IMWRITE_JPEG_QUALITY, 80])
    return f"![{alt}](data:image/jpeg;base64,{base64.b64encode(buf.tobytes()).decode()})" if ok else ""


def write_cohort_index(layout: DataLayout) -> Path:
    """``out/session_report/index.html``: every session with a report, with its result-table row."""
    from .results import build_result_table

    base = layout.out_dir / "session_report"
    table = {(r["session"], r["bone"]): r for r in build_result_table(layout)["rows"]}
    items = []
    for s in layout.session_keys():
        if not (base / s / "report.html").exists():
            continue
        cells = []
        for bone in ("femur", "tibia"):
            r = table.get((s, bone), {})
            iou, ok = r.get("seg_iou_median"), r.get("reg_success_rate")
            cells.append(f"{bone}: IoU {'-' if iou is None else f'{iou:.3f}'}, registration success "
                         f"{'-' if ok is None else f'{ok:.0%}'}")
        items.append(f"<li><a href='{s}/report.html'>{s}</a> ({'; '.join(cells)})</li>")
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>KneeNav cohort</title></head><body>"
            f"<h1>KneeNav cohort: {len(items)} session reports</h1><ul>{''.join(items)}</ul></body></html>")
    return write_text_atomic(base / "index.html", page)
