"""The soft tissue of the knee scene (mm, in the bones' anatomical frames): the thigh and calf
envelopes carved by a medial parapatellar arthrotomy, the menisci and the infrapatellar fat pad
over the tibia, the everted patella; and the per-subject size of the tibia's exposure.

Each builder returns :class:`.scene.SceneObject` fields (a dict) for ``KneeScene`` to add.
"""

from __future__ import annotations

import numpy as np

from ..lib.camera import make_T, rotation_about
from . import shapes


# the joint space behind and below the posterior condyles (femur frame, mm): in deep flexion the
# condyles' posterior faces look down the tibia into it, and with the tibia distracted the camera
# sees them through it (the gap station of :mod:`.camera_path`)
GAP_POCKET_CENTRE_MM = (0.0, -40.0, -12.0)
GAP_POCKET_RADII_MM = (42.0, 14.0, 24.0)


def draw_exposure(ex: np.random.Generator) -> dict:
    """The tibia's exposure of one subject (mm, s, rad): the wound's height and half sizes, the
    fat pad's offset and half width, the subluxation's amplitude, period and phase."""
    return {"wound_z_mm": float(ex.uniform(-5.0, 1.0)),
            "wound_half_width_mm": float(ex.uniform(32.0, 40.0)),
            "wound_half_height_mm": float(ex.uniform(13.0, 19.0)),
            "fat_pad_x_mm": float(ex.uniform(-8.0, 8.0)),
            "fat_pad_half_width_mm": float(ex.uniform(10.0, 18.0)),
            "subluxation_mm": float(ex.uniform(2.0, 8.0)),
            "subluxation_period_s": float(ex.uniform(5.0, 11.0)),
            "subluxation_phase": float(ex.uniform(0.0, 2 * np.pi))}


def envelopes(r: np.random.Generator, e: dict) -> list[dict]:
    """The thigh and calf envelopes (SceneObject fields; attached to femur and tibia) carved by the
    surgical opening; ``r`` draws the femoral wound, ``e`` is the subject's :func:`draw_exposure`.

    The opening is a medial parapatellar arthrotomy with the patella everted: it exposes the
    distal femur widely (proximally to the anterior cortex, at the epicondyles through the
    retracted medial and lateral gutters, and the posterior condyles through the flexion gap) and, on the tibia, the anterior half of the plateau and the proximal
    anterior cortex down to ~15 mm below the joint line, through the skin in front of the
    tibia. The menisci and the infrapatellar fat pad (:func:`tibial_soft_tissue`) partly
    cover that rim. The tibial opening's size varies per subject (``exposure``); through the
    session the tibia's anterior subluxation (a retractor behind it) and the flexion move it.
    """
    fw_c = np.array([0.0, 22.0, -24.0 + r.uniform(-4, 4)])
    fw_r = np.array([38.0 + r.uniform(-4, 4), 42.0, 48.0 + r.uniform(-5, 5)])
    r.uniform(-4, 4)     # the first round's tibial draw, kept so the later draws stay the same
    # the well reaches the plateau's middle (y -16): with the tibia pulled forward the surgeon sees
    # the whole plateau but its posterior rim
    tw_c = np.array([0.0, 20.0, e["wound_z_mm"]])
    tw_r = np.array([e["wound_half_width_mm"], 36.0, e["wound_half_height_mm"]])

    def thigh_wound(p):
        # the arthrotomy, its proximal extension over the anterior cortex, and the medial and
        # lateral gutters held open by retractors (the epicondyles are seen through them)
        d = shapes.ellipsoid_sdf(p, fw_c, fw_r)
        d = np.minimum(d, shapes.ellipsoid_sdf(p, np.array([0.0, 34.0, 56.0]), np.array([30.0, 44.0, 48.0])))
        for side in (-1.0, 1.0):
            d = np.minimum(d, shapes.ellipsoid_sdf(p, np.array([side * 50.0, -6.0, 8.0]), np.array([22.0, 24.0, 24.0])))
        d = np.minimum(d, shapes.ellipsoid_sdf(p, np.array(GAP_POCKET_CENTRE_MM), np.array(GAP_POCKET_RADII_MM)))
        return d

    def thigh(p):
        d = shapes.capsule_sdf(p, np.array([0.0, -6.0, 45.0]), np.array([0.0, -10.0, 260.0]), 60.0)
        d = shapes.smooth_min(d, shapes.ellipsoid_sdf(p, np.array([0.0, -2.0, 12.0]), np.array([56.0, 46.0, 30.0])), 10.0)
        return shapes.smooth_max(d, -thigh_wound(p), 4.0)

    def calf_wound(p):
        # an elliptic well above the wound's centre (open through the envelope's top and the
        # skin in front), a half-ellipsoid below it: the cortex is bared down to tw_c - tw_r
        q = p - tw_c
        q[:, 2] = np.minimum(q[:, 2], 0.0)
        return shapes.ellipsoid_sdf(q, np.zeros(3), tw_r)

    def calf(p):
        d = shapes.capsule_sdf(p, np.array([0.0, 0.0, -14.0]), np.array([0.0, -8.0, -260.0]), 52.0)
        d = shapes.smooth_min(d, shapes.ellipsoid_sdf(p, np.array([0.0, 2.0, -10.0]), np.array([50.0, 44.0, 22.0])), 8.0)
        return shapes.smooth_max(d, -calf_wound(p), 4.0)

    tv, tf = shapes.implicit(thigh, [-80, -80, -60], [80, 70, 262], 3.0)
    cv, cf = shapes.implicit(calf, [-70, -70, -262], [70, 65, 16], 3.0)
    return [dict(name="tissue_thigh", material="tissue", vertices=tv, faces=tf, parent="femur", wound=thigh_wound),
            dict(name="tissue_calf", material="tissue", vertices=cv, faces=cf, parent="tibia", wound=calf_wound)]


def tibial_soft_tissue(e: dict) -> list[dict]:
    """The menisci (C-shaped rims on the plateau's periphery, open toward the eminence) and the
    infrapatellar fat pad in front of the anterior rim: unlabelled tissue over the tibia."""
    out = []
    for k, side in enumerate((1.0, -1.0)):
        c = np.array([side * 20.0, -2.0, 1.5])

        def meniscus(p, c=c, side=side):
            q = p - c
            ring = np.hypot(np.hypot(q[:, 0] / 1.25, q[:, 1]) - 16.0, q[:, 2]) - 3.2
            return shapes.smooth_max(ring, -side * q[:, 0] - 4.0, 1.0)   # open toward the midline

        v, f = shapes.implicit(meniscus, c - [26, 22, 6], c + [26, 22, 6], 1.5)
        out.append(dict(name=f"meniscus_{k}", material="meniscus", vertices=v, faces=f, parent="tibia"))
    fat_c = np.array([e["fat_pad_x_mm"], 28.0, -5.0])
    fat_r = np.array([e["fat_pad_half_width_mm"], 7.0, 10.0])

    def fat_pad(p):
        return shapes.ellipsoid_sdf(p, fat_c, fat_r)

    v, f = shapes.implicit(fat_pad, fat_c - fat_r - 3, fat_c + fat_r + 3, 2.0)
    return out + [dict(name="fat_pad", material="fat", vertices=v, faces=f, parent="tibia")]


def everted_patella(lateral: float) -> dict:
    """The patella everted beside the femur's lateral side (``lateral``: +1 or -1, the sign of x)."""

    def sdf(p):
        return shapes.ellipsoid_sdf(p, np.zeros(3), np.array([21.0, 11.0, 24.0]))

    v, f = shapes.implicit(sdf, [-24, -14, -27], [24, 14, 27], 2.0)
    R = rotation_about([0, 0, 1.0], 90.0 * lateral)
    return dict(name="patella", material="patella", vertices=v, faces=f, parent="femur",
                T_parent_obj=make_T(R, [lateral * 82.0, 38.0, 32.0]))
