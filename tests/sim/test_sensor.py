"""The D435 model against the real D435 frame, and its parts one by one."""

from __future__ import annotations

import numpy as np
import pytest

from kneenav_pipeline.config import parse_set_overrides
from kneenav_pipeline.params import SensorParams
from kneenav_pipeline.lib.depth_quality import recording_depth_quality
from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.sim.cohort import simulate_cohort
from kneenav_pipeline.sim.sensor import D435
from tests.recordings import real_d435_bag
from tests.sim.conftest import tiny_params

REAL_ROI = "40,20,200,200"          # the wall patch of ../shared/data/README.md
# the real file's depth stream: 640x480, fx 390.43 px (a horizontal field of view of 78.66 deg)
REAL_DEPTH = {"depth_width": 640, "depth_height": 480, "depth_hfov_deg": 78.66}


def _wall(root, **sensor):
    params = tiny_params(seconds=0.2, sensor={**REAL_DEPTH, **sensor}, scene={"kind": "wall", "wall_distance_mm": 1740.0})
    return simulate_cohort(root, params, seed=3)[0]["recording"]


@pytest.fixture(scope="module")
def real_quality():
    return recording_depth_quality(real_d435_bag(), roi=REAL_ROI)["median"]


def test_simulated_wall_matches_the_real_d435_frame(tmp_path, real_quality):
    """A wall at 1740 mm seen with the real file's intrinsics: plane RMS within 25 %, residual
    correlation at 1 and 5 px within 0.1, fill rate within 0.1 of the real frame's."""
    sim = recording_depth_quality(_wall(tmp_path / "wall"), roi=REAL_ROI, true_distance_mm=1740.0)["median"]
    assert sim["plane_rms_mm"] == pytest.approx(real_quality["plane_rms_mm"], rel=0.25)
    assert abs(sim["corr_1px"] - real_quality["corr_1px"]) < 0.1
    assert abs(sim["corr_5px"] - real_quality["corr_5px"]) < 0.1
    assert abs(sim["fill_rate"] - real_quality["fill_rate"]) < 0.1
    assert abs(sim["z_accuracy_percent"]) < 1.5          # a fraction of a percent of scale bias, plus flatness


def test_the_ideal_model_has_independent_noise(tmp_path):
    sim = recording_depth_quality(_wall(tmp_path / "ideal", model="ideal"), roi=REAL_ROI)["median"]
    assert abs(sim["corr_1px"]) < 0.15 and abs(sim["corr_5px"]) < 0.1


def test_right_imager_shadow_is_left_of_a_foreground_edge():
    """A box at 300 mm before a wall at 600 mm: the right imager (at +x) cannot see the wall just
    left of the box, for about the disparity difference in pixels; nothing right of it."""
    sensor = D435.from_params(SensorParams(depth_width=212, depth_height=120))
    z = np.full((120, 212), 600.0)
    z[:, 100:140] = 300.0
    shadow = sensor.imager_shadow(z)
    fb = sensor.depth.fx * sensor.params.baseline_mm
    width = fb / 300.0 - fb / 600.0                       # px
    cols = np.nonzero(shadow[60])[0]
    assert cols.max() == 99 and cols.min() == pytest.approx(100 - width, abs=1.5)
    assert not shadow[:, 100:].any()


def test_each_device_keeps_its_own_errors():
    sensor = D435.from_params(SensorParams())
    a, b, a2 = sensor.device(7), sensor.device(8), sensor.device(7)
    assert a.depth_scale_factor == a2.depth_scale_factor and np.array_equal(a.T_color_depth_true, a2.T_color_depth_true)
    assert a.depth_scale_factor != b.depth_scale_factor
    moved_mm = np.linalg.norm(a.T_color_depth_true[:3, 3] - sensor.T_color_depth[:3, 3])
    assert 0.0 < moved_mm < 3.0 and a.color_true.fx != sensor.color.fx
    flat = a.flatness_mm(np.full((48, 64), 1000.0), sensor.depth)
    assert np.ptp(flat) == pytest.approx(abs(a.flatness_pp_fraction) * 1000.0, rel=1e-6)
    lo, hi = sensor.params.flatness_pp_percent
    assert lo <= 100 * abs(a.flatness_pp_fraction) <= hi
    ideal = D435.from_params(SensorParams(model="ideal")).device(7)
    assert ideal.depth_scale_factor == 1.0 and ideal.flatness_pp_fraction == 0.0


def test_set_overrides_are_nested_and_validated():
    assert parse_set_overrides(["sensor.depth_width=640", "scene.occluders=false", "seconds=2.5"]) == {
        "sensor": {"depth_width": 640}, "scene": {"occluders": False}, "seconds": 2.5}
    with pytest.raises(InputError, match="give KEY=VALUE"):
        parse_set_overrides(["sensor.depth_width"])
    with pytest.raises(InputError, match="sensor.nope"):
        tiny_params(**parse_set_overrides(["sensor.nope=1"]))


def test_dry_femur_scene_shows_the_femur_and_its_marker_only(tmp_path):
    """The thesis's floor setup: no tibia, no tissue, no occluders; the femur and its marker in view."""
    import pandas as pd

    params = tiny_params(seconds=0.3, scene={"kind": "dry-femur"})
    row = simulate_cohort(tmp_path, params, seed=4)[0]
    gt = tmp_path / "sim" / row["session"] / "ground_truth"
    frames = pd.read_parquet(gt / "frames.parquet")
    assert (frames["femur_px"] > 0).all() and (frames["tibia_px"] == 0).all()
    assert set(pd.read_parquet(gt / "markers.parquet")["bone"]) == {"femur"}
