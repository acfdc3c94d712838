"""Check the scorer against NAVSIM's official outputs (the golden files of shared/oracle).

The file format is `navsim-pdms-golden/1` (oracle README §5): scenes with the official
metric-cache block and cases with `trajectory_local` and `official` results.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from drift.data.map import CARPARK_AREA, INTERSECTION, Area, Lane, MapLayers, Roadblock
from drift.data.scene import Scene
from drift.errors import DriftError
from drift.scoring.keys import GOLDEN_V1_KEYS, GOLDEN_V2_KEYS
from drift.scoring.metric_cache import PDM_STATES_KEY, from_golden
from drift.scoring.reference.pdm_score import epdms, score_v1, score_v2

V1_KEYS, V2_KEYS = GOLDEN_V1_KEYS, GOLDEN_V2_KEYS  # the compared keys (drift.scoring.keys)


@dataclass
class CaseCheck:
    scene: str
    case: str
    ours: dict[str, float]
    official: dict[str, float]
    tolerance: float

    def mismatches(self) -> list[str]:
        bad = []
        for key, expected in self.official.items():
            got = self.ours.get(key, math.nan)
            if not (
                abs(got - expected) <= self.tolerance or (math.isnan(got) and math.isnan(expected))
            ):
                bad.append(key)
        return bad


def load_golden(path: str | Path) -> dict:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DriftError(f"{path}: no such golden file") from None
    except ValueError as exc:
        raise DriftError(f"{path}: not JSON ({exc})") from None
    if (
        not isinstance(data, dict)
        or not str(data.get("format", "")).startswith(("navsim-pdms-golden", "navsim-epdms-golden"))
        or "scenes" not in data
    ):
        raise DriftError(
            f"{path}: not a golden file (need format navsim-pdms-golden/1 or navsim-epdms-golden/1 and 'scenes')"
        )
    return data


def official_metrics(values: dict, keys: tuple[str, ...]) -> dict[str, float]:
    return {
        k: (math.nan if values.get(k) is None else float(values[k])) for k in keys if k in values
    }


def check_cases(data: dict, metrics: str, tolerance: float = 1e-6) -> list[CaseCheck]:
    """Score every case with our scorer; one CaseCheck per case."""
    checks = []
    for scene in data["scenes"]:
        if metrics == "pdms":
            cache = from_golden(scene, "v1")
            for case in scene["cases"]:
                result = score_v1(cache, case["trajectory_local"])
                ours = dict(result.metrics, score=result.score)
                checks.append(
                    CaseCheck(
                        scene["name"],
                        case["name"],
                        ours,
                        official_metrics(case["official"], V1_KEYS),
                        tolerance,
                    )
                )
        else:
            now, prev = from_golden(scene, "v2"), from_golden(scene, "v2", prev=True)
            for case in scene["cases"]:
                result = score_v2(now, case["trajectory_local"])
                previous = score_v2(prev, case["trajectory_local_prev"])
                ec, final = epdms(result, previous)
                ours = dict(
                    result.metrics,
                    pdm_score=result.score,
                    two_frame_extended_comfort=ec,
                    score=final,
                )
                checks.append(
                    CaseCheck(
                        scene["name"],
                        case["name"],
                        ours,
                        official_metrics(case["official"], V2_KEYS),
                        tolerance,
                    )
                )
    return checks


def format_report(checks: list[CaseCheck]) -> str:
    lines = []
    for c in checks:
        bad = c.mismatches()
        status = "ok  " if not bad else "FAIL"
        detail = ", ".join(
            f"{k}: ours {c.ours.get(k, math.nan):.6f} vs official {c.official[k]:.6f}" for k in bad
        )
        lines.append(
            f"{status} {c.scene:<22} {c.case:<28} score {c.ours.get('score', math.nan):.6f} vs {c.official.get('score', math.nan):.6f}  {detail}"
        )
    failed = sum(bool(c.mismatches()) for c in checks)
    lines.append(
        f"{len(checks) - failed}/{len(checks)} cases agree on every sub-score (tolerance {checks[0].tolerance if checks else 0:g})"
    )
    return "\n".join(lines)


# ---- golden scene description → the project's map model ----------------------------------------
def golden_map_layers(scene: dict) -> MapLayers:
    """The scene's `map` block (oracle README §5) as MapLayers (ids kept as in the file)."""
    import numpy as np

    m = scene["map"]
    lanes = {}
    for lane in m["lanes"]:
        lanes[lane["id"]] = Lane(
            id=lane["id"],
            name=lane.get("name", lane["id"]),
            layer=lane["layer"],
            roadblock_id=lane["roadblock_id"],
            polygon=np.asarray(lane["polygon"], dtype=float),
            centerline=np.asarray(lane["centerline"], dtype=float),
            speed_limit_mps=float(lane["speed_limit_mps"])
            if lane.get("speed_limit_mps") is not None
            else math.nan,
            width=float("nan"),
            incoming=list(lane.get("incoming", [])),
            outgoing=list(lane.get("outgoing", [])),
        )
    roadblocks = {
        rb["id"]: Roadblock(
            rb["id"],
            rb.get("name", rb["id"]),
            rb["layer"],
            np.asarray(rb["polygon"], dtype=float),
            list(rb["lane_ids"]),
            list(rb.get("incoming", [])),
            list(rb.get("outgoing", [])),
        )
        for rb in m["roadblocks"]
    }
    areas = {}
    for layer, key in ((INTERSECTION, "intersections"), (CARPARK_AREA, "carpark_areas")):
        for area in m.get(key, []):
            areas[area["id"]] = Area(
                area["id"],
                area.get("name", area["id"]),
                layer,
                np.asarray(area["polygon"], dtype=float),
            )
    return MapLayers(scene["name"], lanes, roadblocks, areas)


def golden_scene(
    scene: dict, version: str = "v1", prev: bool = False, pdm_from: str = "official"
) -> Scene:
    """A golden scene description (navsim_frames, agents_global_2hz, map) in the project's scene
    format. PDM-Closed's cached fields come from the official metric cache (``pdm_from="official"``:
    only the ``version``'s reference, the one the file holds) or from our own PDM-Closed
    (``"ours"``: both references)."""
    import numpy as np

    from drift.data.scene import AGENT_TYPES, NUM_FRAMES, NUM_STATES, TL_GREEN, TL_RED

    frames = scene["navsim_frames"]
    agents = scene["agents_global_2hz"]
    start = (
        0 if (version == "v1" or prev) else 1
    )  # v2 files hold 15 frames: "prev" is 0–13, "now" 1–14
    frames, agents = frames[start : start + NUM_FRAMES], agents[start : start + NUM_FRAMES]
    ego_poses = np.array([f["ego_pose_global"] for f in frames], dtype=float)
    times = np.arange(NUM_FRAMES) * 0.5
    fine = np.linspace(-1.5, 5.0, NUM_STATES) + 1.5
    ego_states = np.zeros((NUM_STATES, 7))
    for k in range(2):
        ego_states[:, k] = np.interp(fine, times, ego_poses[:, k])
    ego_states[:, 2] = np.interp(fine, times, np.unwrap(ego_poses[:, 2]))
    tokens: list[str] = []
    index: dict[str, int] = {}
    rows = []
    for f, frame in enumerate(agents):
        for a in frame["agents"]:
            if a["token"] not in index:
                index[a["token"]] = len(tokens)
                tokens.append(a["token"])
            rows.append(
                (
                    f,
                    index[a["token"]],
                    AGENT_TYPES.index(a["type"]),
                    a["x"],
                    a["y"],
                    a["heading"],
                    a["length"],
                    a["width"],
                    a["height"],
                    a.get("vx") or 0.0,
                    a.get("vy") or 0.0,
                )
            )
    rows_arr = np.array(rows, dtype=float).reshape(-1, 11)
    lights = scene["traffic_lights"]
    tl_ids = [str(cid) for cid, _ in lights]
    tl_state = np.tile(
        np.array([TL_RED if red else TL_GREEN for _, red in lights], dtype=np.uint8),
        (NUM_STATES, 1),
    )
    layers = golden_map_layers(scene)
    route_blocks = [str(r) for r in scene["route_roadblock_ids"]]
    route_lanes = [
        lane
        for rb in route_blocks
        if rb in layers.roadblocks
        for lane in layers.roadblocks[rb].lane_ids
    ]
    block = scene["metric_cache_prev" if prev else "metric_cache"]
    extras: dict = {}
    if pdm_from == "official":
        # the file's own reference: golden_v1's metric cache is v1.1's (v1-ranked), golden_v2's
        # is HEAD's (v2-ranked, navsim.md §4.1), so it goes under that version's key only
        extras = {
            PDM_STATES_KEY[version]: np.stack(
                [
                    [p["rear_axle"][0], p["rear_axle"][1], p["rear_axle"][2]] + [0.0] * 8
                    for p in block["pdm_closed_trajectory"]
                ]
            ),
            "pdm_centerline": np.asarray(block["centerline"], dtype=float),
            "pdm_route_lane_ids": list(block["route_lane_ids"]),
        }
    current = frames[3]
    scene_record = Scene(
        token=current["token"],
        source="golden",
        split="golden",
        log_name=scene["name"],
        map_name=scene["name"],
        timestamp_us=int(current["timestamp"]),
        predecessor_token="",
        ego_poses=ego_poses,
        ego_velocity=np.array([f["ego_velocity"] for f in frames], dtype=np.float32),
        ego_acceleration=np.array([f["ego_acceleration"] for f in frames], dtype=np.float32),
        driving_command=np.array([f["driving_command"] for f in frames[:4]], dtype=np.int8),
        ego_states=ego_states,
        agent_frame=rows_arr[:, 0].astype(np.int8),
        agent_track=rows_arr[:, 1].astype(np.int32),
        agent_type=rows_arr[:, 2].astype(np.int8),
        agent_box=rows_arr[:, 3:9],
        agent_velocity=rows_arr[:, 9:11],
        agent_tokens=tokens,
        tl_connector_ids=tl_ids,
        tl_state=tl_state,
        route_roadblock_ids=route_blocks,
        route_lane_ids=route_lanes,
        route_centerline=np.zeros((0, 3)),
        extras=extras,
    )
    if pdm_from == "ours":
        from drift.scoring.curation import add_pdm_closed

        add_pdm_closed(scene_record, layers)
    return scene_record
