"""`kneenav bench ingest`: the whole ingest against FFmpeg alone, peak memory, marker accuracy.

1. Speed: frames per second of ``extract_frames`` (decode the recording, pipe into FFmpeg's fps
   filter, match depth, write 16-bit depth PNGs and color PNGs) against FFmpeg alone reading the
   same raw RGB frames from a file and writing the same color PNGs through the same fps filter.
   The two alternate, ``repeats`` times each, in one run.
2. Memory: peak RSS of the ingest (Python process and its FFmpeg child, each in a fresh process)
   for a recording and for one 10x longer (its frames looped with continuous timestamps).
3. Marker poses against the simulator's ground truth, per corner refinement method.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

from kneenav_pipeline.lib.results import write_results_section as write_section

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"


def _simulate(root: Path, seconds: float, seed: int = 5) -> dict:
    from kneenav_pipeline.config import load_stage_params
    from kneenav_pipeline.sim.cohort import simulate_cohort

    params = load_stage_params("simulate", "demo", overrides={"subjects": 1, "seconds": seconds})
    return simulate_cohort(root, params, seed=seed)[0]


def loop_recording(src: Path, dst: Path, times: int) -> Path:
    """A recording ``times`` as long: ``src``'s frames repeated with continuous frame numbers and
    timestamps (same device, streams, intrinsics and extrinsics)."""
    from kneenav_pipeline.lib.recording import open_recording
    from kneenav_pipeline.sim.realsense_writer import RealSenseBagWriter

    with open_recording(src) as rec:
        n = rec.frame_counts["color"]
        period = int(round(1e9 / rec.stream("color").fps))
        offset = None
        with RealSenseBagWriter(dst, depth=rec.depth, color=rec.color, fps=int(rec.stream("color").fps),
                                T_color_depth=rec.T_color_depth, depth_scale=rec.depth_scale_m) as w:
            for k in range(times):
                t0 = None
                for c, d in zip(rec.iter_color(), rec.iter_depth()):
                    t0 = c.t_ns if t0 is None else t0
                    offset = d.t_ns - c.t_ns
                    i = k * n + c.frame_number
                    t = k * n * period + (c.t_ns - t0)
                    w.write_color(i, t, c.pixels)
                    w.write_depth(i, t + offset, d.pixels)
    return dst


def _time_ingest(recording: Path, out: Path) -> float:
    from kneenav_pipeline.lib.frames import extract_frames
    from kneenav_pipeline.lib.recording import open_recording

    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    with open_recording(recording) as rec:
        extract_frames(rec, out, fps=10.0)
    return time.perf_counter() - t


def _time_ffmpeg_alone(raw: Path, width: int, height: int, fps_in: float, out: Path) -> float:
    import imageio_ffmpeg

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-loglevel", "error", "-nostdin", "-f", "rawvideo", "-pix_fmt",
           "rgb24", "-s", f"{width}x{height}", "-r", str(fps_in), "-i", str(raw), "-vf", "fps=10",
           "-start_number", "0", str(out / "%06d.png")]
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t


def _peak_rss(recording: Path, out: Path) -> dict:
    """Peak RSS (MB) of the ingest in a fresh process, and of its FFmpeg child."""
    code = ("import resource, sys, json\n"
            "from kneenav_pipeline.lib.frames import extract_frames\n"
            "from kneenav_pipeline.lib.recording import open_recording\n"
            "with open_recording(sys.argv[1]) as rec:\n"
            "    t = extract_frames(rec, sys.argv[2], fps=10.0)\n"
            "print(json.dumps({'frames': len(t), 'python_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,"
            " 'ffmpeg_mb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))\n")
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.run([sys.executable, "-c", code, str(recording), str(out)], capture_output=True, text=True,
                          check=True, cwd=REPO)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _marker_accuracy(root: Path, session: str, recording: Path) -> list[dict]:
    import pandas as pd

    from kneenav_pipeline.lib.camera import rotation_error_deg
    from kneenav_pipeline.lib.markers import detect_markers, make_detector
    from kneenav_pipeline.lib.recording import open_recording

    gt_dir = root / "sim" / session / "ground_truth"
    gt = pd.read_parquet(gt_dir / "markers.parquet").set_index(["frame_number", "marker_id"])
    size = json.loads((gt_dir / "camera.json").read_text())["scene_params"]["marker_size_mm"]
    with open_recording(recording) as rec:
        frames = [(f.frame_number, f.pixels) for f in rec.iter_color()]
        intr = rec.color
    rows = []
    for method in ("auto", "apriltag", "subpix", "contour"):
        det = make_detector("DICT_4X4_50", method)
        rot, trans, secs = [], [], []
        for number, rgb in frames:
            t = time.perf_counter()
            found = detect_markers(rgb, intr, size, det)
            secs.append(time.perf_counter() - t)
            for d in found:
                T = np.asarray(gt.loc[(number, d.marker_id), "T_cam_marker"]).reshape(4, 4)
                rot.append(rotation_error_deg(T, d.T_cam_marker))
                trans.append(float(np.linalg.norm(T[:3, 3] - d.T_cam_marker[:3, 3])))
        q = lambda v, p: float(np.percentile(v, p)) if v else float("nan")  # noqa: E731
        rows.append({"corner refinement": method, "detections": len(rot), "frames": len(frames),
                     "rot median (deg)": q(rot, 50), "rot IQR": f"{q(rot, 25):.2f}-{q(rot, 75):.2f}",
                     "trans median (mm)": q(trans, 50), "trans IQR": f"{q(trans, 25):.2f}-{q(trans, 75):.2f}",
                     "ms/frame median": 1000 * q(secs, 50)})
    return rows


SIMULATE_PRESETS = (("ci", 1.0), ("demo", 3.0), ("full", 2.0))     # (preset, seconds): the README's table


def simulate_cost(work: Path, progress=print) -> list[dict]:
    """`kneenav simulate --subjects 1 --preset P --seconds S --seed 1` in a fresh process per
    preset: wall time, that process's peak RSS (os.wait4) and the recording's size; one run each."""
    rows = []
    for preset, seconds in SIMULATE_PRESETS:
        progress(f"simulate cost: {preset} preset, {seconds:g} s")
        out = work / f"sim_{preset}"
        t = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "kneenav_pipeline", "simulate", "--out", str(out), "--subjects", "1",
                                 "--preset", preset, "--seconds", str(seconds), "--seed", "1"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
        if os.waitstatus_to_exitcode(status) != 0:
            raise RuntimeError(f"kneenav simulate --preset {preset} failed")
        bag = next((out / "raw").glob("*.bag"))
        rows.append({"preset": preset, "seconds simulated": seconds, "wall time (s)": round(wall, 1),
                     "peak RSS (GB)": round(usage.ru_maxrss / 1024 ** 2, 2), "recording (MB)": round(bag.stat().st_size / 1e6, 1)})
    return rows


def _spread(v: list[float]) -> str:
    return f"{np.median(v):.2f} ({np.percentile(v, 25):.2f}-{np.percentile(v, 75):.2f})"


def run(seconds: float = 3.0, repeats: int = 5, long_factor: int = 10, results: Path = RESULTS,
        progress=print) -> str:
    """Run the ingest benchmark and write its section of ``results``; returns the markdown."""
    import pandas as pd

    from kneenav_pipeline.lib.recording import open_recording

    work = Path(tempfile.mkdtemp(prefix="kneenav-bench-ingest-"))
    try:
        progress(f"simulating a {seconds:g} s demo-preset session")
        row = _simulate(work / "data", seconds)
        rec_path = Path(row["recording"])
        raw = work / "color.rgb"
        with open_recording(rec_path) as rec, open(raw, "wb") as f:
            width, height, fps_in = rec.color.width, rec.color.height, rec.stream("color").fps
            n_src = 0
            for c in rec.iter_color():
                f.write(np.ascontiguousarray(c.pixels).tobytes())
                n_src += 1
        ingest_s, ffmpeg_s = [], []
        for k in range(repeats):
            progress(f"speed: repeat {k + 1}/{repeats}")
            ingest_s.append(_time_ingest(rec_path, work / "ingest"))
            ffmpeg_s.append(_time_ffmpeg_alone(raw, width, height, fps_in, work / "ffmpeg"))
        ingest_fps = [n_src / s for s in ingest_s]
        ffmpeg_fps = [n_src / s for s in ffmpeg_s]
        ratio = [a / b for a, b in zip(ingest_s, ffmpeg_s)]

        progress(f"memory: the recording and one {long_factor}x longer")
        long_path = loop_recording(rec_path, work / "long.bag", long_factor)
        mem = [{"recording": f"{seconds:g} s ({n_src} color frames, {rec_path.stat().st_size / 1e6:.0f} MB)",
                **_peak_rss(rec_path, work / "mem_short")},
               {"recording": f"{seconds * long_factor:g} s ({n_src * long_factor} color frames, "
                             f"{long_path.stat().st_size / 1e6:.0f} MB)", **_peak_rss(long_path, work / "mem_long")}]
        progress("marker poses against ground truth")
        markers = _marker_accuracy(work / "data", row["session"], rec_path)
        sim_cost = simulate_cost(work, progress)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    cores = os.cpu_count()
    speed = pd.DataFrame([
        {"pipeline": "kneenav ingest (decode + FFmpeg fps filter + depth match + writes)",
         "source frames/s, median (IQR)": _spread(ingest_fps), "seconds, median (IQR)": _spread(ingest_s)},
        {"pipeline": "FFmpeg alone (raw RGB file -> fps filter -> PNG)",
         "source frames/s, median (IQR)": _spread(ffmpeg_fps), "seconds, median (IQR)": _spread(ffmpeg_s)},
    ])
    mem_df = pd.DataFrame(mem).rename(columns={"frames": "10 fps frames", "python_mb": "peak RSS python (MB)",
                                               "ffmpeg_mb": "peak RSS ffmpeg (MB)"})
    md = "\n".join([
        "## Ingest (`kneenav bench ingest`)",
        "",
        f"Command: `kneenav bench ingest --seconds {seconds:g} --repeats {repeats}`; date {date.today()}; "
        f"machine: {platform.machine()} with {cores} cores, Python {platform.python_version()}.",
        f"Input: one simulated demo-preset session ({width}x{height} color, depth, {fps_in:g} fps, "
        f"{seconds:g} s, {n_src} color frames, `.bag`), ingested to 10 fps PNG frames.",
        "",
        f"### Speed ({repeats} alternating repeats each)",
        "",
        speed.to_markdown(index=False),
        "",
        f"Ingest / FFmpeg-alone time: median {np.median(ratio):.2f}x (IQR {np.percentile(ratio, 25):.2f}-"
        f"{np.percentile(ratio, 75):.2f}); aim: within 1.5x.",
        "",
        "### Peak memory (fresh process each)",
        "",
        mem_df.to_markdown(index=False, floatfmt=".0f"),
        "",
        "The long recording is the short one's frames looped with continuous timestamps.",
        "",
        "### Marker poses against the simulator's ground truth (every 30 fps frame)",
        "",
        pd.DataFrame(markers).to_markdown(index=False, floatfmt=".2f"),
        "",
        "### The simulator's cost per preset (one session, one run each)",
        "",
        "`kneenav simulate --out DIR --subjects 1 --preset P --seconds S --seed 1` in a fresh process: wall time, "
        "its peak RSS, the `.bag` it writes. The time includes building the subject's procedural bones and tissue.",
        "",
        pd.DataFrame(sim_cost).to_markdown(index=False),
        "",
    ])
    write_section(results, "ingest", md)
    return md
