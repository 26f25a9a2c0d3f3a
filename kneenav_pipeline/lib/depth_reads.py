"""Reading a frame's depth at color pixels (mm): the windowed median of :func:`depth_at`, the
depth aligned to the color grid of a frame of the ``frames`` asset (whole, on a coarser grid, or
on demand where it is read), and the grid the success test compares depth on. Numpy in, numpy out.
"""

from __future__ import annotations

import numpy as np

from .camera import Intrinsics
from .pointcloud import align_depth_to_color, depth_points_in_color, depth_roi_for_color_box, zbuffer_depth


class AlignedDepthOnDemand:
    """One frame's depth on the color grid (:func:`align_depth_to_color`), aligned only where it
    is read: :func:`depth_at` on it projects the depth pixels that can reach the box of the pixels
    read and their windows (:func:`depth_roi_for_color_box`), and grows the box when a later read
    falls outside it. Inside the box the values are those of the whole frame's alignment; a
    landmark stage reads a few dozen pixels of a 1920x1080 frame."""

    def __init__(self, depth_raw: np.ndarray, depth_scale_m: float, depth: Intrinsics, color: Intrinsics,
                 T_color_depth: np.ndarray):
        self._args = (np.asarray(depth_raw), depth_scale_m, depth, color, np.asarray(T_color_depth, float))
        self.shape = (color.height, color.width)
        self._box: tuple[int, int, int, int] | None = None
        self._image = np.zeros(self.shape, np.float32)

    def depth_at(self, uv_px: np.ndarray, window: int = 5) -> np.ndarray:
        H, W = self.shape
        u, v, inside = _pixels(uv_px, self.shape)
        if inside.any():
            r = window // 2
            need = (max(u[inside].min() - r, 0), max(v[inside].min() - r, 0),
                    min(u[inside].max() + r, W - 1), min(v[inside].max() + r, H - 1))
            if self._box is not None:     # the union: the aligned box itself when it holds the reads
                need = (*np.minimum(need[:2], self._box[:2]), *np.maximum(need[2:], self._box[2:]))
            if need != self._box:
                # grown by a tenth of the image each way: the next reads (the other landmarks of
                # the same knee) mostly fall inside, and each growth projects the box again
                mu, mv = W // 10, H // 10
                self._align((max(need[0] - mu, 0), max(need[1] - mv, 0), min(need[2] + mu, W - 1),
                             min(need[3] + mv, H - 1)))
        return depth_at(self._image, uv_px, window)

    def _align(self, box: tuple[int, int, int, int]) -> None:
        raw, scale, depth, color, T = self._args
        dc = depth_points_in_color(raw, scale, depth, color, T, roi_depth=depth_roi_for_color_box(box, depth, color, T))
        x0, y0, x1, y1 = box
        image = np.zeros(self.shape, np.float32)
        image[y0:y1 + 1, x0:x1 + 1] = zbuffer_depth(dc, color)[y0:y1 + 1, x0:x1 + 1]
        self._image, self._box = image, box


def evidence_grid(color: Intrinsics, depth: Intrinsics) -> Intrinsics:
    """The color camera on a grid no finer across than the depth sensor's: where a frame's depth
    is compared with a posed model (the success test, the depth refinement). Each depth pixel is
    one measurement; a finer grid only repeats them (a 1920x1080 color frame has 5x the pixels of
    its 848x480 depth) and multiplies the rays cast and the windows read. A color grid already as
    coarse (the demo's 640x360) is kept as it is."""
    return color if color.width <= depth.width else color.scaled(depth.width / color.width)


def aligned_depth(frames_dir, depth_path: str, recording, grid: Intrinsics | None = None, *,
                  on_demand: bool = False):
    """(H,W) float32 depth in mm on the color grid of one frame of the frames asset (``depth_path``
    relative to ``frames_dir``; ``recording``: the recording asset table), or None without one;
    ``grid``: another grid of the color camera (:func:`evidence_grid`) instead of its own;
    ``on_demand``: an :class:`AlignedDepthOnDemand` instead (for readers of a few pixels)."""
    from pathlib import Path

    import cv2

    from .recording import recording_geometry

    if not depth_path:
        return None
    raw = cv2.imread(str(Path(frames_dir) / depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        return None
    depth, color, T_color_depth, scale = recording_geometry(recording)
    if on_demand:
        return AlignedDepthOnDemand(raw, scale, depth, grid or color, T_color_depth)
    return align_depth_to_color(raw, scale, depth, grid or color, T_color_depth)


class WindowMedianDepth:
    """One frame's depth image (mm) with :func:`depth_at`'s window medians kept as they are
    computed: the candidate poses of one registration read mostly the same pixels (the bone's),
    so each pixel's median is taken once a frame, not once a pose. Pass it where a function
    takes ``depth_mm`` and reads it through :func:`depth_at`; the image must not change."""

    def __init__(self, depth_mm: np.ndarray, window: int = 5):
        self.depth_mm = np.asarray(depth_mm)
        self.shape = self.depth_mm.shape
        self.window = window
        self._median = np.full(self.shape, np.nan)
        self._done = np.zeros(self.shape, bool)

    def depth_at(self, uv_px: np.ndarray, window: int = 5) -> np.ndarray:
        """:func:`depth_at` of the image at (n,2) pixels (u, v)."""
        if window != self.window:
            return depth_at(self.depth_mm, uv_px, window)
        W = self.shape[1]
        u, v, inside = _pixels(uv_px, self.shape)
        out = np.full(len(u), np.nan)
        u, v = u[inside], v[inside]
        todo = ~self._done[v, u]
        if todo.any():
            flat = np.unique(v[todo] * W + u[todo])
            tv, tu = np.divmod(flat, W)
            self._median[tv, tu] = _window_median(self.depth_mm, tu, tv, self.window)
            self._done[tv, tu] = True
        out[inside] = self._median[v, u]
        return out


def depth_at(depth_mm, uv_px: np.ndarray, window: int = 5) -> np.ndarray:
    """(n,) median of the valid (> 0) depths in a ``window`` x ``window`` neighbourhood of each
    pixel (mm); NaN where none is valid or the pixel is outside the image. ``depth_mm``: (H,W),
    or an object that reads itself (:class:`WindowMedianDepth`: medians kept;
    :class:`AlignedDepthOnDemand`: aligned only where read)."""
    if not isinstance(depth_mm, np.ndarray):
        return depth_mm.depth_at(uv_px, window)     # WindowMedianDepth, AlignedDepthOnDemand
    u, v, inside = _pixels(uv_px, depth_mm.shape)
    out = np.full(len(u), np.nan)
    out[inside] = _window_median(depth_mm, u[inside], v[inside], window)
    return out


def _pixels(uv_px: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, inside): the (n,2) pixel coordinates rounded to int columns and rows, and which lie
    in an image of ``shape`` (H, W)."""
    u = np.round(uv_px[:, 0]).astype(int)
    v = np.round(uv_px[:, 1]).astype(int)
    return u, v, (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])


def _window_median(depth_mm: np.ndarray, u: np.ndarray, v: np.ndarray, window: int) -> np.ndarray:
    """(n,) :func:`depth_at` at pixels (u, v) inside the image."""
    H, W = depth_mm.shape
    r = window // 2
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    uu = np.clip(u[:, None] + du.ravel()[None], 0, W - 1)
    vv = np.clip(v[:, None] + dv.ravel()[None], 0, H - 1)
    vals = depth_mm[vv, uu].astype(float)
    vals[vals <= 0] = np.nan
    out = np.full(len(u), np.nan)
    k = np.isfinite(vals).sum(axis=1)
    ok = k > 0
    # the median of each row's valid values: sorted, NaNs last, the middle one or two of the k valid
    # (the same as np.nanmedian, about 10x faster on (n, 25) rows)
    srt, k = np.sort(vals[ok], axis=1), k[ok]
    rows = np.arange(len(k))
    out[ok] = 0.5 * (srt[rows, (k - 1) // 2] + srt[rows, k // 2])
    return out
