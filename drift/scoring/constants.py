"""Constants of NAVSIM's PDM scorer, each citing navsim.md."""

from __future__ import annotations

# navsim.md §3.3: nuPlan get_pacifica_parameters, defined once with the scene model
from drift.data.scene import (  # noqa: F401  (re-exported for the scorer's modules)
    EGO_FRONT_LENGTH,
    EGO_HALF_LENGTH,
    EGO_HALF_WIDTH,
    EGO_LENGTH,
    EGO_REAR_LENGTH,
    EGO_WIDTH,
    REAR_AXLE_TO_CENTER,
    WHEEL_BASE,
)

# navsim.md §3.3: the 11-value state vector (pdm_enums.StateIndex), rear-axle quantities
(
    X,
    Y,
    HEADING,
    VX,
    VY,
    AX,
    AY,
    STEERING_ANGLE,
    STEERING_RATE,
    ANGULAR_VELOCITY,
    ANGULAR_ACCELERATION,
) = range(11)
STATE_SIZE = 11


# navsim.md §3.1: proposal sampling, 40 poses at 0.1 s plus t = 0
NUM_PROPOSAL_STATES = 41
DT = 0.1
HORIZON_S = 4.0

# navsim.md §3.6: ego-area flag columns
MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC = range(3)
