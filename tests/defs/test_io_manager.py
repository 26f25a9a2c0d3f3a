import resource
import subprocess
import sys

import pandas as pd
from dagster import asset, materialize

from kneenav_pipeline.defs.io_manager import ParquetIOManager
from kneenav_pipeline.defs.partitions import sessions_partitions


class Unserializable:
    pass


def test_parquet_io_manager_layout_and_atomicity(layout, dagster_instance):
    payload = {"df": pd.DataFrame({"frame_index": [0, 1, 2], "t_ms": [0.0, 100.0, 200.0]})}

    @asset(name="frames", partitions_def=sessions_partitions)
    def frames_table() -> pd.DataFrame:
        return payload["df"]

    @asset(name="segmentation_model")
    def unpartitioned() -> pd.DataFrame:
        # a child that holds 160 MB (as FFmpeg holds frames): the step's children peak must show it
        subprocess.run([sys.executable, "-c", "b = bytearray(160 * 2**20); b[::4096] = b'x' * len(b[::4096])"],
                       check=True)
        return pd.DataFrame({"v": [1]})

    dagster_instance.add_dynamic_partitions("sessions", ["s01"])
    io = {"io_manager": ParquetIOManager(root=str(layout.root))}
    assert materialize([frames_table], partition_key="s01", instance=dagster_instance, resources=io).success
    path = layout.table_path("frames", "s01")
    assert path == layout.root / "out" / "tables" / "frames" / "s01.parquet"
    pd.testing.assert_frame_equal(pd.read_parquet(path), payload["df"])

    good = path.read_bytes()
    # pyarrow fails while converting the second column: the previous file must survive intact.
    payload["df"] = pd.DataFrame({"frame_index": [0], "bad": [Unserializable()]})
    result = materialize([frames_table], partition_key="s01", instance=dagster_instance, resources=io,
                         raise_on_error=False)
    assert not result.success
    assert path.read_bytes() == good
    assert sorted(p.name for p in path.parent.iterdir()) == ["s01.parquet"]

    result = materialize([unpartitioned], instance=dagster_instance, resources=io)
    assert result.success
    # every stored table records the step process's peak memory (the sizing in the README)
    md = result.asset_materializations_for_node("segmentation_model")[0].metadata
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert 50 < md["process_peak_rss_mb"].value <= own + 0.1          # this process, in MB
    assert md["children_peak_rss_mb"].value >= 160    # the child's 160 MB (the largest child so far)
    assert layout.table_path("segmentation_model").name == "all.parquet"
    assert layout.table_path("segmentation_model").exists()


def test_parquet_io_manager_on_a_non_local_filesystem(dagster_instance):
    """The same IO manager on an fsspec filesystem that is not the local disk (memory://, as
    s3:// or gs:// would be in a cluster): upstream tables written there are read back downstream."""
    import fsspec
    from dagster import AssetIn

    @asset(name="frames", partitions_def=sessions_partitions)
    def frames_table() -> pd.DataFrame:
        return pd.DataFrame({"frame_index": [0, 1], "t_ms": [0.0, 100.0]})

    @asset(name="marker_poses", partitions_def=sessions_partitions, ins={"frames": AssetIn("frames")})
    def downstream(frames: pd.DataFrame) -> pd.DataFrame:
        return frames.assign(n=len(frames))

    dagster_instance.add_dynamic_partitions("sessions", ["s07"])
    io = {"io_manager": ParquetIOManager(root="memory://kneenav-remote")}
    assert materialize([frames_table, downstream], partition_key="s07", instance=dagster_instance,
                       resources=io).success
    fs = fsspec.filesystem("memory")
    assert fs.exists("/kneenav-remote/out/tables/frames/s07.parquet")
    with fs.open("/kneenav-remote/out/tables/marker_poses/s07.parquet", "rb") as f:
        assert pd.read_parquet(f)["n"].tolist() == [2, 2]
