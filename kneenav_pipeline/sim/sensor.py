"""The D435 sensor model: color and depth cameras, the depth-to-color extrinsic, depth artefacts.

``model: d435`` (the default) is calibrated on a real D435 frame (../shared/data/realsense: plane
RMS 24-26 mm at 1.7-1.8 m, residuals correlated 0.99 at 1 px and 0.84-0.86 at 5 px):

- noise in the disparity domain, d = f B / z (px): a smooth Gaussian random field (white noise
  blurred with sigma ``noise_correlation_px``, whose autocorrelation exp(-r^2 / 4 sigma^2) is 0.99
  at 1 px, 0.85 at 5 px and 1/e at 2 sigma = 12 px) of RMS ``noise_subpixel_correlated``, plus an
  independent part; sigma_z = z^2 sigma_d / (f B), Intel's formula;
- per device (fixed by the device seed, so one simulated camera keeps its errors across
  sessions): a smooth bowl/ring flatness error of ``flatness_pp_percent`` of z peak to peak and
  a depth scale bias; a factory calibration that differs from the nominal one the recording
  stores (depth-to-color extrinsic, color intrinsics);
- the right imager's shadow: no depth where the background left of a foreground edge is hidden
  from the right imager (the depth origin is the left imager, the right one at +baseline in x);
- specular highlights: holes, or outliers for ``specular_outlier_share`` of them; translucent
  tissue and cartilage read too far (a per-material subsurface bias, an assumption);
- timing (in the session writer): depth captured ``color_depth_offset_ms`` after color, color
  rows read out over ``color_readout_ms`` (rolling shutter).

``model: ideal`` is the first round's sensor (independent Gaussian noise by Intel's formula) for
ablations. Both: no depth below 105 mm (D435 min Z), at grazing angles, at some depth edges;
flying pixels (a mix of foreground and background) at depth edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import SensorParams
from ..lib.camera import Intrinsics, make_T, rotation_about

MIN_Z_MM = 105.0                          # D435 minimum depth (thesis Table 3.1)


@dataclass(frozen=True)
class DeviceErrors:
    """One simulated camera's own errors (the recording stores the nominal calibration)."""

    depth_scale_factor: float              # measured z = true z x factor
    flatness_pp_fraction: float            # signed: peak-to-peak of the flatness error / z
    flatness_ring_cycles: float            # ring frequency, cycles over the half diagonal
    flatness_ring_weight: float            # 0: a bowl, 1: a ring
    T_color_depth_true: np.ndarray         # the extrinsic the camera really has (mm)
    color_true: Intrinsics                 # the color intrinsics the camera really has

    def flatness_mm(self, z_mm: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """The flatness error (H, W, mm) of depth ``z_mm`` on the depth grid ``intr``: a function
        of the normalized image radius r (0 at the principal point, 1 at the corners), scaled to
        ``flatness_pp_fraction`` of z peak to peak."""
        h, w = z_mm.shape
        v, u = np.mgrid[0:h, 0:w]
        r = np.hypot((u - intr.ppx) / (w / 2.0), (v - intr.ppy) / (h / 2.0)) / np.sqrt(2.0)
        bowl = r ** 2
        ring = 0.5 * (1 - np.cos(2 * np.pi * self.flatness_ring_cycles * r))
        shape = (1 - self.flatness_ring_weight) * bowl + self.flatness_ring_weight * ring
        shape = (shape - shape.mean()) / max(float(np.ptp(shape)), 1e-9)
        return self.flatness_pp_fraction * shape * z_mm


@dataclass(frozen=True)
class D435:
    color: Intrinsics            # nominal: what the recording stores
    depth: Intrinsics
    fps: int
    T_color_depth: np.ndarray   # nominal depth-camera points -> color-camera frame (mm)
    params: SensorParams

    @classmethod
    def from_params(cls, p: SensorParams) -> "D435":
        color = Intrinsics.from_hfov(p.color_width, p.color_height, p.color_hfov_deg)
        depth = Intrinsics.from_hfov(p.depth_width, p.depth_height, p.depth_hfov_deg)
        # The depth origin is the left IR imager; the RGB imager sits beside it along +x.
        return cls(color, depth, p.fps, make_T(t=[-v for v in p.depth_to_color_mm]), p)

    @property
    def realistic(self) -> bool:
        return self.params.model == "d435"

    def depth_sigma_mm(self, z_mm: np.ndarray) -> np.ndarray:
        """Total depth noise RMS (mm) at ``z_mm``: Intel's z^2 formula with the model's subpixel."""
        return z_mm ** 2 * self.subpixel_rms() / (self.depth.fx * self.params.baseline_mm)

    def subpixel_rms(self) -> float:
        """RMS disparity noise (px) of the model (the smooth and the independent part together)."""
        p = self.params
        if not self.realistic:
            return p.depth_noise_subpixel
        return float(np.hypot(p.noise_subpixel_correlated, p.noise_subpixel_independent))

    def device(self, seed: int | None) -> DeviceErrors:
        """The errors of the camera with ``seed`` (none for the ideal model or ``seed=None``)."""
        p = self.params
        if not self.realistic or seed is None:
            return DeviceErrors(1.0, 0.0, 1.0, 0.0, self.T_color_depth, self.color)
        rng = np.random.default_rng([int(seed), 435])
        lo, hi = p.flatness_pp_percent
        pp = rng.uniform(lo, hi) / 100.0 * rng.choice([-1.0, 1.0])
        axis = rng.normal(size=3)
        dR = rotation_about(axis, float(rng.normal(0, p.extrinsic_rotation_sd_deg)))
        dT = make_T(dR, rng.normal(0, p.extrinsic_translation_sd_mm, 3))
        c = self.color
        f = 1.0 + rng.normal(0, p.color_focal_sd_percent / 100.0)
        pp_px = rng.normal(0, p.color_principal_sd_percent / 100.0 * c.width, 2)
        color_true = Intrinsics(c.width, c.height, c.fx * f, c.fy * f, c.ppx + pp_px[0], c.ppy + pp_px[1],
                                c.model, c.coeffs)
        return DeviceErrors(1.0 + rng.normal(0, p.depth_scale_bias_percent_sd / 100.0), pp,
                            rng.uniform(*p.flatness_ring_cycles), rng.uniform(0.0, 1.0), dT @ self.T_color_depth,
                            color_true)

    # ------------------------------------------------------------------ depth
    def imager_shadow(self, z_mm: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels the right imager (at +baseline in x) cannot see. A pixel of
        disparity d(u) is hidden when a pixel k to its right has d(u + k) - k > d(u): the right
        imager sees that nearer surface where it would see this one."""
        fb = self.depth.fx * self.params.baseline_mm
        d = np.where(z_mm > 0, fb / np.maximum(z_mm, 1e-6), 0.0)
        h, w = d.shape
        reach = np.zeros_like(d)
        k_max = int(min(w - 1, np.ceil(d.max() - d[d > 0].min()))) if (d > 0).any() else 0
        for k in range(1, k_max + 1):
            reach[:, : w - k] = np.maximum(reach[:, : w - k], d[:, k:] - k)
        return (z_mm > 0) & (reach > d + 0.5)

    def disparity_noise_px(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """(H, W) disparity noise (px): the smooth random field plus the independent part."""
        from scipy.ndimage import gaussian_filter

        p = self.params
        s = p.noise_correlation_px
        # blurred unit white noise has variance 1 / (4 pi s^2): rescale to unit variance
        field = gaussian_filter(rng.standard_normal(shape), s, mode="reflect") * np.sqrt(4 * np.pi) * s
        return p.noise_subpixel_correlated * field + p.noise_subpixel_independent * rng.standard_normal(shape)

    def measure_depth(self, z_mm: np.ndarray, cos_incidence: np.ndarray, specular: np.ndarray,
                      rng: np.random.Generator, depth_scale_mm: float = 1.0, device: DeviceErrors | None = None,
                      subsurface_mm: np.ndarray | None = None) -> np.ndarray:
        """True z-depth (H,W, mm; inf or 0 where nothing was hit) -> raw uint16 sensor depth.

        ``cos_incidence``: |cos| of the angle between the ray and the surface normal;
        ``specular``: bool (H,W), specular highlights seen by the IR pair; ``device``: the camera's
        own errors; ``subsurface_mm``: (H,W) per-material bias (translucent tissue reads too far).
        """
        p = self.params
        z = np.where(np.isfinite(z_mm), z_mm, 0.0).astype(np.float64)
        valid = z > MIN_Z_MM
        if self.realistic:
            device = device or self.device(None)
            if p.imager_shadow:
                valid &= ~self.imager_shadow(z)
            z_in = z + (subsurface_mm if subsurface_mm is not None else 0.0)
            fb = self.depth.fx * p.baseline_mm
            disparity = fb / np.maximum(z_in, 1.0) + self.disparity_noise_px(z.shape, rng)
            z_noisy = fb / np.maximum(disparity, 1e-3)
            z_noisy = z_noisy * device.depth_scale_factor + device.flatness_mm(z, self.depth)
            outlier = specular & (rng.random(z.shape) < p.specular_outlier_share)
            z_noisy = np.where(outlier, z_noisy + rng.normal(0, p.specular_outlier_sd_mm, z.shape), z_noisy)
            holes = specular & ~outlier
        else:
            z_noisy = z + p.depth_bias_mm + rng.standard_normal(z.shape) * self.depth_sigma_mm(z)
            holes = specular
        grazing = cos_incidence < np.cos(np.radians(p.grazing_invalid_deg))
        valid &= ~grazing
        if p.specular_invalid:
            valid &= ~holes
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
