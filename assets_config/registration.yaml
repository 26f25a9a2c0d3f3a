# Bone point clouds and registration to the pre-operative models
voxel_mm: 2.0
inlier_threshold_mm: 2.0
thesis_min_inlier_ratio: 0.8     # thesis: success when >= 80% of points lie within 2 mm
min_points: 200
depth_range_mm: [150.0, 1000.0]
tracking: true
seed: 0
success_test:                    # Registration.success (the thesis rule stays as thesis_success); kneenav bench confidence
  min_support: 0.4               # scene points within inlier_threshold_mm of the posed model (leaks tolerated)
  max_violation_ratio: 0.01      # posed-model pixels where the depth image sees through the model
  max_violation_ratio_cloud_only: 0.05   # the same for a frame without a depth image (evidence: the points alone)
  min_consistent_ratio: 0.2      # posed-model pixels whose measured depth agrees with the model
  min_tested_pixels: 50
  tol_mm: 1.5                    # + 2 sigma(z) of the 5x5-median depth
  silhouette_margin_px: 2
  max_incidence_deg: 70.0
  max_rival_ratio: 0.9           # refuse when a distinct pose has 90 % of the pose's depth-confirmed pixels (rivals.py)
  max_motion_deg: 20.0           # tracking: only rivals this close to the previous frame's pose compete
  max_motion_mm: 30.0
