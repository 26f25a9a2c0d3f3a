"""Manual bone labels: PNG masks (0 background, 1 femur, 2 tibia) or COCO polygon JSON.

Files in ``labels/manual/<session>/`` are named by the recording's color frame number
(``000121.png``), the identity of a frame whatever fps the ingest uses; a COCO file (any
``*.json`` there, as exported by CVAT, Label Studio or Roboflow) names its images the same way
(the number in ``file_name``) with categories called femur and tibia.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import InputError

LABEL_OF = {"femur": 1, "tibia": 2}


def read_mask_png(path: Path) -> np.ndarray:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None or m.ndim != 2:
        raise InputError(f"label {path} is not a single-channel PNG mask")
    if m.max() > 2:
        raise InputError(f"label {path} has value {int(m.max())}; expected 0 background, 1 femur, 2 tibia")
    return m.astype(np.uint8)


def _frame_number(name: str, where: Path) -> int:
    m = re.search(r"(\d+)(?=\.[A-Za-z]+$)", Path(name).name)
    if not m:
        raise InputError(f"{where}: image {name!r} has no frame number in its name")
    return int(m.group(1))


def read_coco(path: Path) -> dict[int, np.ndarray]:
    """{color frame number: (H,W) uint8 mask} from a COCO instances JSON with polygon segmentations."""
    import cv2

    try:
        coco = json.loads(Path(path).read_text())
        images = {im["id"]: im for im in coco["images"]}
        cats = {c["id"]: c["name"].strip().lower() for c in coco["categories"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"COCO labels {path} cannot be read: {e}") from None
    unknown = sorted(set(cats.values()) - set(LABEL_OF))
    if unknown:
        raise InputError(f"COCO labels {path}: unknown categories {unknown} (expected femur, tibia)")
    masks = {im_id: np.zeros((int(im["height"]), int(im["width"])), np.uint8) for im_id, im in images.items()}
    for ann in coco.get("annotations", []):
        seg = ann.get("segmentation")
        if not isinstance(seg, list):
            raise InputError(f"COCO labels {path}: annotation {ann.get('id')} is RLE; export polygons")
        mask = masks[ann["image_id"]]
        for poly in seg:
            pts = np.asarray(poly, np.float64).reshape(-1, 2)
            cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], LABEL_OF[cats[ann["category_id"]]])
    return {_frame_number(images[i]["file_name"], path): m for i, m in masks.items()}


def read_manual_labels(folder: Path) -> dict[int, Path | np.ndarray]:
    """Manual labels of a session: {color frame number: PNG path or decoded COCO mask}."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    out: dict[int, Path | np.ndarray] = {}
    for p in sorted(folder.glob("*.png")):
        out[_frame_number(p.name, folder)] = p
    for p in sorted(folder.glob("*.json")):
        out.update(read_coco(p))
    return out


def load_label(value: Path | np.ndarray) -> np.ndarray:
    return value if isinstance(value, np.ndarray) else read_mask_png(value)
