"""Constants of NAVSIM's PDM scorer, each citing navsim.md."""

from __future__ import annotations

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

# navsim.md §3.3: nuPlan get_pacifica_parameters
EGO_WIDTH = 2.297
EGO_HALF_WIDTH = 1.1485
EGO_FRONT_LENGTH = 4.049
EGO_REAR_LENGTH = 1.127
EGO_LENGTH = 5.176
EGO_HALF_LENGTH = 2.588
WHEEL_BASE = 3.089
REAR_AXLE_TO_CENTER = 1.461  # half_length − rear_length

# navsim.md §3.1: proposal sampling, 40 poses at 0.1 s plus t = 0
NUM_PROPOSAL_STATES = 41
DT = 0.1
HORIZON_S = 4.0

# navsim.md §3.6: ego-area flag columns
MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC = range(3)
