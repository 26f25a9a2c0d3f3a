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


def test_built_dir_replaces_a_folder_whole_or_not_at_all(tmp_path):
    import pytest

    from kneenav_pipeline.lib.atomic import built_dir

    dest = tmp_path / "v1"
    with built_dir(dest) as work:
        (work / "a.txt").write_text("first")
    assert (dest / "a.txt").read_text() == "first"
    with pytest.raises(RuntimeError):
        with built_dir(dest) as work:
            (work / "a.txt").write_text("half")
            raise RuntimeError("killed")
    assert (dest / "a.txt").read_text() == "first"
    with built_dir(dest) as work:
        (work / "b.txt").write_text("second")
    assert sorted(p.name for p in dest.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v1"]           # no hidden leftovers
