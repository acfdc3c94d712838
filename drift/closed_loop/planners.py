"""The planners a closed-loop episode can drive with, behind one call (issue 18).

``make_planner(spec)`` takes:
- ``logged_human``: the logged ego's own future, 8 poses at 0.5 s from the re-simulated track,
  made local to the ego's driven pose (closed loop's "human": the registered ``human`` agent
  reads a scene's logged future, which a live scene does not have);
- ``pdm_closed``: PDM-Closed run live at every decision on the live scene (privileged: map,
  route and agents; nuPlan's closed-loop reference planner), not the plan cached at build time;
- any other registered agent (``constant_velocity`` …): ``AGENTS.create(name).plan(scene)``;
- ``checkpoint:<run dir>``: a trained planner's final weights, on the live camera frames (or
  the BEV raster), command and ego status, its proposal noise drawn per scene and decision.

Each returns (8, 3) float poses (x, y, heading) in the local rear-axle frame of the current
driven pose. torch is imported by the checkpoint planner only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from drift.data.geometry import global_to_local
from drift.data.scene import CURRENT_FRAME, NUM_TRAJECTORY_POSES, Scene
from drift.errors import DriftError

CHECKPOINT_PREFIX = "checkpoint:"
STEPS_PER_POSE = 5  # 0.5 s poses of 0.1 s steps


@dataclass
class Decision:
    """What a planner may read at one decision besides the live scene and its frames."""

    index: int  # the decision's number in the episode (0 at the takeover)
    step: int  # the simulation's recorded-step number now
    layers: Any  # the map (drift/data/map.py MapLayers): privileged planners only
    logged_track: np.ndarray | None = None  # (n, 3) the logged ego's rear-axle track
    logged_first_step: int = 0  # the recorded step of logged_track[0]
    logged_states: np.ndarray | None = None  # (n, 11) its scorer states, row for row


class EpisodePlanner(Protocol):
    name: str

    def plan(self, scene: Scene, images: np.ndarray, decision: Decision) -> np.ndarray: ...


class AgentPlanner:
    """A registered agent on the live scene."""

    def __init__(self, name: str) -> None:
        from drift.registry import AGENTS

        if name == "human":
            raise DriftError(
                "closed loop: the human agent reads a scene's logged future, which a live scene "
                "has not; use logged_human (the re-simulated ego's own track)"
            )
        if name not in AGENTS:
            raise DriftError(
                f"closed loop: unknown planner {name!r}; valid: logged_human, pdm_closed, "
                f"checkpoint:<run dir>, {', '.join(n for n in AGENTS.names() if n != 'human')}"
            )
        self.name = name
        self.agent = AGENTS.create(name)

    def plan(self, scene: Scene, images: np.ndarray, decision: Decision) -> np.ndarray:
        return np.asarray(self.agent.plan(scene), dtype=np.float64)


class LoggedHuman:
    """The logged ego's next 4 s from its re-simulated track, local to the driven pose.

    Its default tracker is ``perfect``: log playback, the ego takes the logged states themselves
    at every 0.1 s step (:meth:`trajectory`), as nuPlan replays its expert with the log-future
    planner and perfect tracking; ``--tracker lqr`` drives the same plans through the LQR."""

    name = "logged_human"
    default_tracker = "perfect"
    # its plans exist only while the logged ego's track lasts: the episode ends with "log_end"
    # where the logged vehicle left the simulation (it arrived), as nuPlan's expert replay ends
    # with its log; held at its last pose it would stand in the lane, and in log-replay the
    # logged traffic behind it, which never saw it stop, drives into it
    follows_log = True

    def trajectory(self, decision: Decision, state: np.ndarray) -> np.ndarray:
        """(6, 11) the logged states of the next 0.5 s, row 0 the driven ``state``."""
        if decision.logged_states is None:
            raise DriftError("logged_human needs the logged ego states of the episode")
        now = decision.step - decision.logged_first_step
        rows = np.minimum(now + np.arange(STEPS_PER_POSE + 1), len(decision.logged_states) - 1)
        out = np.array(decision.logged_states[rows], dtype=np.float64)
        out[0] = state
        return out

    def plan(self, scene: Scene, images: np.ndarray, decision: Decision) -> np.ndarray:
        track = decision.logged_track
        if track is None:
            raise DriftError("logged_human needs the logged ego track of the episode")
        now = decision.step - decision.logged_first_step
        rows = now + STEPS_PER_POSE * np.arange(1, NUM_TRAJECTORY_POSES + 1)
        rows = np.minimum(rows, len(track) - 1)  # past the log's end: hold its last pose
        return global_to_local(track[rows], scene.ego_pose)


class PDMClosedLive:
    """PDM-Closed (navsim.md §4) planned on the live scene at every decision: the
    privileged reference of closed-loop driving (nuPlan's closed-loop PDM-Closed)."""

    name = "pdm_closed"

    def plan(self, scene: Scene, images: np.ndarray, decision: Decision) -> np.ndarray:
        from drift.scoring.curation import pdm_closed_inputs
        from drift.scoring.fast.pdm_closed import pdm_closed_fast

        result = pdm_closed_fast(decision.layers, *pdm_closed_inputs(scene))
        states = np.asarray(result.states)[STEPS_PER_POSE::STEPS_PER_POSE][
            :NUM_TRAJECTORY_POSES, :3
        ]
        return global_to_local(states, scene.ego_pose)


class CheckpointPlanner:
    """A trained run's planner on the live inputs (the batch drift/train/data.py makes)."""

    def __init__(self, run_dir: str, seed: int = 0, overrides: list[str] | None = None) -> None:
        import torch

        from drift.model.checkpoint import load_planner

        self.name = f"{CHECKPOINT_PREFIX}{run_dir}"
        self.torch = torch
        self.cfg, self.model, self.pca = load_planner(run_dir, overrides or ())
        self.inputs = self.model.inputs(self.cfg.model)
        self.seed = int(seed)
        self.alpha_row = self.model.proposal_alpha(1)

    def plan(self, scene: Scene, images: np.ndarray, decision: Decision) -> np.ndarray:
        from drift.data.synth.scenes import stable_hex
        from drift.experiments.predict import scene_noise

        torch = self.torch
        batch: dict[str, Any] = {
            "index": torch.tensor([0]),
            "command": torch.from_numpy(
                np.asarray(scene.driving_command[CURRENT_FRAME], np.float32)
            )[None],
            "ego": torch.from_numpy(np.asarray(scene.ego_status(), np.float32))[None],
        }
        if "frames" in self.inputs:
            frames = torch.from_numpy(np.array(images)).permute(0, 3, 1, 2).float() / 255.0
            batch["frames"] = frames[None]
        if "bev" in self.inputs:
            from drift.data.bev import BevSpec, rasterize

            spec = self.inputs["bev"] or BevSpec()
            batch["bev"] = torch.from_numpy(rasterize(scene, decision.layers, spec)).float()[None]
        noise = None
        if self.model.noise_dim is not None:
            # a draw per scene and decision, from the seed: the same seed, the same episode
            key = stable_hex(scene.token, decision.index)
            shape = (self.alpha_row.shape[1], self.model.noise_dim)
            noise = scene_noise(key, self.seed, shape)[None]
        with torch.no_grad():
            out = self.model.propose(batch, noise=noise)
        return out["trajectory"][0].numpy().astype(np.float64)


def planner_label(planner: str) -> str:
    """A planner as figures and titles name it: a checkpoint by its run's last two folders (its
    config hash and seed), not the absolute path of the machine that drove it."""
    if not planner.startswith(CHECKPOINT_PREFIX):
        return planner
    run = Path(planner[len(CHECKPOINT_PREFIX) :])
    return f"{CHECKPOINT_PREFIX}…/{run.parent.name}/{run.name}"


def make_planner(spec: str, seed: int = 0, overrides: list[str] | None = None) -> EpisodePlanner:
    """The planner named by ``spec`` (module docstring)."""
    if spec.startswith(CHECKPOINT_PREFIX):
        return CheckpointPlanner(spec[len(CHECKPOINT_PREFIX) :], seed, overrides)
    if spec == "logged_human":
        return LoggedHuman()
    if spec == "pdm_closed":
        return PDMClosedLive()
    return AgentPlanner(spec)


def check_plan(plan: Any) -> np.ndarray:
    """(8, 3) finite poses, else a DriftError saying what came back (the episode ends with a
    ``planner_error`` infraction, never the run)."""
    array = np.asarray(plan, dtype=np.float64)
    if array.shape != (NUM_TRAJECTORY_POSES, 3):
        raise DriftError(f"the planner returned shape {array.shape}, need (8, 3)")
    if not np.isfinite(array).all():
        raise DriftError("the planner returned a non-finite pose (NaN or inf)")
    return array
