"""The D435 sensor model: color and depth cameras, the depth-to-color extrinsic, depth artefacts.

Depth noise follows Intel's stereo RMS formula, sigma_z = z^2 * subpixel / (f_px * baseline)
(all in mm / px), plus an optional bias; invalid (0) depth on specular highlights, at grazing
angles and at depth edges; flying pixels (a mix of foreground and background) at depth edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import SensorParams
from ..lib.camera import Intrinsics, make_T


@dataclass(frozen=True)
class D435:
    color: Intrinsics
    depth: Intrinsics
    fps: int
    T_color_depth: np.ndarray   # depth-camera points -> color-camera frame (mm)
    params: SensorParams

    @classmethod
    def from_params(cls, p: SensorParams) -> "D435":
        color = Intrinsics.from_hfov(p.color_width, p.color_height, p.color_hfov_deg)
        depth = Intrinsics.from_hfov(p.depth_width, p.depth_height, p.depth_hfov_deg)
        # The depth origin is the left IR imager; the RGB imager sits beside it along +x.
        return cls(color, depth, p.fps, make_T(t=[-v for v in p.depth_to_color_mm]), p)

    def depth_sigma_mm(self, z_mm: np.ndarray) -> np.ndarray:
        p = self.params
        return z_mm ** 2 * p.depth_noise_subpixel / (self.depth.fx * p.baseline_mm)

    def measure_depth(self, z_mm: np.ndarray, cos_incidence: np.ndarray, specular: np.ndarray,
                      rng: np.random.Generator, depth_scale_mm: float = 1.0) -> np.ndarray:
        """True z-depth (H,W, mm; inf or 0 where nothing was hit) -> raw uint16 sensor depth.

        ``cos_incidence``: |cos| of the angle between the ray and the surface normal;
        ``specular``: bool (H,W), specular highlights seen by the IR pair.
        """
        p = self.params
        z = np.where(np.isfinite(z_mm), z_mm, 0.0).astype(np.float64)
        valid = z > 105.0                                   # D435 min Z 10.5 cm
        z_noisy = z + p.depth_bias_mm + rng.standard_normal(z.shape) * self.depth_sigma_mm(z)
        grazing = cos_incidence < np.cos(np.radians(p.grazing_invalid_deg))
        valid &= ~grazing
        if p.specular_invalid:
            valid &= ~specular
        # depth edges: neighbours that differ by more than 8% of z
        pad = np.pad(z, 1, mode="edge")
        jump = np.zeros_like(z, dtype=bool)
        for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nb = pad[1 + dy:1 + dy + z.shape[0], 1 + dx:1 + dx + z.shape[1]]
            jump |= np.abs(nb - z) > 0.08 * np.maximum(z, 1.0)
        if p.flying_pixels:
            far = np.maximum.reduce([pad[1 + dy:1 + dy + z.shape[0], 1 + dx:1 + dx + z.shape[1]]
                                     for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0))])
            fly = jump & (rng.random(z.shape) < 0.35) & (far > 0) & (z > 0)
            mix = rng.uniform(0.2, 0.8, size=z.shape)
            z_noisy = np.where(fly, z + mix * (far - z), z_noisy)
            jump &= ~fly
        if p.edge_invalid_px > 0:
            from scipy.ndimage import binary_dilation

            jump = binary_dilation(jump, iterations=p.edge_invalid_px) if p.edge_invalid_px > 1 else jump
            valid &= ~(jump & (rng.random(z.shape) < 0.6))
        raw = np.where(valid, np.round(z_noisy / depth_scale_mm), 0)
        return np.clip(raw, 0, 65535).astype(np.uint16)
