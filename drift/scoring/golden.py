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
from drift.errors import DriftError
from drift.scoring.metric_cache import from_golden
from drift.scoring.pdm_score import epdms, score_v1, score_v2

V1_KEYS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "score",
)
V2_KEYS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "multiplicative_metrics_prod",
    "pdm_score",
    "two_frame_extended_comfort",
    "score",
)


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


def _official(values: dict, keys: tuple[str, ...]) -> dict[str, float]:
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
                        _official(case["official"], V1_KEYS),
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
                        _official(case["official"], V2_KEYS),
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
