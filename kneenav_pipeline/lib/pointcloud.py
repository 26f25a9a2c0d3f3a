"""Depth to color alignment and bone point clouds (thesis equations 3.5-3.7).

A depth pixel (u, v) with raw value d becomes the depth-camera point P_d = d * scale * K_d^-1 (u, v, 1)
(undistorted with the depth stream's model), moves into the color camera by P_c = R P_d + t
(``T_color_depth``, mm), and lands on the color pixel K_rgb * proj(P_c) (with the color stream's
distortion). Each depth pixel covers a footprint of color pixels (where its corners u -+ 0.5,
v -+ 0.5 at its depth land on the color grid, as librealsense's ``align`` spreads it): the color
image has up to 5.1x (full preset) as many pixels as the depth image, so a single pixel per depth
point would leave a hidden background point visible unless a nearer one landed on exactly its
pixel. A point is ``visible`` when no nearer footprint covers its own color pixel (within
``z_tol_mm``); the aligned depth image draws each visible point on its own pixel
(:func:`zbuffer_depth` says why). Points the color
camera cannot see because a nearer surface hides them, though no nearer point lands on their very
pixel (the band beside a foreground edge where the two cameras' parallax differs: the depth camera
sees background that the color camera sees as the foreground), are found by a row scan like
librealsense's occlusion removal and are not ``visible``. All in mm, arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics, transform_points


@dataclass
class DepthInColor:
    points_mm: np.ndarray      # (N,3) valid depth points in the color camera frame, mm
    uv: np.ndarray             # (N,2) their color pixel coordinates (float)
    pixel: np.ndarray          # (N,) linear color pixel index (row * width + col), -1 outside
    visible: np.ndarray        # (N,) bool: no nearer footprint on its color pixel (within z_tol_mm)


def _footprint_zbuffer(footprint: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height*width,) float64: the nearest z (mm) whose footprint covers each color pixel (inf
    where none). ``footprint``: (N,4) inclusive pixel boxes x0, y0, x1, y1, already in the image."""
    zbuf = np.full(width * height, np.inf)
    if not len(z):
        return zbuf
    span_x = footprint[:, 2] - footprint[:, 0]
    span_y = footprint[:, 3] - footprint[:, 1]
    corner = footprint[:, 1] * width + footprint[:, 0]
    # one pass per footprint size (a few: 1-4 px each way), every pixel of the box at once
    size = span_y * (int(span_x.max()) + 1) + span_x
    order = np.argsort(size, kind="stable")
    bounds = np.flatnonzero(np.diff(size[order])) + 1
    for group in np.split(order, bounds):
        sx, sy = int(span_x[group[0]]), int(span_y[group[0]])
        offsets = (np.arange(sy + 1)[:, None] * width + np.arange(sx + 1)[None, :]).ravel()
        np.minimum.at(zbuf, (corner[group, None] + offsets[None, :]).ravel(), np.repeat(z[group], len(offsets)))
    return zbuf


def _color_footprints(uv: np.ndarray, z_color_mm: np.ndarray, z_depth_mm: np.ndarray, depth: Intrinsics,
                      color: Intrinsics) -> np.ndarray:
    """(N,4) int x0, y0, x1, y1: the color pixels a depth pixel covers, from its color pixel
    coordinates ``uv`` (N,2) and its footprint there: a depth pixel at depth z_d seen at z_c from the
    color camera spans (fx_c / fx_d) (z_d / z_c) color pixels across (and likewise in y), ends
    rounded as librealsense rounds its projected corners (x + 0.5 truncated); unclipped, -1 where
    ``uv`` is undefined. The pinhole scale (no distortion, parallel cameras) is a first-order
    model of the corners' projection: a D435's color lens distorts by under 1 % of that scale."""
    scale = z_depth_mm / np.where(z_color_mm > 1e-6, z_color_mm, np.nan)
    half_x = 0.5 * (color.fx / depth.fx) * scale
    half_y = 0.5 * (color.fy / depth.fy) * scale
    out = np.stack([np.floor(uv[:, 0] - half_x + 0.5), np.floor(uv[:, 1] - half_y + 0.5),
                    np.floor(uv[:, 0] + half_x + 0.5), np.floor(uv[:, 1] + half_y + 0.5)], axis=1)
    return np.where(np.isfinite(out), out, -1).astype(np.int64)


def nonzero_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) inclusive pixel box of a mask's nonzero pixels; None when it has none."""
    m = np.asarray(mask)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if not len(rows):
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def depth_roi_for_color_box(box: tuple[int, int, int, int], depth: Intrinsics, color: Intrinsics,
                            T_color_depth: np.ndarray, *, z_min_mm: float = 100.0,
                            margin: float = 0.03) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) inclusive box of the depth pixels that can land in the color ``box`` (or
    cover it with their footprint, or hide a point that lands there) at any depth beyond
    ``z_min_mm`` (the D435's minimum range is 105 mm). A depth pixel at depth z lands at
    u_c = ppx_c + fx_c (x_d z + t_x) / (z + t_z) with x_d = (u_d - ppx_d) / fx_d: the baseline's
    parallax fx_c t_x / z grows toward the near limit, so the box is widened by it on the side it
    shifts to, plus ``margin`` of the image for the cameras' small relative rotation (under 1 deg)
    and the lenses' distortion (under 1 %), plus 4 px of footprint."""
    t = np.asarray(T_color_depth, float)[:3, 3]
    shift_u = color.fx * t[0] / z_min_mm                      # color px at the near limit
    shift_v = color.fy * t[1] / z_min_mm
    x0, y0, x1, y1 = box
    pad_u, pad_v = margin * color.width + 4, margin * color.height + 4
    u_lo, u_hi = x0 - pad_u - max(shift_u, 0.0), x1 + pad_u - min(shift_u, 0.0)
    v_lo, v_hi = y0 - pad_v - max(shift_v, 0.0), y1 + pad_v - min(shift_v, 0.0)
    to_du = lambda u: (u - color.ppx) / color.fx * depth.fx + depth.ppx      # noqa: E731
    to_dv = lambda v: (v - color.ppy) / color.fy * depth.fy + depth.ppy      # noqa: E731
    # the far limit (no parallax) bounds the other side: both ends are in the widened box
    return (max(0, int(np.floor(to_du(u_lo)))), max(0, int(np.floor(to_dv(v_lo)))),
            min(depth.width - 1, int(np.ceil(to_du(u_hi)))), min(depth.height - 1, int(np.ceil(to_dv(v_hi)))))


def depth_points_in_color(depth_raw: np.ndarray, depth_scale_m: float, depth: Intrinsics, color: Intrinsics,
                          T_color_depth: np.ndarray, *, z_tol_mm: float = 3.0, footprints: bool = True,
                          roi_depth: tuple[int, int, int, int] | None = None) -> DepthInColor:
    """Every valid depth pixel as a color-frame point with its color pixel and its z-buffer
    visibility (culled by each point's footprint on the color grid).

    ``depth_raw``: (Hd,Wd) uint16 raw units (``depth_scale_m`` metres each, 0 = no depth).
    A point is ``visible`` when it is within ``z_tol_mm`` of the nearest footprint covering its
    color pixel (points hidden from the color camera behind nearer surfaces are not).
    ``footprints=False``: each point covers its one color pixel only (the first round's z-buffer,
    which lets background leak at occluding edges; kept to measure that in ``bench measures``).
    ``roi_depth``: (x0, y0, x1, y1) inclusive; only the depth pixels inside it are projected
    (:func:`depth_roi_for_color_box`: those that can matter to a color box).
    """
    d = np.asarray(depth_raw)
    if d.shape != (depth.height, depth.width):
        raise ValueError(f"depth image {d.shape} does not match the depth intrinsics "
                         f"{depth.height}x{depth.width}")
    if roi_depth is not None:
        x0, y0, x1, y1 = roi_depth
        d = np.zeros_like(d)
        d[y0:y1 + 1, x0:x1 + 1] = np.asarray(depth_raw)[y0:y1 + 1, x0:x1 + 1]
    v, u = np.nonzero(d)
    z = d[v, u].astype(np.float64) * depth_scale_m * 1000.0
    ideal = depth.undistort_pixels(np.stack([u, v], axis=1).astype(np.float64))
    x = (ideal[:, 0] - depth.ppx) / depth.fx
    y = (ideal[:, 1] - depth.ppy) / depth.fy
    pts = transform_points(T_color_depth, np.stack([x * z, y * z, z], axis=1))
    front = pts[:, 2] > 1e-6
    uv = np.full((len(pts), 2), np.nan)
    uv[front] = color.project(pts[front])
    col, row = np.round(uv[:, 0]), np.round(uv[:, 1])
    inside = front & (col >= 0) & (col < color.width) & (row >= 0) & (row < color.height)
    pixel = np.full(len(pts), -1, np.int64)
    pixel[inside] = row[inside].astype(np.int64) * color.width + col[inside].astype(np.int64)
    fp = (_color_footprints(uv, pts[:, 2], z, depth, color) if footprints
          else np.nan_to_num(np.stack([col, row, col, row], axis=1), nan=-1).astype(np.int64))
    # the pixel itself is always covered (rounding of a footprint narrower than a pixel)
    fp[inside, 0] = np.minimum(fp[inside, 0], col[inside])
    fp[inside, 1] = np.minimum(fp[inside, 1], row[inside])
    fp[inside, 2] = np.maximum(fp[inside, 2], col[inside])
    fp[inside, 3] = np.maximum(fp[inside, 3], row[inside])
    fp[:, 0::2] = np.clip(fp[:, 0::2], 0, color.width - 1)
    fp[:, 1::2] = np.clip(fp[:, 1::2], 0, color.height - 1)
    zbuf = _footprint_zbuffer(fp[inside], pts[inside, 2], color.width, color.height)
    visible = np.zeros(len(pts), bool)
    visible[inside] = pts[inside, 2] <= zbuf[pixel[inside]] + z_tol_mm
    color_x_mm = float(np.linalg.solve(T_color_depth, np.array([0.0, 0.0, 0.0, 1.0]))[0])
    visible &= ~occluded_in_color(u, v, uv[:, 0], d.shape, color_x_mm)
    return DepthInColor(pts, uv, pixel, visible)


def occluded_in_color(u: np.ndarray, v: np.ndarray, u_color: np.ndarray, shape: tuple[int, int],
                      color_x_mm: float, margin_px: float = 0.5) -> np.ndarray:
    """(N,) bool: depth pixels (u, v) whose color column ``u_color`` runs back over a nearer
    surface's. Along a depth row the color column of a visible surface grows with u; with the
    color camera at ``color_x_mm`` > 0 (to the right of the depth origin) nearer points shift
    further left, so a point whose color column lies right of a point to its right (by more than
    ``margin_px``) is hidden behind it. Mirrored for a color camera on the left."""
    grid = np.full(shape, np.nan)
    grid[v, u] = u_color
    if color_x_mm < 0:
        grid = -grid[:, ::-1]                      # mirror: the same scan covers the other side
    rev = grid[:, ::-1]                            # right to left
    run_min = np.fmin.accumulate(rev, axis=1)
    before = np.full_like(run_min, np.nan)
    before[:, 1:] = run_min[:, :-1]                # the minimum over the points strictly to the right
    hidden = (rev > before + margin_px)[:, ::-1]
    if color_x_mm < 0:
        hidden = hidden[:, ::-1]
    return hidden[v, u]


def align_depth_to_color(depth_raw: np.ndarray, depth_scale_m: float, depth: Intrinsics, color: Intrinsics,
                         T_color_depth: np.ndarray) -> np.ndarray:
    """(Hc,Wc) float32 z-depth in mm on the color image grid (0 where no visible depth point
    lands; :func:`zbuffer_depth`)."""
    return zbuffer_depth(depth_points_in_color(depth_raw, depth_scale_m, depth, color, T_color_depth), color)


def zbuffer_depth(dc: DepthInColor, color: Intrinsics) -> np.ndarray:
    """(Hc,Wc) float32 z-depth in mm of already projected depth points: each visible point (culled
    by the footprints) on its own color pixel, the nearest where two land on one, 0 where none does.
    The footprints decide what is hidden, not what is drawn: a pixel that took the nearest of the
    ~2 (demo) to 5 (full) noisy samples of its footprint would sit nearer than the surface by about
    half the noise, and hide see-through evidence of a wrong pose (``bench confidence-scene`` on one
    demo root: with this image filled over footprints 64 poses accepted, 41 of them wrong; with the
    one-pixel z-buffer 54 and 32); ``depth_reads.depth_at``'s 5x5 median fills the holes."""
    zbuf = np.full(color.width * color.height, np.inf)
    ok = (dc.pixel >= 0) & dc.visible
    np.minimum.at(zbuf, dc.pixel[ok], dc.points_mm[ok, 2])
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(color.height, color.width).astype(np.float32)


def bone_clouds(dc: DepthInColor, mask: np.ndarray, *, labels: dict[str, int] | None = None,
                depth_range_mm: tuple[float, float] = (105.0, 1000.0)) -> dict[str, np.ndarray]:
    """{bone: (N,3) mm} the visible depth points whose color pixel the (Hc,Wc) ``mask`` labels as
    that bone, within ``depth_range_mm`` of the color camera (z)."""
    labels = labels or {"femur": 1, "tibia": 2}
    flat = np.asarray(mask).ravel()
    z = dc.points_mm[:, 2]
    ok = dc.visible & (dc.pixel >= 0) & (z >= depth_range_mm[0]) & (z <= depth_range_mm[1])
    lab = np.zeros(len(z), np.int64)
    lab[ok] = flat[dc.pixel[ok]]
    return {bone: dc.points_mm[ok & (lab == k)] for bone, k in labels.items()}


def clean_cloud(points_mm: np.ndarray, *, nb_neighbors: int = 20, std_ratio: float = 2.0,
                normal_radius_mm: float = 10.0, voxel_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Voxel downsampling at ``voxel_mm`` (0: none), statistical outlier removal, then normals
    (radius ``normal_radius_mm``, 30 neighbours at most) oriented toward the camera at the origin.
    Returns (points (M,3) mm, normals (M,3)). The voxels make the cloud's density physical, not the
    color camera's: at 400 mm a 1920x1080 color pixel spans 0.3 mm and a 640x360 one 0.9 mm, so
    without them a full-size frame's cloud has 9x the points for the same bone (and its 20
    neighbours and 30 normal neighbours span a third of the distance); 1 mm is below the D435's
    noise there (1.2-2.3 mm)."""
    import open3d as o3d

    pts = np.asarray(points_mm, np.float64)
    if len(pts) < max(nb_neighbors, 3):
        return pts.reshape(-1, 3), np.zeros((len(pts), 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if voxel_mm > 0:
        pc = pc.voxel_down_sample(voxel_mm)
        if len(pc.points) < max(nb_neighbors, 3):
            return np.asarray(pc.points), np.zeros((len(pc.points), 3))
    pc, _ = pc.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_mm, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pc.points), np.asarray(pc.normals)


def write_ply(path, points_mm: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Binary PLY (float32 x y z [nx ny nz], mm), written atomically."""
    from .atomic import atomic_path

    pts = np.asarray(points_mm, np.float32).reshape(-1, 3)
    cols = [pts]
    props = ["x", "y", "z"]
    if normals is not None:
        cols.append(np.asarray(normals, np.float32).reshape(-1, 3))
        props += ["nx", "ny", "nz"]
    data = np.ascontiguousarray(np.concatenate(cols, axis=1).astype("<f4"))
    header = ("ply\nformat binary_little_endian 1.0\ncomment units mm, color camera frame\n"
              f"element vertex {len(pts)}\n" + "".join(f"property float {p}\n" for p in props) + "end_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(data.tobytes())


def extract_bone_clouds(frames_dir, frames_index, masks_dir, masks_index, depth: Intrinsics, color: Intrinsics,
                        T_color_depth: np.ndarray, depth_scale_m: float, out_dir, *,
                        depth_range_mm: tuple[float, float] = (150.0, 1000.0), min_points: int = 200,
                        normal_radius_mm: float = 10.0, voxel_mm: float = 1.0, progress=None):
    """One cleaned cloud per frame and bone (color camera frame, mm) as PLY under
    ``out_dir/<bone>/NNNNNN.ply``; returns one row per frame and bone: frame_index, bone,
    mask_px, points (after cleaning), path ("" when none), reason (why no cloud was kept). Only
    the depth pixels that can land in the mask's bounding box are projected
    (:func:`depth_roi_for_color_box`); ``voxel_mm``: :func:`clean_cloud`'s."""
    from pathlib import Path

    import cv2
    import pandas as pd

    from .errors import InputError

    out_dir = Path(out_dir)
    depth_of = dict(zip(frames_index["frame_index"].astype(int), frames_index["depth_path"]))
    rows = []
    for r in masks_index.itertuples(index=False):
        k = int(r.frame_index)
        mask = cv2.imread(str(Path(masks_dir) / r.mask_path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"bone mask {Path(masks_dir) / r.mask_path} cannot be read")
        if mask.shape[:2] != (color.height, color.width):
            raise InputError(f"bone mask {Path(masks_dir) / r.mask_path} is {mask.shape[1]}x{mask.shape[0]} px; "
                             f"the color frames are {color.width}x{color.height}")
        dpath = depth_of.get(k, "")
        raw = cv2.imread(str(Path(frames_dir) / dpath), cv2.IMREAD_UNCHANGED) if dpath else None
        roi = nonzero_box(mask)
        dc = None if raw is None or roi is None else depth_points_in_color(
            raw, depth_scale_m, depth, color, T_color_depth,
            roi_depth=depth_roi_for_color_box(roi, depth, color, T_color_depth))
        clouds = bone_clouds(dc, mask, depth_range_mm=depth_range_mm) if dc is not None else {}
        for bone, label in (("femur", 1), ("tibia", 2)):
            row = {"frame_index": k, "bone": bone, "mask_px": int((mask == label).sum()), "points": 0, "path": "",
                   "reason": ""}
            if raw is None:
                row["reason"] = "no depth frame matched"
            elif row["mask_px"] == 0:
                row["reason"] = "bone not in the mask"
            else:
                pts, normals = clean_cloud(clouds[bone], normal_radius_mm=normal_radius_mm, voxel_mm=voxel_mm)
                row["points"] = len(pts)
                if len(pts) < min_points:
                    row["reason"] = f"{len(pts)} points, fewer than {min_points}"
                else:
                    name = f"{bone}/{k:06d}.ply"
                    (out_dir / bone).mkdir(parents=True, exist_ok=True)
                    write_ply(out_dir / name, pts, normals)
                    row["path"] = name
            rows.append(row)
        if progress:
            progress(1)
    return pd.DataFrame(rows, columns=["frame_index", "bone", "mask_px", "points", "path", "reason"])
