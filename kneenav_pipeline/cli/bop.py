"""The BOP verbs of the CLI: `kneenav bop` (estimate poses, write BOP CSV, print AR) and
`kneenav bop-eval` (score any BOP CSV the same way)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub, common) -> None:
    p = sub.add_parser("bop", parents=[common], help="6D poses on a BOP dataset: masks -> clouds -> register; "
                                                    "writes BOP CSV and prints AR")
    p.add_argument("--dataset", required=True, help="BOP dataset folder (models/, test/, test_targets_bop19.json)")
    p.add_argument("--masks", choices=["oracle", "model"], required=True,
                   help="instance masks from the ground truth, or from the segmentation network")
    p.add_argument("--out", required=True,
                   help="a folder (the CSV is named METHOD-MASKS_DATASET-SPLIT.csv there, as BOP's toolkit reads "
                        "it) or a .csv path named that way")
    p.add_argument("--targets-file", default=None, metavar="JSON",
                   help="BOP targets to estimate ({scene_id, im_id, obj_id, inst_count} list; default: the "
                        "dataset's test_targets_bop19.json where it has one; 'none': every annotated object)")
    p.add_argument("--method", choices=["kneenav", "fpfh-ransac"], default="kneenav",
                   help="kneenav: the project's register; fpfh-ransac: the Open3D baseline on the same masks")
    p.add_argument("--model", default=None, help="mask network folder (--masks model): loaded when it holds a "
                                                 "checkpoint, else trained there (default: <out>.masknet)")
    p.add_argument("--train-images", type=int, default=400, help="synthetic training images (default 400)")
    p.add_argument("--epochs", type=int, default=8, help="training epochs of the mask network (default 8; "
                                                          "about 30 min on 2 CPU cores)")
    p.add_argument("--input-size", type=int, nargs=2, default=[192, 256], metavar=("H", "W"),
                   help="network input size, multiples of 32 (default 192 256)")
    p.add_argument("--backgrounds", default=None,
                   help="folder of real photographs for the composites (default ../shared/data/rgbd)")

    p = sub.add_parser("bop-eval", parents=[common], help="score a BOP results CSV: AR_VSD, AR_MSSD, AR_MSPD")
    p.add_argument("--dataset", required=True)
    p.add_argument("--results", required=True, help="BOP CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--targets", choices=["depth", "all"], default="depth",
                   help="the BOP19 targets of images with depth (default), or all of them")


def format_scores(scores) -> str:
    import pandas as pd

    head = (f"AR {scores.ar:.3f}  (AR_VSD {scores.ar_vsd:.3f}, AR_MSSD {scores.ar_mssd:.3f}, "
            f"AR_MSPD {scores.ar_mspd:.3f})  on {scores.targets} targets in {scores.images} images "
            f"({scores.which_targets}); {scores.estimates} estimates; {scores.time_per_image_s:.2f} s/image")
    return head + "\n" + pd.DataFrame(scores.per_object).to_markdown(index=False, floatfmt=("g", "g", ".3f", ".3f", ".3f"))


def bop_output_path(out: Path, method: str, masks: str, dataset: Path, split: str = "test") -> Path:
    """The results CSV of ``--out``: inside a folder, ``METHOD-MASKS_DATASET-SPLIT.csv``; a ``.csv``
    path must itself be named so BOP's toolkit reads it (InputError otherwise)."""
    from ..lib.bop.results import parse_result_name, result_file_name
    from ..lib.errors import InputError

    if out.suffix == ".csv":
        parse_result_name(out.name)
        return out
    try:
        return out / result_file_name(f"{method}-{masks}", dataset.resolve().name, split)
    except ValueError as e:
        raise InputError(f"--out {out}: {e}; give a .csv path named METHOD_DATASET-SPLIT.csv") from None


def read_targets(dataset: Path, targets_file: str | None) -> list[dict] | None:
    """The targets ``--targets-file`` names (default: the dataset's test_targets_bop19.json where
    present; ``none``: None, every annotated object)."""
    from ..lib.bop.dataset import BopDataset

    if targets_file == "none":
        return None
    ds = BopDataset(dataset)
    if targets_file is None:
        return ds.targets() if (ds.root / "test_targets_bop19.json").is_file() else None
    return ds.targets(str(Path(targets_file).resolve()))


def cmd_bop(args: argparse.Namespace) -> int:
    from ..lib.bop.dataset import BopDataset
    from ..lib.bop.evaluate import evaluate
    from ..lib.bop.pipeline import run_bop
    from ..lib.bop.results import write_results_csv

    from ..lib.bop.pipeline import DEFAULT_BACKGROUNDS

    out = bop_output_path(Path(args.out), args.method, args.masks, Path(args.dataset))
    model = Path(args.model) if args.model else out.with_suffix(".masknet")
    targets = read_targets(Path(args.dataset), args.targets_file)
    estimates, quality = run_bop(args.dataset, args.masks, args.method, model_dir=model,
                                 train_images=args.train_images, epochs=args.epochs, input_size=args.input_size,
                                 backgrounds=Path(args.backgrounds) if args.backgrounds else DEFAULT_BACKGROUNDS,
                                 targets=targets, log=lambda m: print(f"bop: {m}", flush=True))
    print(f"wrote {write_results_csv(out, estimates)} ({len(estimates)} poses)")
    if args.masks == "model" and quality:
        vals = [v for v in quality.values() if v == v]
        print(f"mask IoU against the oracle masks: median {sorted(vals)[len(vals) // 2]:.3f} over {len(vals)} objects")
    print(format_scores(evaluate(BopDataset(args.dataset), estimates)))
    return 0


def cmd_bop_eval(args: argparse.Namespace) -> int:
    from ..lib.bop.dataset import BopDataset
    from ..lib.bop.evaluate import evaluate
    from ..lib.bop.results import read_results_csv

    print(format_scores(evaluate(BopDataset(args.dataset), read_results_csv(args.results), targets=args.targets)))
    return 0
