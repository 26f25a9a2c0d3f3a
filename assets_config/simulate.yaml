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
scene:
  camera_distance_mm: [250.0, 600.0]   # hand-held camera, 25-60 cm from the knee
  flexion_deg: [70.0, 100.0]           # knee flexion range through the session
  occluders: true
  markers: true
  marker_size_mm: 20.0
  aruco_dictionary: DICT_4X4_50
  manual_label_every: 10               # every n-th 10-fps frame gets a "manual" label
