import subprocess
import sys

import pytest
import yaml

from kneenav_pipeline.cli import main


def test_sessions_add_then_list_round_trips(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    monkeypatch.setenv("DAGSTER_HOME", str(data / ".dagster"))
    rec = tmp_path / "incoming" / "cad01_left.bag"
    rec.parent.mkdir()
    rec.write_bytes(b"\0" * 32)
    assert main(["--data", str(data), "sessions", "add", str(rec), "--subject", "cad01", "--side", "left",
                 "--role", "test", "--femur", str(tmp_path / "f.stl"), "--tibia", str(tmp_path / "t.stl"),
                 "--units", "m", "--femur-markers", "3,4", "--tibia-markers", "5", "--copy"]) == 0
    manifest = yaml.safe_load((data / "sessions" / "cad01_left.yaml").read_text())
    assert manifest["recording"] == "raw/cad01_left.bag" and (data / "raw" / "cad01_left.bag").exists()
    assert manifest["markers"]["femur"] == [3, 4] and manifest["preop"]["tibia"]["units"] == "m"
    capsys.readouterr()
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
