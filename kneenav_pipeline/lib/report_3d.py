"""The session report's interactive 3D views (plotly): per bone, the registered pre-op model, the
bone cloud coloured by its distance to the model, each route's landmarks, and the camera.

Offline: the figures reference ``plotly.min.js`` (plotly's own bundled build) written once beside
the session folders (``out/session_report/plotly.min.js``), never a CDN. Geometry comes from
:func:`.slicer_session.session_geometry`, the same as the Slicer export's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import write_text_atomic

DISTANCE_CAP_MM = 5.0             # the cloud's colour scale: 0 (on the model) to 5 mm and beyond
MODEL_FACES = 6000                # the model is decimated to about this many triangles for the page
CLOUD_POINTS = 4000               # and the cloud subsampled to at most this many points


def plotly_js(report_root: Path) -> Path:
    """``report_root/plotly.min.js``: plotly's bundled build, (re)written when missing or stale."""
    from plotly.offline import get_plotlyjs

    path = Path(report_root) / "plotly.min.js"
    js = get_plotlyjs()
    if not path.is_file() or path.stat().st_size != len(js.encode()):
        write_text_atomic(path, js)
    return path


def view_frames(registrations, bone: str, chosen: int | None = None) -> dict[str, int]:
    """{caption: frame_index} of the views of a bone: the ``chosen`` frame (default: the accepted
    registration with the highest inlier ratio, else the attempted one) and the median frame (the
    registration whose RMSE is the median of the accepted ones, else of the attempted ones)."""
    tried = registrations[(registrations["bone"] == bone) & registrations["T_cam_model"].notna()]
    if tried.empty:
        return {}
    pool = tried[tried["success"].astype(bool)]
    pool = pool if len(pool) else tried
    out = {}
    if chosen is not None and chosen in set(tried["frame_index"].astype(int)):
        out[f"frame {chosen} (chosen)"] = int(chosen)
    else:
        out[f"frame {int(pool.loc[pool['inlier_ratio'].idxmax(), 'frame_index'])} (best inlier ratio)"] = \
            int(pool.loc[pool["inlier_ratio"].idxmax(), "frame_index"])
    rmse = pool["rmse_mm"].to_numpy(float)
    k = int(np.nanargmin(np.abs(rmse - np.nanmedian(rmse)))) if np.isfinite(rmse).any() else 0
    median = int(pool.iloc[k]["frame_index"])
    if median not in out.values():
        out[f"frame {median} (median RMSE)"] = median
    return out


def _decimated(mesh, faces: int):
    """(vertices, faces) of ``mesh`` decimated to about ``faces`` triangles (Open3D's quadric)."""
    import open3d as o3d

    if len(mesh.faces) <= faces:
        return np.asarray(mesh.vertices), np.asarray(mesh.faces)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
                                  o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    m = m.simplify_quadric_decimation(target_number_of_triangles=faces)
    return np.asarray(m.vertices), np.asarray(m.triangles)


def camera_frustum(depth_mm: float, half_w: float = 0.4, half_h: float = 0.25) -> np.ndarray:
    """(16,3) polyline (NaN-separated segments, mm) of a camera at the origin looking down +z."""
    c = np.array([[-half_w, -half_h, 1], [half_w, -half_h, 1], [half_w, half_h, 1], [-half_w, half_h, 1]]) * depth_mm
    o, nan = np.zeros(3), np.full(3, np.nan)
    return np.array([o, c[0], nan, o, c[1], nan, o, c[2], nan, o, c[3], nan, c[0], c[1], c[2], c[3], c[0]][:16])


def bone_figure(geometry, frame_index: int, bone: str, title: str):
    """A plotly Figure of one bone at one frame (module docstring), camera frame, mm."""
    import plotly.graph_objects as go

    from .camera import transform_points
    from .slicer_session import ROUTE_COLORS

    T, r = geometry.pose(frame_index, bone)
    traces = []
    verts, faces = _decimated(geometry.meshes[bone], MODEL_FACES)
    v = transform_points(T, verts)
    traces.append(go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=faces[:, 0], j=faces[:, 1], k=faces[:, 2],
                            color="rgb(230,220,200)", opacity=0.55, name=f"{bone} model (registered)",
                            showlegend=True, hoverinfo="skip"))
    pts = geometry.cloud(frame_index, bone)
    if pts is not None and len(pts):
        if len(pts) > CLOUD_POINTS:
            pts = pts[np.random.default_rng(0).choice(len(pts), CLOUD_POINTS, replace=False)]
        d = geometry.distance_mm(bone, T, pts)
        traces.append(go.Scatter3d(x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], mode="markers", name="bone cloud",
                                   marker=dict(size=2, color=np.minimum(d, DISTANCE_CAP_MM), cmin=0,
                                               cmax=DISTANCE_CAP_MM, colorscale="Viridis",
                                               colorbar=dict(title="distance to model (mm)", len=0.6)),
                                   text=[f"{x:.2f} mm" for x in d], hoverinfo="text"))
    for route, items in geometry.routes(frame_index, bone).items():
        color = "rgb({},{},{})".format(*(int(255 * c) for c in ROUTE_COLORS[route]))
        xyz, labels = [], []
        for name, kind, p, _ in items:
            for q in p:
                xyz.append(q)
                labels.append(name)
            xyz.append(np.full(3, np.nan))          # a gap: a line's two ends join, separate landmarks do not
            labels.append("")
        xyz = np.array(xyz)
        traces.append(go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers+lines", name=f"landmarks: {route}",
                                   line=dict(color=color, width=5), marker=dict(size=4, color=color),
                                   text=labels, hoverinfo="text+name", connectgaps=False))
    f = camera_frustum(40.0)
    traces.append(go.Scatter3d(x=f[:, 0], y=f[:, 1], z=f[:, 2], mode="lines", name="camera (looks down +z)",
                               line=dict(color="black", width=3), hoverinfo="name"))
    verdict = "accepted" if r.success else "not accepted"
    fig = go.Figure(traces)
    fig.update_layout(title=f"{bone}, {title}: registration {verdict}, inlier ratio {r.inlier_ratio:.2f}",
                      height=520, margin=dict(l=0, r=0, t=40, b=0), legend=dict(x=0, y=1),
                      scene=dict(aspectmode="data", xaxis_title="x (mm)", yaxis_title="y (mm)", zaxis_title="z (mm)",
                                 camera=dict(up=dict(x=0, y=-1, z=0), eye=dict(x=0.6, y=-0.6, z=-1.2))))
    return fig


def views_html(layout, session: str, chosen_frame: int | None = None) -> tuple[str, int]:
    """(HTML of every bone's views, number of views): plotly divs that need ``plotly.min.js``
    loaded by the page; a paragraph saying why where a session has none."""
    from .errors import InputError
    from .slicer_session import session_geometry

    try:
        g = session_geometry(layout, session)
    except InputError as e:
        return f"<p>no 3D view: {e}</p>", 0
    parts, n = [], 0
    for bone in g.meshes:
        for caption, fi in view_frames(g.registrations, bone, chosen_frame).items():
            parts.append(bone_figure(g, fi, bone, caption).to_html(full_html=False, include_plotlyjs=False,
                                                                      div_id=f"view3d-{bone}-{fi}"))
            n += 1
    return ("".join(parts) or "<p>no 3D view: no registered frame</p>"), n
