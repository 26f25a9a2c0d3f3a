# Bone point clouds and registration to the pre-operative models
voxel_mm: 2.0
inlier_threshold_mm: 2.0
thesis_min_inlier_ratio: 0.8     # thesis: success when >= 80% of points lie within 2 mm
min_points: 200
depth_range_mm: [150.0, 1000.0]
normal_radius_mm: 10.0           # cloud normals; 6 mm before the realistic sensor (bench registration calibrates)
cloud_voxel_mm: 1.0              # clouds downsampled at 1 mm before cleaning (a 1920x1080 frame: 0.3 mm a pixel)
icp_tukey_sigmas: 2.0            # ICP Tukey scale = 2 stereo sigmas at 400 mm (a fixed 1 mm before; bench registration)
tracking: true
seed: 0
success_test:                    # Registration.success (the thesis rule stays as thesis_success); kneenav bench confidence
  # calibrated on the realistic D435 model (RESULTS.md; before it, on the ideal sensor: 0.4, 1 %, 20 %, k 2, no
  # predicted-error limit)
  min_support: 0.5               # scene points within inlier_threshold_mm of the posed model (leaks tolerated)
  max_violation_ratio: 0.005     # posed-model pixels where the depth image sees through the model
  max_violation_ratio_cloud_only: 0.05   # the same for a frame without a depth image (evidence: the points alone)
  min_consistent_ratio: 0.5      # posed-model pixels whose measured depth agrees with the model
  min_tested_pixels: 50
  tol_mm: 1.5                    # + k_sigma x the stereo noise sigma(z) of the recording's depth camera
  k_sigma: 1.0
  subpixel_rms: 0.16             # the D435's disparity noise (px; the real frame) -> sigma(z) with the recording's fx
  noise_correlation_px: 12.0     # 1/e distance of the depth error, depth px (the real frame)
  max_predicted_rot_deg: 7.0     # the confirmed surface must pin the rotation to this SD (uncertainty.py)
  max_predicted_trans_mm: .inf
  silhouette_margin_mm: 2.0      # at least 2 px (was 2 px on every grid: too thin at 1920x1080, 7 px there)
  max_incidence_deg: 70.0
  max_rival_ratio: 0.9           # refuse when a distinct pose has 90 % of the pose's depth-confirmed pixels (rivals.py)
  max_motion_deg: 20.0           # tracking: only rivals this close to the previous frame's pose compete
  max_motion_mm: 30.0
