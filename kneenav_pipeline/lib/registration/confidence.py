"""Is a registration right? Evidence that separates correct from wrong poses under segmentation leaks.

The thesis accepts a pose when >= 80 % of the scene points lie within 2 mm of the posed model. Leaks
(tissue, cartilage, tools at the mask border) lower that ratio on correct poses, and a small smooth
patch keeps it high on wrong ones. The test here asks what the depth image says about the posed
model, not only what the segmented points say:

* **free space**: the posed model is ray-cast from the camera through the depth image's pixels. Where the sensor measured a depth *farther* than the model surface by more than the
  tolerance, it saw through the place where the pose puts bone: a violation. Nearer measurements
  are occlusions (tissue, tools, hands) and prove nothing. ``violation_ratio`` = violations /
  pixels with a measurement.
* **support**: the fraction of scene points within the inlier threshold of the posed model surface
  (exact point-to-mesh distance; the thesis's ratio), with a floor low enough for 40 % leaks.

The comparison uses the median of the valid depths in a 5x5 window around each pixel (which also
bridges the holes of a depth image aligned to a larger color grid), with a tolerance at depth z of
``tol_mm + k_sigma sigma(z)``: sigma(z) = sensor_sigma_mm (z / 400 mm)^2 is the stereo depth noise
(Intel's z^2 formula, :func:`stereo_sigma_mm`, from the recording's depth focal length and
baseline). A real D435's noise is correlated over about 12 px, so the 5x5 median does not reduce
it; on an idealized independent-noise sensor it would, and the tolerance is then loose. A correct pose must also be confirmed by the
depth image on part of its visible surface (``consistent_ratio``), so that a pose hidden behind
everything (all occluded, nothing violated) is not accepted, and that confirmed surface must pin
the pose down: its predicted error (:mod:`.uncertainty`, from its shape and the sensor's
correlated noise) must be within ``max_predicted_rot_deg`` and ``max_predicted_trans_mm``, so that
a small or flat patch whose pose the sensor's noise leaves several degrees loose is not accepted. Without a depth image, the scene points themselves are rasterized into a virtual
camera (evidence then covers only the segmented footprint, and is noisier: its violation limit is
``max_violation_ratio_cloud_only``). Thresholds are calibrated by
``kneenav bench confidence`` (benchmarks/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..depth_reads import depth_at
from .model import PreparedModel
from .params import Registration, RegistrationParams
from .uncertainty import pose_uncertainty


@dataclass(frozen=True)
class ConfidenceParams:
    """Thresholds of the test; the defaults are the ones `kneenav bench confidence` calibrated
    (benchmarks/RESULTS.md), also in assets_config/registration.yaml."""

    min_support: float = 0.5              # scene points within inlier_threshold_mm of the model
    max_violation_ratio: float = 0.005    # model pixels the depth image sees through
    max_violation_ratio_cloud_only: float = 0.05  # the same without a depth image (sparse, noisier evidence)
    min_tested_pixels: int = 50           # fewer: not enough evidence to accept
    min_consistent_ratio: float = 0.5     # model pixels whose measured depth agrees (not all occluded)
    silhouette_margin_mm: float = 2.0     # model pixels this close to its silhouette (mm at the model's depth, >= 2 px) are not tested
    max_incidence_deg: float = 70.0       # nor where the model is seen obliquely (depth changes fast there)
    tol_mm: float = 1.5
    k_sigma: float = 1.0
    sensor_sigma_mm: float = 1.15         # depth noise RMS at 400 mm (stereo_sigma_mm: D435, 848 px, 87 deg)
    noise_correlation_mm: float = 10.7    # 1/e distance of the depth error at 400 mm (12 px of that camera)
    max_predicted_rot_deg: float = 7.0             # the confirmed surface's predicted rotation SD ...
    max_predicted_trans_mm: float = float("inf")   # ... and translation SD (uncertainty.py)
    inlier_threshold_mm: float = 2.0
    # the margin to the strongest distinct rival (:mod:`.rivals`); inf turns the check off
    max_rival_ratio: float = 0.9          # a rival with this share of the pose's confirmed pixels: ambiguous
    distinct_deg: float = 3.0             # a rival differs by more than this rotation ...
    distinct_mm: float = 3.0              # ... or translation at the cloud's centroid (rivals: a pose difference, not an error)
    rival_perturb_deg: float = 10.0       # rival starts: the pose turned by this and by 180 deg
    max_motion_deg: float = 20.0          # tracking: rivals farther than this from the previous frame's pose ...
    max_motion_mm: float = 30.0           # ... (a hand-held camera at 10 fps) do not compete


@dataclass
class PoseEvidence:
    support: float            # thesis inlier ratio: scene points within the threshold of the model
    violation_ratio: float    # tested model pixels seen through by the sensor
    consistent_ratio: float   # tested model pixels whose measured depth agrees with the model
    occluded_ratio: float     # tested model pixels with something nearer in front
    tested_pixels: int
    accepted: bool
    reason: str = ""
    residual_mm: float = float("nan")   # median |measured - model| depth where they are within 10 mm
    predicted_rot_sd_deg: float = float("inf")    # the pose's predicted error from the confirmed surface
    predicted_trans_sd_mm: float = float("inf")   # (.uncertainty; inf: too little or degenerate)
    rival_ratio: float = float("nan")   # strongest distinct rival's confirmed pixels / this pose's (.rivals)
    rival: str = ""                     # how that rival was found, and how far it lies


def stereo_sigma_mm(depth_fx_px: float, baseline_mm: float = 50.0, subpixel_rms: float = 0.16,
                    z_mm: float = 400.0) -> float:
    """Depth noise RMS (mm) of a stereo camera at ``z_mm``: z^2 subpixel / (f B) (Intel's formula;
    ``subpixel_rms`` in px of disparity, 0.16 measured on a real D435 frame, README "The simulated
    sensor"; ``depth_fx_px`` the depth camera's focal length in px, ``baseline_mm`` its baseline)."""
    return float(z_mm ** 2 * subpixel_rms / (depth_fx_px * baseline_mm))


def depth_noise_params(depth_fx_px: float, baseline_mm: float = 50.0, subpixel_rms: float = 0.16,
                       correlation_px: float = 12.0) -> dict:
    """The :class:`ConfidenceParams` noise fields of a stereo depth camera: ``sensor_sigma_mm``
    (:func:`stereo_sigma_mm` at 400 mm) and ``noise_correlation_mm`` (the 1/e distance of its
    error, ``correlation_px`` pixels of that camera: 12 on the real D435 frame, at 400 mm)."""
    return {"sensor_sigma_mm": stereo_sigma_mm(depth_fx_px, baseline_mm, subpixel_rms),
            "noise_correlation_mm": float(correlation_px * 400.0 / depth_fx_px)}


def virtual_camera(points_mm: np.ndarray, pixel_mm: float = 1.5) -> Intrinsics:
    """A pinhole camera at the origin (looking down +z) whose pixels are about ``pixel_mm`` wide at
    the points' median depth and whose image holds all of them (for clouds without a depth image)."""
    p = np.asarray(points_mm, float)
    p = p[p[:, 2] > 0.1 * np.median(p[:, 2])]      # points near z = 0 would need an unbounded image
    z = float(np.median(p[:, 2]))
    f = z / pixel_mm
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    half_w = int(np.ceil(f * np.abs(x).max())) + 8
    half_h = int(np.ceil(f * np.abs(y).max())) + 8
    return Intrinsics(2 * half_w + 1, 2 * half_h + 1, f, f, float(half_w), float(half_h))


def rasterize_depth(points_mm: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H,W) float32 z-buffer (mm; 0 = nothing) of camera-frame points, nearest point per pixel."""
    p = np.asarray(points_mm, float)
    p = p[p[:, 2] > 1.0]
    uv = np.round(intr.project(p)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    flat = uv[ok, 1] * intr.width + uv[ok, 0]
    buf = np.full(intr.width * intr.height, np.inf)
    np.minimum.at(buf, flat, p[ok, 2])
    buf[~np.isfinite(buf)] = 0.0
    return buf.reshape(intr.height, intr.width).astype(np.float32)


def pose_evidence(T_cam_model: np.ndarray, scene_points_mm: np.ndarray, model: PreparedModel, *,
                  depth_mm: np.ndarray | None = None, intr: Intrinsics | None = None,
                  params: ConfidenceParams = ConfidenceParams(), support: float | None = None) -> PoseEvidence:
    """The evidence for one pose and the decision. ``model``: the prepared model
    (:func:`.model.prepare_model`: its ray-casting scene renders it and gives the support's exact
    point-to-mesh distances); ``depth_mm``+``intr``: the frame's depth aligned to ``intr``;
    ``support``: the inlier ratio at ``params.inlier_threshold_mm`` when the caller has it."""
    pts = np.asarray(scene_points_mm, float)
    if support is None:
        support = model.inlier_stats(T_cam_model, pts, params.inlier_threshold_mm)[0] if len(pts) else 0.0
    limit = params.max_violation_ratio
    if depth_mm is None or intr is None:
        if not len(pts) or np.median(pts[:, 2]) <= 1.0:
            return PoseEvidence(support, 1.0, 0.0, 0.0, 0, False,
                                reason="the cloud is not in front of the camera (median z <= 1 mm): "
                                       "camera-frame points are needed for free-space evidence")
        intr = virtual_camera(pts)
        depth_mm = rasterize_depth(pts, intr)
        limit = params.max_violation_ratio_cloud_only
    view = model.view(T_cam_model, intr, params.max_incidence_deg)
    margin_px = 0
    if params.silhouette_margin_mm > 0 and (view.depth_mm > 0).any():
        # the silhouette is where a sub-degree error or a flying pixel flips foreground to background;
        # the band is physical (a pose within the sensor's error shifts it by a millimetre or two),
        # so it is wider in pixels on a finer grid (7 px at 1920x1080 and 400 mm); at least the 2 px
        # that bench confidence calibrated the test with on 848x480 and 424x240 depth
        margin_px = max(2, int(round(params.silhouette_margin_mm * intr.fx / float(np.median(view.depth_mm[view.depth_mm > 0])))))
    # the median of the valid depths in a 5x5 window: it fills the holes of a depth image aligned to
    # a larger color grid (and cuts independent noise about 3x; a real D435's correlated noise, not)
    u, v = view.pixels(margin_px)
    z, meas = view.depth_at(u, v).astype(float), depth_at(depth_mm, np.stack([u, v], axis=1).astype(float))
    tested = np.isfinite(meas)
    z, meas, u, v = z[tested], meas[tested], u[tested], v[tested]
    sigma = params.sensor_sigma_mm * (z / 400.0) ** 2
    tol = params.tol_mm + params.k_sigma * sigma
    n = int(tested.sum())
    viol = int((meas > z + tol).sum())
    occl = int((meas < z - tol).sum())
    ratio = viol / n if n else 1.0
    near = np.abs(meas - z) <= 10.0
    ok = np.abs(meas - z) <= tol
    # the pixels of one correlation area share their error (uncertainty.py): at any depth, pi
    # (noise_correlation_mm fx / 400 mm)^2 pixels of this image
    unc = pose_uncertainty(np.stack([(u[ok] - intr.ppx) / intr.fx * z[ok], (v[ok] - intr.ppy) / intr.fy * z[ok], z[ok]],
                                    axis=1), view.normals_at(u[ok], v[ok]), sigma[ok],
                           np.pi * (params.noise_correlation_mm * intr.fx / 400.0) ** 2)
    ev = PoseEvidence(support, ratio, (n - viol - occl) / n if n else 0.0, occl / n if n else 0.0, n, False,
                      residual_mm=float(np.median(np.abs(meas - z)[near])) if near.any() else float("nan"),
                      predicted_rot_sd_deg=unc.rot_sd_deg, predicted_trans_sd_mm=unc.trans_sd_mm)
    if n < params.min_tested_pixels:
        ev.reason = f"{n} model pixels with a depth measurement, fewer than {params.min_tested_pixels}"
    elif support < params.min_support:
        ev.reason = f"support {support:.2f} below {params.min_support}"
    elif ev.consistent_ratio < params.min_consistent_ratio:
        ev.reason = (f"the depth image confirms {ev.consistent_ratio:.0%} of the posed model's visible surface "
                     f"(at least {params.min_consistent_ratio:.0%} needed)")
    elif ratio > limit:
        ev.reason = f"the sensor sees through {ratio:.1%} of the posed model (limit {limit:.1%})"
    elif unc.rot_sd_deg > params.max_predicted_rot_deg or unc.trans_sd_mm > params.max_predicted_trans_mm:
        ev.reason = (f"the confirmed surface pins the pose only to {unc.rot_sd_deg:.1f} deg / {unc.trans_sd_mm:.1f} mm "
                     f"(predicted SD; limits {params.max_predicted_rot_deg:g} deg / {params.max_predicted_trans_mm:g} mm)")
    else:
        ev.accepted = True
    return ev


def judge_pose(T_cam_model: np.ndarray, mode: str, scene_points_mm: np.ndarray, support_pts: np.ndarray,
               model: PreparedModel, prm: RegistrationParams, params: ConfidenceParams, *,
               depth_mm: np.ndarray | None = None, intr: Intrinsics | None = None) -> Registration:
    """A candidate pose as a :class:`.params.Registration` judged by the test: its inlier ratio
    and RMSE at ``prm.inlier_threshold_mm`` and the test's support, both counted on
    ``support_pts`` (the cloud's fixed subset, ``pipeline.support_subset``), and the evidence of
    :func:`pose_evidence` on the whole cloud ``scene_points_mm`` and the depth image."""
    ratio, rmse = model.inlier_stats(T_cam_model, support_pts, prm.inlier_threshold_mm)
    support = ratio if params.inlier_threshold_mm == prm.inlier_threshold_mm else \
        model.inlier_stats(T_cam_model, support_pts, params.inlier_threshold_mm)[0]
    ev = pose_evidence(T_cam_model, scene_points_mm, model, depth_mm=depth_mm, intr=intr, params=params,
                       support=support)
    return Registration(T_cam_model, ratio, rmse, ev.accepted, 0.0, True, mode, len(scene_points_mm),
                        thesis_success=ratio >= prm.min_inlier_ratio, evidence=ev)
