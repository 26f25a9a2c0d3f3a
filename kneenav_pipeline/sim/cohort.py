"""A simulated cohort: subjects differing in shape, side, sex, look; one session each, with roles
that allow leave-one-subject-out cross-validation (at least two train subjects, the last test)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..config import load_stage_params
from ..params import SimulateParams
from ..lib.errors import InputError
from ..lib.layout import DataLayout
from .bones import load_real_bone, procedural_knee
from .session import SubjectSpec, build_manifest, simulate_session, write_preop

REAL_SETS = ("vsd_z013", "vsd_z027")


def assign_roles(n: int) -> list[str]:
    """train for all but the last subject (test); one validation subject from 5 subjects on."""
    if n == 1:
        return ["test"]
    roles = ["train"] * (n - 1) + ["test"]
    if n >= 5:
        roles[-2] = "validation"
    return roles


def subject_specs(params: SimulateParams, seed: int) -> list[SubjectSpec]:
    rng = np.random.default_rng(seed)
    roles = assign_roles(params.subjects)
    specs = []
    for k in range(params.subjects):
        side = "left" if rng.random() < 0.5 else "right"
        sex = "F" if rng.random() < 0.5 else "M"
        subj_seed = int(rng.integers(0, 2**31))
        real = params.real_bones_dir and k % 2 == 1
        if real:
            base = Path(params.real_bones_dir) / REAL_SETS[(k // 2) % len(REAL_SETS)]
            if not base.is_dir():
                raise InputError(f"real bones folder {base} does not exist")
            s = "L" if side == "left" else "R"
            lm_file = base / "femur_landmarks_5raters.json"
            femur = load_real_bone(base / f"Femur_{s}.ply", "femur", side,
                                   landmarks_file=lm_file if side == "left" and lm_file.exists() else None)
            tibia = load_real_bone(base / f"Tibia_{s}.ply", "tibia", side)
            sex = "F"  # both VSD subjects are women
        else:
            femur, tibia = procedural_knee(subj_seed, side, sex)
        ids = {"femur": (2 * k) % 50, "tibia": (2 * k + 1) % 50}
        specs.append(SubjectSpec(f"sub{k + 1:02d}", side, sex, roles[k], femur, tibia, ids, subj_seed))
    return specs


def simulate_cohort(root: str | Path, params: SimulateParams, seed: int = 0, progress_factory=None) -> list[dict]:
    """Write a cohort under the data root; returns one summary dict per session."""
    layout = DataLayout(root).ensure()
    out = []
    for k, spec in enumerate(subject_specs(params, seed)):
        session = f"s{k + 1:02d}"
        preop = write_preop(layout, spec)
        bar = progress_factory(session, int(round(params.seconds * params.sensor.fps))) if progress_factory else None
        res = simulate_session(layout, session, spec, params, progress=bar.update if bar else None)
        if bar:
            bar.close()
        build_manifest(layout, session, spec, res.recording, preop, params)
        out.append({"session": session, "subject": spec.subject, "role": spec.role, "side": spec.side,
                    "sex": spec.sex, "bones": spec.femur.source, "recording": str(res.recording),
                    "frames": res.frames, "seconds": round(res.seconds_wall, 2), "mb": round(res.bytes / 1e6, 2)})
    return out


def simulate_cohort_cli(args) -> int:
    from tqdm import tqdm

    from ..lib.layout import resolve_data_root

    from ..config import deep_merge, parse_set_overrides

    over = {"preset": args.preset}
    for key in ("subjects", "seconds", "format"):
        if getattr(args, key, None) is not None:
            over[key] = getattr(args, key)
    if args.sdk_trailer:
        over["sdk_trailer"] = True
    if args.real_bones:
        over["real_bones_dir"] = args.real_bones
    scene = {}
    if getattr(args, "scene", None):
        scene["kind"] = args.scene
    if getattr(args, "distance_mm", None) is not None:
        scene["wall_distance_mm"] = args.distance_mm
    if scene:
        over["scene"] = scene
    over = deep_merge(over, parse_set_overrides(getattr(args, "set", [])))
    params = load_stage_params("simulate", None if args.preset == "full" else args.preset, overrides=over)
    root = resolve_data_root(args.out or getattr(args, "data", None))
    t0 = time.perf_counter()
    rows = simulate_cohort(root, params, seed=args.seed,
                           progress_factory=lambda s, n: tqdm(total=n, desc=f"simulate {s}", unit="frame"))
    for r in rows:
        print(f"{r['session']}  {r['subject']}  {r['role']:10s} {r['side']:5s} {r['frames']:4d} frames  "
              f"{r['seconds']:6.1f} s  {r['mb']:8.1f} MB  {r['recording']}")
    print(f"cohort of {len(rows)} sessions in {root} ({time.perf_counter() - t0:.1f} s)")
    return 0
