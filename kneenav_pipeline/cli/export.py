"""``kneenav export slicer --session KEY [--frames all|successful|N,M] --out DIR``: a session as a
folder 3D Slicer loads (thin: parses, calls :func:`..lib.slicer_session.export_session`, prints)."""

from __future__ import annotations


def add_parsers(sub, common) -> None:
    p = sub.add_parser("export", parents=[common], help="results in the field's tools (3D Slicer)")
    esub = p.add_subparsers(dest="export_verb", required=True, metavar="FORMAT")
    s = esub.add_parser("slicer", parents=[common], help="a session as a folder for 3D Slicer: models, clouds, "
                                                         "ITK transforms, Markups landmarks")
    s.add_argument("--session", required=True, help="session key")
    s.add_argument("--frames", default="successful",
                   help="all | successful (a bone passed the success test; default) | frame indices N,M,...")
    s.add_argument("--out", required=True, metavar="DIR", help="the folder to write (replaced atomically)")


def cmd_export(args) -> int:
    from ..lib.layout import DataLayout, resolve_data_root
    from ..lib.slicer_session import export_session

    layout = DataLayout(resolve_data_root(getattr(args, "data", None)))
    res = export_session(layout, args.session, args.out, frames=args.frames,
                         log=lambda m: print(m, flush=True))
    print(f"wrote {res.folder}: {res.files} files, {len(res.frames)} frames")
    for what, why in res.skipped.items():
        print(f"  left out {what}: {why}")
    return 0
