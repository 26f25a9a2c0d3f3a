"""The fused landmark route (lib/landmarks/fusion.py), by hand-computed values."""

import numpy as np
import pytest

from kneenav_pipeline.lib.landmarks.fusion import RouteEstimate, fuse, geometric_sd_mm


def test_geometric_sd_adds_floor_translation_and_the_rotation_lever_in_quadrature():
    # sqrt(3^2 + 1^2 + (2 deg = 0.034907 rad x 30 mm)^2) = sqrt(9 + 1 + 1.09662)
    assert geometric_sd_mm(1.0, 2.0, 30.0, 3.0) == pytest.approx(np.sqrt(11.09662), abs=1e-4)
    assert geometric_sd_mm(0.0, 0.0, 50.0, 3.0) == 3.0
    assert np.isnan(geometric_sd_mm(float("nan"), 1.0, 10.0, 3.0))


def test_one_route_alone_is_taken_as_it_is():
    g = RouteEstimate(np.array([[100.0, 50.0]]), 2.0)
    assert fuse(g, None) == (g, "geometric")
    assert fuse(None, g) == (g, "dl")
    assert fuse(None, None) == (None, "")


def test_agreeing_routes_give_their_inverse_variance_mean():
    g = RouteEstimate(np.array([[100.0, 50.0]]), 2.0, np.array([0.0, 0.0, 400.0]))
    d = RouteEstimate(np.array([[106.0, 50.0]]), 4.0, np.array([8.0, 0.0, 400.0]))
    f, source = fuse(g, d)
    # weights 1/4 and 1/16: u = (100/4 + 106/16) / (5/16) = 101.2; SD 1/sqrt(5/16) = 1.78885
    assert source == "both"
    np.testing.assert_allclose(f.points_px, [[101.2, 50.0]])
    assert f.sd_px == pytest.approx(1.0 / np.sqrt(0.3125))
    np.testing.assert_allclose(f.point_mm, [1.6, 0.0, 400.0])


def test_routes_beyond_the_gate_are_not_averaged():
    g = RouteEstimate(np.array([[100.0, 50.0]]), 2.0)
    # 50 px apart, more than 3 x sqrt(2^2 + 4^2) = 13.4 px: the smaller SD wins
    assert fuse(g, RouteEstimate(np.array([[150.0, 50.0]]), 4.0)) == (g, "geometric")
    sure = RouteEstimate(np.array([[150.0, 50.0]]), 1.0)
    assert fuse(g, sure) == (sure, "dl")
    # a gate of 30 SDs takes them both
    assert fuse(g, RouteEstimate(np.array([[150.0, 50.0]]), 4.0), gate_sigma=30.0)[1] == "both"


def test_a_learned_route_without_an_error_model_defers_to_the_registration():
    g = RouteEstimate(np.array([[100.0, 50.0]]), 2.0)
    assert fuse(g, RouteEstimate(np.array([[101.0, 50.0]]), float("nan"))) == (g, "geometric")


def test_line_ends_are_matched_before_averaging():
    g = RouteEstimate(np.array([[0.0, 0.0], [10.0, 0.0]]), 2.0)
    d = RouteEstimate(np.array([[10.0, 1.0], [0.0, 1.0]]), 2.0)     # the same line, its ends the other way
    f, source = fuse(g, d)
    assert source == "both"
    np.testing.assert_allclose(f.points_px, [[0.0, 0.5], [10.0, 0.5]])
