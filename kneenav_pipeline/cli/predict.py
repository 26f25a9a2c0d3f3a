"""``kneenav predict INPUT --out DIR``: the trained models applied to any footage (thin: parses,
opens, shows progress, prints the summary; the work is :mod:`..lib.footage`)."""

from __future__ import annotations

import sys

from ..lib.errors import InputError


def add_parsers(sub, common) -> None:
    p = sub.add_parser("predict", parents=[common],
                       help="segment bones and find landmarks in any video, image folder or RealSense file")
    p.add_argument("input", help="a video file (mp4, mov, mkv, avi, ...), a folder of png/jpg images, or a .bag/.db3")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (replaced atomically when it holds an "
                                                               "earlier prediction)")
    p.add_argument("--model", default="", metavar="NAME=VERSION,...",
                   help="segmentation=VERSION,landmarks=VERSION (a version under models/, or a folder; "
                        "landmarks=none to skip them); default: the newest of each")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second taken from a video or recording (10)")
    p.add_argument("--every", type=int, default=1, help="then keep every N-th frame (1)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--side", choices=["left", "right"], default=None,
                   help="the knee's side (landmark networks trained on right knees mirror a left one)")
    p.add_argument("--labels", metavar="DIR", help="label PNGs named like the masks: score IoU and Dice per bone")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--no-video", action="store_true", help="skip the overlay video")
    p.add_argument("--preset", choices=["ci", "demo"], default=None, help="parameter preset (landmark threshold)")


def parse_models(text: str) -> dict[str, str]:
    """{"segmentation": VERSION, "landmarks": VERSION} from ``segmentation=V,landmarks=W``."""
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        name, sep, version = item.partition("=")
        if not sep or name not in ("segmentation", "landmarks") or not version:
            raise InputError(f"--model {text!r}: give segmentation=VERSION and/or landmarks=VERSION")
        out[name] = version
    return out


def cmd_predict(args) -> int:
    from tqdm import tqdm

    from ..config import stage_params
    from ..lib.footage.inference import load_model_set
    from ..lib.landmarks.models import reading_options
    from ..lib.footage.reader import open_footage
    from ..lib.footage.run import check_out_dir, predict_footage
    from ..lib.layout import DataLayout, resolve_data_root

    wanted = parse_models(args.model)
    lp = stage_params("landmarks", args.preset)
    if args.batch_size < 1:
        raise InputError("--batch-size must be >= 1")
    check_out_dir(args.out)
    footage = open_footage(args.input, fps=args.fps, every=args.every)
    layout = DataLayout(resolve_data_root(getattr(args, "data", None)))
    models = load_model_set(layout, segmentation=wanted.get("segmentation"), landmarks=wanted.get("landmarks"),
                            device=args.device, landmark_options=reading_options(lp))
    print(f"kneenav predict: {footage.kind} {footage.path} at {footage.fps:g} fps"
          + (f", every {footage.every}" if footage.every > 1 else "")
          + f"; segmentation {models.segmentation_version}, landmarks {models.landmarks_version or 'none'}"
          + (f" ({models.landmarks.method}, {len(models.landmarks)} landmarks)" if models.landmarks else "")
          + f" on {models.device}", file=sys.stderr)
    with tqdm(total=footage.expected_frames, unit="frame", file=sys.stderr, dynamic_ncols=True,
              disable=None) as bar:
        run = predict_footage(footage, models, args.out, labels_dir=args.labels, batch_size=args.batch_size,
                              video=not args.no_video, progress=bar.update,
                              command="kneenav " + " ".join(sys.argv[1:]), side=args.side)
    for name, reason in run.skipped:
        print(f"kneenav predict: skipped {name}: {reason}", file=sys.stderr)
    print(f"{len(run.table)} frames in {run.seconds:.1f} s ({run.frames_per_s:.2f} frames/s) -> {run.out_dir}")
    if run.scores is not None:
        print(run.scores.to_markdown(index=False, floatfmt=".4f"))
    elif args.labels:
        print(f"no frame had a usable label in {args.labels}")
    return 0
