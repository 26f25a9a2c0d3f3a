"""benchmarks/throughput.py: the section says when a run's sizes cannot be read as a sizing."""

import pandas as pd


def _measurements(slope_s_per_frame: float):
    runs, steps = [], []
    for executor in ("in-process", "multiprocess"):
        for frames in (10, 20, 40):
            for repeat in (0, 1):
                runs.append({"executor": executor, "session": f"t{frames:03d}", "frames": frames, "repeat": repeat,
                             "seconds": 60.0 + slope_s_per_frame * frames, "tree_peak_rss_mb": 1500.0})
    for frames in (10, 20, 40):
        for step, base in (("frames", 1.0), ("propagated_labels", 40.0)):
            steps.append({"session": f"t{frames:03d}", "frames": frames, "step": step,
                          "seconds": base + slope_s_per_frame * frames, "rss_mb": 400.0})
    return pd.DataFrame(runs), pd.DataFrame(steps)


def test_a_run_whose_longer_sessions_ran_faster_is_not_a_sizing(tmp_path):
    from benchmarks.throughput import FULL_FRAMES, write_section

    runs, steps = _measurements(0.1)
    md = write_section(runs, steps, 2, tmp_path / "RESULTS.md")
    assert "Not a sizing" not in md and "60.0 s per session + 0.10 s per frame" in md
    assert (tmp_path / "RESULTS.md").read_text().count("## Throughput and sizing") == 1
    runs, steps = _measurements(-0.1)
    md = write_section(runs, steps, 2, tmp_path / "RESULTS.md")
    assert "**Not a sizing:** 2 of the steps" in md and "frames, propagated_labels" in md
    assert "no per-frame growth can be read from this run" in md
    assert f"at {FULL_FRAMES} frames" in md
