"""Depth quality of a flat target, as Intel's Depth Quality Tool measures it, plus the spatial
correlation of the error.

Over a region of interest of one depth frame (a matte plane facing the camera):

- ``fill_rate``: share of ROI pixels with a depth (0..1);
- ``plane_rms_mm``: RMS of the orthogonal distances of the ROI's 3D points to their
  least-squares plane (mm), and ``plane_rms_percent`` of the median distance;
- ``subpixel_rms_px``: the same error in the disparity domain, RMS over pixels of
  f*B/z_measured - f*B/z_plane (px; f in depth px, B the stereo baseline in mm): the "effective
  subpixel" of Intel's RMS formula sigma_z = z^2 * subpixel / (f * B);
- ``z_accuracy_percent``: (median z - true distance) / true distance x 100, when it is given;
- ``corr_1px``, ``corr_5px``: Pearson correlation of plane residuals 1 and 5 px apart along a
  row (0 for independent noise, near 1 for a smooth error), and ``corr_length_px``: the first lag
  at which it falls below 1/e.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .camera import Intrinsics


@dataclass(frozen=True)
class DepthQuality:
    fill_rate: float
    median_z_mm: float
    plane_rms_mm: float
    plane_rms_percent: float
    subpixel_rms_px: float
    z_accuracy_percent: float | None
    corr_1px: float
    corr_5px: float
    corr_length_px: float | None
    valid_px: int

    def to_dict(self) -> dict:
        return asdict(self)


def parse_roi(text: str | None, width: int, height: int) -> tuple[int, int, int, int]:
    """``"X0,Y0,X1,Y1"`` (px, end exclusive) -> a tuple inside the image; None: the central 40 %
    of each side, Intel's Depth Quality Tool default."""
    if not text:
        return (int(width * 0.3), int(height * 0.3), int(width * 0.7), int(height * 0.7))
    try:
        x0, y0, x1, y1 = (int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--roi {text!r}: give X0,Y0,X1,Y1 in pixels") from None
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(f"--roi {text!r} is not inside the {width}x{height} depth image")
    return x0, y0, x1, y1


def row_correlation(residual: np.ndarray, lag: int) -> float:
    """Pearson correlation of ``residual`` (H, W; NaN where invalid) with itself ``lag`` px along
    each row, over the pairs where both are valid."""
    a, b = residual[:, :-lag].ravel(), residual[:, lag:].ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 10:
        return float("nan")
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


def depth_quality(depth_mm: np.ndarray, intr: Intrinsics, roi: tuple[int, int, int, int], *,
                  baseline_mm: float = 50.0, true_distance_mm: float | None = None,
                  max_lag_px: int = 40) -> DepthQuality:
    """Quality of the flat target in ``roi`` of a depth image (H, W, mm; 0 = no depth)."""
    x0, y0, x1, y1 = roi
    z = np.asarray(depth_mm, np.float64)[y0:y1, x0:x1]
    valid = np.isfinite(z) & (z > 0)
    n = int(valid.sum())
    if n < 10:
        raise ValueError(f"the ROI {roi} has {n} pixels with depth: too few to fit a plane")
    v, u = np.mgrid[y0:y1, x0:x1]
    x = (u - intr.ppx) / intr.fx * z
    y = (v - intr.ppy) / intr.fy * z
    pts = np.stack([x[valid], y[valid], z[valid]], axis=1)
    centre = pts.mean(axis=0)
    normal = np.linalg.svd(pts - centre, full_matrices=False)[2][2]
    dist = (pts - centre) @ normal                         # signed orthogonal distance, mm
    median_z = float(np.median(z[valid]))
    # where each pixel's ray meets the plane: the plane's depth at that pixel
    rays = np.stack([(u - intr.ppx) / intr.fx, (v - intr.ppy) / intr.fy, np.ones_like(z)], axis=-1)[valid]
    z_plane = (centre @ normal) / (rays @ normal)
    disparity_err = intr.fx * baseline_mm * (1.0 / z[valid] - 1.0 / z_plane)
    residual = np.full(z.shape, np.nan)
    residual[valid] = dist
    corr = [row_correlation(residual, k) for k in range(1, max_lag_px + 1)]
    below = [k + 1 for k, c in enumerate(corr) if np.isfinite(c) and c < np.exp(-1)]
    rms = float(np.sqrt(np.mean(dist ** 2)))
    return DepthQuality(
        fill_rate=n / z.size, median_z_mm=median_z, plane_rms_mm=rms, plane_rms_percent=100.0 * rms / median_z,
        subpixel_rms_px=float(np.sqrt(np.mean(disparity_err ** 2))),
        z_accuracy_percent=None if true_distance_mm is None else
        float(100.0 * (median_z - true_distance_mm) / true_distance_mm),
        corr_1px=corr[0], corr_5px=corr[4] if len(corr) >= 5 else float("nan"),
        corr_length_px=float(below[0]) if below else None, valid_px=n)


def recording_depth_quality(path, *, roi: str | None = None, true_distance_mm: float | None = None,
                            max_frames: int | None = None, baseline_mm: float | None = None) -> dict:
    """Depth quality of every depth frame of a recording (real or simulated) over ``roi``.

    Returns {"recording", "roi", "baseline_mm", "frames": [per-frame metrics with frame_number],
    "median": {metric: median over frames}}. The baseline is the file's Stereo Baseline option,
    else ``baseline_mm``, else 50 mm (the D435's).
    """
    from .recording import open_recording

    frames = []
    with open_recording(path) as rec:
        box = parse_roi(roi, rec.depth.width, rec.depth.height)
        b = rec.stereo_baseline_mm or baseline_mm or 50.0
        for f in rec.iter_depth():
            q = depth_quality(f.pixels * (rec.depth_scale_m * 1000.0), rec.depth, box, baseline_mm=b,
                              true_distance_mm=true_distance_mm)
            frames.append({"frame_number": f.frame_number, **q.to_dict()})
            if max_frames and len(frames) >= max_frames:
                break
    if not frames:
        raise ValueError(f"recording {path} has no depth frames")
    keys = [k for k in frames[0] if k != "frame_number"]
    median = {}
    for k in keys:
        vals = [fr[k] for fr in frames if fr[k] is not None and np.isfinite(fr[k])]
        median[k] = float(np.median(vals)) if vals else None
    return {"recording": str(path), "roi": list(box), "baseline_mm": b, "frames": frames, "median": median}
