"""The simulated TKA scene: bones in a flexed knee, soft-tissue envelope with the surgical opening,
everted patella, ArUco markers on pins, occluders that come and go, drapes, camera path.

Two more scenes characterize the sensor: ``wall`` (a matte plane filling the view, facing a
still camera at ``wall_distance_mm``) and ``dry-femur`` (the thesis's Sec. 3.5.1 floor setup: a
matte-painted femur with its marker on a stand before a backdrop, no tissue, no occluders, the
camera moving around it at the session's distances).

World frame = the femur's anatomical frame (RAS at the femoral knee centre, mm). Objects are
meshes in their own frame with a pose ``T_world_obj(t)``; bones are attached to their anatomical
frame, pins, markers and tissue to their bone, occluders move on their own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..lib.camera import look_at, make_T, rotation_about
from . import shapes, tissue
from .bones import BoneModel
from .camera_path import DEFAULT_STATIONS, STATIONS, blended, station_weights

LABELS = {"femur": 1, "tibia": 2}


@dataclass
class SceneObject:
    name: str
    material: str
    vertices: np.ndarray          # (N,3) mm, object frame
    faces: np.ndarray
    parent: str                   # "world", "femur" or "tibia" (anatomical frames)
    T_parent_obj: np.ndarray = field(default_factory=lambda: np.eye(4))
    label: int = 0                # ground-truth class when visible: 0 bg, 1 femur, 2 tibia
    marker_id: int | None = None
    marker_texture: np.ndarray | None = None   # (S,S) uint8, the whole plate incl. white border
    plate_mm: float = 0.0
    motion: Callable[[float], np.ndarray | None] | None = None   # T_world_obj(t), None = absent
    wound: Callable[[np.ndarray], np.ndarray] | None = None       # SDF of the opening (tissue)


def _frame_from_z(z: np.ndarray, up_hint=np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    z = z / np.linalg.norm(z)
    x = np.cross(up_hint, z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(np.array([1.0, 0, 0]), z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def aruco_plate_texture(dictionary: str, marker_id: int, px: int = 120, border: float = 0.25) -> np.ndarray:
    """The printed marker: the ArUco pattern with a white border of ``border`` x marker size each side."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    m = cv2.aruco.generateImageMarker(d, int(marker_id), px)
    pad = int(round(px * border))
    return cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


@dataclass
class SubjectLook:
    """Per-subject appearance: drape and glove colours, lighting, skin prep."""

    drape_rgb: tuple
    glove_rgb: tuple
    skin_rgb: tuple
    light_dir: np.ndarray
    light_gain: float


def random_look(rng: np.random.Generator) -> SubjectLook:
    drapes = [(0.20, 0.42, 0.55), (0.18, 0.45, 0.38), (0.30, 0.35, 0.60), (0.15, 0.30, 0.45)]
    gloves = [(0.86, 0.78, 0.58), (0.35, 0.55, 0.85), (0.90, 0.88, 0.80)]
    skins = [(0.72, 0.46, 0.30), (0.80, 0.60, 0.48), (0.60, 0.38, 0.26)]
    ld = np.array([rng.uniform(-0.4, 0.4), rng.uniform(0.3, 0.8), rng.uniform(0.2, 0.7)])
    return SubjectLook(drapes[rng.integers(len(drapes))], gloves[rng.integers(len(gloves))],
                       skins[rng.integers(len(skins))], ld / np.linalg.norm(ld), float(rng.uniform(0.85, 1.15)))


class KneeScene:
    """Everything in the field of view of one session, as functions of time ``t`` (s)."""

    def __init__(self, femur: BoneModel, tibia: BoneModel, *, rng: np.random.Generator, seconds: float,
                 flexion_deg: tuple[float, float], camera_distance_mm: tuple[float, float],
                 marker_ids: dict[str, int], dictionary: str, marker_size_mm: float,
                 occluders: bool = True, markers: bool = True, kind: str = "knee",
                 wall_distance_mm: float = 1740.0, stations=DEFAULT_STATIONS):
        self.femur, self.tibia = femur, tibia
        self.side = femur.side
        self.seconds = float(seconds)
        self.rng = rng
        self.look = random_look(rng)
        self.flexion = tuple(flexion_deg)
        self.cam_dist = tuple(camera_distance_mm)
        self.lateral = -1.0 if self.side == "left" else 1.0   # +x is medial on a left knee
        self._phase = rng.uniform(0, 2 * np.pi, size=8)
        self._flex_period = rng.uniform(6.0, 14.0)
        self.kind, self.wall_distance_mm = kind, float(wall_distance_mm)
        # the tibia's exposure, per subject, from a child stream (the other draws stay as they were)
        self.exposure = tissue.draw_exposure(rng.spawn(1)[0])
        # the camera's stations (:mod:`.camera_path`), where this subject's cycle starts: a child stream too
        unknown = sorted(set(stations) - set(STATIONS))
        if unknown or not stations:
            raise ValueError(f"camera stations must be among {sorted(STATIONS)}, got {list(stations)!r}")
        self.stations = tuple(stations)
        self._station_offset = float(rng.spawn(1)[0].uniform(0, len(self.stations)))
        self.objects: list[SceneObject] = []
        if kind == "wall":
            self._build_wall()
            return
        self._build_bones(("femur",) if kind == "dry-femur" else ("femur", "tibia"),
                          material="matte_bone" if kind == "dry-femur" else "bone")
        if kind == "dry-femur":
            if markers:
                self._build_markers({"femur": marker_ids["femur"]}, dictionary, marker_size_mm)
            self._build_backdrop()
            return
        self._build_tissue()
        if markers:
            self._build_markers(marker_ids, dictionary, marker_size_mm)
        self._build_drape()
        if occluders:
            self._build_occluders()

    # ------------------------------------------------------------ kinematics
    def station(self, t: float) -> dict:
        """The camera path's station parameters at ``t`` (:func:`.camera_path.blended`)."""
        return blended(station_weights(t, self.seconds, self.stations, self._station_offset), self.lateral,
                       self.flexion)

    def flexion_deg(self, t: float) -> float:
        st = self.station(t)
        lo, hi = st["flex_lo"], st["flex_hi"]
        return lo + (hi - lo) * 0.5 * (1 - np.cos(2 * np.pi * t / self._flex_period + self._phase[0]))

    def subluxation_mm(self, t: float) -> float:
        """The tibia's anterior translation (mm): a retractor behind the plateau pulls it forward to
        expose it, and the assistant's pull comes and goes; pulled further for the distal view."""
        e = self.exposure
        pull = e["subluxation_mm"] * 0.5 * (1 - np.cos(2 * np.pi * t / e["subluxation_period_s"] + e["subluxation_phase"]))
        return pull + self.station(t)["subluxation"]

    def T_world_tibia_anat(self, t: float) -> np.ndarray:
        return self.T_world_tibia_anat_at(self.flexion_deg(t), self.subluxation_mm(t), self.station(t)["distraction"])

    def T_world_tibia_anat_at(self, flexion_deg: float, subluxation_mm: float = 0.0,
                              distraction_mm: float = 0.0) -> np.ndarray:
        """The tibia rotates about the flexion axis (x, through the posterior condyle centres),
        slides ``subluxation_mm`` anteriorly (+y of its own frame) and ``distraction_mm`` distally
        along its own axis (-z: the joint gap opened by a spreader)."""
        pivot = np.array([0.0, -8.0, -4.0])
        R = rotation_about([1.0, 0, 0], -flexion_deg)
        T_ext = make_T(t=[0.0, -2.0, -26.0])       # tibia frame at extension: plateau under condyles
        return make_T(t=pivot) @ make_T(R) @ make_T(t=-pivot) @ T_ext @ make_T(t=[0.0, subluxation_mm, -distraction_mm])

    def T_world_parent(self, parent: str, t: float) -> np.ndarray:
        if parent == "femur":
            return np.eye(4)
        if parent == "tibia":
            return self.T_world_tibia_anat(t)
        return np.eye(4)

    def T_world_obj(self, obj: SceneObject, t: float) -> np.ndarray | None:
        if obj.motion is not None:
            return obj.motion(t)
        return self.T_world_parent(obj.parent, t) @ obj.T_parent_obj

    def T_world_bone_model(self, bone: str, t: float) -> np.ndarray:
        """Maps the pre-op model coordinates of ``bone`` into the world."""
        model = self.femur if bone == "femur" else self.tibia
        return self.T_world_parent(bone, t) @ model.T_anat_model

    def nominal_view_dir(self) -> np.ndarray:
        """Unit vector from the knee toward the camera's mean position."""
        el = np.radians(38.0)
        return np.array([0.0, np.cos(el), -np.sin(el)])

    def target(self) -> np.ndarray:
        return np.array([0.0, 10.0, -22.0])

    def T_world_cam(self, t: float) -> np.ndarray:
        """A hand-held camera at the path's stations (:mod:`.camera_path`): slow drift of distance,
        azimuth and elevation around the station's, plus a little shake (the wall's camera stands
        still; around the dry femur it sweeps wider)."""
        p = self._phase
        if self.kind == "wall":
            return look_at(self._wall_centre + self._wall_normal * self.wall_distance_mm, self._wall_centre,
                           np.array([0.0, 0.0, 1.0]))
        if self.kind == "dry-femur":
            lo, hi = self.cam_dist
            d = lo + (hi - lo) * (0.5 + 0.5 * np.sin(0.5 * t + p[1]))
            az = np.radians(55.0 * np.sin(0.35 * t + p[3]))
            el = np.radians(30.0 + 20.0 * np.sin(0.29 * t + p[4]))
            direction = np.array([np.sin(az), np.cos(az) * np.cos(el), -np.cos(az) * np.sin(el)])
            shake = 1.0 * np.array([np.sin(7.1 * t + p[5]), np.sin(6.3 * t + p[6]), np.sin(5.7 * t + p[7])])
            return look_at(self.target() + d * direction + shake, self.target(), np.array([0.0, 0.0, 1.0]))
        lo, hi = self.cam_dist
        st = self.station(t)
        d = lo + (hi - lo) * (0.5 + 0.35 * np.sin(0.45 * t + p[1]) + 0.15 * np.sin(1.3 * t + p[2]))
        az = np.radians(st["az"] + st["az_swing"] * np.sin(0.3 * t + p[3]))
        el = np.radians(st["el"] + st["el_swing"] * np.sin(0.37 * t + p[4]))
        direction = np.array([np.sin(az), np.cos(az) * np.cos(el), -np.cos(az) * np.sin(el)])
        shake = 1.5 * np.array([np.sin(7.1 * t + p[5]), np.sin(6.3 * t + p[6]), np.sin(5.7 * t + p[7])])
        target = st["target"] + np.array([6.0 * np.sin(0.5 * t + p[2]), 0.0, 8.0 * np.sin(0.4 * t + p[3])])
        up = np.array([0.25 * np.sin(0.2 * t + p[6]), 0.0, 1.0])
        return look_at(target + d * direction + shake, target, up)

    # ------------------------------------------------------------ objects
    def _add(self, **kw) -> SceneObject:
        obj = SceneObject(**kw)
        self.objects.append(obj)
        return obj

    def _build_bones(self, bones=("femur", "tibia"), material: str = "bone"):
        for bone in bones:
            model = self.femur if bone == "femur" else self.tibia
            self._add(name=bone, material=material, vertices=model.vertices, faces=model.faces, parent=bone,
                      T_parent_obj=model.T_anat_model, label=LABELS[bone])

    def _build_wall(self):
        """A matte plane 4 m wide facing the camera's mean direction."""
        self._wall_normal = self.nominal_view_dir()
        self._wall_centre = self.target()
        v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * 2000.0
        f = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], np.int64)
        self._add(name="wall", material="wall", vertices=v, faces=f, parent="world",
                  T_parent_obj=make_T(_frame_from_z(self._wall_normal), self._wall_centre))

    def _build_backdrop(self):
        """The lab behind the dry femur: a matte board 300 mm behind the stand, and the stand's post."""
        n = self.nominal_view_dir()
        v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * 1500.0
        f = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], np.int64)
        self._add(name="backdrop", material="wall", vertices=v, faces=f, parent="world",
                  T_parent_obj=make_T(_frame_from_z(n), self.target() - n * 300.0))
        pv, pf = shapes.cylinder(8.0, 280.0)
        self._add(name="stand", material="metal", vertices=pv, faces=pf, parent="femur",
                  T_parent_obj=make_T(_frame_from_z(-n), np.array([0.0, -10.0, 120.0])))

    def _build_tissue(self):
        """Thigh and calf envelopes carved by the arthrotomy, the menisci and fat pad over the
        tibia, the everted patella (:mod:`.tissue`)."""
        for obj in tissue.envelopes(self.rng, self.exposure) + tissue.tibial_soft_tissue(self.exposure):
            self._add(**obj)
        self._add(**tissue.everted_patella(self.lateral))

    def _build_markers(self, marker_ids: dict[str, int], dictionary: str, marker_size_mm: float):
        plate_mm = marker_size_mm * 1.5
        pins = {"femur": (np.array([self.lateral * 24.0, 14.0, 42.0]), np.array([self.lateral * 0.35, 1.0, 0.2])),
                "tibia": (np.array([self.lateral * 16.0, 12.0, -38.0]), np.array([self.lateral * 0.3, 1.0, 0.1]))}
        mid = self.T_world_tibia_anat_at(float(np.mean(self.flexion)))
        for bone, (base, direction) in pins.items():
            if bone not in marker_ids:
                continue
            direction = direction / np.linalg.norm(direction)
            length = 62.0
            R_pin = _frame_from_z(direction)
            v, f = shapes.cylinder(2.0, length)
            self._add(name=f"pin_{bone}", material="metal", vertices=v, faces=f, parent=bone,
                      T_parent_obj=make_T(R_pin, base))
            # Marker frame (OpenCV convention): x right, y up on the print, z out of the face.
            tip = base + direction * length
            # Surgeons turn the markers toward the camera: face the nominal view direction.
            R_wp = np.eye(3) if bone == "femur" else mid[:3, :3]
            z = R_wp.T @ self.nominal_view_dir()
            z = z + 0.25 * direction
            z /= np.linalg.norm(z)
            up = R_wp.T @ np.array([0.0, 0.0, 1.0])
            up = up - z * (z @ up)
            y = up / np.linalg.norm(up)
            x = np.cross(y, z)
            T = make_T(np.stack([x, y, z], axis=1), tip + z * 2.0)
            pv, pf = shapes.plate(plate_mm)
            self._add(name=f"marker_{bone}", material="marker", vertices=pv, faces=pf, parent=bone,
                      T_parent_obj=T, marker_id=int(marker_ids[bone]),
                      marker_texture=aruco_plate_texture(dictionary, marker_ids[bone]), plate_mm=plate_mm)

    def _build_drape(self):
        tgt = self.target()
        n = np.array([0.0, 0.75, -0.66])
        R = _frame_from_z(n)
        v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * 1500.0
        f = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], np.int64)
        self._add(name="drape", material="drape", vertices=v, faces=f, parent="world",
                  T_parent_obj=make_T(R, tgt - n * 140.0))

    def _interval_motion(self, start_far: np.ndarray, end_near: np.ndarray, R: np.ndarray,
                         t0: float, t1: float, ramp: float = 0.6):
        def motion(t):
            if t < t0 or t > t1:
                return None
            a = min(1.0, (t - t0) / ramp, (t1 - t) / ramp)
            a = 0.5 - 0.5 * np.cos(np.pi * max(a, 0.0))
            wobble = 3.0 * np.array([np.sin(3.1 * t), np.sin(2.3 * t), np.sin(2.7 * t)])
            return make_T(R, start_far + a * (end_near - start_far) + wobble)
        return motion

    def _events(self, duty: float, min_len: float) -> list[tuple[float, float]]:
        """Random on-intervals covering about ``duty`` of the session."""
        out, t = [], self.rng.uniform(0, 0.6)
        while t < self.seconds:
            length = max(min_len, self.rng.exponential(self.seconds * duty / 1.5 + 0.3))
            out.append((t, min(self.seconds + 1, t + length)))
            t += length + self.rng.exponential(self.seconds * (1 - duty) / 1.5 + 0.3)
        return out

    def _build_occluders(self):
        tgt = self.target()
        hv, hf = shapes.gloved_hand(self.rng)
        for k, (t0, t1) in enumerate(self._events(0.35, 0.8)):
            side = self.lateral if k % 2 == 0 else -self.lateral
            near = tgt + np.array([side * 55.0, 62.0, self.rng.uniform(-30, 30)])
            far = near + np.array([side * 260.0, 80.0, 0.0])
            R = _frame_from_z(np.array([-side, -0.3, -0.2]), np.array([0.0, 1.0, 0.0]))
            self._add(name=f"hand_{k}", material="glove", vertices=hv, faces=hf, parent="world",
                      motion=self._interval_motion(far, near, R, t0, t1))
        rv, rf = shapes.box(np.array([9.0, 2.0, 70.0]))
        for k, (t0, t1) in enumerate(self._events(0.4, 1.0)):
            near = tgt + np.array([-self.lateral * 42.0, 58.0, 20.0])
            far = near + np.array([-self.lateral * 200.0, 120.0, 60.0])
            R = rotation_about([0, 1.0, 0], 70.0 * self.lateral) @ rotation_about([1.0, 0, 0], -30.0)
            self._add(name=f"retractor_{k}", material="metal", vertices=rv, faces=rf, parent="world",
                      motion=self._interval_motion(far, near, R, t0, t1))
        sv, sf = shapes.cylinder(18.0, 130.0)
        bv, bf = shapes.box(np.array([12.0, 0.6, 40.0]))
        saw_v = np.vstack([sv, bv + np.array([0.0, 0.0, -40.0])])
        saw_f = np.vstack([sf, bf + len(sv)])
        for k, (t0, t1) in enumerate(self._events(0.2, 0.8)):
            near = tgt + np.array([0.0, 70.0, -70.0])
            far = near + np.array([0.0, 150.0, -250.0])
            R = _frame_from_z(np.array([0.0, 0.5, -1.0]))
            self._add(name=f"saw_{k}", material="metal", vertices=saw_v, faces=saw_f, parent="world",
                      motion=self._interval_motion(far, near, R, t0, t1))

    # ------------------------------------------------------------ landmarks
    def landmarks_world(self, t: float) -> dict[tuple[str, str], np.ndarray]:
        """{(bone, landmark): (k,3) world points} at time t."""
        out = {}
        for bone, model in (("femur", self.femur), ("tibia", self.tibia)):
            T = self.T_world_bone_model(bone, t)
            for name, p in model.landmarks.items():
                pts = np.atleast_2d(p)
                out[(bone, name)] = pts @ T[:3, :3].T + T[:3, 3]
        return out
