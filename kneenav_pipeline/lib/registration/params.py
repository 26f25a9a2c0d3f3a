"""The parameters of the registration search and refinement, and its result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegistrationParams:
    """Lengths in mm. The global search's bases and hits, the hypothesis scoring subset, the
    inlier threshold (mm) and the thesis's minimum inlier ratio, ICP's Tukey scale (2 sigma); the
    random subset of the cloud that ranks candidate poses (``support_points``: the exact point-to-mesh
    distance is the costliest step of judging a pose; the reported ratio uses every point)."""

    voxel_mm: float = 3.0               # scene voxel size
    model_spacing_mm: float = 3.5       # model sample spacing
    band_mm: tuple[float, float] = (20.0, 60.0)
    bases: int = 100                    # scene bases drawn
    max_hits_per_base: int = 30
    score_points: int = 300
    inlier_threshold_mm: float = 2.0
    min_inlier_ratio: float = 0.8
    sensor_sigma_mm: float = 1.0        # Tukey scale = 2 sigma
    icp_iterations: int = 40
    refine_top: int = 3
    min_points: int = 100
    support_points: int = 2000          # candidates are ranked on this many scene points; the result's ratio on all
    seed: int = 0


@dataclass
class Registration:
    """``T_scene_model`` (4x4, mm); ``inlier_ratio``: the fraction of the scene points within the
    inlier threshold of the posed model surface (exact point-to-mesh distance), ``rmse_mm`` theirs;
    ``success``: the pose passed the confidence test (:mod:`.confidence`); ``thesis_success``: the
    thesis criterion (inlier_ratio >= min_inlier_ratio); ``evidence``: the test's numbers."""

    T_scene_model: np.ndarray
    inlier_ratio: float
    rmse_mm: float
    success: bool
    seconds: float
    converged: bool = True
    mode: str = "global"
    points_used: int = 0
    reason: str = ""
    thesis_success: bool = False
    evidence: object = None
