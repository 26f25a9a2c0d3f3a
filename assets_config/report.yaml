contact_sheet_frames: 12
