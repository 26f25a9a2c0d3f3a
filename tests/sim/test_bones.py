import numpy as np
import pytest
from scipy.spatial import cKDTree

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.sim.bones import (FEMUR_LANDMARKS, TIBIA_LANDMARKS, load_mesh_mm, load_real_bone,
                                        procedural_knee)
from tests.conftest import SHARED_DATA


def _surface_dist(model, pts):
    m = model.trimesh()
    samples = m.sample(60000, seed=0) if "seed" in m.sample.__code__.co_varnames else m.sample(60000)
    return cKDTree(np.vstack([samples, model.vertices])).query(np.atleast_2d(pts))[0]


@pytest.mark.parametrize("side", ["left", "right"])
def test_procedural_bones_are_closed_and_carry_landmarks_on_surface(side):
    femur, tibia = procedural_knee(5, side, "M")
    for model, names in ((femur, FEMUR_LANDMARKS), (tibia, TIBIA_LANDMARKS)):
        mesh = model.trimesh()
        assert mesh.is_watertight and mesh.volume > 5e4       # closed, outward, bone-sized (mm^3)
        assert set(model.landmarks) == set(names)
        pts = np.vstack([np.atleast_2d(p) for p in model.landmarks.values()])
        assert _surface_dist(model, pts).max() < 1.5
    # anatomy: medial is +x on a left knee, -x on a right knee; posterior condyles behind (-y)
    sign = 1 if side == "left" else -1
    assert sign * femur.landmarks["medial_epicondyle"][0] > 25 > sign * femur.landmarks["lateral_epicondyle"][0]
    assert femur.landmarks["posterior_medial_condyle"][1] < -20 and femur.landmarks["anterior_cortex"][1] > 5
    assert femur.landmarks["distal_medial_condyle"][2] < -15


def test_subjects_differ_and_mirroring_is_exact():
    a, _ = procedural_knee(1, "left", "F")
    b, _ = procedural_knee(2, "left", "M")
    assert abs(a.trimesh().volume - b.trimesh().volume) / a.trimesh().volume > 0.02
    left, _ = procedural_knee(3, "left", "F")
    right, _ = procedural_knee(3, "right", "F")
    np.testing.assert_allclose(right.vertices, left.vertices * [-1, 1, 1])
    np.testing.assert_allclose(right.landmarks["knee_centre"], left.landmarks["knee_centre"] * [-1, 1, 1])


@pytest.mark.skipif(not (SHARED_DATA / "bones").is_dir(), reason="../shared/data/bones is absent")
def test_real_meshes_load_in_mm_with_rater_landmarks():
    vsd = SHARED_DATA / "bones" / "vsd_z013"
    femur = load_real_bone(vsd / "Femur_L.ply", "femur", "left", landmarks_file=vsd / "femur_landmarks_5raters.json")
    assert femur.landmark_raters["medial_epicondyle"].shape == (20, 4)   # 5 raters x 4 trials: rater, x, y, z
    assert sorted(set(femur.landmark_raters["medial_epicondyle"][:, 0])) == [1, 2, 3, 4, 5]
    assert _surface_dist(femur, femur.landmarks["medial_epicondyle"])[0] < 3.0
    R = femur.T_anat_model[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0.999
    anat = lambda p: R @ p + femur.T_anat_model[:3, 3]  # noqa: E731
    assert anat(femur.landmarks["medial_epicondyle"])[0] > 20          # medial = +x on a left knee
    assert anat(femur.landmarks["posterior_medial_condyle"])[1] < -10  # posterior = -y
    jam = load_mesh_mm(SHARED_DATA / "bones" / "jam_lenhart2015" / "lenhart2015-R-tibia-bone.stl")
    assert 100 < np.linalg.norm(jam.extents) < 1000                    # metres detected, now mm


def test_bad_mesh_inputs(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_mesh_mm(tmp_path / "none.ply")
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"solid x\nendsolid x\n")
    with pytest.raises(InputError, match="bad.stl"):
        load_mesh_mm(bad)
    femur, _ = procedural_knee(1, "left", "F")
    m = femur.trimesh()
    m.apply_scale(1 / 1000.0)
    p = tmp_path / "femur_m.ply"
    m.export(p)
    with pytest.raises(InputError, match="is not a bone"):
        load_mesh_mm(p, units="mm")                                   # declared mm, really metres
    assert np.linalg.norm(load_mesh_mm(p).extents) > 50               # detected as metres
