# Anatomical landmarks: labels, per-landmark U-Nets, predictions
band_width_px: 9
disc_radius_px: 8
seed: 0
trials: 4
