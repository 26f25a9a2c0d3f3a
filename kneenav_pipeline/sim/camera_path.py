"""The simulated surgeon's views of the knee: stations the hand-held camera visits in a TKA.

Trajectory model. A session visits the configured stations in a cycle (anterior, medial, distal,
gap, lateral by default; each subject starts at a random one). The cycle takes the session's
length, at most ``MAX_CYCLE_S``, shared by the stations' relative ``dwell`` (at least
``MIN_DWELL_S`` each), so a session of 2 s or more sees each station once; the camera dwells at a
station and moves to the next over the last ``BLEND`` of its dwell (a smoothstep of every
parameter). In a 2 s session those moves take 0.15-0.3 s: quick for a hand, so those frames carry
motion (rolling shutter, the depth-to-color delay) as a real recording's repositioning does.
The dwells favour the views that alone show a landmark (the gap: the posterior condyles; the
front: the anterior cortex), aiming at each of the 13 landmarks in a fifth of the frames.
Around each station's mean the camera drifts and shakes as a held camera does (:meth:`.scene.KneeScene.T_world_cam`).

Stations (angles in the femur's anatomical frame, deg; the camera's direction from the knee is
``(sin az, cos az cos el, -cos az sin el)``, az toward +x, el below the horizontal toward the feet):

- ``anterior``: the trochlea and the distal femur from the front, knee flexed 70-100 deg (the
  scene's ``flexion_deg``): Whiteside's line, the knee centre, the distal condyles, the anterior
  cortex.
- ``medial`` / ``lateral``: from the side, 45-60 deg off the front, 80-95 deg flexion, looking at
  the epicondyle through the retracted gutter.
- ``distal``: deep flexion (110-125 deg) with the tibia pulled forward by a retractor behind it
  (``DISTAL_SUBLUXATION_MM`` more), the camera low at the foot end looking up the femur's axis:
  the distal condyles and the tibial plateau.
- ``gap``: deeper flexion (115-125 deg), the tibia distracted ``GAP_DISTRACTION_MM`` along its axis
  (a spreader in the flexion gap), the camera in front of the shin looking up it (120 deg below the
  horizontal): the posterior condyles through the opened gap (:data:`.tissue.GAP_POCKET_CENTRE_MM`),
  with the distal condyles end-on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLEND = 0.5                    # share of a station's dwell spent moving to the next
MIN_DWELL_S = 0.3              # at least this long at a station
MAX_CYCLE_S = 20.0             # one round of the stations at most this long
DISTAL_SUBLUXATION_MM = 16.0   # the tibia pulled forward for the distal view (on top of the subject's)
GAP_EL_DEG = 120.0
GAP_FLEXION_DEG = (115.0, 125.0)
GAP_DISTRACTION_MM = 12.0


@dataclass(frozen=True)
class Station:
    az_deg: float              # mean azimuth toward the knee's lateral side (+) or medial (-)
    el_deg: float              # mean elevation below the horizontal
    az_swing_deg: float        # drift amplitudes around the mean
    el_swing_deg: float
    flexion_deg: tuple | None  # knee flexion range at the station (None: the scene's)
    subluxation_mm: float      # extra anterior pull of the tibia
    target_mm: tuple           # what the camera looks at (femur frame; x toward lateral)
    distraction_mm: float = 0.0  # the tibia pushed along its own axis away from the femur (a spreader)
    dwell: float = 1.0         # relative time at the station in a cycle


STATIONS = {
    "anterior": Station(0.0, 38.0, 18.0, 14.0, None, 0.0, (0.0, 10.0, -22.0), dwell=1.2),
    "medial": Station(-52.0, 24.0, 8.0, 8.0, (80.0, 95.0), 0.0, (-30.0, 0.0, -8.0), dwell=0.8),
    "lateral": Station(52.0, 24.0, 8.0, 8.0, (80.0, 95.0), 0.0, (30.0, 0.0, -8.0), dwell=0.8),
    "distal": Station(0.0, 50.0, 12.0, 8.0, (95.0, 110.0), DISTAL_SUBLUXATION_MM, (0.0, -15.0, -30.0), dwell=0.9),
    "gap": Station(0.0, GAP_EL_DEG, 10.0, 6.0, GAP_FLEXION_DEG, 0.0, (0.0, -26.0, -14.0), GAP_DISTRACTION_MM,
                   dwell=1.5),
}
DEFAULT_STATIONS = ("anterior", "medial", "distal", "gap", "lateral")


def station_weights(t: float, seconds: float, stations, offset: float) -> dict[str, float]:
    """{station: weight} at time ``t`` (s) of a session of ``seconds``, weights summing to 1:
    the current station's dwell (its share of the cycle by :attr:`Station.dwell`), then a
    smoothstep into the next; ``offset`` (in stations, e.g. a random draw in [0, n)) is where the
    subject's cycle starts."""
    stations = list(stations)
    n = len(stations)
    if n == 1:
        return {stations[0]: 1.0}
    rel = np.array([STATIONS[name].dwell for name in stations], float)
    dwell_s = np.maximum(min(float(seconds), MAX_CYCLE_S) * rel / rel.sum(), MIN_DWELL_S)
    edges = np.concatenate([[0.0], np.cumsum(dwell_s)])
    tau = (t + offset / n * edges[-1]) % edges[-1]
    k = int(np.clip(np.searchsorted(edges, tau, side="right") - 1, 0, n - 1))
    x = np.clip(((tau - edges[k]) / dwell_s[k] - (1 - BLEND)) / BLEND, 0.0, 1.0)
    w_next = float(x * x * (3 - 2 * x))
    out = {name: 0.0 for name in stations}
    out[stations[k]] += 1.0 - w_next
    out[stations[(k + 1) % n]] += w_next
    return out


def blended(weights: dict[str, float], lateral: float, scene_flexion: tuple[float, float]) -> dict:
    """The station parameters mixed by ``weights``: az, el, swings (deg), flexion range (deg),
    extra subluxation (mm) and target (mm, femur frame); ``lateral`` (+1 right knee, -1 left)
    turns the stations' lateral (+x) to the knee's lateral side."""
    out = {"az": 0.0, "el": 0.0, "az_swing": 0.0, "el_swing": 0.0, "flex_lo": 0.0, "flex_hi": 0.0,
           "subluxation": 0.0, "distraction": 0.0, "target": np.zeros(3)}
    for name, w in weights.items():
        st = STATIONS[name]
        lo, hi = st.flexion_deg or scene_flexion
        out["az"] += w * st.az_deg * lateral
        out["el"] += w * st.el_deg
        out["az_swing"] += w * st.az_swing_deg
        out["el_swing"] += w * st.el_swing_deg
        out["flex_lo"] += w * lo
        out["flex_hi"] += w * hi
        out["subluxation"] += w * st.subluxation_mm
        out["distraction"] += w * st.distraction_mm
        out["target"] = out["target"] + w * np.array([st.target_mm[0] * lateral, *st.target_mm[1:]])
    return out
