import pandas as pd
import pytest

from kneenav_pipeline.lib.atomic import atomic_path, write_parquet_atomic, write_text_atomic


def test_failed_write_leaves_previous_file(tmp_path):
    target = tmp_path / "t.txt"
    write_text_atomic(target, "good")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "good"
    assert [p.name for p in tmp_path.iterdir()] == ["t.txt"]


def test_parquet_roundtrip(tmp_path):
    df = pd.DataFrame({"a": [1, 2], "b": ["x", "y"]})
    path = write_parquet_atomic(df, tmp_path / "sub" / "t.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(path), df)
