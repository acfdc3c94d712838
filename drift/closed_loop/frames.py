"""One live simulation frame of every agent, in the SimLog's conventions (simulate.py).

The closed-loop parts exchange this record: the live simulation (sumo_run.py) produces it, the
observer (observe.py) turns frames into scenes and images, the metrics (metrics.py) read the
traffic lights and lanes. Rows follow ``_record`` in drift/data/synth/simulate.py, so a frame of
an unperturbed replay equals the SimLog's rows at that step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drift.data.synth.simulate import FRAME_STEPS, SimLog
from drift.errors import DriftError


@dataclass
class AgentFrame:
    """Every agent and traffic light at one step of a live simulation."""

    step: int  # recorded-step numbering of SimLog: the state after step + 1 simulationStep calls
    names: list[str]  # SUMO ids, vehicles first then persons, each in id order (as _record)
    kind: np.ndarray  # (n,) int8 KIND_VEHICLE / KIND_PEDESTRIAN
    vtype: list[str]
    dims: np.ndarray  # (n, 3) float64 length, width, height
    state: (
        np.ndarray
    )  # (n, 6) float64 front-bumper x, y, yaw (rad, CCW from +x), speed, lat. speed, accel
    lanes: list[str]  # SUMO lane id per agent, "" off-lane and for persons
    tl_states: list[str]  # per traffic light, in SimLog.tl_ids order: SUMO state string


def remove_from_frame(frame: AgentFrame, name: str) -> AgentFrame:
    """The frame without agent ``name`` (log-replay mode: the SUMO copy of the logged ego is
    not traffic for the planner's ghost ego, design §2); unchanged if it is not there."""
    keep = np.array([n != name for n in frame.names], dtype=bool)
    return AgentFrame(
        step=frame.step,
        names=[n for n in frame.names if n != name],
        kind=frame.kind[keep],
        vtype=[v for v, k in zip(frame.vtype, keep, strict=True) if k],
        dims=frame.dims[keep],
        state=frame.state[keep],
        lanes=[lane for lane, k in zip(frame.lanes, keep, strict=True) if k],
        tl_states=list(frame.tl_states),
    )


def recorded_frame(log: SimLog, step: int) -> AgentFrame:
    """The log's frame at a 0.5 s frame step: what LiveSim.frame() gives there in a replay the
    ego does not touch (between frame steps a SimLog holds only the ego-type vehicles)."""
    if step % FRAME_STEPS or not 0 <= step < len(log.step_start) - 1:
        raise DriftError(
            f"step {step}: a log has every agent only at steps that are multiples of "
            f"{FRAME_STEPS}, from 0 to {len(log.step_start) - 2}"
        )
    rows = np.arange(log.step_start[step], log.step_start[step + 1])
    agents = log.row_agent[rows]
    return AgentFrame(
        step=step,
        names=[log.agent_names[a] for a in agents],
        kind=log.agent_kind[agents],
        vtype=[log.agent_vtype[a] for a in agents],
        dims=log.agent_dims[agents],
        state=log.row_state[rows],
        lanes=[log.lane_names[code] if code >= 0 else "" for code in log.row_lane[rows]],
        tl_states=list(log.tl_states[step]),
    )
