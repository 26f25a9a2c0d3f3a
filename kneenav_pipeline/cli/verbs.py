"""The ``kneenav`` verbs over a data root: sessions, materialize, results, config, simulate, ui
and daemon (thin: each parses its arguments' meaning and calls lib/, sim/ or Dagster)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..lib.errors import KneeNavError
from ..lib.layout import resolve_data_root

PROJECT_DIR = Path(__file__).resolve().parents[2]


def cmd_sessions(args) -> int:
    from ..lib.layout import DataLayout
    from ..lib.manifest import MarkerSpec, PreopModel, PreopModels, SessionManifest, load_manifest, write_manifest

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

    from .runner import use_data_root

    from ..lib.recording import open_recording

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

        from ..lib.atomic import atomic_path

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
    from ..lib.layout import check_session_key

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
    failed asset check on one line and returns them (``cli.runner.CheckFailure``)."""
    from .runner import materialize_assets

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
    from .runner import use_data_root
    from ..definitions import ALL_ASSETS

    layout = use_data_root(resolve_data_root(getattr(args, "data", None)))
    select = [s.strip() for s in args.select.split(",") if s.strip()] if args.select else \
        [k.to_user_string() for a in ALL_ASSETS for k in a.keys]
    from .runner import plan_phases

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
    from ..lib.layout import DataLayout
    from ..lib.results import build_result_table, format_result_table, write_result_json

    table = build_result_table(DataLayout(resolve_data_root(getattr(args, "data", None))))
    if args.json == "-":
        print(json.dumps(table, indent=2))
    elif args.json:
        print(f"wrote {write_result_json(table, args.json)}")
    else:
        print(format_result_table(table))
    return 0


def cmd_config(args) -> int:
    from ..config import validate_config_dir

    checked = validate_config_dir(args.dir)
    print(f"config ok: {len(checked)} stage/preset combinations validated")
    return 0


def cmd_simulate(args) -> int:
    from ..sim.cohort import simulate_cohort_cli

    return simulate_cohort_cli(args)


def _run_dagster(args, tool: str, tool_args: list[str], banner: str) -> int:
    """Run a Dagster command-line tool on the data root until it exits or Ctrl-C/SIGTERM stops it."""
    from .runner import use_data_root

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
