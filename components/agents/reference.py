"""Reference planners scored like models (navsim.md §5.1): human, constant velocity, PDM-Closed."""

from __future__ import annotations

import numpy as np

from drift.data.geometry import global_to_local
from drift.data.scene import NUM_TRAJECTORY_POSES, Scene
from drift.registry import AGENTS
from drift.scoring.baselines import constant_velocity_poses


@AGENTS.register("human")
class HumanAgent:
    """The logged future (privileged: NAVSIM's HumanAgent reads the scene)."""

    privileged = True

    def plan(self, scene: Scene) -> np.ndarray:
        return scene.human_trajectory()


@AGENTS.register("constant_velocity")
class ConstantVelocityAgent:
    """navsim.md §5.1: pose_k = ((k + 1) · 0.5 · ‖v‖, 0, 0) for 8 poses; no sensors."""

    privileged = False

    def plan(self, scene: Scene) -> np.ndarray:
        return constant_velocity_poses(float(np.linalg.norm(scene.ego_status()[:2])))


@AGENTS.register("pdm_closed")
class PDMClosedAgent:
    """The cached PDM-Closed trajectory sampled at 0.5 s (privileged: it reads the map and agents).

    The v1-ranked one (``pdm_states``): a predictions file holds one plan per scene, so its
    EPDMS row scores the v1-ranked plan too, while the EP *reference* of EPDMS is the v2-ranked
    PDM-Closed (``pdm_states_v2``, navsim.md §4.1). On scenes where the rankings differ its EP
    in v2 is below 1; a v2 PDM-Closed row would need a second predictions file."""

    privileged = True

    def plan(self, scene: Scene) -> np.ndarray:
        if "pdm_states" not in scene.extras:
            from drift.errors import CacheError

            raise CacheError(
                f"scene {scene.token}: no PDM-Closed trajectory in the cache; rebuild it"
            )
        states = np.asarray(scene.extras["pdm_states"])[5 : 5 * NUM_TRAJECTORY_POSES + 1 : 5, :3]
        return global_to_local(states, scene.ego_pose).astype(np.float32)
