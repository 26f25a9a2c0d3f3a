import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from kneenav_pipeline.cli import main
from tests.recordings import real_d435_bag, rewrite_bag, tiny_bag


def test_sessions_add_then_list_round_trips(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    monkeypatch.setenv("DAGSTER_HOME", str(data / ".dagster"))
    rec = tmp_path / "incoming" / "cad01_left.bag"
    rec.parent.mkdir()
    tiny_bag(rec)
    assert main(["--data", str(data), "sessions", "add", str(rec), "--subject", "cad01", "--side", "left",
                 "--role", "test", "--femur", str(tmp_path / "f.stl"), "--tibia", str(tmp_path / "t.stl"),
                 "--units", "m", "--femur-markers", "3,4", "--tibia-markers", "5", "--copy"]) == 0
    manifest = yaml.safe_load((data / "sessions" / "cad01_left.yaml").read_text())
    assert manifest["recording"] == "raw/cad01_left.bag" and (data / "raw" / "cad01_left.bag").exists()
    assert manifest["markers"]["femur"] == [3, 4] and manifest["preop"]["tibia"]["units"] == "m"
    assert "recording: bag, color 16x12 @ 30 fps, depth 16x12, depth scale 0.001 m" in capsys.readouterr().out
    assert main(["--data", str(data), "sessions", "list"]) == 0
    out = capsys.readouterr().out
    assert "cad01_left" in out and "test" in out and "[ok]" in out
    from dagster import DagsterInstance

    with DagsterInstance.get() as inst:
        assert "cad01_left" in inst.get_dynamic_partitions("sessions")


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["--data", str(tmp_path), "sessions", "add", str(tmp_path / "none.bag"), "--subject", "x",
                 "--side", "left", "--role", "train", "--femur", "f", "--tibia", "t"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("kneenav: error: recording") and "does not exist" in err and "\n" not in err
    assert main(["--data", str(tmp_path), "materialize", "--session", "nope", "--select", "recording"]) == 2
    assert "session nope has no manifest" in capsys.readouterr().err


def test_materialize_unknown_asset(tmp_path, capsys, write_session, layout, monkeypatch):
    monkeypatch.setenv("DAGSTER_HOME", str(layout.dagster_home))
    write_session("s01")
    assert main(["--data", str(layout.root), "materialize", "--all", "--select", "franes"]) == 2
    assert "unknown asset 'franes'" in capsys.readouterr().err


def test_python_dash_m_and_config_validate():
    proc = subprocess.run([sys.executable, "-m", "kneenav_pipeline", "config", "validate"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "config ok" in proc.stdout


@pytest.mark.parametrize("verb", [["results", "--json", "-"]])
def test_results_json_on_empty_root(tmp_path, capsys, verb):
    assert main(["--data", str(tmp_path), *verb]) == 0
    assert '"rows": []' in capsys.readouterr().out


def test_sessions_add_refuses_an_unreadable_recording_in_the_readers_words(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    monkeypatch.setenv("DAGSTER_HOME", str(data / ".dagster"))
    bad = tmp_path / "garbage.bag"
    bad.write_bytes(b"\0" * 32)
    args = ["--subject", "x", "--side", "left", "--role", "train", "--femur", "f.stl", "--tibia", "t.stl"]
    assert main(["--data", str(data), "sessions", "add", str(bad), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"kneenav: error: recording {bad} is not a RealSense .bag or .db3 file"
    cut = tmp_path / "cut.bag"
    cut.write_bytes(tiny_bag(tmp_path / "good.bag").read_bytes()[:600])   # cut in the static block
    assert main(["--data", str(data), "sessions", "add", str(cut), *args]) == 2
    assert "nothing usable precedes the damage" in capsys.readouterr().err
    assert not (data / "sessions" / "garbage.yaml").exists() and not (data / "sessions" / "cut.yaml").exists()


def _add_real_session(data: Path, recording: Path, capsys) -> str:
    assert main(["--data", str(data), "sessions", "add", str(recording), "--session", "real", "--subject", "real",
                 "--side", "left", "--role", "test", "--femur", "f.stl", "--tibia", "t.stl"]) == 0
    return capsys.readouterr().err


def test_the_real_6fps_recording_ingests_with_every_check_passing(tmp_path, capsys, monkeypatch):
    """The frame-count check uses the recording's own fps (6), not 30."""
    data = tmp_path / "data"
    monkeypatch.setenv("DAGSTER_HOME", str(data / ".dagster"))
    assert _add_real_session(data, real_d435_bag(), capsys) == ""
    code = main(["--data", str(data), "materialize", "--session", "real", "--select", "recording,frames"])
    out = capsys.readouterr().out
    assert code == 0 and out.strip().splitlines()[-1] == "done", out
    import pandas as pd

    frames = pd.read_parquet(data / "out" / "tables" / "frames" / "real.parquet")
    assert list(frames["color_frame_number"].unique()) == [162]
    # its one color frame (360.7135 s) is 101.6 ms before the first depth frame (360.8151 s), more
    # than half a depth period at 6 fps (83.3 ms): no depth is matched to it
    assert frames["depth_missing"].all()


def test_materialize_exits_3_and_prints_each_failed_error_check(tmp_path, capsys, monkeypatch):
    """Depth units of 0.1 m (a file edited by hand): the recording is read, its check fails."""
    data = tmp_path / "data"
    monkeypatch.setenv("DAGSTER_HOME", str(data / ".dagster"))

    def edit(topic, msg):
        if topic.endswith("/option/Depth Units/value"):
            msg.data = 0.1
        return msg
    rec = rewrite_bag(real_d435_bag(), tmp_path / "real.bag", edit=edit)
    _add_real_session(data, rec, capsys)
    code = main(["--data", str(data), "materialize", "--session", "real", "--select", "recording"])
    out = capsys.readouterr().out
    assert code == 3, out
    assert ("check recording.recording_has_required_streams [real] failed (ERROR): depth scale 0.1 m is "
            "implausible") in out
    assert out.strip().splitlines()[-1] == "materialized, but 1 check(s) failed"
    assert (data / "out" / "tables" / "recording" / "real.parquet").is_file()      # materialized all the same


def test_a_failed_warn_check_is_printed_and_fails_only_with_strict(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    monkeypatch.setenv("DAGSTER_HOME", str(data / ".dagster"))
    rec = rewrite_bag(real_d435_bag(), tmp_path / "real.bag", drop=["option/Depth Units/"])
    err = _add_real_session(data, rec, capsys)
    assert err.startswith("kneenav: warning: recording") and "declares no depth units" in err
    select = ["--data", str(data), "materialize", "--session", "real", "--select", "recording"]
    assert main(select) == 0
    out = capsys.readouterr().out
    assert "check recording.recording_is_complete [real] failed (WARN): depth scale assumed 0.001 m" in out
    assert "done (1 WARN check(s) failed; --strict makes them fail the command)" in out
    assert main([*select, "--strict"]) == 3
    assert "materialized, but 1 check(s) failed" in capsys.readouterr().out


def test_sensor_quality_on_the_real_recording(tmp_path, capsys):
    import json

    out = tmp_path / "q.json"
    assert main(["sensor-quality", str(real_d435_bag()), "--roi", "40,20,200,200", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 depth frames, ROI x 40-200 y 20-200, baseline 50.17 mm" in text and "plane-fit RMS" in text
    res = json.loads(out.read_text())
    assert [f["frame_number"] for f in res["frames"]] == [169, 170]
    assert 20.0 < res["median"]["plane_rms_mm"] < 30.0 and res["median"]["corr_1px"] > 0.95
    assert main(["sensor-quality", str(real_d435_bag()), "--roi", "600,0,700,10"]) == 2
    assert "is not inside the 640x480 depth image" in capsys.readouterr().err
