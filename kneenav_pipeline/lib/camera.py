"""Pinhole camera models and rigid transforms (mm). Numpy in, numpy out.

Conventions (DESIGN.md): 4x4 float64 transforms named ``T_<to>_<from>``; camera frames look down
+z with x right and y down (OpenCV / RealSense); geometry in millimetres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

DISTORTION_MODELS = ("None", "Brown Conrady", "Inverse Brown Conrady", "Modified Brown Conrady")


@dataclass(frozen=True)
class Intrinsics:
    """A RealSense-style video stream model: size (px), focal lengths and principal point (px),
    distortion model name and 5 coefficients (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "None"
    coeffs: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"invalid intrinsics {self.width}x{self.height} px, fx={float(self.fx):.4g}, "
                             f"fy={float(self.fy):.4g} (all must be positive)")
        object.__setattr__(self, "coeffs", tuple(float(c) for c in self.coeffs))

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Square pixels, centred principal point, horizontal field of view in degrees."""
        fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return cls(width, height, fx, fx, (width - 1) / 2.0, (height - 1) / 2.0)

    def scaled(self, factor: float) -> "Intrinsics":
        """The same camera on a grid ``factor`` times as fine (0.5: half the pixels across): size
        rounded, focal lengths scaled, the principal point scaled about pixel corners (a pixel
        centre at u maps to (u + 0.5) factor - 0.5); the distortion is the same."""
        if factor <= 0:
            raise ValueError(f"scale factor {factor} must be positive")
        return Intrinsics(max(1, int(round(self.width * factor))), max(1, int(round(self.height * factor))),
                          self.fx * factor, self.fy * factor, (self.ppx + 0.5) * factor - 0.5,
                          (self.ppy + 0.5) * factor - 0.5, self.model, self.coeffs)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.ppx], [0, self.fy, self.ppy], [0, 0, 1]], dtype=np.float64)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["coeffs"] = list(self.coeffs)
        return d

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N,3) camera-frame points (z>0) -> (N,2) pixel coordinates (no distortion applied
        when ``model`` is "None")."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[:, 2]
        x, y = p[:, 0] / z, p[:, 1] / z
        if self.model != "None" and any(self.coeffs):
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y))
        return np.stack([self.fx * x + self.ppx, self.fy * y + self.ppy], axis=1)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(N,2) measured pixel coordinates -> (N,2) pixel coordinates of the distortion-free
        pinhole model with the same K (RealSense models: "Inverse Brown Conrady" maps measured to
        ideal directly; "Brown Conrady" and "Modified Brown Conrady" are inverted iteratively)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.model == "None" or not any(self.coeffs):
            return uv.copy()
        k1, k2, p1, p2, k3 = self.coeffs
        xd, yd = (uv[:, 0] - self.ppx) / self.fx, (uv[:, 1] - self.ppy) / self.fy

        def brown(x, y):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y))

        if self.model == "Inverse Brown Conrady":
            x, y = brown(xd, yd)
        else:
            x, y = xd.copy(), yd.copy()
            for _ in range(20):      # fixed point: x = xd - (brown(x) - x)
                bx, by = brown(x, y)
                x, y = xd - (bx - x), yd - (by - y)
        return np.stack([self.fx * x + self.ppx, self.fy * y + self.ppy], axis=1)

    def pixel_rays(self) -> np.ndarray:
        """(H,W,3) ray directions with z = 1 through every pixel centre (undistorted model)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([(u - self.ppx) / self.fx, (v - self.ppy) / self.fy, np.ones_like(u)], axis=-1)

    def backproject(self, depth_mm: np.ndarray) -> np.ndarray:
        """(H,W) z-depth in mm -> (H,W,3) camera-frame points in mm (0 depth gives 0 points)."""
        return self.pixel_rays() * np.asarray(depth_mm, dtype=np.float64)[..., None]


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """A 4x4 rigid transform from a 3x3 rotation and a 3-vector translation (mm)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N,3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def rotation_about(axis: np.ndarray, deg: float) -> np.ndarray:
    """(3,3) rotation by ``deg`` degrees about ``axis`` (any length; right-handed)."""
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, dtype=np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(deg)).as_matrix()


def turn_about(T: np.ndarray, axis: np.ndarray, deg: float, centre: np.ndarray) -> np.ndarray:
    """The 4x4 pose ``T`` turned by ``deg`` about the line along ``axis`` through ``centre`` (both
    in T's target frame, e.g. camera frame, mm)."""
    R = rotation_about(axis, deg)
    centre = np.asarray(centre, dtype=np.float64)
    return make_T(R, centre - R @ centre) @ T


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees: arccos((tr - 1) / 2)."""
    c = (np.trace(R_a[:3, :3].T @ R_b[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error_mm(T_est: np.ndarray, T_true: np.ndarray, point_model: np.ndarray) -> float:
    """Distance (mm) between where ``T_est`` and ``T_true`` put the model-frame point
    ``point_model`` (3,): the translation error at that point. The project's tables measure it at
    the bone's knee centre (:data:`.registration.evaluation.REFERENCE_LANDMARK`), never at the
    mesh's origin (a CT mesh's origin can lie half a metre from the knee, where a rotation error
    swings it far)."""
    p = np.append(np.asarray(point_model, float), 1.0)
    return float(np.linalg.norm((T_est @ p)[:3] - (T_true @ p)[:3]))


def look_at(eye: np.ndarray, target: np.ndarray, world_up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """``T_world_cam`` for a camera at ``eye`` looking at ``target`` (+z forward, image y along
    -``world_up``)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(world_up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)
