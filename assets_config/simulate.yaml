# Simulator parameters (kneenav simulate). Presets in ci.yaml / demo.yaml override parts of this.
preset: full
subjects: 3
seconds: 10.0
format: bag            # bag (ROS1, librealsense layout) | db3 (ROS2 rosbag2 SQLite)
sdk_trailer: false     # imitate SDK-recorded bags (4-byte depth-units trailer after Image data)
real_bones_dir: null   # e.g. ../shared/data/bones: subjects alternate procedural and real meshes
sensor:                # Intel RealSense D435 defaults (thesis: 1920x1080 color, 848x480 depth, 30 fps)
  color_width: 1920
  color_height: 1080
  depth_width: 848
  depth_height: 480
  fps: 30
  color_hfov_deg: 69.0
  depth_hfov_deg: 87.0
  baseline_mm: 50.0
  depth_to_color_mm: [15.0, 0.0, 0.0]
  depth_noise_subpixel: 0.08   # RMS error = z^2 * subpixel / (focal_px * baseline) (Intel)
  depth_bias_mm: 0.0
  grazing_invalid_deg: 78.0    # no depth where the surface is seen more obliquely than this
  specular_invalid: true       # no depth on specular highlights
  flying_pixels: true          # mixed depth at depth edges
  edge_invalid_px: 1
  # --- the realistic D435 model (model: ideal keeps only the lines above, for ablations) ---
  model: d435
  # Disparity noise, calibrated with `kneenav sensor-quality` on a simulated wall at 1740 mm with
  # the real D435 file's depth intrinsics (../shared/data/realsense: plane RMS 24.9-25.9 mm,
  # correlation 0.988 at 1 px, 0.834-0.863 at 5 px, 1/e at 12-15 px). Simulated: 24.4-24.8 mm,
  # 0.988, 0.838-0.840, 12 px over 5 devices (README, "The simulated sensor").
  noise_subpixel_correlated: 0.16     # px RMS of the smooth field (the real frame's effective subpixel)
  noise_correlation_px: 6.2           # Gaussian sigma: autocorrelation exp(-r^2/4s^2) = 0.85 at 5 px
  noise_subpixel_independent: 0.012   # px RMS per pixel: keeps the 1 px correlation at 0.988
  # Per device (fixed by sensor.device_seed, else the subject's seed):
  # Flatness and scale bias are the largest part of the registration floor (bench floor ablation:
  # without them the true error fell from 2.57 deg / 2.42 mm to 1.23 / 1.43). Chosen within the
  # published range so that the dry-femur floor lands on the thesis's (RESULTS.md, "Sensor floor"):
  flatness_pp_percent: [0.3, 0.8]     # bowl/ring flatness error, % of z peak to peak over the image
                                      # (librealsense #3210: about 1 % on a wall filling the view)
  flatness_ring_cycles: [0.5, 1.0]    # ring cycles from the centre to the corners (1 = one ring)
  depth_scale_bias_percent_sd: 0.2    # depth scale bias SD, % (assumption: "a fraction of a percent";
                                      # one measured out-of-box D435 was -2 % at 1 m, uncalibrated)
  extrinsic_translation_sd_mm: 0.5    # true depth-to-color extrinsic vs the stored one, per axis
  extrinsic_rotation_sd_deg: 0.1      #   (assumption: no published D435 factory tolerance)
  color_focal_sd_percent: 0.3         # true color focal length vs the stored one (assumption)
  color_principal_sd_percent: 0.15    # principal point, % of the image width (about 3 px at 1920)
  # Timing: depth (global shutter) 8 ms after color (realsense-ros #3365); color rolling shutter
  color_depth_offset_ms: 8.0
  color_readout_ms: 20.0              # top to bottom row (assumption for the OV2740 at 30 fps)
  imager_shadow: true                 # no depth where the right imager cannot see the background
  specular_outlier_share: 0.3         # of specular highlights: outliers instead of holes (assumption)
  specular_outlier_sd_mm: 10.0
  tissue_depth_bias_mm: 1.0           # translucent tissue/fat read too far (assumption: no D4xx data)
  cartilage_depth_bias_mm: 0.5        # articular cartilage (assumption)
  device_seed: null
scene:
  kind: knee                           # knee | wall (a matte plane) | dry-femur (thesis Sec. 3.5.1)
  wall_distance_mm: 1740.0
  camera_distance_mm: [250.0, 600.0]   # hand-held camera, 25-60 cm from the knee
  flexion_deg: [70.0, 100.0]           # knee flexion range at the anterior station
  # the surgeon's views, visited in a cycle (sim/camera_path.py): front; medial and lateral (the
  # epicondyles through the gutters); distal (95-110 deg, tibia pulled forward: the plateau); gap
  # (115-125 deg, tibia distracted: the posterior condyles)
  camera_stations: [anterior, medial, distal, gap, lateral]
  occluders: true
  markers: true
  marker_size_mm: 20.0
  aruco_dictionary: DICT_4X4_50
  manual_label_every: 10               # every n-th 10-fps frame gets a "manual" label
