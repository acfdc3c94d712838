"""Hand-built NAVSIM metric caches for the scorer's quirk tests (navsim.md §3–4, §7).

A straight road along +x in a local frame (optionally rotated / translated into a UTM-like
frame by the property tests):

    y =  8.75 ┌──────────────────────────────────┐
              │ oncoming lane 2001 (roadblock 2000, not on the route)
    y =  5.25 ├──────────────────────────────────┤
              │ forward lane 1002 (left)          │  roadblock 1000
    y =  1.75 ├ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─ ─┤
              │ forward lane 1001 (ego lane)      │
    y = −1.75 └──────────────────────────────────┘   x from −60 m to 160 m

Route lanes 1001 and 1002; an optional INTERSECTION box; the PDM-Closed centerline along y = 0;
the PDM-Closed reference trajectory: 51 states at 0.1 s at constant speed from the ego pose.
Agents are given per 10 Hz step as box dicts and go through ``observation_from_tracks``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from shapely.geometry import Polygon

from drift.scoring.constants import HEADING, X, Y
from drift.scoring.metric_cache import (
    AGENT_CLASSES,
    RED_LIGHT_PREFIX,
    MetricCache,
    ego_state_vector,
    observation_from_tracks,
)

T0_US = 1_630_000_001_500_000  # the current frame's timestamp (as in the golden files)
STEP_US = 100_000
X_MIN, X_MAX = -60.0, 160.0
LANE_WIDTH = 3.5
EGO_LANE = (-1.75, 1.75)  # lane 1001
LEFT_LANE = (1.75, 5.25)  # lane 1002
ONCOMING_LANE = (5.25, 8.75)  # lane 2001
V1_STEPS, V2_STEPS = 51, 41  # navsim.md §3.5: 0 … 5.0 s [v1], 0 … 4.0 s [v2]


def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """(4, 2) axis-aligned rectangle, counter-clockwise."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def track(
    token: str,
    x: float,
    y: float,
    vx: float = 0.0,
    vy: float = 0.0,
    heading: float = 0.0,
    kind: str = "vehicle",
    length: float = 4.8,
    width: float = 2.0,
    steps: int = V1_STEPS,
) -> list[dict | None]:
    """A box moving at constant velocity, one dict per 10 Hz step (velocity 0 for non-agents)."""
    agent = kind in AGENT_CLASSES
    return [
        {
            "token": token,
            "type": kind,
            "is_agent": agent,
            "x": x + vx * 0.1 * k,
            "y": y + vy * 0.1 * k,
            "heading": heading,
            "length": length,
            "width": width,
            "vx": vx if agent else None,
            "vy": vy if agent else None,
        }
        for k in range(steps)
    ]


def straight_trajectory(speed: float, y: float = 0.0, n: int = 8) -> np.ndarray:
    """(n, 3) local poses at 0.5 s: constant speed along +x at lateral offset y."""
    t = 0.5 * (np.arange(n) + 1)
    return np.stack([speed * t, np.full(n, y), np.zeros(n)], axis=-1)


def braking_trajectory(speed: float, decel: float, n: int = 8) -> np.ndarray:
    """(n, 3) local poses at 0.5 s: constant deceleration from ``speed`` to a stop, then still."""
    t = 0.5 * (np.arange(n) + 1)
    t_stop = speed / decel
    tt = np.minimum(t, t_stop)
    x = speed * tt - 0.5 * decel * tt**2
    return np.stack([x, np.zeros(n), np.zeros(n)], axis=-1)


def build_cache(
    ego_speed: float = 10.0,
    *,
    ego_y: float = 0.0,
    ego_x: float = 0.0,
    ego_accel: tuple[float, float] = (0.0, 0.0),
    version: str = "v1",
    agents: Sequence[list[dict | None]] = (),
    intersection: tuple[float, float, float, float] | None = None,
    red_lights: dict[int, list[np.ndarray]] | None = None,
    pdm_speed: float | None = None,
    centerline: np.ndarray | None = None,
    road_right: float = EGO_LANE[0],
    route_lane_ids: Sequence[str] = ("1001", "1002"),
    past_states: np.ndarray | None = None,
    human_trajectory: np.ndarray | None = None,
    time_us: int = T0_US,
    token: str = "hand_built",
) -> MetricCache:
    """A MetricCache on the straight road; ``agents`` are per-step lists from :func:`track`
    (None where a track is absent); ``red_lights`` maps a step to its red-light polygons."""
    steps = V1_STEPS if version == "v1" else V2_STEPS
    per_step = [[a[k] for a in agents if k < len(a) and a[k] is not None] for k in range(steps)]
    red = None
    if version == "v2":
        red_lights = red_lights or {}
        red = [
            (
                [f"{RED_LIGHT_PREFIX}{600 + i}" for i in range(len(red_lights.get(k, [])))],
                [np.asarray(p, dtype=float) for p in red_lights.get(k, [])],
            )
            for k in range(steps)
        ]
    observation = observation_from_tracks(per_step, red)

    ids = ["1000", "2000", "1001", "1002", "2001"]
    types = ["ROADBLOCK", "ROADBLOCK", "LANE", "LANE", "LANE"]
    polygons = [
        rect(X_MIN, X_MAX, road_right, LEFT_LANE[1]),
        rect(X_MIN, X_MAX, *ONCOMING_LANE),
        rect(X_MIN, X_MAX, road_right, EGO_LANE[1]),
        rect(X_MIN, X_MAX, *LEFT_LANE),
        rect(X_MIN, X_MAX, *ONCOMING_LANE),
    ]
    if intersection is not None:
        ids.append("9000")
        types.append("INTERSECTION")
        polygons.append(rect(*intersection))

    if centerline is None:
        xs = np.linspace(X_MIN, X_MAX, 23)
        centerline = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=-1)

    ego = ego_state_vector((ego_x, ego_y, 0.0), (ego_speed, 0.0), ego_accel)
    speed = ego_speed if pdm_speed is None else pdm_speed
    pdm_states = np.zeros((51, 11))
    pdm_states[:, X] = ego_x + speed * 0.1 * np.arange(51)
    pdm_states[:, Y] = ego_y
    pdm_states[:, HEADING] = 0.0
    past_times = None
    if past_states is not None:
        past_times = time_us + np.arange(-3, 1, dtype=np.int64) * 500_000
    return MetricCache(
        token=token,
        time_us=int(time_us),
        ego_state=ego,
        observation=observation,
        map_ids=ids,
        map_types=types,
        map_polygons=polygons,
        route_lane_ids=list(route_lane_ids),
        centerline=np.asarray(centerline, dtype=float),
        pdm_times_us=time_us + np.arange(51, dtype=np.int64) * STEP_US,
        pdm_states=pdm_states,
        past_times_us=past_times,
        past_states=past_states,
        human_trajectory=None if human_trajectory is None else np.asarray(human_trajectory),
    )


def past_states(
    speed: float = 10.0, ax: float | Sequence[float] = 0.0, ego_x: float = 0.0
) -> np.ndarray:
    """(4, 11) ego states at −1.5, −1.0, −0.5, 0 s driving along y = 0 at ``speed`` (ax logged
    as given: a scalar or one value per frame)."""
    t = np.array([-1.5, -1.0, -0.5, 0.0])
    axs = np.broadcast_to(np.asarray(ax, dtype=float), (4,))
    return np.stack(
        [
            ego_state_vector((ego_x + speed * ti, 0.0, 0.0), (speed, 0.0), (a, 0.0))
            for ti, a in zip(t, axs, strict=True)
        ]
    )


# ---- independent geometry (navsim.md §3.4), to check that a scene is what it claims ----------
REAR_TO_CENTRE, HALF_LENGTH, HALF_WIDTH = 1.461, 2.588, 1.1485


def ego_polygon(state: np.ndarray) -> Polygon:
    """The ego footprint of one rear-axle state: centre 1.461 m ahead, 5.176 × 2.297 m."""
    h = state[HEADING]
    u = np.array([np.cos(h), np.sin(h)])
    n = np.array([-np.sin(h), np.cos(h)])
    c = state[[X, Y]] + REAR_TO_CENTRE * u
    return Polygon(
        [
            c + HALF_LENGTH * u + HALF_WIDTH * n,
            c - HALF_LENGTH * u + HALF_WIDTH * n,
            c - HALF_LENGTH * u - HALF_WIDTH * n,
            c + HALF_LENGTH * u - HALF_WIDTH * n,
        ]
    )


def centre_x(states: np.ndarray) -> np.ndarray:
    """(T,) x of the footprint centre (the progress coordinate on the straight centerline)."""
    return states[:, X] + REAR_TO_CENTRE * np.cos(states[:, HEADING])


def contact_steps(cache: MetricCache, states: np.ndarray, token: str) -> list[int]:
    """The 10 Hz steps at which the ego footprint (states (41, 11)) touches ``token``'s box."""
    index = cache.observation.tokens.index(token)
    out = []
    for t, state in enumerate(states):
        ids, corners = cache.observation.steps[t]
        ego = ego_polygon(state)
        if any(
            int(i) == index and ego.intersects(Polygon(c))
            for i, c in zip(ids, corners, strict=True)
        ):
            out.append(t)
    return out


def simulate(cache: MetricCache, poses_local: np.ndarray) -> np.ndarray:
    """(2, 41, 11): [PDM-Closed, agent] simulated as the scorer does (navsim.md §3.1–3.3), built
    from the public simulation functions."""
    from drift.scoring.reference.simulation import (
        agent_proposal_states,
        local_to_global_poses,
        reference_proposal_states,
        simulate_proposals,
    )

    origin = cache.ego_state[[X, Y, HEADING]]
    agent = agent_proposal_states(
        cache.ego_state, cache.time_us, local_to_global_poses(poses_local, origin), 0.5
    )
    reference = reference_proposal_states(cache.pdm_times_us, cache.pdm_states, cache.time_us)
    return simulate_proposals(np.stack([reference, agent]), cache.ego_state)
