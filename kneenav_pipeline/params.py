"""The stages' parameter schemas: one pydantic model per ``assets_config/<stage>.yaml`` (and per
section of it), each forbidding unknown keys; :mod:`.config` reads, merges and validates the files
against them (:data:`STAGES`)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class StageParams(BaseModel):
    """The base of every section: unknown keys are an error."""

    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------- simulate
class SensorParams(StageParams):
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


class SceneParams(StageParams):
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


class SimulateParams(StageParams):
    preset: Literal["ci", "demo", "full"] = "full"
    subjects: int = Field(3, ge=1)
    seconds: float = Field(10.0, gt=0)
    format: Literal["bag", "db3"] = "bag"
    sdk_trailer: bool = False
    sensor: SensorParams = SensorParams()
    scene: SceneParams = SceneParams()
    real_bones_dir: str | None = Field(None, description="folder of real meshes (../shared/data/bones)")


# ---------------------------------------------------------------- ingest
class FramesParams(StageParams):
    fps: float = Field(10.0, gt=0, le=90)
    image_format: Literal["png", "jpg"] = "png"
    jpeg_quality: int = Field(95, ge=50, le=100)


class MarkerParams(StageParams):
    dictionary: str | None = Field(None, description="None: take it from the manifest")
    size_mm: float | None = Field(None, gt=0)
    max_reprojection_px: float = Field(3.0, gt=0)
    corner_refinement: Literal["auto", "subpix", "apriltag", "contour"] = "auto"


class InpaintParams(StageParams):
    method: Literal["telea", "ns"] = "telea"
    margin_px: int = Field(6, ge=0, description="mask dilation around plate and pin, px")
    radius_px: int = Field(5, ge=1, description="cv2.inpaint neighbourhood radius, px")
    plate_scale: float = Field(1.5, ge=1.0, le=4.0, description="plate edge / black-square edge")
    pin_search_scale: float = Field(2.2, ge=1.0, le=6.0, description="pin search zone edge / plate edge")
    pin_max_saturation: int = Field(40, ge=0, le=255, description="HSV saturation below which a pixel may be metal")


class IngestParams(StageParams):
    frames: FramesParams = FramesParams()
    marker_poses: MarkerParams = MarkerParams()
    inpainted_frames: InpaintParams = InpaintParams()


# ---------------------------------------------------------------- segmentation
class SearchSpace(StageParams):
    epochs: list[int] = [4, 8, 12]
    learning_rate: list[float] = Field(default=[1e-5, 1e-3], min_length=2, max_length=2)
    dropout: list[float] = Field(default=[0.0, 0.7], min_length=2, max_length=2)
    freeze_encoder: list[bool] = [False, True]
    decoder_filters: list[Literal[16, 32]] = [16, 32]
    input_size: list[list[int]] = [[256, 320]]


class PropagationParams(StageParams):
    """The thesis's semi-supervised labelling: a model fitted to one bone instance's labels."""
    frames_per_instance: int = Field(100, ge=1, description="K manual frames per session, spread over time")
    holdout_every: int = Field(5, ge=0, description="every n-th manual frame is held out for agreement; 0: none")
    epochs: int = Field(12, ge=1)
    min_steps: int = Field(300, ge=1, description="at least this many optimizer steps (more epochs when K is small)")
    learning_rate: float = Field(1e-3, gt=0)
    decoder_filters: Literal[16, 32] = 16
    input_size: list[int] = Field(default=[256, 320], min_length=2, max_length=2)


class SegmentationParams(StageParams):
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
class SuccessTestParams(StageParams):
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


class RegistrationParams(StageParams):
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


class HeatmapParams(StageParams):
    """The heatmap method: one network for the knee, a channel per landmark end, on the knee's crop."""
    epochs: int = Field(30, ge=1)
    max_steps: int | None = Field(None, ge=1, description="at most this many optimizer steps (fewer epochs when "
                                                          "there are many training frames); None: the epochs")
    learning_rate: float = Field(1e-3, gt=0)
    lr_schedule: Literal["constant", "cosine"] = Field(
        "constant", description="the learning rate over the training: constant, or falling from learning_rate to 0 "
                                "along a half cosine over the optimizer steps")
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
    upright: bool = Field(False, description="turn each frame knee-up before the crop (the tibia-to-femur direction "
                                             "at the top; lib/segmentation/roi.py upright_affine)")
    presence_maps: bool = Field(True, description="read each landmark's presence from maps of its own, so that its "
                                                  "training does not flatten the location maps (heatmaps.py)")
    batch_size: int | None = Field(None, ge=1, description="frames a step; None: the landmark stage's batch_size "
                                                           "(shared with the binary networks)")
    frozen_blocks: int = Field(5, ge=0, le=5, description="encoder blocks (conv1 ... conv5) kept at their starting "
                                                       "weights (applied only when the network starts from trained "
                                                       "weights): their backward pass is skipped")
    line_fit: bool = Field(False, description="a line landmark is one channel whose target is its visible segment, "
                                              "read by a line fit weighted by the map; false: a channel per end "
                                              "read by its soft-argmax")


class FusionParams(StageParams):
    """Fusing the geometric and the learned landmark route by their predicted errors (lib/landmarks/fusion.py)."""
    geometric_floor_mm: float = Field(3.0, ge=0, description="the sensor floor added to a registration's predicted "
                                                             "SD (bench floor: 2.83 mm on the realistic D435)")
    gate_sigma: float = Field(3.0, gt=0, description="routes farther apart than this many combined SDs are not "
                                                     "averaged: the one with the smaller SD is taken")


class LandmarkParams(StageParams):
    method: Literal["heatmap", "binary"] = Field(
        "heatmap", description="heatmap: one network for the knee on its crop, a channel per landmark end read by "
                               "its soft-argmax; binary: the thesis's sigmoid U-Net per landmark on the whole frame "
                               "(the baseline; kneenav bench landmarks compares them)")
    heatmap: HeatmapParams = HeatmapParams()
    fusion: FusionParams = FusionParams()
    band_width_px: int = Field(9, ge=1, description="label band width of a line landmark (px, full frame)")
    min_line_length_px: float = Field(9.0, ge=0, description="a predicted line whose ends lie closer (px, full "
                                                              "frame) has no direction: reported missing (0: none)")
    disc_radius_px: int = Field(8, ge=1, description="label disc radius of a point landmark (px, full frame)")
    depth_tolerance_mm: float = Field(5.0, gt=0, description="visibility: |measured - landmark depth| at most this")
    max_pose_offset_mm: float = Field(10.0, gt=0, description="a marker pose whose depth is farther than this from "
                                                                "the measured bone's (median) labels nothing in that frame")
    depth_search_mm: float = Field(6.0, ge=0, description="visibility under a marker pose: the depth test takes the "
                                                           "best depth within this radius on the bone around the "
                                                           "projection (the pose's in-plane error; 0 = the pixel only)")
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
    inference_runtime: Literal["auto", "eager", "onnxruntime", "bf16"] = Field(
        "auto", description="landmark_predictions and kneenav predict: the heatmap networks' runtime, as "
                            "segmentation.inference_runtime (auto = bfloat16 on a CPU with native bfloat16, else "
                            "ONNX Runtime on the CPU; eager PyTorch on a GPU)")


class ReportParams(StageParams):
    contact_sheet_frames: int = Field(12, ge=1)
    view_3d_frame: int | None = Field(None, ge=0, description="the frame of each bone's first interactive 3D view "
                                      "(default: its accepted registration with the highest inlier ratio); the "
                                      "second is the median-RMSE frame")


STAGES: dict[str, type[StageParams]] = {
    "simulate": SimulateParams,
    "ingest": IngestParams,
    "segmentation": SegmentationParams,
    "registration": RegistrationParams,
    "landmarks": LandmarkParams,
    "report": ReportParams,
}
