"""ArUco marker detection and pose (cv2.aruco, sub-pixel corners, solvePnP IPPE square).

Marker frame (OpenCV's convention): origin at the centre of the black square, x right and y up on
the print, z out of its face. ``T_cam_marker`` maps marker-frame points (mm) into the color camera
frame. Corners come in ArUco order: top-left, top-right, bottom-right, bottom-left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics
from .errors import InputError


@dataclass(frozen=True)
class MarkerDetection:
    marker_id: int
    corners_px: np.ndarray      # (4,2) measured (distorted) pixel corners, ArUco order
    T_cam_marker: np.ndarray    # (4,4) mm
    reprojection_px: float      # RMS corner reprojection error, px
    ambiguity: float = 0.0      # RMS error of the best / the other IPPE solution: near 1 = a flip may be wrong


def aruco_dictionary(name: str):
    """The cv2.aruco predefined dictionary called ``name`` (e.g. "DICT_4X4_50")."""
    import cv2

    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise InputError(f"unknown ArUco dictionary {name!r} (expected a cv2.aruco name such as DICT_4X4_50)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


CORNER_REFINEMENT = {"none": 0, "subpix": 1, "contour": 2, "apriltag": 3}


class MarkerDetector:
    """cv2.aruco detection with sub-pixel corners; ``detect(gray)`` -> [((4,2) corners, id)].

    "auto" (the default) finds markers with cornerSubPix refinement (fast, finds small markers),
    then refines each one with AprilTag's edge-fitted quad on a crop around it (on the simulator's
    25 px markers, a third of cornerSubPix's pose error and without its inward bias; on a crop it
    costs a few ms instead of ~90 ms a 640x360 frame). A marker AprilTag cannot refit keeps its
    cornerSubPix corners.
    """

    def __init__(self, dictionary: str, corner_refinement: str = "auto"):
        if corner_refinement != "auto" and corner_refinement not in CORNER_REFINEMENT:
            raise InputError(f"unknown corner refinement {corner_refinement!r} "
                             f"(auto | {' | '.join(CORNER_REFINEMENT)})")
        self.auto = corner_refinement == "auto"
        self._find = self._detector(dictionary, "subpix" if self.auto else corner_refinement)
        self._refine = self._detector(dictionary, "apriltag") if self.auto else None

    @staticmethod
    def _detector(dictionary: str, method: str):
        import cv2

        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = CORNER_REFINEMENT[method]
        params.cornerRefinementWinSize = 3
        params.cornerRefinementMaxIterations = 50
        params.cornerRefinementMinAccuracy = 0.01
        return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)

    def detect(self, gray: np.ndarray) -> list[tuple[np.ndarray, int]]:
        corners, ids, _ = self._find.detectMarkers(gray)
        if ids is None:
            return []
        out = []
        for c, marker_id in zip(corners, ids.ravel()):
            c = c.reshape(4, 2).astype(np.float64)
            if self.auto:
                c = self._refit(gray, c, int(marker_id))
            out.append((c, int(marker_id)))
        return out

    def _refit(self, gray: np.ndarray, corners: np.ndarray, marker_id: int) -> np.ndarray:
        h, w = gray.shape
        side = np.ptp(corners, axis=0).max()
        lo = np.maximum(np.floor(corners.min(axis=0) - side).astype(int), 0)
        hi = np.minimum(np.ceil(corners.max(axis=0) + side).astype(int), [w, h])
        crop = np.ascontiguousarray(gray[lo[1]:hi[1], lo[0]:hi[0]])
        found, ids, _ = self._refine.detectMarkers(crop)
        if ids is None:
            return corners
        for c, i in zip(found, ids.ravel()):
            c = c.reshape(4, 2).astype(np.float64) + lo
            # the same marker, not a neighbour: corners within a quarter of its side
            if int(i) == marker_id and np.abs(c - corners).max() < 0.25 * side:
                return c
        return corners


def make_detector(dictionary: str, corner_refinement: str = "auto") -> MarkerDetector:
    """A :class:`MarkerDetector` for a cv2.aruco dictionary name."""
    return MarkerDetector(dictionary, corner_refinement)


def marker_object_points(size_mm: float) -> np.ndarray:
    """(4,3) corners of a square marker of edge ``size_mm`` in the marker frame, ArUco order."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)


def detect_marker_ids(rgb: np.ndarray, detector) -> list[int]:
    """Ids of every marker the detector finds in an (H,W,3) uint8 RGB image."""
    import cv2

    return sorted(i for _, i in detector.detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)))


def marker_ids_in_frames(paths, dictionary: str) -> list[list[int]]:
    """For each image file of ``paths``: the ids of every marker of ``dictionary`` found in it
    (:func:`detect_marker_ids`), frames side by side on :func:`.frame_pool.frame_workers` threads."""
    from .frame_pool import map_frames, per_thread
    from .images import read_rgb

    detector = per_thread(lambda: make_detector(dictionary))
    return map_frames(lambda path: detect_marker_ids(read_rgb(path), detector()), paths)


def detect_markers(rgb: np.ndarray, intr: Intrinsics, size_mm: float, detector) -> list[MarkerDetection]:
    """Detect markers in an (H,W,3) uint8 RGB color frame and estimate each pose.

    Corners are undistorted with the stream's own model, then solvePnP (IPPE square) gives the
    pose on the distortion-free pinhole; the reprojection error is the RMS over the 4 corners.
    """
    import cv2

    if size_mm <= 0:
        raise InputError(f"marker size must be positive, got {size_mm} mm")
    obj = marker_object_points(size_mm)
    K = intr.K
    out = []
    for measured, marker_id in detector.detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)):
        ideal = intr.undistort_pixels(measured)
        # IPPE gives both poses of the planar ambiguity, best first, with their RMS errors
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, ideal, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if n == 0 or tvecs[0][2, 0] <= 0:
            continue
        errs = np.asarray(errs, float).ravel()
        T = np.eye(4)
        T[:3, :3], _ = cv2.Rodrigues(rvecs[0])
        T[:3, 3] = tvecs[0].ravel()
        ambiguity = float(errs[0] / errs[1]) if n > 1 and errs[1] > 0 else 0.0
        out.append(MarkerDetection(int(marker_id), measured, T, float(errs[0]), ambiguity))
    return out


def plate_polygon_px(det: MarkerDetection, intr: Intrinsics, plate_mm: float) -> np.ndarray:
    """(4,2) pixel corners of the square plate of edge ``plate_mm`` that carries the marker
    (the print's white border included), projected with the estimated pose."""
    from .camera import transform_points

    pts = transform_points(det.T_cam_marker, marker_object_points(plate_mm))
    return intr.project(pts)


POSE_COLUMNS = ["frame_index", "color_frame_number", "marker_id", "bone", "size_mm", "corners_px",
                "T_cam_marker", "reprojection_px", "ambiguity", "accepted"]


def marker_pose_table(frames_dir, frames_index, intr: Intrinsics, *, dictionary: str, size_mm: float,
                      bone_of_id: dict[int, str], max_reprojection_px: float, corner_refinement: str = "auto",
                      progress=None):
    """Detect and pose every marker in the ``frames`` asset's color images.

    ``frames_index``: the frames table (frame_index, color_frame_number, color_path relative to
    ``frames_dir``). Returns one row per frame and marker (columns ``POSE_COLUMNS``): corners as 8
    floats (px), ``T_cam_marker`` as 16 floats row-major (mm), ``bone`` "femur" | "tibia" |
    "unknown" (an id the manifest does not assign), ``accepted`` when the RMS reprojection error is
    at most ``max_reprojection_px``; ``ambiguity`` as in :class:`MarkerDetection`. Frames run side
    by side on :func:`.frame_pool.frame_workers` threads.
    """
    from pathlib import Path

    import pandas as pd

    from .frame_pool import map_frames, per_thread
    from .images import read_rgb

    detector = per_thread(lambda: make_detector(dictionary, corner_refinement))

    def one_frame(r) -> list[dict]:
        rgb = read_rgb(Path(frames_dir) / r.color_path)
        return [{"frame_index": int(r.frame_index), "color_frame_number": int(r.color_frame_number),
                 "marker_id": det.marker_id, "bone": bone_of_id.get(det.marker_id, "unknown"),
                 "size_mm": float(size_mm), "corners_px": det.corners_px.ravel().tolist(),
                 "T_cam_marker": det.T_cam_marker.ravel().tolist(),
                 "reprojection_px": det.reprojection_px, "ambiguity": det.ambiguity,
                 "accepted": bool(det.reprojection_px <= max_reprojection_px)}
                for det in detect_markers(rgb, intr, size_mm, detector())]

    rows = [row for frame in map_frames(one_frame, frames_index.itertuples(index=False), progress=progress)
            for row in frame]
    return pd.DataFrame(rows, columns=POSE_COLUMNS)


def detections_from_table(rows) -> list[MarkerDetection]:
    """MarkerDetections back from rows of :func:`marker_pose_table`."""
    return [MarkerDetection(int(r.marker_id), np.asarray(r.corners_px, float).reshape(4, 2),
                            np.asarray(r.T_cam_marker, float).reshape(4, 4), float(r.reprojection_px),
                            float(r.ambiguity))
            for r in rows.itertuples(index=False)]
