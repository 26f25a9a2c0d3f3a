# Ingest: recording -> frames @ fps (FFmpeg) + matched depth -> marker poses -> inpainted frames
frames:
  fps: 10.0
  image_format: png     # png | jpg
  jpeg_quality: 95
marker_poses:
  dictionary: null      # null: from the session manifest
  size_mm: null         # null: from the session manifest
  max_reprojection_px: 3.0
inpainted_frames:
  method: telea         # telea | ns (cv2.inpaint)
  margin_px: 6
  radius_px: 5
