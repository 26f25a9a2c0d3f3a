"""The predicted pose error of uncertainty.py against hand-computed cases."""

import numpy as np

from kneenav_pipeline.lib.registration.uncertainty import pose_uncertainty


def _box(n_side: int = 11, half_mm: float = 20.0):
    """Grid points on the 6 faces of a cube (centre at the origin), with outward normals."""
    g = np.linspace(-half_mm, half_mm, n_side)
    a, b = [x.ravel() for x in np.meshgrid(g, g)]
    pts, nrm = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((len(a), 3))
            others = [i for i in range(3) if i != axis]
            p[:, others[0]], p[:, others[1]], p[:, axis] = a, b, sign * half_mm
            n = np.zeros_like(p)
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


def test_a_box_gives_the_textbook_translation_sd_and_the_correlation_inflation():
    p, n = _box()
    sigma, per_axis = 0.5, 2 * 11 * 11        # two opposite faces constrain each axis
    u = pose_uncertainty(p + [0, 0, 400.0], n, sigma)
    # symmetric about the centroid: translation and rotation decouple, SD = sigma / sqrt(N)
    assert abs(u.trans_sd_mm - sigma / np.sqrt(per_axis)) < 1e-9
    # rotation about z (every axis alike): (p x n)_z = -y on the x faces and x on the y faces, 0 on
    # the z faces; over 4 faces of an 11 x 11 grid: 4 x 11 x sum(g^2)
    g = np.linspace(-20, 20, 11)
    info_z = 4 * 11 * np.sum(g ** 2) / sigma ** 2
    assert abs(u.rot_sd_deg - np.degrees(1 / np.sqrt(info_z))) < 1e-9
    # m neighbouring pixels sharing one error: sqrt(m) times the SD, m times fewer samples
    w = pose_uncertainty(p, n, sigma, pixels_per_correlation_area=9.0)
    assert abs(w.trans_sd_mm / u.trans_sd_mm - 3.0) < 1e-9 and abs(w.rot_sd_deg / u.rot_sd_deg - 3.0) < 1e-9
    assert abs(w.independent_samples - len(p) / 9.0) < 1e-9


def test_a_plane_or_too_few_points_leave_the_pose_unconstrained():
    g = np.linspace(-20, 20, 15)
    a, b = [x.ravel() for x in np.meshgrid(g, g)]
    plane = np.stack([a, b, np.full_like(a, 400.0)], axis=1)
    normals = np.tile([0.0, 0.0, -1.0], (len(plane), 1))
    u = pose_uncertainty(plane, normals, 1.0)
    assert np.isinf(u.rot_sd_deg) and np.isinf(u.trans_sd_mm)      # slides in-plane, spins about its normal
    assert np.isinf(pose_uncertainty(plane[:5], normals[:5], 1.0).rot_sd_deg)
