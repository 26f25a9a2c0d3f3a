"""The ``kneenav sensor-quality`` verb: depth quality of a flat target in a recording (thin: parses,
calls ``lib.depth_quality``, prints)."""

from __future__ import annotations

import json
from pathlib import Path

from ..lib.errors import KneeNavError


def add_parsers(sub, common) -> None:
    p = sub.add_parser("sensor-quality", parents=[common],
                       help="depth quality of a flat target in a recording (Intel Depth Quality Tool metrics)")
    p.add_argument("recording")
    p.add_argument("--roi", metavar="X0,Y0,X1,Y1", help="depth pixels (default: the central 40 %% of each side)")
    p.add_argument("--distance-mm", type=float, default=None, help="true distance: adds the Z accuracy")
    p.add_argument("--frames", type=int, default=None, help="at most this many depth frames")
    p.add_argument("--json", metavar="PATH", help="also write per-frame metrics and medians as JSON")


def cmd_sensor_quality(args) -> int:
    from ..lib.atomic import write_text_atomic
    from ..lib.depth_quality import recording_depth_quality

    try:
        res = recording_depth_quality(Path(args.recording), roi=args.roi, true_distance_mm=args.distance_mm,
                                      max_frames=args.frames)
    except ValueError as e:
        raise KneeNavError(str(e)) from None
    m = res["median"]
    x0, y0, x1, y1 = res["roi"]
    print(f"{res['recording']}: {len(res['frames'])} depth frames, ROI x {x0}-{x1} y {y0}-{y1}, "
          f"baseline {res['baseline_mm']:.2f} mm (medians over frames)")
    rows = [("fill rate", f"{m['fill_rate']:.3f}"), ("median distance", f"{m['median_z_mm']:.1f} mm"),
            ("plane-fit RMS", f"{m['plane_rms_mm']:.2f} mm ({m['plane_rms_percent']:.2f} % of distance)"),
            ("subpixel RMS", f"{m['subpixel_rms_px']:.3f} px"),
            ("Z accuracy", "-" if m["z_accuracy_percent"] is None else f"{m['z_accuracy_percent']:+.2f} %"),
            ("residual correlation", f"{m['corr_1px']:.3f} at 1 px, {m['corr_5px']:.3f} at 5 px"),
            ("correlation length", "-" if m["corr_length_px"] is None else f"{m['corr_length_px']:.0f} px (1/e)")]
    for name, value in rows:
        print(f"  {name:22s} {value}")
    if args.json:
        write_text_atomic(Path(args.json), json.dumps(res, indent=1))
    return 0
