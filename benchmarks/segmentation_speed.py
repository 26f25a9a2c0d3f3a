"""`kneenav bench segmentation-speed`: the first part of `kneenav bench segmentation` on its own,
UNet11 inference per runtime at equal output (``segmentation.speed_rows``: eager PyTorch,
channels-last, torch.compile, ONNX Runtime), without the variants' training (about 20 minutes on
2 cores) and the cohort's accuracy."""

from __future__ import annotations

import os
import platform
from datetime import date
from pathlib import Path

from kneenav_pipeline.lib.results import write_results_section

from benchmarks.segmentation import RESULTS, speed_rows


def run(seconds: float | None = None, repeats: int = 5, results: Path = RESULTS, batch: int = 4,
        progress=print) -> str:
    import pandas as pd
    import torch

    from kneenav_pipeline.config import load_stage_params

    input_size = tuple(load_stage_params("segmentation").search_space.input_size[0])
    speed = speed_rows(input_size, batch, repeats, progress)
    md = "\n".join([
        "## Segmentation inference speed (`kneenav bench segmentation-speed`)", "",
        f"Command: `kneenav bench segmentation-speed --repeats {repeats}`; date {date.today()}; machine: "
        f"{platform.machine()} with {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), device cpu.", "",
        f"UNet11 at {input_size[0]}x{input_size[1]} (the default input size), random weights, batches of {batch}, "
        f"{repeats} timed batches after 2 warm-ups per runtime, in one run. Output difference: the maximum absolute "
        "difference of the softmax probabilities against eager, and the share of pixels whose argmax class "
        "differs. `bone_masks` and `kneenav predict` use ONNX Runtime on the CPU "
        "(`segmentation.inference_runtime: auto`).", "",
        pd.DataFrame(speed).to_markdown(index=False, floatfmt=".3g"), ""])
    write_results_section(results, "segmentation-speed", md)
    return md
