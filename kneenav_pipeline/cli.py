"""The ``kneenav`` command: parses arguments, calls lib/, sim/ or Dagster. Thin by design.

Bad input prints one line (``kneenav: error: ...``) and exits 2; ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .cli_sensor import add_parsers as add_sensor_parsers
from .cli_sensor import cmd_sensor_quality
from .lib.errors import KneeNavError
from .lib.layout import resolve_data_root

PROJECT_DIR = Path(__file__).resolve().parent.parent
BENCH_ISSUES = {"floor": 19, "ingest": 4, "segmentation": 5, "registration": 6, "landmarks": 7, "confidence": 11, "throughput": 9, "bop": 10, "confidence-scene": 11}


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
    p.add_argument("what", choices=sorted(BENCH_ISSUES))
    p.add_argument("--seconds", type=float, default=None, help="length of the simulated input (ingest: 3)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats of each side (default 5; confidence: views per cell)")
    p.add_argument("--results", default=None, help="RESULTS.md to update (default benchmarks/RESULTS.md)")
    p.add_argument("--frames", type=int, default=None, help="floor: frames to register (default 40)")
    p.add_argument("--json", default=None, metavar="PATH", help="floor: also write the medians as JSON")

    p = sub.add_parser("results", parents=[common], help="the result table of a data root")
    p.add_argument("--json", metavar="PATH", help="write JSON here ('-' for stdout)")

    from .cli_bop import add_parsers as add_bop_parsers

    add_bop_parsers(sub, common)

    p = sub.add_parser("config", parents=[common], help="validate assets_config/*.yaml")
    p.add_argument("config_verb", choices=["validate"])
    p.add_argument("--dir", default=None, help="config folder (default: the project's assets_config)")
    return parser


# ------------------------------------------------------------------ verbs
def cmd_sessions(args) -> int:
    from .lib.layout import DataLayout
    from .lib.manifest import MarkerSpec, PreopModel, PreopModels, SessionManifest, load_manifest, write_manifest

    layout = DataLayout(resolve_data_root(getattr(args, "data", None)))
    if args.sessions_verb == "list":
        keys = layout.session_keys()
        if not keys:
            print(f"no sessions in {layout.sessions_dir}")
        for key in keys:
            try:
                m = load_manifest(layout.manifest_path(key))
            except KneeNavError as e:
                print(f"{key:14s} INVALID  {e}")
                continue
            rec = m.recording_path(layout.root)
            state = "ok" if rec.exists() else "recording missing"
            print(f"{key:14s} {m.role:10s} {m.subject:10s} {m.knee_side:5s} {m.recording}  [{state}]")
        return 0

    from .defs.runner import use_data_root

    from .lib.recording import open_recording

    rec = Path(args.recording).expanduser().absolute()
    if rec.suffix not in (".bag", ".db3"):
        raise KneeNavError(f"recording {rec} is not a .bag or .db3 file")
    with open_recording(rec) as opened:      # refuse what the pipeline cannot read, in the reader's words
        summary = (f"{opened.format}, color {opened.color.width}x{opened.color.height} "
                   f"@ {opened.stream('color').fps:g} fps, depth {opened.depth.width}x{opened.depth.height}, "
                   f"depth scale {opened.depth_scale_m:g} m ({opened.depth_scale_source}), "
                   f"{opened.frame_counts['color']} color frames, {opened.duration_s:.2f} s")
    session = args.session or rec.stem
    layout = use_data_root(layout.root)

    def ids(text: str, what: str) -> list[int]:
        try:
            return [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise KneeNavError(f"--{what}-markers {text!r}: give comma-separated integers") from None

    def rel(p: Path) -> str:
        p = p.expanduser().absolute()
        return str(p.relative_to(layout.root)) if p.is_relative_to(layout.root) else str(p)

    target = rec
    if args.copy and not rec.is_relative_to(layout.raw_dir):
        import shutil

        from .lib.atomic import atomic_path

        with atomic_path(layout.raw_dir / f"{session}{rec.suffix}") as tmp:
            shutil.copyfile(rec, tmp)
        target = layout.raw_dir / f"{session}{rec.suffix}"
    try:
        manifest = SessionManifest(
            session=session, subject=args.subject, knee_side=args.side, sex=args.sex, sensor=args.sensor,
            role=args.role, recording=rel(target),
            preop=PreopModels(femur=PreopModel(path=rel(Path(args.femur)), units=args.units),
                              tibia=PreopModel(path=rel(Path(args.tibia)), units=args.units)),
            landmarks=rel(Path(args.landmarks)) if args.landmarks else None,
            markers=MarkerSpec(dictionary=args.marker_dictionary, size_mm=args.marker_size_mm,
                               femur=ids(args.femur_markers, "femur"), tibia=ids(args.tibia_markers, "tibia")))
    except ValueError as e:  # pydantic ValidationError is a ValueError
        raise KneeNavError(f"session {session}: {str(e).splitlines()[-1].strip()}") from None
    path = write_manifest(layout.manifest_path(session), manifest)
    from dagster import DagsterInstance

    instance = DagsterInstance.get()
    if session not in instance.get_dynamic_partitions("sessions"):
        instance.add_dynamic_partitions("sessions", [session])
    print(f"added session {session}: {path}\n  recording: {summary}")
    return 0


def _sessions_for(args, layout) -> list[str]:
    from .lib.layout import check_session_key

    if args.all:
        keys = layout.session_keys()
        if not keys:
            raise KneeNavError(f"--all: no session manifests in {layout.sessions_dir}")
        return keys
    for key in args.session:
        try:
            check_session_key(key)
        except ValueError as e:
            raise KneeNavError(str(e)) from None
        if not layout.manifest_path(key).is_file():
            raise KneeNavError(f"session {key} has no manifest {layout.manifest_path(key)}")
    return list(args.session)


EXIT_CHECKS_FAILED = 3     # materialized, but an asset check failed (ERROR, or WARN with --strict)


def run_materialize(layout, select: list[str], sessions: list[str], preset: str | None,
                    debug: bool = False) -> list:
    """Materialize with progress lines; raises KneeNavError naming the failed step. Prints each
    failed asset check on one line and returns them (``defs.runner.CheckFailure``)."""
    from .defs.runner import materialize_assets

    def progress(keys, session):
        print(f"materializing {','.join(keys)}" + (f" [{session}]" if session else ""), flush=True)

    runs = materialize_assets(layout, select, sessions, preset=preset, progress=progress,
                              log_level="DEBUG" if debug else "CRITICAL")
    checks = [c for r in runs for c in r.failed_checks]
    for c in checks:
        print(c.line(), flush=True)
    failed = [r for r in runs if not r.success]
    if failed:
        r = failed[0]
        where = f" [{r.session}]" if r.session else ""
        raise KneeNavError(f"materialize {','.join(r.assets)}{where} failed: {r.error}")
    return checks


def cmd_materialize(args) -> int:
    from .defs.runner import use_data_root
    from .definitions import ALL_ASSETS

    layout = use_data_root(resolve_data_root(getattr(args, "data", None)))
    select = [s.strip() for s in args.select.split(",") if s.strip()] if args.select else \
        [k.to_user_string() for a in ALL_ASSETS for k in a.keys]
    from .defs.runner import plan_phases

    needs_sessions = any(p for p, _ in plan_phases(select))
    sessions = _sessions_for(args, layout)
    if needs_sessions and not sessions:
        raise KneeNavError("give --session KEY (repeatable) or --all")
    checks = run_materialize(layout, select, sessions, args.preset, debug=getattr(args, "debug", False))
    failing = [c for c in checks if c.severity == "ERROR" or args.strict]
    if failing:
        print(f"materialized, but {len(failing)} check(s) failed")
        return EXIT_CHECKS_FAILED
    print("done" + (f" ({len(checks)} WARN check(s) failed; --strict makes them fail the command)" if checks else ""))
    return 0


def cmd_results(args) -> int:
    from .lib.layout import DataLayout
    from .lib.results import build_result_table, format_result_table, write_result_json

    table = build_result_table(DataLayout(resolve_data_root(getattr(args, "data", None))))
    if args.json == "-":
        print(json.dumps(table, indent=2))
    elif args.json:
        print(f"wrote {write_result_json(table, args.json)}")
    else:
        print(format_result_table(table))
    return 0


def cmd_config(args) -> int:
    from .config import validate_config_dir

    checked = validate_config_dir(args.dir)
    print(f"config ok: {len(checked)} stage/preset combinations validated")
    return 0


BENCHES_DIR = Path(__file__).resolve().parents[1] / "benchmarks"
BUILT_BENCHES = {"floor", "ingest", "segmentation", "registration", "landmarks", "confidence", "throughput", "bop", "confidence-scene"}


def _load_bench(name: str):
    """benchmarks/<name>.py of the source checkout (benchmarks are not part of the wheel)."""
    import importlib.util

    path = BENCHES_DIR / f"{name.replace('-', '_')}.py"
    if not path.is_file():
        raise KneeNavError(f"benchmark {path} not found: run kneenav bench from a source checkout")
    spec = importlib.util.spec_from_file_location(f"kneenav_benchmarks_{name.replace('-', '_')}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cmd_bench(args) -> int:
    if args.what not in BUILT_BENCHES:
        raise KneeNavError(f"kneenav bench {args.what} is not implemented yet: see issue {BENCH_ISSUES[args.what]}")
    bench = _load_bench(args.what)
    kwargs = {"repeats": args.repeats}
    if args.seconds is not None:
        kwargs["seconds"] = args.seconds
    if args.results:
        kwargs["results"] = Path(args.results)
    accepted = inspect.signature(bench.run).parameters
    if getattr(args, "data", None) and "data" in accepted:
        kwargs["data"] = args.data      # benches that read a materialized data root
    for option, name in (("frames", "frames"), ("json", "json_path")):
        if getattr(args, option, None) is not None:
            if name not in accepted:
                raise KneeNavError(f"kneenav bench {args.what} takes no --{option}")
            kwargs[name] = getattr(args, option)
    md = bench.run(**kwargs, progress=lambda m: print(f"bench {args.what}: {m}", flush=True))
    print(md)
    return 0


def cmd_simulate(args) -> int:
    from .sim.cohort import simulate_cohort_cli

    return simulate_cohort_cli(args)


def cmd_demo(args) -> int:
    from .sim.demo import run_demo

    return run_demo(args)


def _run_dagster(args, tool: str, tool_args: list[str], banner: str) -> int:
    """Run a Dagster command-line tool on the data root until it exits or Ctrl-C/SIGTERM stops it."""
    from .defs.runner import use_data_root

    layout = use_data_root(resolve_data_root(getattr(args, "data", None)))
    env = dict(os.environ)
    if args.preset:
        env["KNEENAV_PRESET"] = args.preset
    exe = Path(sys.executable).with_name(tool)
    cmd = [str(exe) if exe.exists() else tool, *tool_args, "-w", str(PROJECT_DIR / "workspace.yaml")]

    def _default_signals():
        # A background shell starts children with SIGINT ignored; dagster would then never stop.
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    print(f"{banner} (data root {layout.root}); Ctrl-C stops it", flush=True)
    proc = subprocess.Popen(cmd, env=env, cwd=PROJECT_DIR, preexec_fn=_default_signals, start_new_session=True)
    stopping = {"sig": None}

    def _forward(signum, frame):
        stopping["sig"] = signum
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass

    signal.signal(signal.SIGINT, _forward)
    signal.signal(signal.SIGTERM, _forward)
    while True:
        try:
            rc = proc.wait(timeout=0.5)
            break
        except subprocess.TimeoutExpired:
            if stopping["sig"] is not None:
                deadline = time.monotonic() + 15
                while proc.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.2)
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                rc = proc.wait()
                break
    if stopping["sig"] is not None:
        print(f"{tool} stopped", flush=True)
        return 0
    return rc


def cmd_ui(args) -> int:
    return _run_dagster(args, "dagster", ["dev", "-h", "127.0.0.1", "-p", str(args.port)],
                        f"Dagster UI and daemon on http://127.0.0.1:{args.port}")


def cmd_daemon(args) -> int:
    return _run_dagster(args, "dagster-daemon", ["run"], "Dagster daemon: new_recordings sensor, "
                        "reprocess_sessions schedule, run queue")


def cmd_bop(args) -> int:
    from .cli_bop import cmd_bop as run

    return run(args)


def cmd_bop_eval(args) -> int:
    from .cli_bop import cmd_bop_eval as run

    return run(args)


VERBS = {"sensor-quality": cmd_sensor_quality, "bop": cmd_bop, "bop-eval": cmd_bop_eval, "demo": cmd_demo, "simulate": cmd_simulate, "sessions": cmd_sessions, "materialize": cmd_materialize,
         "ui": cmd_ui, "daemon": cmd_daemon, "bench": cmd_bench, "results": cmd_results, "config": cmd_config}


def _one_line_warnings(show):
    """A ``warnings.showwarning`` that prints the reader's warnings (truncated file, assumed depth
    units) as one ``kneenav: warning:`` line and leaves every other warning to ``show``."""
    from .lib.recording import RecordingWarning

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
