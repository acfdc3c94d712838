"""One live simulation frame of every agent, in the SimLog's conventions (simulate.py).

The closed-loop parts exchange this record: the live simulation (sumo_run.py) produces it, the
observer (observe.py) turns frames into scenes and images, the metrics (metrics.py) read the
traffic lights and lanes. Rows follow ``_record`` in drift/data/synth/simulate.py, so a frame of
an unperturbed replay equals the SimLog's rows at that step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
