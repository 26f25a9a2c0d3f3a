import numpy as np
import pytest

from kneenav_pipeline.config import load_stage_params
from kneenav_pipeline.sim.cohort import simulate_cohort


def tiny_params(**over):
    base = {"subjects": 1, "seconds": 0.5}
    base.update(over)
    return load_stage_params("simulate", "ci", overrides=base)


@pytest.fixture(scope="session")
def sim_bag(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_bag")
    # the sensor's depth is checked against the truth on the front view: a 0.5 s session on the
    # whole camera path would spend much of it moving between stations
    rows = simulate_cohort(root, tiny_params(scene={"camera_stations": ["anterior"]}), seed=11)
    return root, rows[0]


@pytest.fixture(scope="session")
def sim_db3_trailer(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_db3")
    # ci's 320x240 color makes 20 mm markers about 12 px wide, at the detector's limit, where the
    # camera's own sub-pixel calibration decides whether one is found; 30 mm ones are found in every frame
    rows = simulate_cohort(root, tiny_params(format="db3", sdk_trailer=True,
                                             scene={"marker_size_mm": 30.0, "camera_stations": ["anterior"]}),
                           seed=12)
    return root, rows[0]


@pytest.fixture(scope="session")
def sim_markers(tmp_path_factory):
    """A short session at the demo's 640x360 color resolution, where markers are about 25 px wide."""
    root = tmp_path_factory.mktemp("sim_markers")
    sensor = {"color_width": 640, "color_height": 360}
    # the marker tests measure the detector on the front view, where the markers face the camera
    # as surgeons turn them; on the whole camera path (a side station and a move in this 1 s) the
    # median translation error was 6.6 mm (2026-12-15)
    rows = simulate_cohort(root, tiny_params(seconds=1.0, sensor=sensor, scene={"camera_stations": ["anterior"]}),
                           seed=21)
    return root, rows[0]
