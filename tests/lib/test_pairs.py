"""Oriented-pair invariants at phi's seam (+-180 deg): bins wrap, frames stay defined, poses agree."""

import numpy as np
import pytest

from kneenav_pipeline.lib.camera import make_T, rotation_about, rotation_error_deg
from kneenav_pipeline.lib.registration.pairs import (Quantizer, build_pair_table, frames, invariants, lookup,
                                                     poses_from_matches)


def _pair(phi_deg: float, L: float = 40.0):
    """Two oriented points L mm apart along x whose normals' dihedral angle about x is phi_deg."""
    p = np.array([[0.0, 0.0, 0.0], [L, 0.0, 0.0]])
    n1 = np.array([0.3, 1.0, 0.0])
    n2 = np.array([-0.2, *(rotation_about([1.0, 0, 0], phi_deg) @ [0.0, 1.0, 0.0])[1:]])
    n = np.stack([n1 / np.linalg.norm(n1), n2 / np.linalg.norm(n2)])
    return p, n


@pytest.mark.parametrize("phi_deg", [179.0, -179.0, 180.0, 90.0, -90.0, 0.5])
def test_frames_are_rotations_for_every_dihedral_angle(phi_deg):
    p, n = _pair(phi_deg)
    phi = invariants(p[:1], n[:1], p[1:], n[1:])[3][0]
    assert abs(abs(np.degrees(phi)) - abs(phi_deg)) < 1e-6 or abs(phi_deg) == 180.0
    F = frames(p[:1], n[:1], p[1:], n[1:])[0]
    np.testing.assert_allclose(F.T @ F, np.eye(3), atol=1e-12)
    assert np.linalg.det(F) == pytest.approx(1.0, abs=1e-12)


def test_pairs_on_both_sides_of_the_seam_match_and_give_the_pose():
    # the model pair just below +180 deg, the scene's copy (moved rigidly, its second normal turned
    # 4 deg about the pair's axis by sensor noise) just above -180 deg
    p, n = _pair(178.0)
    q_local, qn_local = _pair(-178.0)
    np.testing.assert_allclose(q_local, p)
    T = make_T(rotation_about([0.2, 1.0, -0.4], 70.0), [10.0, -30.0, 400.0])
    q, qn = q_local @ T[:3, :3].T + T[:3, 3], qn_local @ T[:3, :3].T
    Lm, *_, phi_m, _ = invariants(p[:1], n[:1], p[1:], n[1:])
    Ls, t1, t2, phi_s, ok = invariants(q[:1], qn[:1], q[1:], qn[1:])
    assert ok.all() and np.degrees(phi_m[0]) > 177 and np.degrees(phi_s[0]) < -177
    qz = Quantizer()
    assert qz.bins(Ls, t1, t2, phi_s)[3][0] == 0 and qz.bins(Lm, t1, t2, phi_m)[3][0] == qz.phi_bins - 1
    table = build_pair_table(p, n, (20.0, 60.0))
    k, mi, mj = lookup(table, Ls, t1, t2, phi_s, 10, np.random.default_rng(0))
    assert (0, 1) in set(zip(mi.tolist(), mj.tolist())), "the neighbouring bin across the seam was not searched"
    est = poses_from_matches(q[:1], qn[:1], q[1:], qn[1:], p[:1], n[:1], p[1:], n[1:])[0]
    # the bisector frame splits the 4 deg between the two normals: 2 deg of error, not 180
    assert rotation_error_deg(est, T) == pytest.approx(2.0, abs=0.05)
    np.testing.assert_allclose(est[:3, 3] - T[:3, 3], 0.0, atol=2.0)


def test_the_angle_bin_must_divide_a_turn():
    with pytest.raises(ValueError, match="does not divide"):
        Quantizer(angle_rad=np.radians(7.0))
