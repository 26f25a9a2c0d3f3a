"""The ``kneenav`` command's parser and dispatch (the verbs live in :mod:`.verbs`, :mod:`.bench`,
:mod:`.bop`, :mod:`.sensor`, :mod:`.demo`, :mod:`.predict`, :mod:`.export`). Thin by design.

Bad input prints one line (``kneenav: error: ...``) and exits 2; ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ..lib.errors import KneeNavError
from . import verbs
from .bench import BENCHES, cmd_bench
from .bop import add_parsers as add_bop_parsers
from .bop import cmd_bop, cmd_bop_eval
from .export import add_parsers as add_export_parsers
from .export import cmd_export
from .predict import add_parsers as add_predict_parsers
from .predict import cmd_predict
from .sensor import add_parsers as add_sensor_parsers
from .sensor import cmd_sensor_quality


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--data", metavar="DIR", default=argparse.SUPPRESS,
                   help="data root (default: $KNEENAV_DATA or ./data)")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return p


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    parser = argparse.ArgumentParser(prog="kneenav", parents=[common],
                                     description="KneeNav: markerless surgical navigation pipeline for TKA")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("demo", parents=[common],
                       help="simulate a small cohort, materialize everything, print results (default --data data/demo)")
    p.add_argument("--json", metavar="PATH", help="also write the result table as JSON")
    p.add_argument("--results", metavar="PATH", help="also write the run as the demo section of this RESULTS.md")
    p.add_argument("--subjects", type=int, default=None)
    p.add_argument("--seconds", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("simulate", parents=[common], help="write simulated sessions in the RealSense format")
    p.add_argument("--out", metavar="DATA", help="data root to write (default: --data)")
    p.add_argument("--subjects", type=int, default=None)
    p.add_argument("--seconds", type=float, default=None)
    p.add_argument("--preset", choices=["ci", "demo", "full"], default="full")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["bag", "db3"], default=None)
    p.add_argument("--sdk-trailer", action="store_true", help="imitate SDK-recorded bags (depth-units trailer)")
    p.add_argument("--real-bones", metavar="DIR", help="folder of real bone meshes (e.g. ../shared/data/bones)")
    p.add_argument("--scene", choices=["knee", "wall", "dry-femur"], default=None,
                   help="knee (default), a matte wall, or the thesis's dry-femur floor setup")
    p.add_argument("--distance-mm", type=float, default=None, help="wall: the camera's distance (default 1740)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any simulate parameter, e.g. sensor.depth_width=640 (repeatable; YAML values)")

    add_sensor_parsers(sub, common)

    p = sub.add_parser("sessions", parents=[common], help="list or add sessions")
    ssub = p.add_subparsers(dest="sessions_verb", required=True)
    ssub.add_parser("list", parents=[common], help="list sessions and their manifests")
    a = ssub.add_parser("add", parents=[common], help="add a recording with its manifest")
    a.add_argument("recording")
    a.add_argument("--session", help="session key (default: the recording's file name)")
    a.add_argument("--subject", required=True)
    a.add_argument("--side", choices=["left", "right"], required=True)
    a.add_argument("--role", choices=["train", "validation", "test"], required=True)
    a.add_argument("--sex", choices=["F", "M", "unknown"], default="unknown")
    a.add_argument("--sensor", default="D435")
    a.add_argument("--femur", required=True, help="pre-op femur mesh (PLY/STL/OBJ)")
    a.add_argument("--tibia", required=True, help="pre-op tibia mesh (PLY/STL/OBJ)")
    a.add_argument("--units", choices=["mm", "m"], default="mm", help="units of the pre-op meshes")
    a.add_argument("--landmarks", help="model-frame landmark file")
    a.add_argument("--femur-markers", default="1", help="comma-separated ArUco ids on the femur")
    a.add_argument("--tibia-markers", default="2", help="comma-separated ArUco ids on the tibia")
    a.add_argument("--marker-dictionary", default="DICT_4X4_50")
    a.add_argument("--marker-size-mm", type=float, default=20.0)
    a.add_argument("--copy", action="store_true", help="copy the recording into raw/ (the sensor watches it)")

    p = sub.add_parser("materialize", parents=[common], help="materialize assets through Dagster")
    p.add_argument("--session", action="append", default=[], metavar="KEY")
    p.add_argument("--all", action="store_true", help="every session with a manifest")
    p.add_argument("--select", metavar="ASSETS", help="comma-separated asset keys (default: all)")
    p.add_argument("--preset", choices=["ci", "demo"], default=None, help="parameter preset")
    p.add_argument("--strict", action="store_true",
                   help="exit 3 when a WARN check fails too (ERROR checks always do)")

    p = sub.add_parser("ui", parents=[common], help="the Dagster UI on 127.0.0.1")
    p.add_argument("--port", type=int, default=3000)
    p.add_argument("--preset", choices=["ci", "demo"], default=None)

    p = sub.add_parser("daemon", parents=[common],
                       help="the Dagster daemon alone (sensor, schedule, run queue) for a headless server")
    p.add_argument("--preset", choices=["ci", "demo"], default=None)

    p = sub.add_parser("bench", parents=[common], help="benchmarks against the named baselines")
    p.add_argument("what", choices=BENCHES)
    p.add_argument("--seconds", type=float, default=None, help="length of the simulated input (ingest: 3)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats of each side (default 5; confidence: views per cell)")
    p.add_argument("--results", default=None, help="RESULTS.md to update (default benchmarks/RESULTS.md)")
    p.add_argument("--frames", type=int, default=None, help="floor: frames to register (default 40)")
    p.add_argument("--json", default=None, metavar="PATH", help="floor: also write the medians as JSON")
    p.add_argument("--preset", choices=["ci", "demo"], default=None,
                   help="landmarks: the parameter preset the root was made with (default: demo for a demo root)")
    p.add_argument("--train-subjects", type=int, default=None, metavar="N",
                   help="landmarks: simulate N more training subjects into a scratch copy of the root")

    p = sub.add_parser("results", parents=[common], help="the result table of a data root")
    p.add_argument("--json", metavar="PATH", help="write JSON here ('-' for stdout)")

    add_predict_parsers(sub, common)
    add_bop_parsers(sub, common)
    add_export_parsers(sub, common)

    p = sub.add_parser("config", parents=[common], help="validate assets_config/*.yaml")
    p.add_argument("config_verb", choices=["validate"])
    p.add_argument("--dir", default=None, help="config folder (default: the project's assets_config)")
    return parser


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(args)


VERBS = {"sensor-quality": cmd_sensor_quality, "bop": cmd_bop, "bop-eval": cmd_bop_eval, "demo": cmd_demo,
         "simulate": verbs.cmd_simulate, "sessions": verbs.cmd_sessions, "materialize": verbs.cmd_materialize,
         "ui": verbs.cmd_ui, "daemon": verbs.cmd_daemon, "bench": cmd_bench, "results": verbs.cmd_results,
         "config": verbs.cmd_config, "predict": cmd_predict, "export": cmd_export}


def _one_line_warnings(show):
    """A ``warnings.showwarning`` that prints the reader's warnings (truncated file, assumed depth
    units) as one ``kneenav: warning:`` line and leaves every other warning to ``show``."""
    from ..lib.recording import RecordingWarning

    def showwarning(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, RecordingWarning):
            print(f"kneenav: warning: {message}", file=sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)
    return showwarning


def main(argv: list[str] | None = None) -> int:
    import warnings

    parser = build_parser()
    args = parser.parse_args(argv)
    debug = getattr(args, "debug", False)
    if getattr(args, "data", None):
        os.environ["KNEENAV_DATA"] = str(Path(args.data).expanduser().absolute())
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warnings(warnings.showwarning)
            return VERBS[args.verb](args)
    except KneeNavError as e:
        if debug:
            raise
        print(f"kneenav: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("kneenav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
