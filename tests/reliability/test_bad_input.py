"""The bad input real labs produce, stage by stage. Each case ends in a clear one-line error
naming the input (a KneeNavError), or in a recorded skip whose reason says what was wrong; never
in another exception, and never in a successful registration that is wrong.

A case is a function of a temporary folder. It raises, or returns the recorded reason.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import trimesh
import yaml

from kneenav_pipeline.lib.camera import Intrinsics, make_T
from kneenav_pipeline.lib.errors import KneeNavError
from tests.conftest import manifest_dict
from tests.recordings import rewrite_bag, tiny_bag

CASES: dict[str, tuple] = {}


def case(name: str, expect: str):
    """Register a case; ``expect`` is a regex the error or the recorded reason must match."""
    def deco(fn):
        CASES[name] = (fn, expect)
        return fn
    return deco


# ---- recordings -------------------------------------------------------------------------------

def _read_all(path: Path) -> str:
    """Open and decode every frame; the truncation warning, if any, is the recorded reason."""
    from kneenav_pipeline.lib.recording import open_recording

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with open_recording(path) as rec:
            n = sum(1 for _ in rec.iter_color()) + sum(1 for _ in rec.iter_depth())
    notes = [str(w.message) for w in caught if "truncated" in str(w.message)]
    return notes[0] if notes else f"read {n} frames"


for frac in (0.1, 0.3, 0.5, 0.7, 0.9):
    def _cut(tmp, frac=frac):
        good = tiny_bag(tmp / "good.bag", n=6)
        cut = tmp / "cut.bag"
        cut.write_bytes(good.read_bytes()[: int(good.stat().st_size * frac)])
        return _read_all(cut)
    case(f"recording cut at {frac:.0%}", r"truncated")(_cut)


@case("recording with flipped header bytes", r"truncated or corrupt|not a RealSense")
def _flipped(tmp):
    data = bytearray(tiny_bag(tmp / "good.bag").read_bytes())
    for k in range(13, 60):
        data[k] ^= 0x5A
    (tmp / "flipped.bag").write_bytes(bytes(data))
    return _read_all(tmp / "flipped.bag")


@case("recording with only color", r"has no depth stream")
def _only_color(tmp):
    return _read_all(tiny_bag(tmp / "c.bag", drop_depth=True))


@case("recording with only depth", r"has no color stream")
def _only_depth(tmp):
    return _read_all(tiny_bag(tmp / "d.bag", drop_color=True))


@case("recording without intrinsics", r"has no camera_info for stream")
def _no_intrinsics(tmp):
    return _read_all(rewrite_bag(tiny_bag(tmp / "g.bag"), tmp / "noinfo.bag", drop=["info/camera_info"]))


@case("recording with zero focal length", r"invalid intrinsics 16x12 px, fx=0")
def _zero_focal(tmp):
    import dataclasses

    def edit(topic, msg):
        return dataclasses.replace(msg, K=np.zeros(9)) if "camera_info" in topic else msg
    return _read_all(rewrite_bag(tiny_bag(tmp / "g.bag"), tmp / "k0.bag", edit=edit))


@case("recording without depth-to-color extrinsics", r"has no depth-to-color extrinsics")
def _no_tf(tmp):
    return _read_all(rewrite_bag(tiny_bag(tmp / "g.bag"), tmp / "notf.bag", drop=["/tf/"]))


@case("recording that is an empty file", r"is not a RealSense \.bag or \.db3 file")
def _empty_recording(tmp):
    (tmp / "empty.bag").write_bytes(b"")
    return _read_all(tmp / "empty.bag")


@case("recording path that is a folder", r"is a folder, not a \.bag or \.db3 file")
def _folder(tmp):
    (tmp / "rec.bag").mkdir()
    return _read_all(tmp / "rec.bag")


# ---- manifests --------------------------------------------------------------------------------

def _manifest(tmp, **change) -> str:
    from kneenav_pipeline.lib.manifest import load_manifest

    data = manifest_dict("s01", **change)
    for key in [k for k, v in change.items() if v is None]:
        del data[key]
    path = tmp / "s01.yaml"
    path.write_text(yaml.safe_dump(data))
    load_manifest(path)
    return "loaded"


case("manifest without its recording", r"field 'recording': required field is missing")(
    lambda tmp: _manifest(tmp, recording=None))
case("manifest without the pre-op models", r"field 'preop': required field is missing")(
    lambda tmp: _manifest(tmp, preop=None))
case("manifest with mesh units in cm", r"field 'preop.femur.units'.*'mm' or 'm'")(
    lambda tmp: _manifest(tmp, preop={"femur": {"path": "f.ply", "units": "cm"}, "tibia": {"path": "t.ply"}}))
case("manifest with marker size 0 mm", r"field 'markers.size_mm'")(
    lambda tmp: _manifest(tmp, markers={"dictionary": "DICT_4X4_50", "size_mm": 0, "femur": [1], "tibia": [2]}))
case("manifest with an unknown knee side", r"field 'knee_side'")(lambda tmp: _manifest(tmp, knee_side="middle"))


@case("manifest that is not YAML", r"is not valid YAML")
def _not_yaml(tmp):
    from kneenav_pipeline.lib.manifest import load_manifest

    (tmp / "s01.yaml").write_text("session: [s01\n")
    load_manifest(tmp / "s01.yaml")
    return "loaded"


# ---- pre-op meshes ----------------------------------------------------------------------------

def _bone_mesh() -> trimesh.Trimesh:
    """A bone-sized closed surface in mm (a 400 mm capsule, 25 mm radius)."""
    return trimesh.creation.capsule(height=400.0, radius=25.0, count=[24, 24])


def _load(tmp, mesh_bytes_or_mesh, units="mm", name="femur.stl") -> str:
    from kneenav_pipeline.lib.mesh import load_mesh_mm

    path = tmp / name
    if isinstance(mesh_bytes_or_mesh, bytes):
        path.write_bytes(mesh_bytes_or_mesh)
    else:
        mesh_bytes_or_mesh.export(path)
    load_mesh_mm(path, units)
    return "loaded"


case("pre-op mesh in metres declared mm", r"size 0\.4\d+ mm is not a bone \(declared units 'mm' wrong\?\)")(
    lambda tmp: _load(tmp, _bone_mesh().apply_scale(1e-3)))
case("pre-op mesh file empty", r"femur\.stl (cannot be read|is empty)")(lambda tmp: _load(tmp, b""))
case("pre-op mesh file of garbage", r"femur\.ply (cannot be read|is empty)")(
    lambda tmp: _load(tmp, b"ply\nformat ascii 1.0\nelement vertex 9\nend_header\n1 2\n", name="femur.ply"))
case("pre-op mesh that is flat", r"is flat or has no area")(
    lambda tmp: _load(tmp, trimesh.Trimesh(np.c_[np.random.default_rng(0).uniform(0, 300, (40, 2)), np.zeros(40)],
                                           np.random.default_rng(1).integers(0, 40, (60, 3)), process=False),
                      name="femur.ply"))
case("pre-op mesh path missing", r"mesh .*femur\.stl does not exist")(
    lambda tmp: __import__("kneenav_pipeline.lib.mesh", fromlist=["x"]).load_mesh_mm(tmp / "femur.stl"))


def test_a_non_manifold_open_mesh_still_loads_and_registers(tmp_path):
    """Pre-op models from CT segmentation are often open or non-manifold (holes, duplicated or
    dangling faces). That is no reason to refuse them: the registration only needs the surface."""
    from kneenav_pipeline.lib.camera import rotation_error_deg
    from kneenav_pipeline.lib.mesh import load_mesh_mm
    from kneenav_pipeline.lib.registration import register

    mesh, view = _view()
    faces = mesh.faces[np.random.default_rng(2).random(len(mesh.faces)) > 0.05]      # 5 % holes
    faces = np.vstack([faces, faces[:200], [[0, 1, 2], [0, 1, 3], [0, 1, 4]]])       # duplicates, a fan
    broken = trimesh.Trimesh(mesh.vertices, faces, process=False)
    assert not broken.is_watertight
    broken.export(tmp_path / "femur.ply")
    loaded = load_mesh_mm(tmp_path / "femur.ply", "mm")
    r = register(view.points_mm, loaded)
    assert r.success and rotation_error_deg(r.T_scene_model, view.T_cam_model) < 2.0


# ---- frames, masks and point clouds -----------------------------------------------------------

COLOR = Intrinsics.from_hfov(64, 48, 69)
DEPTH = Intrinsics.from_hfov(64, 48, 69)


def _clouds(tmp, mask: np.ndarray, depth_mm: np.ndarray | None, min_points: int = 50) -> str:
    from kneenav_pipeline.lib.pointcloud import extract_bone_clouds

    frames, masks = tmp / "frames", tmp / "masks"
    frames.mkdir(exist_ok=True)
    masks.mkdir(exist_ok=True)
    cv2.imwrite(str(masks / "000000.png"), mask.astype(np.uint8))
    depth_path = ""
    if depth_mm is not None:
        cv2.imwrite(str(frames / "000000.png"), depth_mm.astype(np.uint16))
        depth_path = "000000.png"
    table = extract_bone_clouds(frames, pd.DataFrame({"frame_index": [0], "depth_path": [depth_path]}),
                                masks, pd.DataFrame({"frame_index": [0], "mask_path": ["000000.png"]}),
                                DEPTH, COLOR, np.eye(4), 0.001, tmp / "clouds", min_points=min_points)
    femur = table[table["bone"] == "femur"].iloc[0]
    assert femur["path"] == "" and femur["reason"], "no cloud may be written from this input"
    return femur["reason"]


def _wall(z_mm=400.0):
    return np.full((48, 64), z_mm)


case("empty bone mask", r"bone not in the mask")(lambda tmp: _clouds(tmp, np.zeros((48, 64)), _wall()))
case("bone mask of a few pixels", r"\d+ points, fewer than 50")(
    lambda tmp: _clouds(tmp, np.pad(np.ones((3, 3)), ((20, 25), (30, 31))), _wall()))
case("bone mask of the wrong size", r"bone mask .*000000\.png is 32x24 px; the color frames are 64x48")(
    lambda tmp: _clouds(tmp, np.ones((24, 32)), _wall()))
case("no depth returns (overexposed IR)", r"0 points, fewer than 50")(
    lambda tmp: _clouds(tmp, np.ones((48, 64)), np.zeros((48, 64))))
case("frame without a matched depth frame", r"no depth frame matched")(
    lambda tmp: _clouds(tmp, np.ones((48, 64)), None))


@pytest.mark.parametrize("value", [0, 255], ids=["all-black", "overexposed"])
def test_black_and_overexposed_frames_pass_markers_inpainting_and_segmentation(value):
    """No markers found, nothing inpainted, and a segmentation mask of the frame's size (whatever
    it holds, the cloud stage records why a frame gives no cloud: the cases above)."""
    import torch

    from kneenav_pipeline.lib.inpaint import inpaint
    from kneenav_pipeline.lib.markers import detect_markers, make_detector
    from kneenav_pipeline.lib.segmentation.model import UNet11
    from kneenav_pipeline.lib.segmentation.predict import predict

    rgb = np.full((120, 160, 3), value, np.uint8)
    assert detect_markers(rgb, Intrinsics.from_hfov(160, 120, 69), 20.0, make_detector("DICT_4X4_50")) == []
    assert np.array_equal(inpaint(rgb, np.zeros((120, 160), bool)), rgb)
    torch.manual_seed(0)
    (mask,) = predict(UNet11(num_classes=3, num_filters=16).eval(), [rgb], (64, 96), device="cpu")
    assert mask.shape == (120, 160) and mask.dtype == np.uint8 and mask.max() <= 2


# ---- registration -----------------------------------------------------------------------------

def _view():
    """The procedural femur (mm) and a camera-frame view of it with its true pose (the ideal
    sensor on a 320x240 camera: these tests are about inputs, not the sensor)."""
    from kneenav_pipeline.lib.camera import Intrinsics
    from kneenav_pipeline.sim.bones import procedural_femur
    from kneenav_pipeline.sim.views import render_view

    b = procedural_femur(np.random.default_rng(1))
    return trimesh.Trimesh(b.vertices, b.faces), render_view(b.vertices, b.faces, np.random.default_rng(9),
                                                             intr=Intrinsics.from_hfov(320, 240, 60),
                                                             sensor_model="ideal")


def _register(points, mesh, truth=None) -> str:
    from kneenav_pipeline.lib.camera import rotation_error_deg
    from kneenav_pipeline.lib.registration import register

    r = register(points, mesh)
    if r.success:
        # a success must be right: it is then a recovered input, and its reason says what was dropped
        assert truth is not None, f"registered a cloud that cannot be registered: {r.reason}"
        assert rotation_error_deg(r.T_scene_model, truth) < 3.0
    return r.reason


case("cloud of 5 points", r"5 points, fewer than")(lambda tmp: _register(_view()[1].points_mm[:5], _view()[0]))
case("cloud all on a plane", r"degenerate cloud")(
    lambda tmp: _register(np.c_[np.random.default_rng(1).uniform(-30, 30, (2000, 2)), np.full(2000, 400.0)],
                          _bone_mesh()))
case("cloud of NaN", r"0 points, fewer than")(lambda tmp: _register(np.full((500, 3), np.nan), _bone_mesh()))
case("cloud in metres", r"wrong units \(metres\?\)")(lambda tmp: _register(_view()[1].points_mm / 1000.0, _view()[0]))
case("empty cloud", r"0 points, fewer than")(lambda tmp: _register(np.zeros((0, 3)), _bone_mesh()))


@case("cloud with inf values", r"\d+ non-finite points dropped")
def _inf_cloud(tmp):
    mesh, view = _view()
    pts = view.points_mm.copy()
    pts[::3] = np.inf
    return _register(pts, mesh, truth=view.T_cam_model)


case("model mesh in metres", r"metres\? register takes millimetres")(
    lambda tmp: _register(_view()[1].points_mm, _view()[0].apply_scale(1e-3)))


# ---- landmarks and parameters -----------------------------------------------------------------

@case("landmark file in metres", r"landmarks\.json.*(units|beyond)")
def _landmarks_in_m(tmp):
    from kneenav_pipeline.lib.landmarks.definitions import load_landmarks

    path = tmp / "landmarks.json"
    path.write_text('{"format": "kneenav-landmarks/1", "units": "m", "femur": {"points": {"knee_centre": '
                    '[0.01, 0.02, 0.0]}, "lines": {}}, "tibia": {"points": {}, "lines": {}}}')
    load_landmarks(path, {"femur": 450.0, "tibia": 400.0})
    return "loaded"


case("stage parameter out of range", r"segmentation.*batch_size")(
    lambda tmp: __import__("kneenav_pipeline.config", fromlist=["x"]).load_stage_params(
        "segmentation", overrides={"batch_size": 0}) and "loaded")


# ---- the test ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_gives_a_clear_error_or_a_recorded_skip(name, tmp_path):
    fn, expect = CASES[name]
    try:
        reason = fn(tmp_path)
    except KneeNavError as e:
        text = str(e)
        assert "\n" not in text, f"not one line: {text!r}"
        assert re.search(expect, text), f"error {text!r} does not match {expect!r}"
        return
    assert reason and re.search(expect, reason), f"no error, and the recorded reason {reason!r} does not " \
                                                 f"match {expect!r}"


def test_the_suite_covers_every_stage():
    assert len(CASES) >= 30
