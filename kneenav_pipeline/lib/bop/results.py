"""Pose estimates in the BOP results format (one CSV, as the BOP challenge takes them).

Header ``scene_id,im_id,obj_id,score,R,t,time``; ``R`` is the model-to-camera rotation as 9
space-separated numbers (row-major), ``t`` the translation as 3 (mm), ``time`` the seconds the
method spent on the whole image in the run that produced the row (the same on every row of an
image; -1 when unknown).

File name: BOP's toolkit reads ``METHOD_DATASET-SPLIT.csv`` (``kneenav-oracle_lmo-test.csv``):
the method is everything before the first underscore, so a method name has none
(:func:`result_file_name`, :func:`parse_result_name`).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclass
class Estimate:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_model: np.ndarray      # 4x4, mm
    time_s: float = -1.0


def result_file_name(method: str, dataset: str, split: str = "test") -> str:
    """``METHOD_DATASET-SPLIT.csv`` as BOP's toolkit parses it; ValueError on a name it would misread."""
    for what, value in (("method", method), ("dataset", dataset), ("split", split)):
        if not value or "_" in value:
            raise ValueError(f"BOP {what} name {value!r}: must be non-empty and hold no underscore")
    if "-" in dataset:
        raise ValueError(f"BOP dataset name {dataset!r}: a hyphen would be read as the split")
    return f"{method}_{dataset}-{split}.csv"


def parse_result_name(name: str) -> tuple[str, str, str]:
    """(method, dataset, split) of a results file name, read the way BOP's toolkit reads it
    (``scripts/eval_bop19_pose.py``: the name's ``_``-separated fields, the method first, then
    ``DATASET-SPLIT``); InputError where the toolkit would find no split."""
    stem = Path(name).name
    fields = stem[:-4].split("_") if stem.endswith(".csv") else []
    info = fields[1].split("-") if len(fields) > 1 else []
    if len(info) < 2 or not all([fields[0], info[0], info[1]]):
        raise InputError(f"{name}: BOP results are named METHOD_DATASET-SPLIT.csv "
                         f"(BOP's toolkit would read method {fields[0] if fields else stem!r} and no split)")
    return fields[0], info[0], info[1]


def write_results_csv(path: str | Path, estimates: list[Estimate]) -> Path:
    """Write the estimates atomically; returns the path."""
    import io

    from ..atomic import write_text_atomic

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(HEADER)
    for e in estimates:
        R, t = e.T_cam_model[:3, :3], e.T_cam_model[:3, 3]
        w.writerow([e.scene_id, e.im_id, e.obj_id, f"{e.score:.6f}", " ".join(f"{v:.8f}" for v in R.ravel()),
                    " ".join(f"{v:.6f}" for v in t), f"{e.time_s:.4f}"])
    return write_text_atomic(path, buf.getvalue())


def read_results_csv(path: str | Path) -> list[Estimate]:
    """The estimates of a BOP results CSV; a malformed row is an InputError naming its line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"BOP results {path} does not exist")
    out = []
    with path.open(newline="") as f:
        rows = csv.reader(f)
        header = next(rows, None)
        if header is None or [h.strip() for h in header] != HEADER:
            raise InputError(f"BOP results {path}: the header must be {','.join(HEADER)}, got {header}")
        for line, row in enumerate(rows, start=2):
            if not row:
                continue
            try:
                if len(row) != 7:
                    raise ValueError(f"{len(row)} fields")
                R = np.array(row[4].split(), float)
                t = np.array(row[5].split(), float)
                if R.size != 9 or t.size != 3:
                    raise ValueError(f"R has {R.size} values and t {t.size} (9 and 3 expected)")
                if not (np.isfinite(R).all() and np.isfinite(t).all()):
                    raise ValueError("non-finite pose")
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R.reshape(3, 3), t
                out.append(Estimate(int(row[0]), int(row[1]), int(row[2]), float(row[3]), T, float(row[6])))
            except ValueError as e:
                raise InputError(f"BOP results {path} line {line}: {e}") from None
    return out
