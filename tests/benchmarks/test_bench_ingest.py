"""The ingest benchmark: RESULTS.md sections are replaced in place; the whole run works (slow)."""

import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "ingest.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_ingest", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_write_section_replaces_only_its_own_section(tmp_path):
    bench = _bench()
    results = tmp_path / "RESULTS.md"
    bench.write_section(results, "ingest", "first")
    bench.write_section(results, "registration", "other")
    bench.write_section(results, "ingest", "second")
    text = results.read_text()
    assert "second" in text and "first" not in text and "other" in text
    assert text.count("<!-- bench:ingest -->") == 1


@pytest.mark.slow
def test_bench_ingest_runs_end_to_end(tmp_path):
    md = _bench().run(seconds=0.5, repeats=1, long_factor=2, results=tmp_path / "RESULTS.md", progress=lambda m: None)
    assert "FFmpeg alone" in md and "peak RSS" in md and "auto" in md
    assert (tmp_path / "RESULTS.md").read_text().count("## Ingest") == 1
