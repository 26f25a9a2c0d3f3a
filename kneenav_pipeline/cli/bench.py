"""``kneenav bench WHAT``: runs ``benchmarks/<what>.py`` of the source checkout, which writes its
section of benchmarks/RESULTS.md."""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

from ..lib.errors import KneeNavError

REPO_DIR = Path(__file__).resolve().parents[2]
BENCHES_DIR = REPO_DIR / "benchmarks"
BENCHES = ("bop", "confidence", "confidence-scene", "floor", "full-size", "ingest", "landmarks", "measures", "predict",
           "registration", "segmentation", "segmentation-speed", "throughput")


def load_bench(name: str):
    """The module ``benchmarks.<name>`` of the source checkout (benchmarks are not part of the
    wheel; the checkout's root goes on ``sys.path`` so that benches import each other)."""
    import importlib

    path = BENCHES_DIR / f"{name.replace('-', '_')}.py"
    if not path.is_file():
        raise KneeNavError(f"benchmark {path} not found: run kneenav bench from a source checkout")
    if str(REPO_DIR) not in sys.path:
        sys.path.insert(0, str(REPO_DIR))
    return importlib.import_module(f"benchmarks.{name.replace('-', '_')}")


def cmd_bench(args) -> int:
    bench = load_bench(args.what)
    kwargs = {"repeats": args.repeats}
    if args.seconds is not None:
        kwargs["seconds"] = args.seconds
    if args.results:
        kwargs["results"] = Path(args.results)
    accepted = inspect.signature(bench.run).parameters
    if getattr(args, "data", None) and "data" in accepted:
        kwargs["data"] = args.data      # benches that read a materialized data root
    for option, name in (("frames", "frames"), ("json", "json_path"), ("preset", "preset"),
                         ("train_subjects", "train_subjects")):
        if getattr(args, option, None) is not None:
            if name not in accepted:
                raise KneeNavError(f"kneenav bench {args.what} takes no --{option.replace('_', '-')}")
            kwargs[name] = getattr(args, option)
    md = bench.run(**kwargs, progress=lambda m: print(f"bench {args.what}: {m}", flush=True))
    print(md)
    return 0
