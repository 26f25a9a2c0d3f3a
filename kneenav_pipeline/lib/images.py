"""Frames as images: the one reader of the RGB frames every stage writes (PNG or JPEG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError


def read_rgb(path: Path) -> np.ndarray:
    """(H,W,3) uint8 RGB of an image file (PNG/JPEG; OpenCV reads BGR, flipped here); InputError
    naming the file when it cannot be read as an image."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"frame {path} cannot be read as an image")
    return np.ascontiguousarray(bgr[..., ::-1])
