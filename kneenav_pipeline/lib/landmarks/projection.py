"""Landmarks projected into a frame, kept where they lie on visible bone, and rasterized (thesis 5.1.1).

A landmark's surface path (model frame, mm; :func:`.definitions.surface_path`) is posed with
``T_cam_model`` and projected with the color intrinsics. A sample is *seen* when it projects inside
the image, in front of the camera, on a pixel labelled as its bone, and the measured depth there
(median of the valid depths in a 5x5 window, mm) agrees with the sample's depth within
``depth_tol_mm``: a landmark behind the bone's own front surface, or behind tissue the label
missed, fails the depth test. Labels are bands (lines) or discs (points) drawn over the seen part.

With the bone's mesh (``raycaster``) the tests stand on the pose's own geometry first: a sample is
seen only where it is the posed mesh's first surface along its pixel's ray (within
:data:`SELF_OCCLUSION_TOL_MM`), and the depth test takes out the pose's depth offset
(``depth_offset_mm``: :func:`pose_depth_offset_mm`, the median over the bone's labelled pixels of
the measured depth minus the posed mesh's; the labels reject a marker pose whose offset is large,
:mod:`.labels`). Why: the marker
pose the labels are posed with is weakest along the camera's axis (a 20 mm marker at 25-60 cm;
on a demo root, 2026-12-21, its error at the model origin was -32 to +78 mm in z), so a 5 mm test
against the raw pose hid two thirds of the femoral landmarks the simulator saw on visible bone.

The pose is off in the image plane too, so the depth test may look around the projection
(``depth_search_mm``: a radius on the bone at the sample's depth, :func:`nearest_depth_residual_mm`)
and take the best agreeing depth there. On a demo root's subjects s03-s05 under marker poses
(2026-12-22, femoral landmark-frames against the simulator's truth: true positives / false
negatives / false positives), a radius of 0, 3, 6 and 9 mm gave 70/42/7, 80/32/12, 85/27/12 and
85/27/14; the labels use 6 mm (``landmarks.depth_search_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..depth_reads import depth_at


@dataclass
class LandmarkView:
    """A landmark in one frame. ``uv_px`` (n,2) and ``z_mm`` (n,) for every surface sample;
    ``seen`` (n,) which samples passed the visibility tests."""

    kind: str
    uv_px: np.ndarray
    z_mm: np.ndarray
    seen: np.ndarray

    @property
    def visible(self) -> bool:
        """A point when its sample is seen; a line when at least two samples are."""
        return int(self.seen.sum()) >= (2 if self.kind == "line" else 1)

    @property
    def endpoints_px(self) -> np.ndarray:
        """(2,2) for a line: the first and last seen samples (the visible segment); (1,2) for a
        point; NaN when not visible."""
        if not self.visible:
            return np.full((2 if self.kind == "line" else 1, 2), np.nan)
        uv = self.uv_px[self.seen]
        return uv[[0, -1]] if self.kind == "line" else uv[:1]

    @property
    def endpoints_z_mm(self) -> np.ndarray:
        if not self.visible:
            return np.full(2 if self.kind == "line" else 1, np.nan)
        z = self.z_mm[self.seen]
        return z[[0, -1]] if self.kind == "line" else z[:1]


SELF_OCCLUSION_TOL_MM = 2.0     # a sample this far behind the mesh's first hit on its ray is hidden by its own bone
OFFSET_PIXELS = 400             # bone pixels (a regular subsample) that measure the pose's depth offset
MIN_OFFSET_PIXELS = 20          # fewer with both depths: no offset is taken out
MAX_OFFSET_MM = 100.0           # larger depth differences are not the pose's (a hole, tissue, another object)
SEARCH_STEPS = 5                # the depth search's grid: this many offsets a side over [-r, r]


def nearest_depth_residual_mm(depth_mm, uv_px: np.ndarray, expected_mm: np.ndarray, radius_px: np.ndarray
                              ) -> np.ndarray:
    """(n,) the smallest |measured - expected| depth (mm) over a square grid of
    :data:`SEARCH_STEPS` x :data:`SEARCH_STEPS` pixel offsets within ``radius_px`` (n,) of each
    pixel ``uv_px`` (n,2); ``radius_px`` 0 reads the pixel itself. Measured depths are
    :func:`..depth_reads.depth_at`'s; NaN where none of the grid has a depth."""
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    n = len(uv)
    r = np.broadcast_to(np.asarray(radius_px, float), (n,))
    # without a radius (the simulator's pose, the truth reference: every frame) one read a pixel
    steps = np.linspace(-1.0, 1.0, SEARCH_STEPS) if np.any(r > 0) else np.zeros(1)
    grid = np.stack(np.meshgrid(steps, steps), -1).reshape(-1, 2)                     # (k,2) in [-1,1]
    probes = uv[:, None, :] + grid[None] * r[:, None, None]                           # (n,k,2)
    measured = depth_at(depth_mm, probes.reshape(-1, 2)).reshape(n, -1)
    residual = np.abs(measured - np.asarray(expected_mm, float)[:, None])
    out = np.full(n, np.nan)
    has = np.isfinite(residual).any(1)
    out[has] = np.nanmin(residual[has], 1)
    return out


def pose_depth_offset_mm(raycaster, T_cam_model: np.ndarray, intr: Intrinsics, bone_mask: np.ndarray,
                         depth_mm) -> float:
    """Median over a subsample of ``bone_mask``'s pixels of the measured depth minus the posed
    mesh's first surface (mm; NaN with fewer than :data:`MIN_OFFSET_PIXELS` pairs: the posed mesh
    does not cover the labelled bone, or the bone has no depth)."""
    from ..registration.model import pixel_depths

    vs, us = np.nonzero(bone_mask)
    if len(vs) < MIN_OFFSET_PIXELS:
        return float("nan")
    step = max(1, len(vs) // OFFSET_PIXELS)
    uv = np.stack([us[::step], vs[::step]], 1).astype(float)
    diff = depth_at(depth_mm, uv) - pixel_depths(raycaster, T_cam_model, intr, uv)
    diff = diff[np.isfinite(diff) & (np.abs(diff) < MAX_OFFSET_MM)]
    return float(np.median(diff)) if len(diff) >= MIN_OFFSET_PIXELS else float("nan")


def project_landmark(path_model_mm: np.ndarray, kind: str, T_cam_model: np.ndarray, intr: Intrinsics,
                     bone_mask: np.ndarray | None, depth_mm: np.ndarray | None,
                     depth_tol_mm: float = 5.0, raycaster=None, depth_offset_mm: float = 0.0,
                     depth_search_mm: float = 0.0) -> LandmarkView:
    """Pose and project a landmark's surface samples and test each for visibility.

    ``bone_mask``: (H,W) bool of the landmark's bone, or None to skip the label test;
    ``depth_mm``: (H,W) depth aligned to the color image (0 = none; or what ``depth_reads.depth_at``
    reads, such as ``AlignedDepthOnDemand``), or None to skip the depth test; ``raycaster``: the
    bone mesh's (:func:`..registration.model.mesh_raycaster`) for the self-occlusion test, or None;
    ``depth_offset_mm``: the pose's depth offset the depth test takes out (NaN: none);
    ``depth_search_mm``: the depth test's search radius around the projection (mm on the bone,
    ``fx * depth_search_mm / z`` px at the sample's depth; 0 = the projected pixel only).
    """
    p = np.asarray(path_model_mm, float) @ T_cam_model[:3, :3].T + T_cam_model[:3, 3]
    z = p[:, 2]
    front = z > 1.0
    uv = np.full((len(p), 2), np.nan)
    uv[front] = intr.project(p[front])
    u = np.round(np.nan_to_num(uv[:, 0], nan=-1)).astype(int)
    v = np.round(np.nan_to_num(uv[:, 1], nan=-1)).astype(int)
    seen = front & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    if bone_mask is not None:
        seen[seen] = bone_mask[v[seen], u[seen]]
    if raycaster is not None and seen.any():
        from ..registration.model import pixel_depths

        first = pixel_depths(raycaster, T_cam_model, intr, uv[seen])
        seen[seen] = first >= z[seen] - SELF_OCCLUSION_TOL_MM                # NaN (a miss) fails
    offset = float(depth_offset_mm) if np.isfinite(depth_offset_mm) else 0.0
    if depth_mm is not None and seen.any():
        radius_px = intr.fx * max(float(depth_search_mm), 0.0) / z[seen]
        residual = nearest_depth_residual_mm(depth_mm, uv[seen], z[seen] + offset, radius_px)
        seen[seen] = residual <= depth_tol_mm                                # NaN (no depth) fails
    return LandmarkView(kind, uv, z, seen)


def rasterize(view: LandmarkView, shape: tuple[int, int], *, band_width_px: int, disc_radius_px: int,
              clip_mask: np.ndarray | None = None) -> np.ndarray:
    """(H,W) bool label: a band ``band_width_px`` wide along consecutive seen samples of a line, or
    a disc of ``disc_radius_px`` around a seen point; limited to ``clip_mask`` (the bone) when given."""
    import cv2

    out = np.zeros(shape, np.uint8)
    if not view.visible:
        return out.astype(bool)
    if view.kind == "point":
        u, v = np.round(view.uv_px[view.seen][0]).astype(int)
        cv2.circle(out, (int(u), int(v)), int(disc_radius_px), 1, thickness=-1)
    else:
        # draw only between neighbouring seen samples: an occluded stretch leaves a gap
        pts = np.round(view.uv_px).astype(np.int32)
        for i in np.flatnonzero(view.seen[:-1] & view.seen[1:]):
            cv2.line(out, tuple(map(int, pts[i])), tuple(map(int, pts[i + 1])), 1, thickness=int(band_width_px))
    mask = out.astype(bool)
    return mask & clip_mask if clip_mask is not None else mask
