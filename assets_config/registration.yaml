# Bone point clouds and registration to the pre-operative models
voxel_mm: 2.0
inlier_threshold_mm: 2.0
thesis_min_inlier_ratio: 0.8     # thesis: success when >= 80% of points lie within 2 mm
min_points: 200
depth_range_mm: [150.0, 1000.0]
tracking: true
seed: 0
