"""`kneenav bench segmentation-speed`: segmentation inference per runtime at equal output.

1. Random weights (``segmentation.speed_rows``): UNet11 at the default input size, 16 and 32
   decoder filters, eager PyTorch, channels-last, torch.compile, ONNX Runtime and bfloat16, without
   the variants' training of ``bench segmentation`` (about 20 minutes on 2 cores). Random weights
   leave most pixels near a tie between classes, so this part overstates how often a runtime's
   rounding changes a class.
2. The trained model (where ``--data`` names a root where ``kneenav demo`` or the segmentation
   stage ran): its latest ``segmentation_model`` over the test sessions' inpainted frames, through
   ``predict`` as ``bone_masks`` calls it (both passes of the knee region of interest), per
   runtime: ms a frame and the share of pixels (and of bone pixels) whose class differs from eager
   float32's. This is the agreement the issue's "equal output" (>= 99.9 %) is judged on.
3. A training step per precision (float32, bfloat16 mixed precision) at the demo's and the
   default input size, as ``train_model`` runs them.
"""

from __future__ import annotations

import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section

from benchmarks.segmentation import RESULTS, speed_rows

TRAINED_RUNTIMES = ("eager", "onnxruntime", "bf16")


def training_rows(input_sizes, batch: int, repeats: int, progress=print) -> list[dict]:
    """ms per training step (forward, loss, backward, Adam) of UNet11 with 16 decoder filters in each
    precision ``train_model`` knows, as it runs them (bf16: autocast on channels-last, float32 loss
    and weights), on the same random batch; and the loss after the same ``repeats`` + 2 steps."""
    import contextlib

    import torch

    from kneenav_pipeline.lib.segmentation.train import dice_ce_loss
    from kneenav_pipeline.lib.segmentation.model import UNet11

    rows = []
    for size in input_sizes:
        for precision in ("fp32", "bf16"):
            progress(f"training step {size[0]}x{size[1]}, {precision}")
            torch.manual_seed(0)
            model = UNet11(num_filters=16)
            x, y = torch.randn(batch, 3, *size), torch.randint(0, 3, (batch, *size))
            if precision == "bf16":
                model, x = model.to(memory_format=torch.channels_last), x.contiguous(memory_format=torch.channels_last)
            opt = torch.optim.Adam(model.parameters(), lr=1e-3)
            secs = []
            for k in range(repeats + 2):
                t = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                with (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16"
                      else contextlib.nullcontext()):
                    logits = model(x)
                loss = dice_ce_loss(logits.float(), y, 3)
                loss.backward()
                opt.step()
                if k >= 2:
                    secs.append(time.perf_counter() - t)
            rows.append({"input": f"{size[0]}x{size[1]}", "precision": precision,
                         "ms/step median (IQR)": f"{1000 * np.median(secs):.0f} ({1000 * np.percentile(secs, 25):.0f}-"
                                                 f"{1000 * np.percentile(secs, 75):.0f})",
                         "ms/step median": 1000 * np.median(secs), "loss after the steps": float(loss.detach())})
        fp32 = rows[-2]["ms/step median"]
        for r in rows[-2:]:
            r["speed-up vs fp32"] = fp32 / r["ms/step median"]
    return rows


def trained_rows(data: str, frames: int = 24, repeats: int = 5, progress=print) -> tuple[list[dict], str]:
    """Rows of part 2 and a sentence naming the inputs; ([], reason) where ``data`` has no model."""
    from kneenav_pipeline.lib.discovery import latest_model_version
    from kneenav_pipeline.lib.images import read_rgb
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import load_manifest
    from kneenav_pipeline.lib.segmentation.predict import predict
    from kneenav_pipeline.lib.segmentation.train import load_checkpoint

    layout = DataLayout(Path(data))
    version = latest_model_version(layout, "segmentation")
    if version is None:
        return [], f"{data} has no trained segmentation model: part 2 not run"
    model, cfg, _ = load_checkpoint(layout.model_dir("segmentation", version), "cpu")
    tests = [s for s in layout.session_keys() if load_manifest(layout.manifest_path(s)).role == "test"]
    paths = sorted(p for s in tests for p in layout.asset_dir("inpainted_frames", s).rglob("*.png"))
    if not paths:
        return [], f"{data} has no inpainted frames of a test session: part 2 not run"
    pick = np.linspace(0, len(paths) - 1, min(frames, len(paths))).round().astype(int)
    images = [read_rgb(paths[k]) for k in pick]
    roi = cfg.roi()
    rows, ref = [], None
    for runtime in TRAINED_RUNTIMES:
        progress(f"trained model, {runtime}")
        predict(model, images[:2], cfg.input_size, roi=roi, runtime=runtime)      # warm-up, and the export
        secs = []
        for _ in range(repeats):
            t = time.perf_counter()
            masks = predict(model, images, cfg.input_size, roi=roi, runtime=runtime)
            secs.append((time.perf_counter() - t) / len(images))
        ref = masks if ref is None else ref
        differs = np.mean([np.mean(a != b) for a, b in zip(masks, ref)])
        bone = sum(int(np.sum((a != b) & ((a > 0) | (b > 0)))) for a, b in zip(masks, ref))
        bone_px = sum(int(np.sum((a > 0) | (b > 0))) for a, b in zip(masks, ref))
        rows.append({"runtime": runtime, "ms/frame median (IQR)": f"{1000 * np.median(secs):.1f} "
                     f"({1000 * np.percentile(secs, 25):.1f}-{1000 * np.percentile(secs, 75):.1f})",
                     "ms/frame median": 1000 * np.median(secs), "speed-up vs eager": None,
                     "class differs (% px)": 100 * differs,
                     "class differs (% of bone px)": 100 * bone / max(1, bone_px)})
    for r in rows:
        r["speed-up vs eager"] = rows[0]["ms/frame median"] / r["ms/frame median"]
    h, w = images[0].shape[:2]
    what = (f"segmentation model {version} of `{data}` (input {cfg.input_size[0]}x{cfg.input_size[1]}, "
            f"{cfg.decoder_filters} decoder filters, knee-ROI second pass), {len(images)} inpainted frames "
            f"({w}x{h}) of the test sessions {', '.join(tests)}, {repeats} timed passes after a warm-up")
    return rows, what


def run(seconds: float | None = None, repeats: int = 5, results: Path = RESULTS, batch: int = 4,
        data: str | None = None, progress=print) -> str:
    import pandas as pd
    import torch

    from kneenav_pipeline.config import load_stage_params
    from kneenav_pipeline.lib.segmentation.runtime import cpu_has_native_bf16, resolve_runtime

    input_size = tuple(load_stage_params("segmentation").search_space.input_size[0])
    speed = speed_rows(input_size, batch, repeats, progress)
    demo_size = tuple(load_stage_params("segmentation", "demo").search_space.input_size[0])
    training = training_rows(sorted({demo_size, input_size}), 8, repeats, progress)
    data = data or os.environ.get("KNEENAV_DATA")
    trained, what = trained_rows(data, repeats=repeats, progress=progress) if data else ([], "no `--data` given: "
                                                                                              "part 2 not run")
    auto = resolve_runtime("auto", on_cpu=True)
    lines = [
        "## Segmentation inference speed (`kneenav bench segmentation-speed`)", "",
        f"Command: `kneenav bench segmentation-speed --repeats {repeats}" + (f" --data {data}" if data else "")
        + f"`; date {date.today()}; machine: {platform.machine()} with {os.cpu_count()} cores "
        f"(native bfloat16: {'yes' if cpu_has_native_bf16() else 'no'}), torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), device cpu. `segmentation.inference_runtime: auto` runs `{auto}` "
        "on this machine (`bone_masks`, `kneenav predict`).", "",
        "### The trained model on the pipeline's frames", "",
        what + ". Equal output is judged here: the share of pixels whose class differs from eager float32's.", ""]
    if trained:
        lines += [pd.DataFrame(trained).drop(columns=["ms/frame median"]).to_markdown(index=False, floatfmt=".3g"), ""]
    lines += [
        "### Random weights at the default input size", "",
        f"UNet11 at {input_size[0]}x{input_size[1]}, random weights, batches of {batch}, {repeats} timed batches "
        "after 2 warm-ups per runtime, in one run. Output difference: the maximum absolute difference of the softmax "
        "probabilities against eager, and the share of pixels whose argmax class differs (random weights leave most "
        "pixels near a tie, which overstates how often rounding changes a class).", "",
        pd.DataFrame(speed).to_markdown(index=False, floatfmt=".3g"), "",
        "### Training step by precision", "",
        f"UNet11, 16 decoder filters, a random batch of 8, CE + Dice, Adam; {repeats} timed steps after 2. "
        "`train_model` trains in bf16 where `segmentation.train_precision` / `landmarks.train_precision` is `auto` "
        f"and the CPU has native bfloat16 (here: {'yes' if cpu_has_native_bf16() else 'no'}).", "",
        pd.DataFrame(training).drop(columns=["ms/step median"]).to_markdown(index=False, floatfmt=".3g"), ""]
    md = "\n".join(lines)
    write_results_section(results, "segmentation-speed", md)
    return md
