"""Report stage: the self-contained HTML report per session, and the cohort index."""

import pandas as pd
from dagster import AssetExecutionContext, MetadataValue, asset

from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .resources import DataLayoutResource, ParamsResource

GROUP = "report"


@asset(**asset_kwargs("session_report"), partitions_def=sessions_partitions, group_name=GROUP, code_version="2",
       deps=["recording", "frames", "inpainted_frames", "bone_masks", "bone_registrations", "registration_evaluation",
             "landmark_predictions"],
       description="A self-contained HTML report per session (out/session_report/{session}/report.html, figures "
                   "embedded and kept beside it): recording facts, contact sheet, segmentation metrics and overlays, "
                   "registration table and error plots, interactive 3D views per bone (plotly, offline: "
                   "out/session_report/plotly.min.js), landmark errors and overlays, model versions; and the "
                   "cohort index out/session_report/index.html. Sections of stages that have not run say so.")
def session_report(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource) -> pd.DataFrame:
    from ..lib.report import build_session_report, thumbnail_markdown

    layout = data_layout.layout()
    s = context.partition_key
    p = params.stage("report")
    rep = build_session_report(layout, s, contact_sheet_frames=p.contact_sheet_frames, view_3d_frame=p.view_3d_frame)
    thumbs = "\n\n".join(t for t in (thumbnail_markdown(p, k) for k, p in rep.figures.items()) if t)
    context.add_output_metadata({"report": MetadataValue.path(str(rep.path)),
                                 "cohort_index": MetadataValue.path(str(rep.path.parent.parent / "index.html")),
                                 "summary": MetadataValue.md(rep.markdown + "\n\n" + thumbs)})
    return pd.DataFrame([{"session": s, "path": str(rep.path), "bytes": rep.path.stat().st_size,
                          "figures": ",".join(rep.figures), "views_3d": rep.views_3d}])


assets = [session_report]
asset_checks = []
