"""`kneenav bench bop`: the pipeline as a general 6D pose estimator on the LM-O sample (thesis ch. 4).

For each mask source (oracle: the ground truth's visible masks; model: the UNet11 trained on
synthetic composites of the dataset's models over real photographs) and each method (the
project's ``register``; Open3D FPFH + RANSAC + ICP on the same masks): poses on every image that
has depth, written as BOP CSV under benchmarks/bop/ and scored by ``kneenav bop-eval``'s code.
AR is deterministic (seeded); time per image is the median over ``repeats`` runs with its range,
and the CSV is that median run's, so its ``time`` column is the table's time. The CSVs are named
as BOP's toolkit reads them (``METHOD_DATASET-SPLIT.csv``: ``kneenav-oracle_lmo-test.csv``), and
every run estimates the dataset's BOP19 targets (``test_targets_bop19.json``).
"""

from __future__ import annotations

import os
import platform
import time
from datetime import date
from pathlib import Path

from kneenav_pipeline.lib.results import write_results_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
LMO = REPO.parent / "shared" / "data" / "bop" / "lmo_sample" / "lmo"
ANCHORS = [("thesis entry, BOP 2019 (LM-O)", "0.394", "55.8 s"), ("Vidal-Sensors18, BOP 2019 (LM-O)", "0.582", "3.2 s")]


def run(seconds: float | None = None, repeats: int = 2, results: Path = RESULTS, data: str | None = None,
        progress=print) -> str:
    import numpy as np
    import pandas as pd

    from kneenav_pipeline.lib.bop.dataset import BopDataset
    from kneenav_pipeline.lib.bop.estimate import load_models
    from kneenav_pipeline.lib.bop.evaluate import evaluate
    from kneenav_pipeline.lib.bop.pipeline import run_bop
    from kneenav_pipeline.lib.bop.results import result_file_name, write_results_csv
    from kneenav_pipeline.lib.errors import InputError

    dataset = Path(data) if data else LMO
    if not dataset.is_dir():
        raise InputError(f"BOP dataset {dataset} is absent (../shared/data/bop/lmo_sample/lmo or --data)")
    ds = BopDataset(dataset)
    models = load_models(ds, sorted(ds.objects))     # meshes and raycasters once, for every run and score
    targets = ds.targets()
    out_dir = REPO / "benchmarks" / "bop"
    out_dir.mkdir(exist_ok=True)
    model_dir = out_dir / "masknet"          # trained once, then loaded (delete it to retrain)
    t_train = time.perf_counter()
    rows, per_object = [], []
    mask_iou = None
    for masks in ("oracle", "model"):
        for method in ("kneenav", "fpfh-ransac"):
            times, runs = [], []
            for rep in range(max(1, repeats)):
                ests, quality = run_bop(dataset, masks, method, model_dir=model_dir, models=models, targets=targets,
                                        log=progress)
                per_image = {(e.scene_id, e.im_id): e.time_s for e in ests}
                times.append(float(np.mean(list(per_image.values()))) if per_image else float("nan"))
                runs.append(ests)
                progress(f"{masks} masks, {method}, repeat {rep + 1}: {times[-1]:.1f} s/image")
            if masks == "model":
                mask_iou = quality
            # the CSV of the median run (the lower middle of an even count): its time column is the table's
            ests = runs[int(np.argsort(times)[(len(times) - 1) // 2])]
            for old in out_dir.glob(f"lmo_{masks}_{method}.csv"):
                old.unlink()                   # the name BOP's toolkit misread (method "lmo")
            csv = write_results_csv(out_dir / result_file_name(f"{method}-{masks}", dataset.resolve().name), ests)
            s = evaluate(ds, ests, models=models)
            t = pd.Series(times)
            rows.append({"masks": masks, "method": method, "AR": s.ar, "AR_VSD": s.ar_vsd, "AR_MSSD": s.ar_mssd,
                         "AR_MSPD": s.ar_mspd, "targets": s.targets,
                         "s/image, median run (range)": f"{t.iloc[int(np.argsort(times)[(len(times) - 1) // 2])]:.1f} "
                                                    f"({t.min():.1f}-{t.max():.1f})",
                         "results": f"`benchmarks/bop/{csv.name}`"})
            for o in s.per_object:
                per_object.append({"masks": masks, "method": method, **o})
    seconds_all = time.perf_counter() - t_train
    table = pd.DataFrame(rows)
    anchors = pd.DataFrame([{"masks": "-", "method": name, "AR": ar, "s/image, median run (range)": t}
                            for name, ar, t in ANCHORS])
    po = pd.DataFrame(per_object).pivot_table(index="obj_id", columns=["masks", "method"], values="AR_MSSD")
    po.columns = [f"AR_MSSD {m}/{k}" for m, k in po.columns]
    meta = ""
    if (model_dir / "checkpoint.json").is_file():
        import json

        info = json.loads((model_dir / "checkpoint.json").read_text())
        meta = (f"Mask network: UNet11 (the segmentation stage's TernausNet), {len(info.get('obj_ids', []))} objects + "
                f"background, input {info['config']['input_size']}, {info['config']['epochs']} epochs on "
                f"{info.get('synthetic_images')} synthetic composites over {len(info.get('backgrounds', []))} real "
                f"photographs (../shared/data/rgbd), trained in {info.get('train_seconds', float('nan')):.0f} s; "
                f"mean IoU on 40 held-out composites {info['metrics'].get('mean_iou', float('nan')):.3f}.")
    if mask_iou:
        vals = [v for v in mask_iou.values() if v == v]
        meta += (f" On the LM-O image its masks reach IoU {np.median(vals):.3f} median against the oracle masks "
                 f"(per object: {', '.join(f'{k[2]}: {v:.2f}' for k, v in sorted(mask_iou.items()))}).")
    lines = ["## BOP: LM-O sample (`kneenav bench bop`)", "",
             f"Command: `kneenav bench bop --repeats {max(1, repeats)}`; date {date.today()}; machine: "
             f"{platform.machine()} with {os.cpu_count()} cores; {seconds_all:.0f} s in all.",
             f"Inputs: {dataset} (scene 2; only image 3 has depth, so every method runs on that image's "
             f"{int(table['targets'].iloc[0])} BOP19 targets; VSD on the same). AR = mean of AR_VSD, AR_MSSD, "
             "AR_MSPD (BOP 2019). The anchors are whole-LM-O results from the BOP 2019 challenge, not this one "
             "image: they frame the scale, they are not a like-for-like comparison.", "",
             pd.concat([table, anchors], ignore_index=True).fillna("").to_markdown(index=False, floatfmt=".3f"), "",
             meta, "", "AR_MSSD per object:", "", po.to_markdown(floatfmt=".2f"), ""]
    md = "\n".join(lines)
    write_results_section(results, "bop", md)
    return md
