"""`drift`: the DRIFT planner, encoder + condition tokens + generator + aggregator (paper §III).

The assembly lives in drift/model/planner.py (the core builds its parts from the registries);
this file registers it under its planner name.
"""

from __future__ import annotations

from drift.model.planner import DriftPlanner
from drift.registry import PLANNERS

PLANNERS.register("drift")(DriftPlanner)
