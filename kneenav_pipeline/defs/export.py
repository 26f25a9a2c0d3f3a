"""Export stage: each session as a folder that 3D Slicer loads (``kneenav export slicer`` makes the same)."""

import pandas as pd
from dagster import AssetExecutionContext, MetadataValue, asset

from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .resources import DataLayoutResource

GROUP = "report"


@asset(**asset_kwargs("slicer_export"), partitions_def=sessions_partitions, group_name=GROUP, code_version="1",
       deps=["bone_point_clouds", "bone_registrations", "landmark_predictions"],
       description="The session as a folder for 3D Slicer (out/slicer_export/{session}/): the pre-op models and "
                   "the bone clouds as VTK polydata, each frame's registration as an ITK transform file, the "
                   "landmarks of every route as Markups JSON in the model and the camera frame, all in LPS, "
                   "and a README.txt naming each file's frame and direction. Frames whose registration passed "
                   "the success test.")
def slicer_export(context: AssetExecutionContext, data_layout: DataLayoutResource) -> pd.DataFrame:
    from ..lib.slicer_session import export_session

    layout = data_layout.layout()
    s = context.partition_key
    folder = layout.asset_dir("slicer_export", s)
    res = export_session(layout, s, folder, frames="successful", log=context.log.debug)
    context.add_output_metadata({"folder": MetadataValue.path(str(folder)), "frames": len(res.frames),
                                 "files": res.files,
                                 "left_out": MetadataValue.md("\n".join(f"- {k}: {v}" for k, v in res.skipped.items())
                                                              or "nothing")})
    return pd.DataFrame([{"session": s, "folder": str(folder), "frames": len(res.frames), "files": res.files,
                          "frame_indices": ",".join(map(str, res.frames))}])


assets = [slicer_export]
asset_checks = []
