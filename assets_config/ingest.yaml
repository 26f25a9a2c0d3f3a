# Ingest: recording -> frames @ fps (FFmpeg) + matched depth -> marker poses -> inpainted frames
frames:
  fps: 10.0
  image_format: png     # png | jpg
  jpeg_quality: 95
marker_poses:
  dictionary: null      # null: from the session manifest
  size_mm: null         # null: from the session manifest
  max_reprojection_px: 3.0
  corner_refinement: auto   # auto (apriltag, then subpix for missed ids) | apriltag | subpix | contour
inpainted_frames:
  method: telea         # telea | ns (cv2.inpaint)
  margin_px: 6
  radius_px: 5
  plate_scale: 1.5          # plate edge / black-square edge (the print's white border)
  pin_search_scale: 2.2     # pin search zone edge / plate edge
  pin_max_saturation: 40    # HSV saturation (0-255) below which a pixel may be metal
