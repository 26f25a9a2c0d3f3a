"""`kneenav bench segmentation`: inference speed per runtime, and accuracy on a simulated cohort.

1. Speed: frames per second of UNet11 inference at the default input size (assets_config
   segmentation.yaml: the first search-space input size, 16 and 32 decoder filters) for eager
   PyTorch (NCHW), channels-last, torch.compile (inductor) on channels-last, ONNX Runtime and
   bfloat16 on channels-last (``lib/segmentation/runtime.py``), in one run,
   ``repeats`` timed batches each after warm-up; the output difference against eager (max
   absolute probability difference, share of pixels whose class differs).
2. Per bone, by training variant: UNet11 trained on simulated knee frames (``sim.knee_views``;
   ground-truth labels) of three subjects and tested on a fourth, held out: whole frames with the
   thesis's CE + Dice, with class-weighted CE, knee-ROI crops (two-pass prediction), both; at the
   demo's input size and at the full preset's (256x320), in one run.
3. Accuracy: the test sessions' ``bone_masks`` medians (IoU, Dice per bone, against the
   simulator's ground truth) of a data root where the segmentation stage has run (``kneenav demo``
   makes one), beside the thesis's numbers on real unseen knees.
"""

from __future__ import annotations

import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
THESIS = {"femur": "IoU 0.794 / 0.854, Dice 0.885 / 0.921", "tibia": "IoU 0.610 / 0.689, Dice 0.758 / 0.816"}


def _time(fn, x, repeats: int) -> list[float]:
    import torch

    with torch.inference_mode():
        for _ in range(2):
            fn(x)
        out = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn(x)
            out.append(time.perf_counter() - t)
    return out


def speed_rows(input_size: tuple[int, int], batch: int, repeats: int, progress=print) -> list[dict]:
    import torch

    from kneenav_pipeline.lib.segmentation.model import UNet11

    rows = []
    torch.manual_seed(0)
    x = torch.randn(batch, 3, *input_size)
    for filters in (16, 32):
        model = UNet11(num_filters=filters).eval()
        with torch.inference_mode():
            ref = model.probabilities(model(x))
        variants = [("eager (NCHW)", model, x)]
        cl_model = UNet11(num_filters=filters).eval()
        cl_model.load_state_dict(model.state_dict())
        cl_model = cl_model.to(memory_format=torch.channels_last)
        x_cl = x.contiguous(memory_format=torch.channels_last)
        variants.append(("channels-last", cl_model, x_cl))
        try:
            compiled = torch.compile(cl_model, dynamic=False)
            variants.append(("torch.compile + channels-last", compiled, x_cl))
        except Exception as e:  # noqa: BLE001  (recorded in the table, not hidden)
            rows.append({"filters": filters, "runtime": "torch.compile", "note": f"unavailable: {e}"})
        from kneenav_pipeline.lib.segmentation.runtime import Bf16Model, OnnxModel

        try:
            variants.append(("ONNX Runtime", OnnxModel(model, input_size), x))
        except Exception as e:  # noqa: BLE001  (recorded in the table, not hidden)
            rows.append({"filters": filters, "runtime": "ONNX Runtime", "note": f"unavailable: {e}"})
        variants.append(("bfloat16 + channels-last", Bf16Model(model), x))
        for name, m, inp in variants:
            progress(f"{filters} filters, {name}")
            try:
                secs = _time(lambda t: m(t), inp, repeats)
            except Exception as e:  # noqa: BLE001
                rows.append({"filters": filters, "runtime": name, "note": f"failed: {str(e).splitlines()[0]}"})
                continue
            with torch.inference_mode():
                prob = model.probabilities(m(inp)).contiguous()
            fps = [batch / s for s in secs]
            rows.append({"filters": filters, "runtime": name,
                         "frames/s median (IQR)": f"{np.median(fps):.2f} ({np.percentile(fps, 25):.2f}-"
                                                  f"{np.percentile(fps, 75):.2f})",
                         "ms/frame median": 1000 * np.median(secs) / batch,
                         "speed-up vs eager": None,
                         "max |dp| vs eager": float((prob - ref).abs().max()),
                         "class differs (% px)": 100 * float((prob.argmax(1) != ref.argmax(1)).float().mean())})
        eager = next(r["ms/frame median"] for r in rows if r.get("filters") == filters and r["runtime"].startswith("eager"))
        for r in rows:
            if r.get("filters") == filters and "ms/frame median" in r:
                r["speed-up vs eager"] = eager / r["ms/frame median"]
    return rows


# (name, input size, TrainConfig overrides): the thesis's recipe first, the pipeline's default last
VARIANTS = (("whole frame, CE + Dice (thesis)", (96, 128), {}),
            ("whole frame, class-weighted CE + Dice", (96, 128), {"class_weights": "inverse_sqrt"}),
            ("knee ROI, CE + Dice", (96, 128), {"roi_share": 0.75}),
            ("knee ROI, class-weighted CE + Dice", (96, 128), {"roi_share": 0.75, "class_weights": "inverse_sqrt"}),
            ("whole frame, CE + Dice (thesis)", (256, 320), {}),
            ("knee ROI, class-weighted CE + Dice", (256, 320), {"roi_share": 0.75, "class_weights": "inverse_sqrt"}))


def variant_rows(frames_per_subject: int = 12, epochs: int = 12, frame_hw: tuple[int, int] = (360, 640),
                 work: Path | None = None, progress=print) -> list[dict]:
    """Train every variant of ``VARIANTS`` on subjects 1-3 of a procedural cohort and test it on
    subject 4 (held out): ``frames_per_subject`` frames spread over a 10 s session at ``frame_hw``
    (H, W) px, 87 deg; per bone the median (IQR) IoU and Dice over the test frames that show it."""
    import tempfile

    import cv2

    from kneenav_pipeline.lib.camera import Intrinsics
    from kneenav_pipeline.lib.segmentation.metrics import iou_dice
    from kneenav_pipeline.lib.images import read_rgb
    from kneenav_pipeline.lib.segmentation.config import Sample, TrainConfig
    from kneenav_pipeline.lib.segmentation.predict import predict
    from kneenav_pipeline.lib.segmentation.train import train_model
    from kneenav_pipeline.sim.bones import procedural_knee
    from kneenav_pipeline.sim.knee_views import knee_color_frames

    H, W = frame_hw
    intr = Intrinsics.from_hfov(W, H, 69)         # the D435's color field of view
    work = Path(work or tempfile.mkdtemp(prefix="kneenav-seg-bench-"))
    subjects = {}
    for k in range(4):
        femur, tibia = procedural_knee(100 + k, "left" if k % 2 else "right", "F" if k in (1, 2) else "M")
        times = np.linspace(0.0, 10.0, frames_per_subject, endpoint=False)
        samples = []
        for i, (rgb, lab) in enumerate(knee_color_frames(femur, tibia, 100 + k, times, intr)):
            path = work / f"s{k}_{i:03d}.png"
            cv2.imwrite(str(path), rgb[..., ::-1])
            samples.append(Sample(path, lab, f"s{k}/{i}"))
        subjects[k] = samples
        progress(f"rendered subject {k + 1}/4 ({frames_per_subject} frames at {W}x{H})")
    train = [x for k in (0, 1, 2) for x in subjects[k]]
    test = subjects[3]
    images = [read_rgb(s.image) for s in test]
    ratio = np.median([(s.label == 2).sum() / max(1, (s.label == 1).sum()) for s in test])
    rows = []
    for name, size, over in VARIANTS:
        cfg = TrainConfig(epochs=epochs, learning_rate=1e-3, decoder_filters=16, input_size=size, batch_size=4,
                          seed=0, **over)
        res = train_model(train, cfg, log=lambda m: None)
        t = time.perf_counter()
        preds = predict(res.model, images, cfg.input_size, roi=cfg.roi())
        ms = 1000 * (time.perf_counter() - t) / len(images)
        scores = np.array([[v for c in (1, 2) for v in iou_dice(p, s.label)[c]] for p, s in zip(preds, test)], float)
        row = {"variant": name, "input": f"{size[0]}x{size[1]}", "train s": res.seconds,
               "inference ms/frame": ms}
        for j, bone in enumerate(("femur", "tibia")):
            iou, dice = scores[:, 2 * j], scores[:, 2 * j + 1]
            iou, dice = iou[~np.isnan(iou)], dice[~np.isnan(dice)]
            row[f"{bone} IoU median (IQR)"] = (f"{np.median(iou):.3f} ({np.percentile(iou, 25):.3f}-"
                                               f"{np.percentile(iou, 75):.3f})") if len(iou) else "-"
            row[f"{bone} Dice median"] = float(np.median(dice)) if len(dice) else float("nan")
        rows.append(row)
        progress(f"{name} at {size}: femur {row['femur IoU median (IQR)']}, tibia {row['tibia IoU median (IQR)']}")
    for r in rows:
        r["test tibia/femur area (median)"] = float(ratio)
    return rows


def accuracy_rows(data_root: Path) -> list[dict]:
    import pandas as pd

    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import load_manifest

    layout = DataLayout(data_root)
    rows = []
    for s in layout.session_keys():
        m = load_manifest(layout.manifest_path(s))
        path = layout.table_path("bone_masks", s)
        if m.role != "test" or not path.exists():
            continue
        t = pd.read_parquet(path)
        for bone in ("femur", "tibia"):
            if f"iou_{bone}" not in t:
                continue
            iou, dice = t[f"iou_{bone}"].dropna(), t[f"dice_{bone}"].dropna()
            rows.append({"session": s, "subject": m.subject, "bone": bone, "frames": len(iou),
                         "IoU median (IQR)": f"{iou.median():.3f} ({iou.quantile(.25):.3f}-{iou.quantile(.75):.3f})",
                         "Dice median": f"{dice.median():.3f}", "reference": str(t["reference"].dropna().iloc[0]),
                         "model": str(t["model_version"].iloc[0]), "thesis (2 real unseen knees)": THESIS[bone]})
    return rows


def run(seconds: float | None = None, repeats: int = 5, results: Path = RESULTS, data: str | None = None,
        batch: int = 4, progress=print) -> str:
    import pandas as pd
    import torch

    from kneenav_pipeline.config import load_stage_params

    seg = load_stage_params("segmentation")
    input_size = tuple(seg.search_space.input_size[0])
    speed = speed_rows(input_size, batch, repeats, progress)
    t0 = time.perf_counter()
    variants = variant_rows(progress=progress)
    variants_s = time.perf_counter() - t0
    root = Path(data or os.environ.get("KNEENAV_DATA") or REPO / "data" / "demo")
    acc = accuracy_rows(root) if root.is_dir() else []
    parts = [
        "## Segmentation (`kneenav bench segmentation`)",
        "",
        f"Command: `kneenav bench segmentation --repeats {repeats}`; date {date.today()}; machine: "
        f"{platform.machine()} with {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), device cpu.",
        "",
        f"### Inference speed: UNet11 at {input_size[0]}x{input_size[1]} (the default input size), batches of "
        f"{batch}, {repeats} timed batches after 2 warm-ups",
        "",
        pd.DataFrame(speed).to_markdown(index=False, floatfmt=".3g"),
        "",
        "Output difference: maximum absolute difference of the softmax probabilities against eager, and the "
        "share of pixels whose argmax class differs.",
        "",
        "### Per bone, by training variant (held-out subject)",
        "",
        f"Procedural subjects 1-3 train, subject 4 tests (never seen): 12 frames each over a 10 s simulated "
        f"session at 640x360 (the demo's color size; the full preset's 1920x1080 would take hours to render and "
        f"train here), simulator ground-truth labels; 12 epochs, batch 4, learning rate 1e-3, 16 decoder "
        f"filters, random initialisation, seed 0; {variants_s / 60:.0f} min for all. Input 256x320 is the full "
        f"preset's input size (the largest these 2 cores train in minutes), 96x128 the demo's. ROI: 75 % of the "
        f"training images are knee crops; prediction segments the whole frame, then the crop around the bones "
        f"found (`lib/segmentation/roi.py`). Inference ms/frame includes both passes. Thesis (two real unseen "
        f"knees, ImageNet VGG11): femur {THESIS['femur']}, tibia {THESIS['tibia']}.",
        "",
        pd.DataFrame(variants).to_markdown(index=False, floatfmt=".3g"),
        "",
        f"### Accuracy on a simulated cohort (test sessions of `{root}`)",
        "",
    ]
    if acc:
        parts += [pd.DataFrame(acc).to_markdown(index=False), "",
                  "Trained at demo scale on 2 CPU cores (`kneenav demo`: leave-one-subject-out search, final "
                  "model on the train-role subjects, tested on the unseen subject); random initialisation "
                  "(no ImageNet weights can be downloaded here). The thesis's numbers are on real cadaver "
                  "knees with ImageNet VGG11 weights: not the same task, shown for scale."]
    else:
        parts += [f"No test session with bone masks under {root}: run `kneenav demo` first."]
    md = "\n".join(parts) + "\n"
    write_results_section(results, "segmentation", md)
    return md
