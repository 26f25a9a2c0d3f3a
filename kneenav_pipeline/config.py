"""Typed run parameters, read from ``assets_config/*.yaml`` (one file per stage).

``assets_config/<stage>.yaml`` holds a stage's defaults; ``ci.yaml`` and ``demo.yaml`` are presets
that override some of them, keyed by stage. Every section is a pydantic model that forbids unknown
keys, so a typo or a wrong type is a one-line error naming the file and the key. Dagster-free: the
CLI, the simulator and the Dagster resources all read parameters through :func:`load_stage_params`.
"""

from __future__ import annotations

import copy
from functools import lru_cache
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .lib.errors import InputError

PACKAGE_CONFIG_DIR = Path(__file__).resolve().parent.parent / "assets_config"
PRESETS = ("ci", "demo")


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------- simulate
class SensorParams(_Params):
    color_width: int = Field(1920, gt=0)
    color_height: int = Field(1080, gt=0)
    depth_width: int = Field(848, gt=0)
    depth_height: int = Field(480, gt=0)
    fps: int = Field(30, gt=0, le=90)
    color_hfov_deg: float = Field(69.0, gt=10, lt=170)
    depth_hfov_deg: float = Field(87.0, gt=10, lt=170)
    baseline_mm: float = Field(50.0, gt=0)
    depth_to_color_mm: list[float] = Field(default=[15.0, 0.0, 0.0], min_length=3, max_length=3)
    depth_noise_subpixel: float = Field(0.08, ge=0, description="ideal model: independent stereo subpixel RMS "
                                                               "(Intel z^2 formula)")
    depth_bias_mm: float = 0.0
    grazing_invalid_deg: float = Field(78.0, gt=0, le=90)
    specular_invalid: bool = True
    flying_pixels: bool = True
    edge_invalid_px: int = Field(1, ge=0)
    # The realistic model (simulate.yaml gives each value's source or assumption)
    model: Literal["d435", "ideal"] = "d435"
    noise_subpixel_correlated: float = Field(0.16, ge=0, description="disparity noise RMS (px), smooth part")
    noise_correlation_px: float = Field(6.2, gt=0, description="Gaussian sigma of the smooth part (depth px)")
    noise_subpixel_independent: float = Field(0.012, ge=0, description="disparity noise RMS (px), per pixel")
    flatness_pp_percent: list[float] = Field(default=[0.3, 0.8], min_length=2, max_length=2)
    flatness_ring_cycles: list[float] = Field(default=[0.5, 1.0], min_length=2, max_length=2)
    depth_scale_bias_percent_sd: float = Field(0.2, ge=0)
    extrinsic_translation_sd_mm: float = Field(0.5, ge=0)
    extrinsic_rotation_sd_deg: float = Field(0.1, ge=0)
    color_focal_sd_percent: float = Field(0.3, ge=0)
    color_principal_sd_percent: float = Field(0.15, ge=0, description="of the image width")
    color_depth_offset_ms: float = Field(8.0, ge=0)
    color_readout_ms: float = Field(20.0, ge=0, description="rolling-shutter readout, top row to bottom row")
    imager_shadow: bool = True
    specular_outlier_share: float = Field(0.3, ge=0, le=1)
    specular_outlier_sd_mm: float = Field(10.0, ge=0)
    tissue_depth_bias_mm: float = Field(1.0, description="translucent soft tissue and fat: depth too far")
    cartilage_depth_bias_mm: float = Field(0.5, description="articular cartilage: depth too far")
    device_seed: int | None = Field(None, description="the simulated camera (default: from the subject)")


class SceneParams(_Params):
    kind: Literal["knee", "wall", "dry-femur"] = "knee"
    wall_distance_mm: float = Field(1740.0, gt=105.0, description="wall scene: the camera's distance")
    camera_distance_mm: list[float] = Field(default=[250.0, 600.0], min_length=2, max_length=2)
    flexion_deg: list[float] = Field(default=[70.0, 100.0], min_length=2, max_length=2,
                                     description="knee flexion at the anterior station")
    camera_stations: list[Literal["anterior", "medial", "distal", "gap", "lateral"]] = Field(
        default=["anterior", "medial", "distal", "gap", "lateral"], min_length=1,
        description="the surgeon's views the camera cycles through (sim/camera_path.py); [anterior]: the "
                    "first round's front-only path")
    occluders: bool = True
    markers: bool = True
    marker_size_mm: float = Field(20.0, gt=0)
    aruco_dictionary: str = "DICT_4X4_50"
    manual_label_every: int = Field(10, ge=1, description="every n-th frame gets a 'manual' label")


class SimulateParams(_Params):
    preset: Literal["ci", "demo", "full"] = "full"
    subjects: int = Field(3, ge=1)
    seconds: float = Field(10.0, gt=0)
    format: Literal["bag", "db3"] = "bag"
    sdk_trailer: bool = False
    sensor: SensorParams = SensorParams()
    scene: SceneParams = SceneParams()
    real_bones_dir: str | None = Field(None, description="folder of real meshes (../shared/data/bones)")


# ---------------------------------------------------------------- ingest
class FramesParams(_Params):
    fps: float = Field(10.0, gt=0, le=90)
    image_format: Literal["png", "jpg"] = "png"
    jpeg_quality: int = Field(95, ge=50, le=100)


class MarkerParams(_Params):
    dictionary: str | None = Field(None, description="None: take it from the manifest")
    size_mm: float | None = Field(None, gt=0)
    max_reprojection_px: float = Field(3.0, gt=0)
    corner_refinement: Literal["auto", "subpix", "apriltag", "contour"] = "auto"


class InpaintParams(_Params):
    method: Literal["telea", "ns"] = "telea"
    margin_px: int = Field(6, ge=0, description="mask dilation around plate and pin, px")
    radius_px: int = Field(5, ge=1, description="cv2.inpaint neighbourhood radius, px")
    plate_scale: float = Field(1.5, ge=1.0, le=4.0, description="plate edge / black-square edge")
    pin_search_scale: float = Field(2.2, ge=1.0, le=6.0, description="pin search zone edge / plate edge")
    pin_max_saturation: int = Field(40, ge=0, le=255, description="HSV saturation below which a pixel may be metal")


class IngestParams(_Params):
    frames: FramesParams = FramesParams()
    marker_poses: MarkerParams = MarkerParams()
    inpainted_frames: InpaintParams = InpaintParams()


# ---------------------------------------------------------------- segmentation
class SearchSpace(_Params):
    epochs: list[int] = [4, 8, 12]
    learning_rate: list[float] = Field(default=[1e-5, 1e-3], min_length=2, max_length=2)
    dropout: list[float] = Field(default=[0.0, 0.7], min_length=2, max_length=2)
    freeze_encoder: list[bool] = [False, True]
    decoder_filters: list[Literal[16, 32]] = [16, 32]
    input_size: list[list[int]] = [[256, 320]]


class PropagationParams(_Params):
    """The thesis's semi-supervised labelling: a model fitted to one bone instance's labels."""
    frames_per_instance: int = Field(100, ge=1, description="K manual frames per session, spread over time")
    holdout_every: int = Field(5, ge=0, description="every n-th manual frame is held out for agreement; 0: none")
    epochs: int = Field(12, ge=1)
    min_steps: int = Field(300, ge=1, description="at least this many optimizer steps (more epochs when K is small)")
    learning_rate: float = Field(1e-3, gt=0)
    decoder_filters: Literal[16, 32] = 16
    input_size: list[int] = Field(default=[256, 320], min_length=2, max_length=2)


class SegmentationParams(_Params):
    batch_size: int = Field(10, ge=1)
    train_precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="training arithmetic: auto = bf16 mixed precision on a CPU with native bfloat16, else "
                            "fp32 (kneenav bench segmentation-speed measures both)")
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    trials: int = Field(8, ge=1)
    search_space: SearchSpace = SearchSpace()
    augment: bool = True
    vgg11_weights: str | None = Field(None, description="torchvision-format VGG11 state dict file")
    propagation: PropagationParams = PropagationParams()
    overlays: int = Field(6, ge=0, description="bone_masks: overlay PNGs per session")
    inference_runtime: Literal["auto", "eager", "onnxruntime", "bf16"] = Field(
        "auto", description="bone_masks and kneenav predict: auto = bfloat16 on a CPU with native bfloat16, else "
                            "ONNX Runtime on the CPU; eager PyTorch on a GPU (kneenav bench segmentation-speed "
                            "measures them at equal output)")
    roi_share: float = Field(0.75, ge=0, le=1, description="training images cropped to the knee region; > 0: "
                             "prediction segments the whole frame, then the crop around the bones it found")
    roi_margin: float = Field(0.35, ge=0, description="the crop grows this share of the bones' extent each side")
    class_weights: Literal["none", "inverse_sqrt"] = Field("inverse_sqrt", description="CE weighting of the classes: "
                                                            "inverse_sqrt = 1/sqrt(class pixel share)")


# ---------------------------------------------------------------- registration
class SuccessTestParams(_Params):
    """The registration success test (lib/registration/confidence.py), calibrated by
    `kneenav bench confidence`."""
    min_support: float = Field(0.5, gt=0, le=1, description="scene points within the inlier threshold")
    max_violation_ratio: float = Field(0.005, ge=0, le=1, description="posed-model pixels the sensor sees through")
    max_violation_ratio_cloud_only: float = Field(0.05, ge=0, le=1, description="the same for a frame without depth")
    min_consistent_ratio: float = Field(0.5, ge=0, le=1, description="posed-model pixels the depth image confirms")
    min_tested_pixels: int = Field(50, ge=1)
    tol_mm: float = Field(1.5, gt=0)
    k_sigma: float = Field(1.0, ge=0, description="+ k_sigma x the stereo depth noise at the pixel's depth")
    subpixel_rms: float = Field(0.16, gt=0, description="the depth sensor's disparity noise (px): with the "
                                "recording's depth focal length and baseline, the noise the tolerance allows")
    noise_correlation_px: float = Field(12.0, gt=0, description="1/e distance of the depth error in depth pixels "
                                        "(the real D435 frame: 12)")
    max_predicted_rot_deg: float = Field(7.0, gt=0, description="refuse when the confirmed surface pins "
                                         "the rotation only to this SD (lib/registration/uncertainty.py)")
    max_predicted_trans_mm: float = Field(float("inf"), gt=0, description="the same for the translation")
    silhouette_margin_mm: float = Field(2.0, ge=0, description="posed-model pixels this close to its silhouette "
                                        "(mm at the model's depth) are not tested")
    max_incidence_deg: float = Field(70.0, gt=0, le=90)
    max_rival_ratio: float = Field(0.9, gt=0, description="refuse when a distinct pose (lib/registration/rivals.py) "
                                   "has this share of the pose's depth-confirmed pixels; a large value turns it off")
    max_motion_deg: float = Field(20.0, gt=0, description="tracking: rivals farther from the previous frame's pose "
                                  "do not compete")
    max_motion_mm: float = Field(30.0, gt=0)


class RegistrationParams(_Params):
    voxel_mm: float = Field(2.0, gt=0)
    inlier_threshold_mm: float = Field(2.0, gt=0)
    thesis_min_inlier_ratio: float = Field(0.8, gt=0, le=1)
    min_points: int = Field(200, ge=10)
    depth_range_mm: list[float] = Field(default=[150.0, 1000.0], min_length=2, max_length=2)
    normal_radius_mm: float = Field(10.0, gt=0, description="bone_point_clouds: the cloud's normals over this "
                                    "radius (kneenav bench registration calibrates it)")
    cloud_voxel_mm: float = Field(1.0, ge=0, description="bone_point_clouds: clouds voxel-downsampled at this "
                                  "size before cleaning, so their density is physical, not the color camera's "
                                  "(0: every depth point)")
    icp_tukey_sigmas: float = Field(2.0, ge=0, description="ICP's Tukey scale: this many stereo sigmas of the "
                                    "recording's depth camera at 400 mm (0: a fixed 1 mm, the first round's)")
    tracking: bool = True
    seed: int = 0
    success_test: SuccessTestParams = SuccessTestParams()


# ---------------------------------------------------------------- landmarks
class LandmarkSearchSpace(SearchSpace):
    """Around the thesis's pick for Whiteside's line: 32 filters, unfrozen encoder, lr ~5e-5,
    dropout 0.63, 6 epochs."""
    epochs: list[int] = [4, 6, 8]
    learning_rate: list[float] = Field(default=[1e-5, 5e-4], min_length=2, max_length=2)
    dropout: list[float] = Field(default=[0.3, 0.7], min_length=2, max_length=2)
    freeze_encoder: list[bool] = [False, True]
    decoder_filters: list[Literal[16, 32]] = [16, 32]


class HeatmapParams(_Params):
    """The heatmap method: one network for the knee, a channel per landmark end, on the knee's crop."""
    epochs: int = Field(30, ge=1)
    learning_rate: float = Field(1e-3, gt=0)
    dropout: float = Field(0.3, ge=0, lt=1)
    decoder_filters: Literal[16, 32] = 32
    input_size: list[int] = Field(default=[256, 320], min_length=2, max_length=2,
                                  description="(H, W) of the network input, multiples of 32")
    sigma_px: float = Field(2.0, gt=0, description="the Gaussian the soft-argmax map is pulled toward, px of the "
                                                  "network input")
    roi_share: float = Field(1.0, ge=0, le=1, description="share of training crops of the knee box (prediction: "
                                                          "always the crop when the frame has a bone mask)")
    roi_margin: float = Field(0.35, ge=0, description="knee box growth each side, share of the bones' extent")
    min_presence: float = Field(0.25, gt=0, lt=1, description="a landmark whose presence probability is lower is "
                                                          "reported missing")
    init_from_segmentation: bool = Field(True, description="start from the newest bone segmentation model's weights "
                                                           "(same decoder filters), not from scratch")
    test_time_crops: int = Field(1, ge=1, le=7, description="crops of a frame the network reads, shifted and "
                                                            "scaled, averaged (lib/landmarks/heatmap.py; 1: the box)")
    reading: Literal["mean", "peak"] = Field("mean", description="a channel's point: the soft-argmax (mean) or the "
                                                                 "map's mode refined in a 7x7 window (peak)")


class FusionParams(_Params):
    """Fusing the geometric and the learned landmark route by their predicted errors (lib/landmarks/fusion.py)."""
    geometric_floor_mm: float = Field(3.0, ge=0, description="the sensor floor added to a registration's predicted "
                                                             "SD (bench floor: 2.83 mm on the realistic D435)")
    gate_sigma: float = Field(3.0, gt=0, description="routes farther apart than this many combined SDs are not "
                                                     "averaged: the one with the smaller SD is taken")


class LandmarkParams(_Params):
    method: Literal["heatmap", "binary"] = Field(
        "heatmap", description="heatmap: one network for the knee on its crop, a channel per landmark end read by "
                               "its soft-argmax; binary: the thesis's sigmoid U-Net per landmark on the whole frame "
                               "(the baseline; kneenav bench landmarks compares them)")
    heatmap: HeatmapParams = HeatmapParams()
    fusion: FusionParams = FusionParams()
    band_width_px: int = Field(9, ge=1, description="label band width of a line landmark (px, full frame)")
    disc_radius_px: int = Field(8, ge=1, description="label disc radius of a point landmark (px, full frame)")
    depth_tolerance_mm: float = Field(5.0, gt=0, description="visibility: |measured - landmark depth| at most this")
    line_step_mm: float = Field(1.0, gt=0, description="sampling of a line landmark along the surface")
    pose: Literal["marker", "simulator", "auto"] = Field(
        "auto", description="label pose: marker x model-to-anatomy registration; simulator; auto = marker, else "
                            "the simulator's pose for a bone without a model-to-anatomy registration")
    seed: int = 0
    trials: int = Field(4, ge=1)
    search_landmark: str = Field("femur/whitesides_line", description="the landmark the CV search runs on")
    search_space: LandmarkSearchSpace = LandmarkSearchSpace()
    batch_size: int = Field(8, ge=1)
    train_precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="training arithmetic: auto = bf16 mixed precision on a CPU with native bfloat16, else "
                            "fp32 (kneenav bench segmentation-speed measures both)")
    augment: bool = True
    min_visible_frames: int = Field(5, ge=1, description="a landmark seen in fewer training frames gets no model")
    threshold: float = Field(0.5, gt=0, lt=1, description="probability threshold of the post-processing")
    overlays: int = Field(4, ge=0, description="overlay PNGs per session")


class ReportParams(_Params):
    contact_sheet_frames: int = Field(12, ge=1)
    view_3d_frame: int | None = Field(None, ge=0, description="the frame of each bone's first interactive 3D view "
                                      "(default: its accepted registration with the highest inlier ratio); the "
                                      "second is the median-RMSE frame")


STAGES: dict[str, type[_Params]] = {
    "simulate": SimulateParams,
    "ingest": IngestParams,
    "segmentation": SegmentationParams,
    "registration": RegistrationParams,
    "landmarks": LandmarkParams,
    "report": ReportParams,
}


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text()) if path.exists() else {}
    except yaml.YAMLError as e:
        raise InputError(f"config {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"config {path} must be a mapping, got {type(data).__name__}")
    return data


def deep_merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` merged in, section by section (a copy; neither is changed)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _validate(stage: str, data: dict, source: str) -> _Params:
    try:
        return STAGES[stage].model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        key = ".".join(str(x) for x in first["loc"])
        msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise InputError(f"config {source}: {stage}.{key}: {msg}") from None


def load_stage_params(stage: str, preset: str | None = None, config_dir: str | Path | None = None,
                      overrides: dict | None = None) -> _Params:
    """Parameters of one stage: ``<stage>.yaml``, then the preset's section, then ``overrides``."""
    if stage not in STAGES:
        raise InputError(f"unknown config stage {stage!r}; known: {', '.join(STAGES)}")
    config_dir = Path(config_dir) if config_dir else PACKAGE_CONFIG_DIR
    path = config_dir / f"{stage}.yaml"
    data = _read_yaml(path)
    source = str(path)
    if preset:
        if preset not in PRESETS:
            raise InputError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        preset_path = config_dir / f"{preset}.yaml"
        preset_data = _read_yaml(preset_path)
        unknown = set(preset_data) - set(STAGES)
        if unknown:
            raise InputError(f"config {preset_path}: unknown stage {sorted(unknown)[0]!r}")
        data = deep_merge(data, preset_data.get(stage) or {})
        source = f"{path} + {preset_path}"
    if overrides:
        data = deep_merge(data, overrides)
        source += " + overrides"
    return _validate(stage, data, source)


def parse_set_overrides(items: list[str]) -> dict:
    """``["sensor.depth_width=640", "scene.occluders=false"]`` -> a nested overrides dict (values
    parsed as YAML); validated later with the stage's parameters like the YAML files."""
    import yaml

    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {item!r}: give KEY=VALUE, e.g. sensor.depth_width=640")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise InputError(f"--set {item!r}: the value is not valid YAML") from None
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"--set {item!r}: {part} is set to a value and used as a section")
        node[parts[-1]] = value
    return out


@lru_cache(maxsize=64)
def _cached(stage: str, preset: str | None, config_dir: str) -> _Params:
    return load_stage_params(stage, preset, config_dir)


def stage_params(stage: str, preset: str | None = None, config_dir: str | Path | None = None) -> _Params:
    """Cached :func:`load_stage_params` (no overrides); the result must not be mutated."""
    return _cached(stage, preset or None, str(config_dir or PACKAGE_CONFIG_DIR))


def validate_config_dir(config_dir: str | Path | None = None) -> list[str]:
    """Validate every stage file and every preset; returns the (stage, preset) combinations checked."""
    checked = []
    for preset in (None, *PRESETS):
        for stage in STAGES:
            load_stage_params(stage, preset, config_dir)
            checked.append(f"{stage}:{preset or 'default'}")
    return checked
