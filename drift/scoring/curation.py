"""Build-time metric-cache fields and curation of the embedded benchmark.

Every scene gets PDM-Closed's trajectory, centerline and corrected route at build time (NAVSIM's
metric cache does the same, navsim.md §3.5). With curation on, a scene is dropped when the logged
human fails it (an at-fault collision, leaving the drivable area or a TTC violation: a simulation
artifact, not a driving problem) or when it is near-trivial (the constant-velocity agent already
reaches ``cv_max_pdms``), in the spirit of navtest's challenging-scene selection. Thresholds are
chosen on the val split (``drift-data curation-stats``), never on test, and recorded in the manifest.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drift.data.map import MapLayers
from drift.data.scene import CURRENT_FRAME, CURRENT_STATE, TL_RED, Scene
from drift.scoring.metric_cache import _frame_boxes, ego_state_vector
from drift.scoring.pdm_closed import pdm_closed


def add_pdm_closed(scene: Scene, layers: MapLayers) -> None:
    """Run PDM-Closed on the scene (navsim.md §3.14) and store its fields in ``scene.extras``."""
    ego = ego_state_vector(
        scene.ego_pose, scene.ego_velocity[CURRENT_FRAME], scene.ego_acceleration[CURRENT_FRAME]
    )
    route = set(scene.route_lane_ids)
    red = [
        cid
        for cid, state in zip(scene.tl_connector_ids, scene.tl_state[CURRENT_STATE], strict=True)
        if state == TL_RED and cid in route
    ]
    result = pdm_closed(
        layers,
        ego,
        scene.timestamp_us,
        scene.route_roadblock_ids,
        _frame_boxes(scene, CURRENT_FRAME),
        red,
    )
    scene.extras["pdm_states"] = result.states.astype(np.float64)
    scene.extras["pdm_centerline"] = result.centerline.astype(np.float64)
    scene.extras["pdm_route_lane_ids"] = list(result.route_lane_ids)
    scene.extras["pdm_route_roadblock_ids"] = list(result.route_roadblock_ids)


def reference_scores(scene: Scene, layers: MapLayers) -> dict[str, float]:
    """v1 PDMS sub-scores of the human and of the constant-velocity agent on this scene."""
    from components.agents.reference import ConstantVelocityAgent
    from drift.scoring.metric_cache import from_scene
    from drift.scoring.pdm_score import score_v1

    cache = from_scene(scene, layers, "v1")
    human = score_v1(cache, scene.human_trajectory())
    cv = score_v1(cache, ConstantVelocityAgent().plan(scene))
    return {
        "human_pdms": human.score,
        "human_nc": human.metrics["no_at_fault_collisions"],
        "human_dac": human.metrics["drivable_area_compliance"],
        "human_ttc": human.metrics["time_to_collision_within_bound"],
        "cv_pdms": cv.score,
    }


def annotate(scene: Scene, layers: MapLayers, curation: dict[str, Any]) -> bool:
    """Add the metric-cache fields; return whether the scene is kept."""
    add_pdm_closed(scene, layers)
    if not curation.get("enabled", False):
        return True
    scores = reference_scores(scene, layers)
    scene.extras["curation_scores"] = scores
    human_fails = min(scores["human_nc"], scores["human_dac"], scores["human_ttc"]) < 1.0
    if curation.get("drop_human_failures", True) and human_fails:
        return False
    return scores["cv_pdms"] < float(curation.get("cv_max_pdms", 1.01))
