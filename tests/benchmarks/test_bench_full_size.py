"""bench full-size's tables from step times: the fit per step, the training step's constant, the sum."""

from __future__ import annotations

import re

import pandas as pd
import pytest

from benchmarks.full_size import results_markdown


def test_full_size_hours_fit_each_step_and_keep_training_constant(tmp_path):
    rows = []
    for rep in range(2):
        for frames in (10, 20):
            # 2 s + 0.5 s a frame; a training step: 60 s of training (noisy) + 0.1 s a frame
            rows.append({"frames": frames, "repeat": rep, "step": "frames", "seconds": 2 + 0.5 * frames,
                         "train_s": float("nan")})
            train = 60.0 + (5.0 if frames == 20 else -5.0)      # training noise that a plain fit would read as growth
            rows.append({"frames": frames, "repeat": rep, "step": "propagated_labels",
                         "seconds": train + 0.1 * frames, "train_s": train})
    steps = pd.DataFrame(rows)
    runs = pd.DataFrame({"frames": [10, 20], "seconds": [80.0, 100.0], "tree_peak_rss_mb": [900.0, 950.0]})
    results = tmp_path / "RESULTS.md"
    md = results_markdown(runs, steps, 2, {"color_width": 1920, "color_height": 1080}, results)
    frames_h = (2 + 0.5 * 6000) / 3600
    train_h = (60.0 + 0.1 * 6000) / 3600
    assert f"{frames_h:.2f}" in next(s for s in md.splitlines() if s.startswith("| frames "))
    line = next(s for s in md.splitlines() if s.startswith("| propagated_labels"))
    assert "training 60 s of it" in line and f"{train_h:.2f}" in line
    total = float(re.search(r"from these measurements: ([\d.]+) h", md).group(1))
    assert total == pytest.approx(round(frames_h, 2) + round(train_h, 2), abs=0.051)
    assert "<!-- bench:full-size -->" in results.read_text()
