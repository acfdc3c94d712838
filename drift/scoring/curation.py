"""Build-time metric-cache fields and curation of the embedded benchmark.

Every scene gets PDM-Closed's trajectory, centerline and corrected route at build time (NAVSIM's
metric cache does the same, navsim.md §3.5). With curation on, a scene is dropped when the logged
human fails it (an at-fault collision, leaving the drivable area or a TTC violation: a simulation
artifact, not a driving problem) or when it is near-trivial (the constant-velocity agent already
reaches ``cv_max_pdms``), in the spirit of navtest's challenging-scene selection. Thresholds are
chosen on the val split (``drift-data curation-stats``), never on test, and recorded in the manifest.

``data.curation.pdm_closed`` picks the implementation of PDM-Closed: ``fast`` (default,
:func:`drift.scoring.fast.pdm_closed.pdm_closed_fast`) or ``reference`` (the readable
:func:`drift.scoring.reference.pdm_closed.pdm_closed`); both give the same fields and keep the
same scenes (tests/test_pdm_closed_fast.py). The human's failures are not checked before
PDM-Closed: on the test split they are 10 % of the candidates (the constant-velocity filter,
which needs PDM-Closed's progress, drops most), and scoring the human apart cost more than the
PDM-Closed runs it saved (issue 15 note).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drift.data.map import MapLayers
from drift.data.scene import CURRENT_FRAME, CURRENT_STATE, TL_RED, Scene
from drift.errors import ConfigError
from drift.scoring.fast.pdm_closed import pdm_closed_fast
from drift.scoring.metric_cache import PDM_STATES_KEY, ego_state_vector, frame_boxes
from drift.scoring.reference.pdm_closed import PDMClosedResult, pdm_closed

# data.curation.pdm_closed: the implementation of PDM-Closed at build time (same results)
PDM_CLOSED = {"fast": pdm_closed_fast, "reference": pdm_closed}


def implementation(curation: dict[str, Any]) -> str:
    """``curation["pdm_closed"]`` (default ``fast``), checked."""
    name = str(curation.get("pdm_closed", "fast"))
    if name not in PDM_CLOSED:
        raise ConfigError(
            f"data.curation.pdm_closed={name!r}: expected one of {', '.join(PDM_CLOSED)}"
        )
    return name


def add_pdm_closed(scene: Scene, layers: MapLayers, pdm_closed_impl: str = "fast") -> None:
    """Run PDM-Closed on the scene (navsim.md §3.14) and store its fields in ``scene.extras``:
    the reference ranked by the v1 scorer (``pdm_states``, PDMS) and by the v2 scorer
    (``pdm_states_v2``, EPDMS; navsim.md §4.1), from one simulation of the 15 proposals.
    ``pdm_closed_impl``: ``fast`` or ``reference`` (:data:`PDM_CLOSED`; the same fields)."""
    result = PDM_CLOSED[pdm_closed_impl](layers, *pdm_closed_inputs(scene))
    store_pdm_closed(scene, result)


def pdm_closed_inputs(scene: Scene) -> tuple:
    """The scene's PDM-Closed arguments after ``layers``: (11,) ego state, time, route roadblock
    ids, the current boxes and the red on-route lane connectors."""
    ego = ego_state_vector(
        scene.ego_pose, scene.ego_velocity[CURRENT_FRAME], scene.ego_acceleration[CURRENT_FRAME]
    )
    route = set(scene.route_lane_ids)
    red = [
        cid
        for cid, state in zip(scene.tl_connector_ids, scene.tl_state[CURRENT_STATE], strict=True)
        if state == TL_RED and cid in route
    ]
    return (
        ego,
        scene.timestamp_us,
        scene.route_roadblock_ids,
        frame_boxes(scene, CURRENT_FRAME),
        red,
    )


def store_pdm_closed(scene: Scene, result: PDMClosedResult) -> None:
    """PDM-Closed's metric-cache fields in ``scene.extras``."""
    scene.extras[PDM_STATES_KEY["v1"]] = result.states.astype(np.float64)
    scene.extras[PDM_STATES_KEY["v2"]] = result.states_v2.astype(np.float64)
    scene.extras["pdm_centerline"] = result.centerline.astype(np.float64)
    scene.extras["pdm_route_lane_ids"] = list(result.route_lane_ids)
    scene.extras["pdm_route_roadblock_ids"] = list(result.route_roadblock_ids)


def reference_scores(scene: Scene, layers: MapLayers) -> dict[str, float]:
    """v1 PDMS sub-scores of the human and of the constant-velocity agent on this scene."""
    from drift.scoring.baselines import constant_velocity_poses
    from drift.scoring.fast import score_batch
    from drift.scoring.metric_cache import from_scene

    cache = from_scene(scene, layers, "v1")
    speed = float(np.linalg.norm(scene.ego_status()[:2]))
    poses = np.stack([scene.human_trajectory(), constant_velocity_poses(speed)])
    human, cv = score_batch([cache, cache], poses, "v1")
    return {
        "human_pdms": human.score,
        "human_nc": human.metrics["no_at_fault_collisions"],
        "human_dac": human.metrics["drivable_area_compliance"],
        "human_ttc": human.metrics["time_to_collision_within_bound"],
        "cv_pdms": cv.score,
    }


def annotate(scene: Scene, layers: MapLayers, curation: dict[str, Any]) -> bool:
    """Add the metric-cache fields (PDM-Closed: ``curation["pdm_closed"]``, fast by default);
    return whether the scene is kept."""
    add_pdm_closed(scene, layers, implementation(curation))
    if not curation.get("enabled", False):
        return True
    scores = reference_scores(scene, layers)
    scene.extras["curation_scores"] = scores
    failed = min(scores["human_nc"], scores["human_dac"], scores["human_ttc"]) < 1.0
    if curation.get("drop_human_failures", True) and failed:
        return False
    return scores["cv_pdms"] < float(curation.get("cv_max_pdms", 1.01))


# data.curation.pdm_closed picks an implementation of the same fields: not part of the build
# request (drift.data.build.recorded_config), so a cache built either way is the same request
annotate.execution_keys = ("pdm_closed",)  # type: ignore[attr-defined]


def curation_stats(
    path: str, thresholds: tuple[float, ...] = (0.6, 0.7, 0.8, 0.9, 0.95, 1.01)
) -> str:
    """Human failures and constant-velocity PDMS on an uncurated cache, and what each
    ``cv_max_pdms`` would keep: the table thresholds are chosen from (on val, never on test)."""
    from drift.data.cache import SceneCache

    cache = SceneCache(path)
    rows = []
    for scene in cache:
        scores = reference_scores(scene, cache.map(scene.map_name))
        rows.append(scores)
    n = len(rows)
    human_fail = np.array([min(r["human_nc"], r["human_dac"], r["human_ttc"]) < 1 for r in rows])
    cv = np.array([r["cv_pdms"] for r in rows])
    human = np.array([r["human_pdms"] for r in rows])
    lines = [
        f"{path}: {n} scenes (split {cache.split})",
        f"human fails (NC, DAC or TTC < 1): {human_fail.mean():.1%}  "
        f"[NC {np.mean([r['human_nc'] < 1 for r in rows]):.1%}, DAC {np.mean([r['human_dac'] < 1 for r in rows]):.1%}, "
        f"TTC {np.mean([r['human_ttc'] < 1 for r in rows]):.1%}]",
        "cv_max_pdms  kept   human PDMS  CV PDMS (on the kept scenes)",
    ]
    for threshold in thresholds:
        keep = ~human_fail & (cv < threshold)
        if keep.any():
            lines.append(
                f"  {threshold:5.2f}    {keep.mean():6.1%}   {human[keep].mean():.3f}       {cv[keep].mean():.3f}"
            )
    return "\n".join(lines)
