"""BOP-format datasets, results, pose-error metrics and the pose-estimation pipeline (issue 10)."""
