contact_sheet_frames: 12
view_3d_frame: null  # the first 3D view's frame per bone; null: the best accepted registration (the second: median RMSE)
