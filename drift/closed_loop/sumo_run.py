"""A scene's SUMO simulation run again live, to hand its ego to a planner (issue 18 design §2).

``LiveSim`` starts libsumo with exactly the arguments and demand files of the recorded run
(simulate.py's ``demand_files`` and ``sumo_args``), only with ``--end`` later by the episode's
length (harmless: measured bit-equal, design §0), and subscribes to every agent as ``_record``
does, so that until the ego is touched each live frame equals the SimLog's rows.

libsumo holds one simulation per process (a C++ singleton, no connection object): one LiveSim
may be open at a time, and no simulate() (provenance.resolve) may run while it is. A second
LiveSim raises a DriftError; run concurrent episodes in separate processes.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from types import TracebackType

import numpy as np

from drift.closed_loop.frames import AgentFrame
from drift.closed_loop.provenance import SimRef
from drift.data.scene import EGO_FRONT_LENGTH
from drift.data.synth.sim_inputs import simulation_inputs
from drift.data.synth.simulate import (
    KIND_PEDESTRIAN,
    KIND_VEHICLE,
    PEDESTRIAN_DIMS,
    STEP_LENGTH,
    demand_files,
    subscription_vars,
    sumo_args,
    vehicle_dims,
    yaw_of_angle,
)
from drift.errors import DriftError

KEEP_ROUTE_FREE = 2  # moveToXY: map onto the nearest lane of any edge (design §2: followers
# and crossing traffic see the ego on the lane it is on; 1 would pin it to its route edges)
# SUMO speed-mode bits 3 (regard right of way at intersections) and 4 (brake for red lights)
# only, bits 0-2 (safe speed, max accel, max decel) off: a placed ego's position and speed come
# from moveToXY either way, but these two bits decide what it announces at a junction's links.
# With mode 0 (design §2) an ego placed along its own log changed its follower's speed by 1 m/s
# at a junction (tiny_cache scene 345db0e339dd593d, 0.5 m off after 2 s); with bits 3 and 4 kept
# every other agent stayed exactly on its log, 15 s in 10 bs3d and 10 DRT scenes tried. So other
# drivers expect the ego to keep the junction rules, as they would a human's car.
TAKEOVER_SPEED_MODE = 0b11000
_running: list[LiveSim] = []  # the LiveSim open in this process (libsumo allows one)


def sumo_angle(heading: float) -> float:
    """SUMO's angle (degrees clockwise from north, [0, 360)) of a yaw (rad, CCW from +x)."""
    return math.degrees(math.pi / 2 - heading) % 360.0


class LiveSim:
    """The simulation of ``ref`` running live, ``extra_s`` seconds past its recorded end.

    Steps are counted as SimLog's: after ``step_to(s)`` the live state is recorded step ``s``
    (the state after s + 1 ``simulationStep`` calls)."""

    def __init__(self, ref: SimRef, synth: dict, extra_s: float) -> None:
        self.ref = ref
        self.synth = synth
        self.extra_s = float(extra_s)
        self.calls = 0  # simulationStep calls so far: the live state is recorded step calls − 1
        self.n_steps = 0  # steps the run may take (its --end)
        self.tl_ids: list[str] = []  # SimLog.tl_ids order
        # SUMO id → kind, vtype, dims, taken when the agent enters (as _record does)
        self._agents: dict[str, tuple[int, str, tuple[float, float, float]]] = {}
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._sumo = None

    # ---- life -----------------------------------------------------------------------------
    def __enter__(self) -> LiveSim:
        self.start()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self.close()

    def start(self) -> None:
        if _running:
            raise DriftError(
                f"a live SUMO run ({_running[0].ref.log_name}) is already open in this process: "
                "libsumo runs one simulation per process; close it first or use another process"
            )
        import libsumo

        ref = self.ref
        inputs = simulation_inputs(ref.network, ref.split, self.synth)
        ix = inputs.index
        end = inputs.warmup_s + inputs.demand.duration_s + self.extra_s
        self._tmp = tempfile.TemporaryDirectory(prefix="drift-live-")
        files = demand_files(
            Path(self._tmp.name),
            ref.network,
            ref.sim_seed,
            inputs.edges,
            ix.passenger_edges,
            inputs.walk,
            ix.edge_length,
            inputs.first_lane,
            inputs.demand,
        )
        libsumo.start(sumo_args(ref.network, files, ref.sim_seed, end))
        _running.append(self)
        self._sumo = libsumo
        self.n_steps = int(round(end / STEP_LENGTH))  # as simulate() runs its recording
        self.tl_ids = list(libsumo.trafficlight.getIDList())

    def close(self) -> None:
        if self._sumo is not None:
            self._sumo.close()
            self._sumo = None
            _running.remove(self)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    @property
    def current_step(self) -> int:
        """The recorded step the live state is at (−1 before the first step)."""
        return self.calls - 1

    def _live(self):  # noqa: ANN202 (the libsumo module)
        if self._sumo is None:
            raise DriftError(f"the live SUMO run of {self.ref.log_name} is not open")
        return self._sumo

    # ---- stepping -------------------------------------------------------------------------
    def step(self) -> None:
        """One 0.1 s step; agents that entered are subscribed to as ``_record`` does."""
        sumo = self._live()
        if self.calls >= self.n_steps:
            raise DriftError(
                f"{self.ref.log_name}: the live run ends at step {self.n_steps - 1} "
                f"(recorded end + {self.extra_s:g} s); start it with a larger extra_s"
            )
        from libsumo import constants as tc

        vehicle_vars, person_vars = subscription_vars(tc)
        sumo.simulationStep()
        self.calls += 1
        for vid in sumo.simulation.getDepartedIDList():
            sumo.vehicle.subscribe(vid, vehicle_vars)
            vtype = sumo.vehicle.getTypeID(vid)
            self._agents[vid] = (KIND_VEHICLE, vtype, vehicle_dims(sumo, vid))
        for pid in sumo.simulation.getDepartedPersonIDList():
            sumo.person.subscribe(pid, person_vars)
            self._agents[pid] = (KIND_PEDESTRIAN, "pedestrian", PEDESTRIAN_DIMS)

    def step_to(self, step: int) -> None:
        """Step until the live state is recorded step ``step``."""
        if step < self.current_step:
            raise DriftError(
                f"{self.ref.log_name}: the live run is at step {self.current_step}, past {step}"
            )
        while self.current_step < step:
            self.step()

    # ---- reading --------------------------------------------------------------------------
    def frame(self) -> AgentFrame:
        """Every agent and light now, rows as ``_record`` writes them at a frame step."""
        sumo = self._live()
        from libsumo import constants as tc

        vehicles = sumo.vehicle.getAllSubscriptionResults()  # ids in SUMO's order, as recorded
        persons = sumo.person.getAllSubscriptionResults()
        names = [*vehicles, *persons]
        vvals, pvals = list(vehicles.values()), list(persons.values())
        nv, n = len(vvals), len(vvals) + len(pvals)
        state = np.zeros((n, 6), dtype=np.float64)
        if n:
            state[:, :2] = [v[tc.VAR_POSITION] for v in vvals] + [v[tc.VAR_POSITION] for v in pvals]
            state[:, 2] = [v[tc.VAR_ANGLE] for v in vvals] + [v[tc.VAR_ANGLE] for v in pvals]
            state[:, 3] = [v[tc.VAR_SPEED] for v in vvals] + [v[tc.VAR_SPEED] for v in pvals]
        if nv:  # pedestrians keep lateral speed and acceleration 0 (as recorded)
            state[:nv, 4] = [v[tc.VAR_SPEED_LAT] for v in vvals]
            state[:nv, 5] = [v[tc.VAR_ACCELERATION] for v in vvals]
        state[:, 2] = yaw_of_angle(state[:, 2])
        meta = [self._agents[a] for a in names]
        return AgentFrame(
            step=self.current_step,
            names=names,
            kind=np.array([m[0] for m in meta], dtype=np.int8),
            vtype=[m[1] for m in meta],
            dims=np.array([m[2] for m in meta], dtype=np.float64).reshape(-1, 3),
            state=state,
            lanes=[v[tc.VAR_LANE_ID] for v in vvals] + [""] * len(pvals),
            tl_states=[sumo.trafficlight.getRedYellowGreenState(t) for t in self.tl_ids],
        )

    def ego_present(self, ego_id: str) -> bool:
        """Whether the vehicle is still in the network (it leaves when its route ends)."""
        return ego_id in self._live().vehicle.getIDList()

    # ---- the ego --------------------------------------------------------------------------
    def take_over(self, ego_id: str) -> None:
        """From now on SUMO moves the ego only where ``place`` puts it: no lane changes of its
        own, and none of its speed checks except at junctions (TAKEOVER_SPEED_MODE)."""
        sumo = self._live()
        self._require(ego_id)
        sumo.vehicle.setSpeedMode(ego_id, TAKEOVER_SPEED_MODE)
        sumo.vehicle.setLaneChangeMode(ego_id, 0)

    def place(self, ego_id: str, x: float, y: float, heading: float) -> None:
        """Put the ego at a rear-axle pose (global frame) for the next step: SUMO positions a
        vehicle by its front-bumper centre and angle, and computes its speed from the move
        (design §2: exact to 0.000 m after the step)."""
        sumo = self._live()
        self._require(ego_id)
        front_x = x + EGO_FRONT_LENGTH * math.cos(heading)
        front_y = y + EGO_FRONT_LENGTH * math.sin(heading)
        sumo.vehicle.moveToXY(
            ego_id, "", -1, front_x, front_y, angle=sumo_angle(heading), keepRoute=KEEP_ROUTE_FREE
        )

    def _require(self, ego_id: str) -> None:
        if not self.ego_present(ego_id):
            raise DriftError(
                f"{self.ref.log_name}: vehicle {ego_id!r} is not in the network at step "
                f"{self.current_step} (not departed yet, or arrived)"
            )
